"""Faults a careful user or an attacker meets: a shared run folder that carries code, Ctrl-C, two runners on one
output folder, a killed runner, a full disk, read-only outputs, unit mix-ups, prior-name collisions. Each test
gives the input, the exit status, the words of the one-line message and what is on disk afterwards. The
Ctrl-C, lock and orphan tests run real processes."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bad_input_helpers import FAST_TRAIN, assert_one_clear_line, edit_meta, run_casa, train_argv

CASA = [sys.executable, "-m", "casa_plugin.cli"]
#: a payload that runs a shell command if anything constructs it
PAYLOAD = '_payload: !!python/object/apply:os.system ["touch {marker}"]\n'


@pytest.fixture(scope="module")
def trained_run(tiny_dataset, tmp_path_factory) -> Path:
    """config.yml of a 3-step casa-monosdf run on `tiny`."""
    from casa_plugin.cli import main

    out = tmp_path_factory.mktemp("faults-run")
    assert main([str(a) for a in train_argv(tiny_dataset, out, "--max-num-iterations", "3",
                                            "--steps-per-save", "3")]) == 0
    return out / tiny_dataset.name / "casa-monosdf" / "run" / "config.yml"


def _copy_with_payload(config: Path, tmp_path: Path) -> tuple:
    run = tmp_path / "shared" / "exp" / "casa-monosdf" / "run"
    shutil.copytree(config.parent, run)
    marker = tmp_path / "PWNED"
    with (run / "config.yml").open("a") as handle:
        handle.write(PAYLOAD.format(marker=marker))
    return run, marker


# ----------------------------------------------------------------------------- a shared run folder runs no code
def test_a_config_payload_runs_nothing_in_extract_mesh_and_resume(trained_run, tmp_path, capsys):
    run, marker = _copy_with_payload(trained_run, tmp_path)
    for argv in (["extract-mesh", "--load-config", run / "config.yml", "--resolution", "16", "--output",
                  tmp_path / "m.ply"], ["train", "--resume", run]):
        code, _, err = run_casa(argv, capsys)
        assert_one_clear_line(code, err, 2, ["config.yml", "refused YAML tag", "os.system", "line"])
        assert not marker.exists(), argv[0]
    assert not (tmp_path / "m.ply").exists()


def test_a_config_payload_runs_nothing_when_ablate_resumes_a_row(tiny_with_caches, tmp_path, monkeypatch):
    """A row marked running whose run folder carries a payload: the runner's resume refuses the config (one line
    in the row's log), no code runs, and the row is trained again from the start in a clean folder."""
    from casa_plugin.cli import main as casa_main
    from casa_plugin.experiments import ablation
    from test_ablation import run_in_this_process

    monkeypatch.setattr(ablation, "_run", run_in_this_process)
    data = tmp_path / "scene"
    shutil.copytree(tiny_with_caches, data)
    argv = ["ablate", "--table", "components", "--row", "MonoSDF (uniform)", "--data", str(data),
            "--max-num-iterations", "2", "--resolution", "16", "--output", str(tmp_path / "abl"), "--",
            *FAST_TRAIN]
    assert casa_main(argv) == 0
    row = tmp_path / "abl" / "runs" / "components" / "monosdf-uniform" / "seed0"
    status = json.loads((row / "status.json").read_text())
    (row / "status.json").write_text(json.dumps(dict(status, state="running")))
    marker = tmp_path / "PWNED"
    config = row / "run" / "casa-monosdf" / "run" / "config.yml"
    config.write_text(config.read_text() + PAYLOAD.format(marker=marker))
    assert casa_main(argv) == 0
    assert not marker.exists()
    log = (row / "log.txt").read_text()
    assert "refused YAML tag '!!python/object/apply:os.system'" in log
    assert json.loads((row / "status.json").read_text())["state"] == "finished"
    assert "os.system" not in config.read_text()  # retrained in a clean folder


