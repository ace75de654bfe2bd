"""One clear line for what a file really is, and one way to stop every command: a checkpoint that carries code
(not "an interrupted write"), a full disk before any checkpoint (nothing to resume), a GIF or TGA image (a format
not supported, not a corrupt file), a metrics file whose numbers are strings, and SIGTERM / SIGINT to any casa
command, to the `casa ablate` runner alone included (exit 130, one line naming what was kept, the output lock
released, no child left running). Each test gives the input, the exit status and the words of the one line; the
signal tests run real processes."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from bad_input_helpers import FAST_TRAIN, assert_one_clear_line, edit_meta, error_lines, frame_file, run_casa, \
    train_argv
from test_faults import (CASA, SLOW_ENOUGH, _children, _ctrl_c_reaches_it, _Exploit, _wait_for,  # noqa: F401
                         trained_run)

# ----------------------------------------------------------------------------- 1. a checkpoint that carries code
def _payload_checkpoint(path: Path, marker: Path, step: int = 5) -> None:
    """A step-N.ckpt whose pickle runs `touch MARKER` if an unrestricted unpickler reads it."""
    import torch

    torch.save({"step": step, "pipeline": {"w": torch.zeros(2), "evil": _Exploit(marker)}}, path)


def _good_checkpoint(path: Path, step: int) -> None:
    import torch

    torch.save({"step": step, "pipeline": {"w": torch.zeros(2)}}, path)


CODE_WORDS = ["carries code", "do not load", "delete", "retrain"]


def test_a_checkpoint_that_carries_code_is_named_so_and_a_broken_one_as_an_interrupted_write(tmp_path):
    from casa_plugin.core.state_dicts import CarriesCode
    from casa_plugin.ns.checkpoint import load_state, newest_readable_checkpoint, step_checkpoint

    marker = tmp_path / "PWNED"
    models = tmp_path / "models"
    models.mkdir()
    _payload_checkpoint(models / "step-000000005.ckpt", marker)
    warnings = []
    # only a file that carries code: not "an interrupted write"
    with pytest.raises(ValueError) as refused:
        newest_readable_checkpoint(models, warn=warnings.append)
    text = str(refused.value)
    assert "step-000000005.ckpt" in text and all(w in text for w in CODE_WORDS), text
    assert "interrupted write" not in text and "restore a copy" not in text
    assert len(warnings) == 1 and "carries code" in warnings[0] and "step-000000005.ckpt" in warnings[0]
    with pytest.raises(CarriesCode, match="refused by the weights-only reader: this file carries code.*system"):
        load_state(models / "step-000000005.ckpt")
    with pytest.raises(ValueError, match="step-000000005.ckpt: .*carries code.*do not load it"):
        step_checkpoint(models, 5)
    # and a truncated one beside it: each named as what it is
    (models / "step-000000003.ckpt").write_bytes(b"PK\x03\x04 cut short")
    with pytest.raises(ValueError) as refused:
        newest_readable_checkpoint(models, warn=warnings.append)
    text = str(refused.value)
    assert "step-000000005.ckpt carries code" in text and "step-000000003.ckpt cannot be read (an interrupted write?)" \
        in text, text
    with pytest.raises(ValueError) as broken:
        step_checkpoint(models, 3)
    assert "interrupted write" in str(broken.value) and "carries code" not in str(broken.value)
    # an older good checkpoint is used; the newer one is skipped with a warning that says it carries code
    (models / "step-000000003.ckpt").unlink()
    _good_checkpoint(models / "step-000000002.ckpt", 2)
    warnings.clear()
    path, state = newest_readable_checkpoint(models, warn=warnings.append)
    assert path.name == "step-000000002.ckpt" and state["step"] == 2
    assert len(warnings) == 1 and "skipping checkpoint" in warnings[0] and "carries code" in warnings[0]
    assert not marker.exists()


@pytest.mark.slow
def test_extract_mesh_says_a_checkpoint_carries_code_in_one_line(trained_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(trained_run.parent, run)
    marker = tmp_path / "PWNED"
    for path in (run / "nerfstudio_models").glob("step-*.ckpt"):
        _payload_checkpoint(path, marker, step=2)
    for extra in ([], ["--step", "2"]):
        code, _, err = run_casa(["extract-mesh", "--load-config", run / "config.yml", "--resolution", "16",
                                 "--output", tmp_path / "m.ply", *extra], capsys)
        assert_one_clear_line(code, err, 2, ["step-000000002.ckpt", *CODE_WORDS])
        assert "interrupted write" not in error_lines(err)[0]
        assert not marker.exists() and not (tmp_path / "m.ply").exists()


# ----------------------------------------------------------------------------- 2. a full disk before any checkpoint
def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_a_full_disk_before_any_checkpoint_says_there_is_nothing_to_resume(tmp_path, monkeypatch):
    from casa_plugin import fileio
    from casa_plugin.ns.trainer import CheckpointWriteError
    from test_bad_runs import _fake_trainer

    trainer = _fake_trainer(tmp_path, 1.0)
    monkeypatch.setattr(fileio, "atomic_write", _no_space)
    with pytest.raises(CheckpointWriteError) as full:
        trainer.save_checkpoint(0)
    text = str(full.value)
    for words in ("no space left", "step 0", "no checkpoint was written", "nothing to resume", "free space",
                  "start the training again"):
        assert words in text, (words, text)
    assert "--resume" not in text
    assert not list((tmp_path / "models").glob("*"))  # nothing partial left


@pytest.mark.slow
def test_casa_train_on_a_full_disk_before_its_first_checkpoint_is_one_line(tiny_dataset, tmp_path, monkeypatch,
                                                                            capsys):
    import torch

    monkeypatch.setattr(torch, "save", _no_space)
    code, _, err = run_casa(train_argv(tiny_dataset, tmp_path / "out", "--max-num-iterations", "1",
                                       "--steps-per-save", "1"), capsys)
    assert_one_clear_line(code, err, 2, ["no space left", "nothing to resume", "start the training again"])
    assert "--resume" not in error_lines(err)[0]


# ----------------------------------------------------------------------------- 3. a GIF or TGA image
def _rgb_as(fmt: str, suffix: str, i: int = 0):
    """Frame i's RGB image saved as a FMT file (the same pixels), and meta_data.json pointed at it."""
    def change(data: Path):
        from PIL import Image

        png = frame_file(data, i, "rgb_path")
        other = png.with_suffix(suffix)
        with Image.open(png) as img:
            img.convert("RGB").save(other, format=fmt)
        png.unlink()
        edit_meta(data, lambda meta: meta["frames"][i].update(rgb_path=str(other.relative_to(data))))
    return change


