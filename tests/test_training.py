"""End-to-end on the `tiny` synthetic scene: training decreases the loss, the mesh lands near
the GT (metric frame), checkpoints resume, and nothing touches the network."""

from __future__ import annotations

import json
import socket
import urllib.request

import numpy as np
import pytest
import torch

from casa_plugin.experiments.stages import build_config, trainer_argv

TINY_FLAGS = [
    "--pipeline.datamanager.train-num-rays-per-batch", "256",
    "--pipeline.model.num-samples", "24", "--pipeline.model.num-samples-importance", "24",
    "--steps-per-eval-image", "100000", "--steps-per-eval-batch", "100000",
]


@pytest.fixture()
def no_network(monkeypatch):
    """Any attempt to open a connection fails the test."""
    attempts = []

    def refuse(*args, **kwargs):
        attempts.append(args)
        raise AssertionError(f"network access attempted: {args}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(urllib.request, "urlopen", refuse)
    yield attempts
    assert attempts == []


def tiny_config(data, out, iterations, extra=(), schedule_steps=None):
    argv = trainer_argv("casa-monosdf", "cpu", data, out, "tiny", "run",
                        TINY_FLAGS + ["--max-num-iterations", str(iterations), "--steps-per-save", str(iterations),
                                      "--optimizers.fields.scheduler.max-steps", str(schedule_steps or iterations),
                                      *extra])
    return build_config("casa-monosdf", argv)


@pytest.mark.slow
def test_short_training_decreases_loss_and_meshes_near_gt(tiny_dataset, tmp_path, no_network):
    from casa_plugin.ns.harness import Harness

    config = tiny_config(tiny_dataset, tmp_path, 200)
    harness = Harness(config, seed=0)
    losses = [harness.step(step).loss for step in range(200)]
    first, last = np.mean(losses[:30]), np.mean(losses[-30:])
    assert np.isfinite(losses).all()
    assert last < 0.7 * first, (first, last)

    import trimesh

    from casa_plugin.ns.extraction import extract_run_mesh
    from casa_plugin.core.metrics import nearest_distances, sample_surface
    from casa_plugin.ns.run_reader import LoadedRun

    run = LoadedRun(config=config, pipeline=harness.pipeline, step=199, checkpoint=tmp_path, max_num_iterations=200)
    mesh = extract_run_mesh(run, resolution=64, verbose=False)
    assert len(mesh.faces) > 100
    gt = trimesh.load(tiny_dataset / "gt_mesh.ply", process=False)
    pred = sample_surface(np.asarray(mesh.vertices), np.asarray(mesh.faces), 20000, seed=0)
    # metric frame: the mesh occupies the room's extent, not the normalised cube
    assert np.ptp(pred, axis=0).max() > 2.0
    gt_pts = sample_surface(np.asarray(gt.vertices), np.asarray(gt.faces), 20000, seed=1)
    d = nearest_distances(pred, gt_pts)
    # after 200 CPU steps the walls are in place: most of the surface is within 15 cm of the GT
    assert np.mean(d < 0.15) > 0.5, np.mean(d < 0.15)


@pytest.mark.slow
def test_ns_train_checkpoint_resume_and_extract_mesh(tiny_dataset, tmp_path, no_network, capsys):
    from nerfstudio.scripts.train import main as ns_train_main

    from casa_plugin.cli import main as casa_main

    config = tiny_config(tiny_dataset, tmp_path / "out", 20)
    ns_train_main(config)
    config_path = config.get_base_dir() / "config.yml"
    ckpts = sorted((config.get_base_dir() / "nerfstudio_models").glob("step-*.ckpt"))
    assert [c.name for c in ckpts] == ["step-000000019.ckpt"]

    # resume: nerfstudio runs max-num-iterations MORE steps after the loaded one (20 -> 29)
    resumed = tiny_config(tiny_dataset, tmp_path / "out", 10, schedule_steps=30,
                          extra=["--load-dir", str(ckpts[0].parent), "--timestamp", "resumed"])
    ns_train_main(resumed)
    state = torch.load(resumed.get_base_dir() / "nerfstudio_models" / "step-000000029.ckpt",
                       map_location="cpu", weights_only=True)
    assert state["step"] == 29
    first = torch.load(ckpts[0], map_location="cpu", weights_only=True)
    assert set(state["pipeline"]) == set(first["pipeline"])
    # Adam's step counter continued from the checkpoint (20 + 10), it did not restart
    adam_steps = {float(s["step"]) for s in state["optimizers"]["fields"]["state"].values()}
    assert adam_steps == {30.0}

    out_mesh = tmp_path / "mesh.ply"
    code = casa_main(["extract-mesh", "--load-config", str(config_path), "--resolution", "32",
                      "--output", str(out_mesh)])
    assert code == 0
    info = json.loads(out_mesh.with_suffix(".json").read_text())
    assert info["frame"] == "gt" and info["step"] == 19 and info["training_finished"] is True
    assert "metric GT frame" in capsys.readouterr().out


@pytest.mark.slow
def test_switch_caladt_on_in_an_existing_baseline_run(tiny_dataset, tmp_path, no_network):
    """The README's command: continue a casa-monosdf run as casa-sdf with --load-dir."""
    from nerfstudio.scripts.train import main as ns_train_main

    base = tiny_config(tiny_dataset, tmp_path / "out", 6)
    ns_train_main(base)
    ckpt_dir = base.get_base_dir() / "nerfstudio_models"
    argv = trainer_argv("casa-sdf", "cpu", tiny_dataset, tmp_path / "out", "tiny", "caladt",
                        TINY_FLAGS + ["--max-num-iterations", "4", "--steps-per-save", "4",
                                      "--pipeline.model.saua.schedule", "uniform", "--load-dir", str(ckpt_dir)])
    full = build_config("casa-sdf", argv)
    ns_train_main(full)
    state = torch.load(full.get_base_dir() / "nerfstudio_models" / "step-000000009.ckpt", map_location="cpu",
                       weights_only=True)
    first = torch.load(ckpt_dir / "step-000000005.ckpt", map_location="cpu", weights_only=True)
    # the same parameters; casa-sdf's checkpoint also records its total steps (tau's denominator) and the step
    # CASA was turned on (the first one trained from the baseline's checkpoint)
    from casa_plugin.ns.pipeline import START_STEP_KEY, TOTAL_STEPS_KEY
    assert set(state["pipeline"]) - {TOTAL_STEPS_KEY, START_STEP_KEY} == set(first["pipeline"])
    assert int(state["pipeline"][TOTAL_STEPS_KEY]) == 4 and int(state["pipeline"][START_STEP_KEY]) == 6
