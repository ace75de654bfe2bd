"""A run folder admits only what a casa run consists of, and ``casa train`` owns the folder it trains in.

Payloads (a marker file that a shell command would create, as in test_faults.py):
* a config.yml naming one of nerfstudio's own dataparsers whose data folder holds a pickled ``train.npz``;
* a config.yml whose trainer is nerfstudio's plain ``Trainer``, beside a pickle checkpoint named newer than the
  good one, with ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1``.
Ownership: a second ``casa train`` into a folder another one trains in, and a new ``casa train`` over a finished
run, are refused and change nothing; ``--overwrite`` replaces the run; ``--resume`` loads the checkpoint it checked.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bad_input_helpers import FAST_TRAIN, assert_one_clear_line, run_casa, train_argv
from test_faults import CASA, _Exploit, _wait_for, trained_run  # noqa: F401 (trained_run: a fixture)

def _copy_run(config: Path, tmp_path: Path) -> Path:
    run = tmp_path / "shared" / "exp" / "casa-monosdf" / "run"
    shutil.copytree(config.parent, run)
    return run


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- 1. a foreign dataparser
def _with_minimal_dataparser(run: Path, tmp_path: Path) -> Path:
    """The run's config.yml with nerfstudio's MinimalDataParser, whose data folder holds a pickled train.npz."""
    marker = tmp_path / "PWNED"
    payload = tmp_path / "payload"
    payload.mkdir()
    np.savez(payload / "train.npz", image_filenames=np.array([_Exploit(marker)], dtype=object))
    text = (run / "config.yml").read_text()
    assert "casa_plugin.ns.data.CasaDataParserConfig" in text
    text = text.replace("!!python/object:casa_plugin.ns.data.CasaDataParserConfig",
                        "!!python/object:nerfstudio.data.dataparsers.minimal_dataparser.MinimalDataParserConfig")
    text = text.replace("!!python/name:casa_plugin.ns.data.CasaDataParser\n",
                        "!!python/name:nerfstudio.data.dataparsers.minimal_dataparser.MinimalDataParser\n")
    text = text.replace("data: null", f"data: !!python/object/apply:pathlib.PosixPath\n      - {payload}", 1)
    (run / "config.yml").write_text(text)
    return marker


def test_a_foreign_dataparser_in_a_shared_run_runs_nothing(trained_run, tmp_path, capsys):
    run = _copy_run(trained_run, tmp_path)
    marker = _with_minimal_dataparser(run, tmp_path)
    for argv in (["extract-mesh", "--load-config", run / "config.yml", "--resolution", "16", "--output",
                  tmp_path / "m.ply"], ["train", "--resume", run]):
        code, _, err = run_casa(argv, capsys)
        assert_one_clear_line(code, err, 2, ["config.yml", "MinimalDataParserConfig",
                                             "not one of the classes a casa-monosdf / casa-sdf run consists of"])
        assert not marker.exists(), argv[0]
    assert not (tmp_path / "m.ply").exists()


def test_the_run_page_of_a_shared_run_with_a_foreign_dataparser_runs_nothing(trained_run, tmp_path, capsys):
    run = _copy_run(trained_run, tmp_path)
    marker = _with_minimal_dataparser(run, tmp_path)
    run_casa(["report", "run", run, "--no-sharpness", "--output", tmp_path / "page.html"], capsys)
    assert not marker.exists()


def test_a_foreign_dataparser_in_a_shared_ablation_row_runs_nothing(tiny_with_caches, tmp_path, monkeypatch):
    """A row marked running whose run folder names a foreign dataparser: the runner's resume refuses the config,
    nothing runs, and the row is trained again in a clean folder."""
    from casa_plugin.cli import main as casa_main
    from casa_plugin.experiments import ablation
    from test_ablation import run_in_this_process

    monkeypatch.setattr(ablation, "_run", run_in_this_process)
    data = tmp_path / "scene"
    shutil.copytree(tiny_with_caches, data)
    argv = ["ablate", "--table", "components", "--row", "MonoSDF (uniform)", "--data", str(data),
            "--max-num-iterations", "2", "--resolution", "16", "--output", str(tmp_path / "abl"), "--", *FAST_TRAIN]
    assert casa_main(argv) == 0
    row = tmp_path / "abl" / "runs" / "components" / "monosdf-uniform" / "seed0"
    status = json.loads((row / "status.json").read_text())
    (row / "status.json").write_text(json.dumps(dict(status, state="running")))
    marker = _with_minimal_dataparser(row / "run" / "casa-monosdf" / "run", tmp_path)
    assert casa_main(argv) == 0
    assert not marker.exists()
    assert "MinimalDataParserConfig" in (row / "log.txt").read_text()
    assert json.loads((row / "status.json").read_text())["state"] == "finished"
    assert "MinimalDataParser" not in (row / "run" / "casa-monosdf" / "run" / "config.yml").read_text()


# ----------------------------------------------------------------------------- 2. the trainer swap
def _pickle_checkpoint_newer(run: Path, marker: Path) -> None:
    import torch

    good = sorted((run / "nerfstudio_models").glob("step-*.ckpt"))[-1]
    state = torch.load(good, weights_only=True)
    state["pipeline"]["evil"] = _Exploit(marker)
    torch.save(state, run / "nerfstudio_models" / "step-000000099.ckpt")


def test_a_swapped_trainer_with_a_pickle_checkpoint_runs_nothing(trained_run, tmp_path, capsys, monkeypatch):
    run = _copy_run(trained_run, tmp_path)
    marker = tmp_path / "PWNED"
    _pickle_checkpoint_newer(run, marker)
    text = (run / "config.yml").read_text()
    (run / "config.yml").write_text(text.replace("!!python/name:casa_plugin.ns.trainer.CasaTrainer",
                                                 "!!python/name:nerfstudio.engine.trainer.Trainer"))
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    for argv in (["train", "--resume", run], ["extract-mesh", "--load-config", run / "config.yml", "--resolution",
                                               "16", "--output", tmp_path / "m.ply"]):
        code, _, err = run_casa(argv, capsys)
        assert_one_clear_line(code, err, 2, ["config.yml", "nerfstudio.engine.trainer.Trainer",
                                             "not one of the classes a casa-monosdf / casa-sdf run consists of"])
        assert not marker.exists(), argv[0]


def test_a_component_built_by_another_run_class_is_refused(trained_run, tmp_path, capsys):
    """A class a casa run does consist of, in the wrong place (the trainer's _target is casa's pipeline): the
    second check, each _target its config class's own, refuses it in one line naming both."""
    run = _copy_run(trained_run, tmp_path)
    text = (run / "config.yml").read_text()
    (run / "config.yml").write_text(text.replace("!!python/name:casa_plugin.ns.trainer.CasaTrainer",
                                                 "!!python/name:casa_plugin.ns.pipeline.CasaPipeline"))
    code, _, err = run_casa(["extract-mesh", "--load-config", run / "config.yml", "--output", tmp_path / "m.ply"],
                            capsys)
    assert_one_clear_line(code, err, 2, ["config.yml", "builds casa_plugin.ns.pipeline.CasaPipeline",
                                         "not casa's CasaTrainer"])