def test_a_truncated_config_is_one_line(trained_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(trained_run.parent, run)
    text = (run / "config.yml").read_text()
    (run / "config.yml").write_text(text[: len(text) // 3] + "\n  broken: [unclosed\n")
    code, _, err = run_casa(["extract-mesh", "--load-config", run / "config.yml", "--output", tmp_path / "m.ply"],
                            capsys)
    assert_one_clear_line(code, err, 2, ["config.yml cannot be read as a config", "line"])


def test_the_safe_loader_builds_what_nerfstudio_builds(trained_run):
    """The safe reader constructs the same config as nerfstudio's unrestricted yaml.Loader."""
    import yaml

    from casa_plugin.ns.run_reader import read_config

    ours = read_config(trained_run)
    theirs = yaml.load(trained_run.read_text(), Loader=yaml.Loader)
    assert ours == theirs and type(ours).__name__ == "TrainerConfig"


class _Exploit:
    """Pickles to os.system(...): what a malicious checkpoint holds."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_checkpoints_are_loaded_weights_only_even_when_torch_is_told_otherwise(trained_run, tmp_path, capsys,
                                                                             monkeypatch):
    """`-- --load-dir D --load-step N` and `--load-checkpoint F` go through the weights-only reader, also with
    TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1 (which turns the host's own torch.load into a full unpickler)."""
    import torch

    models = tmp_path / "models"
    marker = tmp_path / "PWNED"
    models.mkdir()
    state = torch.load(sorted((trained_run.parent / "nerfstudio_models").glob("*.ckpt"))[-1], weights_only=True)
    state["pipeline"]["evil"] = _Exploit(marker)
    torch.save(state, models / "step-000000002.ckpt")
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    data = Path(trained_run.parent.parent.parent.parent)  # OUT/<experiment>: the experiment is tiny's name
    from casa_plugin.ns.run_reader import read_config

    data = Path(read_config(trained_run).pipeline.datamanager.data)
    for extra in (["--load-dir", models, "--load-step", "2"], ["--load-checkpoint", models / "step-000000002.ckpt"]):
        code, _, err = run_casa(train_argv(data, tmp_path / "out", "--max-num-iterations", "2", *map(str, extra)),
                                capsys)
        assert_one_clear_line(code, err, 2, ["refused by the weights-only reader", "system"])
        assert not marker.exists()


def test_an_unsafe_angmf_checkpoint_is_refused_in_one_line(tiny_dataset, tmp_path, capsys):
    import torch

    marker = tmp_path / "PWNED"
    torch.save({"model": {"w": _Exploit(marker)}}, tmp_path / "scannet.pt")
    data = tmp_path / "scene"
    shutil.copytree(tiny_dataset, data)
    code, _, err = run_casa(["precompute", "--data", data, "--kappa", "angmf", "--angmf-checkpoint",
                             tmp_path / "scannet.pt"], capsys)
    assert_one_clear_line(code, err, 2, ["scannet.pt", "refused by the weights-only reader", "system"])
    assert "weights_only=False" not in err and len(err.strip().splitlines()) <= 3
    assert not marker.exists()


# ----------------------------------------------------------------------------- Ctrl-C, locks, orphans (processes)
def _wait_for(predicate, timeout: float, what: str):
    end = time.time() + timeout
    while time.time() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _checkpoints(folder: Path):
    return sorted(folder.rglob("step-*.ckpt"))


def _ctrl_c_reaches_it() -> None:
    """preexec_fn: the child starts with SIGINT's default action and unblocked, as a command typed in a terminal
    does, whatever the test worker that starts it inherited (a worker can run with SIGINT ignored or blocked)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


SLOW_ENOUGH = ["--max-num-iterations", "60", "--optimizers.fields.scheduler.max-steps", "60", "--steps-per-save", "5"]


@pytest.mark.slow
def test_ctrl_c_stops_casa_train_with_130_and_names_the_checkpoint(tiny_dataset, tmp_path):
    argv = [*CASA, *map(str, train_argv(tiny_dataset, tmp_path / "out", *SLOW_ENOUGH))]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_ctrl_c_reaches_it)
    _wait_for(lambda: _checkpoints(tmp_path / "out"), 120, "the first checkpoint")
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert "config written" not in out and "Traceback" not in err
    lines = [l for l in err.splitlines() if l.startswith("casa: error: ")]
    assert len(lines) == 1 and "training interrupted at step" in lines[0] and "casa train --resume" in lines[0]
    assert "step-0000000" in lines[0]  # the last checkpoint, by name


def _ablate_argv(data: Path, out: Path, *more: str) -> list:
    return [*CASA, "ablate", "--table", "components", "--row", "MonoSDF (uniform)", "--data", str(data),
            "--resolution", "16", "--output", str(out), *more, "--", *FAST_TRAIN, *SLOW_ENOUGH]


def _children(pid: int):
    import psutil

    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


@pytest.mark.slow
def test_runners_lock_their_output_and_a_killed_runner_takes_its_training_along(tiny_with_caches, tmp_path):
    """Runner A trains; runner B on the same output refuses (one line naming A's PID); A is killed with SIGKILL:
    its training child dies with it; runner C takes over the stale lock and resumes the row to its end."""
    import psutil

    data = tmp_path / "scene"
    shutil.copytree(tiny_with_caches, data)
    out = tmp_path / "abl"
    a = subprocess.Popen(_ablate_argv(data, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for(lambda: _checkpoints(out / "runs"), 180, "runner A's first checkpoint")
    b = subprocess.run(_ablate_argv(data, out), capture_output=True, text=True, timeout=120)
    assert_one_clear_line(b.returncode, b.stderr, 2, ["in use by another casa ablate", f"PID {a.pid}", "--wait"])
    children = _children(a.pid)
    assert any("train" in " ".join(c.cmdline()) for c in children)
    a.kill()  # SIGKILL: no handler runs in the runner
    a.wait()
    gone, alive = psutil.wait_procs(children, timeout=30)
    assert not alive, [c.cmdline() for c in alive]
    row = out / "runs" / "components" / "monosdf-uniform" / "seed0"
    assert json.loads((row / "status.json").read_text())["state"] == "running"  # killed: not a result
    c = subprocess.run(_ablate_argv(data, out), capture_output=True, text=True, timeout=600)
    assert c.returncode == 0, c.stderr[-3000:]
    assert f"taking over the lock of {out}" in c.stdout and f"PID {a.pid}" in c.stdout
    status = json.loads((row / "status.json").read_text())
    assert status["state"] == "finished" and status.get("resumed") is True
    assert not (out / ".casa-ablate.lock").exists()


@pytest.mark.slow
def test_ctrl_c_under_ablate_is_never_a_result_and_is_resumed(tiny_with_caches, tmp_path):
    data = tmp_path / "scene"
    shutil.copytree(tiny_with_caches, data)
    out = tmp_path / "abl"
    # a new process group, as a terminal's foreground job: Ctrl-C reaches the runner and its child
    a = subprocess.Popen(_ablate_argv(data, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True, preexec_fn=_ctrl_c_reaches_it)
    _wait_for(lambda: _checkpoints(out / "runs"), 180, "the first checkpoint")
    os.killpg(a.pid, signal.SIGINT)
    _, err = a.communicate(timeout=60)
    assert a.returncode == 130, err[-2000:]
    assert "Traceback" not in err and "interrupted" in err
    row = out / "runs" / "components" / "monosdf-uniform" / "seed0"
    status = json.loads((row / "status.json").read_text())
    assert status["state"] in ("interrupted", "running") and "metrics" not in status
    assert not (row / "mesh.ply").exists() and not (out / ".casa-ablate.lock").exists()
    rerun = subprocess.run(_ablate_argv(data, out), capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    status = json.loads((row / "status.json").read_text())
    assert status["state"] == "finished" and status.get("resumed") is True


def test_a_waiting_runner_takes_the_lock_when_its_holder_exits(tmp_path):
    """--wait: the lock of a live process is waited for, and taken when that process is gone."""
    import socket
    import threading

    from casa_plugin.experiments.ablation import LOCK_FILE, OutputLock

    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": holder.pid, "host": socket.gethostname(),
                                                  "started": "earlier", "command": "casa ablate ..."}))
    lines, got = [], []
    waiter = threading.Thread(target=lambda: got.append(OutputLock(tmp_path, wait=True, poll=0.05,
                                                                   log=lines.append).acquire()))
    waiter.start()
    _wait_for(lambda: lines, 10, "the waiting line")
    assert f"waiting for PID {holder.pid}" in lines[0] and not got
    holder.kill()
    holder.wait()
    waiter.join(timeout=10)
    assert got and got[0].held and json.loads((tmp_path / LOCK_FILE).read_text())["pid"] == os.getpid()
    assert any("taking over" in line for line in lines)
    got[0].release()
    assert not (tmp_path / LOCK_FILE).exists()


# ----------------------------------------------------------------------------- disk full, read-only outputs
def test_a_full_disk_at_a_checkpoint_is_one_line_and_keeps_the_earlier_one(tmp_path, monkeypatch, capsys):
    import errno

    import torch

    from casa_plugin.ns import trainer as trainer_module
    from test_bad_runs import _fake_trainer

    trainer = _fake_trainer(tmp_path, 1.0)
    trainer.save_checkpoint(3)
    earlier = trainer.checkpoint_dir / "step-000000003.ckpt"
    real_save = torch.save

    def full_disk(obj, f, *args, **kwargs):
        f.write(b"x" * 100)  # a partial write, then the device is full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(trainer_module.CheckpointWriteError, match="no space left.*step 5.*the last checkpoint is "
                                                                  ".*step-000000003.ckpt"):
        trainer.save_checkpoint(5)
    monkeypatch.setattr(torch, "save", real_save)
    assert sorted(p.name for p in trainer.checkpoint_dir.iterdir()) == ["step-000000003.ckpt"]
    assert earlier.stat().st_size > 1000
    # what a killed write leaves (another process's temporary) is removed at the next start
    dead = subprocess.Popen(["true"])
    dead.wait()
    leftover = trainer.checkpoint_dir / f".step-000000007.ckpt.tmp-{dead.pid}"
    leftover.write_bytes(b"partial")
    from casa_plugin.fileio import remove_stale_temporaries

    assert remove_stale_temporaries(trainer.checkpoint_dir) == [leftover] and earlier.exists()


def _read_only_folder() -> Path:
    """A folder no file can be created in, even by root: the kernel's read-only /sys."""
    folder = Path("/sys/kernel")
    try:
        (folder / ".casa-probe").touch()
    except OSError:
        return folder
    pytest.skip("no read-only folder on this machine")


def test_read_only_outputs_are_refused_before_the_work(trained_run, tiny_dataset, tmp_path, capsys):
    blocked = _read_only_folder() / "casa-out"
    cases = [
        (train_argv(tiny_dataset, blocked, "--max-num-iterations", "1"), ["--output-dir", "not writable"]),
        (["extract-mesh", "--load-config", trained_run, "--output", blocked / "mesh.ply"], ["--output", "not writable"]),
        (["eval", "--mesh", tiny_dataset / "gt_mesh.ply", "--gt", tiny_dataset / "gt_mesh.ply", "--protocol",
          "scannet", "--output", blocked / "eval.json"], ["--output", "not writable"]),
        (["eval", "--mesh", tiny_dataset / "gt_mesh.ply", "--gt", tiny_dataset / "gt_mesh.ply", "--protocol",
          "scannet", "--output", tmp_path], ["--output", "is a directory", "eval.json"]),
    ]
    for argv, words in cases:
        code, out, err = run_casa(argv, capsys)
        assert_one_clear_line(code, err, 2, words)
        assert "nothing was computed" in err or "is a directory" in err
        assert "checkpoint" not in out and "culling" not in out  # refused before loading or evaluating anything


# ----------------------------------------------------------------------------- units in casa eval
def _scaled_gt(data: Path, tmp_path: Path, factor: float, name: str) -> Path:
    import trimesh

    mesh = trimesh.load(data / "gt_mesh.ply", process=False)
    mesh.vertices = np.asarray(mesh.vertices) * factor
    path = tmp_path / name
    mesh.export(path)
    return path


def test_millimetres_and_metres_are_told_apart(tiny_dataset, tmp_path, capsys):
    gt_mm = _scaled_gt(tiny_dataset, tmp_path, 1000.0, "gt_mm.ply")
    base = ["eval", "--protocol", "scannet", "--cull", "none", "--output", tmp_path / "e.json"]
    # a GT in mm, a mesh in m
    code, _, err = run_casa(base + ["--mesh", tiny_dataset / "gt_mesh.ply", "--gt", gt_mm, "--data", tiny_dataset],
                            capsys)
    assert_one_clear_line(code, err, 2, ["1000x larger than the mesh", "millimetres", "0.001"])
    # both in mm, with the dataset: the cameras are in metres
    code, _, err = run_casa(base + ["--mesh", gt_mm, "--gt", gt_mm, "--data", tiny_dataset], capsys)
    assert_one_clear_line(code, err, 2, ["training cameras span", "millimetres"])
    # both in mm without a dataset: evaluated, with a warning that says so
    code, out, err = run_casa(base + ["--mesh", gt_mm, "--gt", gt_mm], capsys)
    assert code == 0 and "look like millimetres" in out


def test_a_planar_mesh_inside_the_gt_box_is_evaluated_not_refused(tiny_dataset, tmp_path, capsys):
    import trimesh

    gt = trimesh.load(tiny_dataset / "gt_mesh.ply", process=False)
    lo, hi = np.asarray(gt.vertices).min(0), np.asarray(gt.vertices).max(0)
    z = lo[2]  # the floor: a flat square on it (its box has no height)
    square = trimesh.Trimesh([[lo[0], lo[1], z], [hi[0], lo[1], z], [hi[0], hi[1], z], [lo[0], hi[1], z]],
                             [[0, 1, 2], [0, 2, 3]], process=False)
    square.export(tmp_path / "floor.ply")
    code, out, err = run_casa(["eval", "--mesh", tmp_path / "floor.ply", "--gt", tiny_dataset / "gt_mesh.ply",
                               "--protocol", "scannet", "--cull", "none", "--output", tmp_path / "e.json"], capsys)
    assert code == 0, err
    assert json.loads((tmp_path / "e.json").read_text())["metrics"]["prec"] > 0.9


# ----------------------------------------------------------------------------- priors: names that collide, templates
def _two_folders(data: Path) -> None:
    """Frames 0 and 1 moved to a/000000_rgb.png and b/000000_rgb.png: the same file name in two folders."""
    meta = json.loads((data / "meta_data.json").read_text())
    for i, folder in ((0, "a"), (1, "b")):
        (data / folder).mkdir()
        src = data / meta["frames"][i]["rgb_path"]
        src.rename(data / folder / "000000_rgb.png")
    edit_meta(data, lambda m: (m["frames"][0].update(rgb_path="a/000000_rgb.png"),
                               m["frames"][1].update(rgb_path="b/000000_rgb.png")))


def _prior_folder(data: Path, tmp_path: Path, by_folder: bool) -> Path:
    meta = json.loads((data / "meta_data.json").read_text())
    src = tmp_path / "priors"
    for f in meta["frames"]:
        rel = Path(f["rgb_path"])
        stem = rel.stem[:-4] if rel.stem.endswith("_rgb") else rel.stem
        target = src / (rel.parent if by_folder else Path(".")) / f"{stem}_depth.npy"
        target.parent.mkdir(parents=True, exist_ok=True)
        np.save(target, np.load(data / f["mono_depth_path"]))
    return src


def test_prior_names_keep_the_images_folder_and_a_shared_source_is_refused(tiny_dataset, tmp_path, capsys):
    data = tmp_path / "scene"
    shutil.copytree(tiny_dataset, data, ignore=shutil.ignore_patterns("casa_uncertainty"))
    _two_folders(data)
    # one source file would serve both frames: refused
    flat = _prior_folder(data, tmp_path / "flat", by_folder=False)
    code, _, err = run_casa(["priors", "--data", data, "--from-dir", flat], capsys)
    assert_one_clear_line(code, err, 2, ["frames 0 and 1", "a/000000_rgb.png", "b/000000_rgb.png", "{dir}"])
    # by folder: two files, in two output folders
    nested = _prior_folder(data, tmp_path / "nested", by_folder=True)
    code, _, err = run_casa(["priors", "--data", data, "--from-dir", nested, "--depth-name",
                             "{dir}/{stem}_depth"], capsys)
    assert code == 0, err
    frames = json.loads((data / "meta_data.json").read_text())["frames"]
    assert (frames[0]["mono_depth_path"], frames[1]["mono_depth_path"]) == (
        "mono_priors/a/000000_depth.npy", "mono_priors/b/000000_depth.npy")


@pytest.mark.parametrize("template", ["{basename}_depth", "{stem", "depth"])
def test_a_bad_prior_name_template_is_one_line(tiny_dataset, tmp_path, capsys, template):
    data = tmp_path / "scene"
    shutil.copytree(tiny_dataset, data, ignore=shutil.ignore_patterns("casa_uncertainty"))
    code, _, err = run_casa(["priors", "--data", data, "--from-dir", tmp_path, "--depth-name", template], capsys)
    assert_one_clear_line(code, err, 2, ["--depth-name", repr(template), "{stem}", "{name}", "{dir}"])