IMAGE_FORMAT_CASES = [("gif", "GIF", ".gif"), ("tga", "TGA", ".tga")]


@pytest.mark.parametrize("reader", ["precompute", "train"])
@pytest.mark.parametrize("case", IMAGE_FORMAT_CASES, ids=[c[0] for c in IMAGE_FORMAT_CASES])
def test_a_gif_or_tga_image_is_an_unsupported_format_not_a_corrupt_file(case, reader, scene, tmp_path, capsys):
    from casa_plugin.dataset.images import ImageError, read_image

    _, fmt, suffix = case
    _rgb_as(fmt, suffix)(scene)
    argv = (["precompute", "--data", scene] if reader == "precompute"
            else train_argv(scene, tmp_path / "out", "--max-num-iterations", "1"))
    code, _, err = run_casa(argv, capsys)
    assert_one_clear_line(code, err, 2, ["frames[0].rgb_path", f"000000_rgb{suffix}",
                                         f"{fmt} images are not supported", "PNG", "JPEG", "convert it",
                                         "000000_rgb.png"])
    line = error_lines(err)[0]
    assert "corrupt" not in line and "truncated" not in line
    with pytest.raises(ImageError, match=f"{fmt} images are not supported"):  # the dataparser's reader too
        read_image(frame_file(scene, 0, "rgb_path"))


# ----------------------------------------------------------------------------- 4. a metrics file with strings
def _eval_json(fscore) -> dict:
    return {"metrics": {"acc": 0.01, "comp": 0.02, "prec": 0.9, "recall": 0.8, "fscore": fscore},
            "regions": {"planar": {"fscore": 0.9}}, "parameters": {"threshold": 0.05}}