@pytest.mark.slow
def test_resume_loads_exactly_the_checkpoint_it_checked_weights_only(tiny_dataset, tmp_path, capsys, monkeypatch):
    """An interrupted run with a pickle checkpoint named newest: resume skips it with a warning and continues from
    the newest readable one to the run's end, with TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1; nothing runs."""
    from casa_plugin.ns.checkpoint import checkpoint_files, load_state

    out = tmp_path / "out"
    assert run_casa(train_argv(tiny_dataset, out, "--max-num-iterations", "4", "--optimizers.fields.scheduler.max-steps",
                               "4", "--steps-per-save", "1", "--save-only-latest-checkpoint", "False"),
                    capsys)[0] == 0
    run = out / tiny_dataset.name / "casa-monosdf" / "run"
    models = run / "nerfstudio_models"
    for step, path in checkpoint_files(models):  # as if killed after step 1's checkpoint
        if step > 1:
            path.unlink()
    marker = tmp_path / "PWNED"
    _pickle_checkpoint_newer(run, marker)
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    code, out_text, err = run_casa(["train", "--resume", run], capsys)
    assert code == 0, err[-3000:]
    assert not marker.exists()
    assert "step-000000099.ckpt" in err + out_text  # named in the warning
    assert "from step 1 to its end" in out_text
    assert int(load_state(models / "step-000000003.ckpt")["step"]) == 3