def test_casa_report_run_refuses_a_metrics_file_whose_numbers_are_strings(tiny_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yml").write_text("# never read: the metrics are refused first\n")
    bad = tmp_path / "metrics.json"
    bad.write_text(json.dumps(_eval_json("0.9")))
    argv = ["report", "run", run, "--data", tiny_dataset, "--mesh", tiny_dataset / "gt_mesh.ply", "--no-sharpness",
            "--output", tmp_path / "page.html"]
    code, _, err = run_casa([*argv, "--metrics", bad], capsys)
    assert_one_clear_line(code, err, 2, [str(bad), "'metrics.fscore'", '"0.9"', "not a number", "casa eval"])
    # the same string in the file to compare with
    good = tmp_path / "good.json"
    good.write_text(json.dumps(_eval_json(0.9)))
    code, _, err = run_casa([*argv, "--metrics", good, "--reference", bad], capsys)
    assert_one_clear_line(code, err, 2, ["--reference", str(bad), "'metrics.fscore'", "not a number"])
    assert not (tmp_path / "page.html").exists()


def test_the_ablation_tables_refuse_a_status_whose_numbers_are_strings(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "abl"
    row = out / "runs" / "components" / "monosdf-uniform" / "seed0"
    row.mkdir(parents=True)
    (row / "status.json").write_text(json.dumps(
        {"table": "components", "row": "MonoSDF (uniform)", "seed": 0, "method": "casa-monosdf", "state": "finished",
         "metrics": _eval_json(0.9)["metrics"], "regions": {"planar": "0.5"}}))
    code, _, err = run_casa(["ablate", "--table", "components", "--row", "MonoSDF (uniform)", "--data", tiny_dataset,
                             "--output", out, "--report-only"], capsys)
    assert_one_clear_line(code, err, 2, [str(row / "status.json"), "'regions.planar'", "not a number"])


# ----------------------------------------------------------------------------- 5. SIGTERM = Ctrl-C in every command
@pytest.mark.parametrize("command", ["eval", "extract-mesh", "ablate", "synth"])
def test_sigterm_stops_any_command_like_ctrl_c(command, tmp_path, monkeypatch, capsys):
    """Whatever the command, SIGTERM in the middle of it: exit 130 and one `casa CMD: interrupted (SIGTERM)` line, no
    traceback, and the handler that was there before is put back."""
    import importlib
    import time

    module = importlib.import_module("casa_plugin.cli." + {"eval": "evaluate", "extract-mesh": "extract_mesh"}.get(
        command, command))

    def signalled(args):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(10)  # the signal ends this
        raise AssertionError("SIGTERM did not interrupt the command")

    monkeypatch.setattr(module, "run", signalled)
    before = signal.getsignal(signal.SIGTERM)
    argv = {"eval": ["eval", "--mesh", "m.ply", "--gt", "g.ply", "--protocol", "scannet", "--output",
                     tmp_path / "e.json"],
            "extract-mesh": ["extract-mesh", "--load-config", "c.yml", "--output", tmp_path / "m.ply"],
            "ablate": ["ablate", "--output", tmp_path / "abl"],
            "synth": ["synth", "--output", tmp_path / "scene"]}[command]
    code, _, err = run_casa(argv, capsys)
    assert code == 130 and "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith(f"casa {command}: interrupted (SIGTERM)")]
    assert len(lines) == 1 and "nothing partial was written" in lines[0], err
    if command in ("eval", "extract-mesh"):  # a file output: named
        assert str(argv[-1]) + " was not written" in lines[0]
    assert signal.getsignal(signal.SIGTERM) == before


def _lines_of(stream, into: list) -> threading.Thread:
    thread = threading.Thread(target=lambda: into.extend(iter(stream.readline, "")), daemon=True)
    thread.start()
    return thread


@pytest.mark.slow
def test_sigterm_to_extract_mesh_is_130_and_one_line(trained_run, tmp_path):
    """A real `casa extract-mesh` (a dense 256^3 grid: long enough) gets SIGTERM once it has loaded its checkpoint."""
    mesh = tmp_path / "mesh.ply"
    proc = subprocess.Popen([*CASA, "extract-mesh", "--load-config", str(trained_run), "--resolution", "256",
                             "--levels", "1", "--output", str(mesh)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    out: list = []
    reader = _lines_of(proc.stdout, out)
    try:
        _wait_for(lambda: any("casa extract-mesh: checkpoint" in line for line in out) or proc.poll() is not None,
                  180, "the checkpoint line")
        assert proc.poll() is None, "".join(out)
        proc.send_signal(signal.SIGTERM)
        err = proc.stderr.read()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=10)
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith("casa extract-mesh: interrupted")]
    assert len(lines) == 1 and "SIGTERM" in lines[0] and f"{mesh} was not written" in lines[0], err[-2000:]
    assert not mesh.exists()


# ----------------------------------------------------------------------------- 5/6. a signal to the ablate runner
ROWS = ("MonoSDF (uniform)", "+CALADT (uniform priors)")
SLUGS = ("monosdf-uniform", "caladt-uniform-priors")


def _trainings(pid: int) -> list:
    import psutil

    found = []
    for child in _children(pid):
        try:
            if child.cmdline()[3:4] == ["train"]:
                found.append(child)
        except psutil.Error:  # a child that just ended
            continue
    return found


@pytest.mark.slow
@pytest.mark.parametrize("sig,jobs", [(signal.SIGTERM, 1), (signal.SIGTERM, 2), (signal.SIGINT, 2)],
                         ids=["sigterm-jobs-1", "sigterm-jobs-2", "sigint-jobs-2"])
def test_a_signal_to_the_ablate_runner_alone_stops_its_trainings_and_releases_the_lock(sig, jobs, tiny_with_caches,
                                                                                      tmp_path):
    """`kill -TERM` / `kill -INT` to the runner's PID only (as a script or a scheduler sends it; its trainings get
    nothing): the runner stops its trainings (SIGTERM, then SIGKILL), records their rows as interrupted, prints one
    line naming them and the command that resumes them, releases OUT/.casa-ablate.lock and exits 130; no child is
    left running."""
    import psutil

    from casa_plugin.experiments.ablation import LOCK_FILE

    data = tmp_path / "scene"
    shutil.copytree(tiny_with_caches, data)
    out = tmp_path / "abl"
    rows = ROWS[:jobs]
    argv = [*CASA, "ablate", "--table", "components", "--data", str(data), "--resolution", "16", "--output", str(out),
            "--jobs", str(jobs)]
    for row in rows:
        argv += ["--row", row]
    argv += ["--", *FAST_TRAIN, *SLOW_ENOUGH]
    runner = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                              start_new_session=True, preexec_fn=_ctrl_c_reaches_it)
    try:
        _wait_for(lambda: len(_trainings(runner.pid)) == jobs or runner.poll() is not None, 240,
                  f"{jobs} training(s)")
        assert runner.poll() is None, runner.stderr.read()[-3000:]
        assert (out / LOCK_FILE).is_file()
        everyone = _children(runner.pid)
        os.kill(runner.pid, sig)  # the runner alone, not its process group
        _, err = runner.communicate(timeout=120)
    finally:
        if runner.poll() is None:
            runner.kill()
            runner.wait()
    _, alive = psutil.wait_procs(everyone, timeout=30)
    assert not alive, [p.cmdline() for p in alive]
    assert runner.returncode == 130, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    lines = [line for line in err.splitlines() if line.startswith("casa ablate: interrupted")]
    assert len(lines) == 1, err[-3000:]
    line = lines[0]
    assert signal.Signals(sig).name in line and "run the same casa ablate command again to resume" in line, line
    assert f"the output lock {out / LOCK_FILE} is released" in line, line
    assert not (out / LOCK_FILE).exists()
    for row, slug in zip(rows, SLUGS):
        assert f"components / {row} / seed 0" in line, line
        status = json.loads((out / "runs" / "components" / slug / "seed0" / "status.json").read_text())
        assert status["state"] == "interrupted" and "metrics" not in status, status