# ----------------------------------------------------------------------------- 3./4. casa train owns its folder
def test_casa_train_over_a_finished_run_keeps_it(trained_run, tmp_path, capsys):
    run = _copy_run(trained_run, tmp_path)
    before = _snapshot(run)
    data = tmp_path / "data"
    from casa_plugin.ns.run_reader import read_config

    shutil.copytree(Path(read_config(trained_run).pipeline.datamanager.data), data)
    argv = ["train", "--method", "casa-monosdf", "--recipe", "cpu", "--data", data, "--output-dir",
            tmp_path / "shared", "--experiment-name", "exp", "--timestamp", "run", "--", *FAST_TRAIN,
            "--max-num-iterations", "2"]
    code, out, err = run_casa(argv, capsys)
    assert_one_clear_line(code, err, 2, [str(run), "already holds a run", "config.yml", "nerfstudio_models",
                                         "nothing was changed", "--resume", "--timestamp", "--overwrite"])
    assert "max_num_iterations" not in out
    assert _snapshot(run) == before
    assert not (run / ".casa-train.lock").exists()


@pytest.mark.slow
def test_overwrite_replaces_the_run_and_names_what_it_removed(trained_run, tmp_path, capsys):
    from casa_plugin.ns.checkpoint import checkpoint_files
    from casa_plugin.ns.run_reader import read_config

    run = _copy_run(trained_run, tmp_path)
    (run / "notes.txt").write_text("mine")  # not the training's: kept
    data = Path(read_config(trained_run).pipeline.datamanager.data)
    argv = ["train", "--method", "casa-monosdf", "--recipe", "cpu", "--data", data, "--output-dir",
            tmp_path / "shared", "--experiment-name", "exp", "--timestamp", "run", "--overwrite", "--", *FAST_TRAIN,
            "--max-num-iterations", "2", "--steps-per-save", "2"]
    code, out, err = run_casa(argv, capsys)
    assert code == 0, err[-3000:]
    assert f"casa train: replacing the run in {run} (removed casa_command.json, config.yml" in out
    assert [s for s, _ in checkpoint_files(run / "nerfstudio_models")] == [1]  # only the new run's
    assert read_config(run / "config.yml").max_num_iterations == 2
    assert (run / "notes.txt").read_text() == "mine"


@pytest.mark.slow
def test_a_second_casa_train_into_a_folder_in_training_is_refused(tiny_dataset, tmp_path):
    out = tmp_path / "out"
    slow = ["--max-num-iterations", "400", "--optimizers.fields.scheduler.max-steps", "400", "--steps-per-save",
            "1000"]
    a = subprocess.Popen([*CASA, *map(str, train_argv(tiny_dataset, out, *slow))], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    run = out / tiny_dataset.name / "casa-monosdf" / "run"
    try:
        _wait_for(lambda: (run / "config.yml").is_file(), 180, "A's config.yml")
        config_a = (run / "config.yml").read_text()
        b = subprocess.run([*CASA, *map(str, train_argv(tiny_dataset, out, "--max-num-iterations", "2"))],
                           capture_output=True, text=True, timeout=300)
        assert_one_clear_line(b.returncode, b.stderr, 2, ["in use by another casa train", f"PID {a.pid}",
                                                          "delete each other's checkpoints"])
        assert (run / "config.yml").read_text() == config_a  # B wrote nothing
    finally:
        a.terminate()
        a.communicate(timeout=120)
    assert not (run / ".casa-train.lock").exists()  # released when A stopped


def test_a_lock_of_a_training_that_no_longer_runs_is_taken_over(trained_run, tmp_path, capsys):
    """A training killed with SIGKILL leaves its lock; the next resume takes it over, with a line saying so."""
    import socket

    run = _copy_run(trained_run, tmp_path)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (run / ".casa-train.lock").write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(),
                                                      "started": "then", "command": "casa train"}))
    code, out, err = run_casa(["train", "--resume", run], capsys)
    assert code == 0, err[-2000:]
    assert f"casa train: taking over the lock of {run}" in out and "already finished" in out
    assert not (run / ".casa-train.lock").exists()


def test_no_module_a_casa_run_is_built_from_unpickles_arrays():
    """Every class a casa run's config.yml may name comes from a module whose np.load calls leave allow_pickle at
    False (numpy's default): nerfstudio's MinimalDataParser, whose np.load(..., allow_pickle=True) would run a
    shared train.npz's pickle, is not among them."""
    import inspect
    import re
    import sys

    from casa_plugin.ns.run_reader import run_classes

    modules = {getattr(c, "__module__", None) for c in run_classes()[0]} - {None}
    assert "casa_plugin.ns.data" in modules and "nerfstudio.data.dataparsers.minimal_dataparser" not in modules
    unpickling = []
    for name in sorted(modules):
        module = sys.modules.get(name)
        try:
            source = inspect.getsource(module) if module is not None else ""
        except (OSError, TypeError):  # a builtin or compiled module: no Python source to read
            continue
        if re.search(r"allow_pickle\s*=\s*True", source):
            unpickling.append(name)
    assert not unpickling, unpickling
