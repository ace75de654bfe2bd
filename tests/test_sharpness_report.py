"""`casa report sharpness`: the mesh coloured by s(x) of a trained casa-sdf run."""

from __future__ import annotations

import contextlib
import json
import sys

import numpy as np
import pytest
import torch

from casa_plugin.cli.train import build_config, trainer_argv

RUN_FOLDER_MODULES = ("casa_plugin.cli.report", "casa_plugin.ns.sharpness_report", "casa_plugin.ns.run_reader",
                      "casa_plugin.ns.checkpoint", "casa_plugin.ns.trainer", "casa_plugin.ns.resume")


@contextlib.contextmanager
def run_folder_calls():
    """The calls from one of RUN_FOLDER_MODULES into another: (caller module, callee module, callee function)."""
    calls = []

    def profile(frame, event, arg):
        if event != "call" or frame.f_back is None:
            return
        callee, caller = frame.f_globals.get("__name__"), frame.f_back.f_globals.get("__name__")
        if callee in RUN_FOLDER_MODULES and caller in RUN_FOLDER_MODULES and callee != caller:
            calls.append((caller, callee, frame.f_code.co_name))

    sys.setprofile(profile)
    try:
        yield calls
    finally:
        sys.setprofile(None)


@pytest.mark.slow
def test_report_sharpness_of_a_trained_run(tiny_dataset, tmp_path):
    from nerfstudio.scripts.train import main as ns_train_main

    from casa_plugin.cli import main as casa_main

    argv = trainer_argv("casa-sdf", "cpu", tiny_dataset, tmp_path, "tiny", "run",
                        ["--max-num-iterations", "10", "--steps-per-save", "10", "--pipeline.model.saua.schedule",
                         "uniform", "--pipeline.datamanager.train-num-rays-per-batch", "64",
                         "--pipeline.model.caladt.tau-0", "0.0", "--pipeline.model.caladt.tau-1", "0.5"])
    config = build_config("casa-sdf", argv)
    ns_train_main(config)
    out = tmp_path / "fig" / "sharpness.png"
    with run_folder_calls() as calls:
        assert casa_main(["report", "sharpness", "--load-config", str(config.get_base_dir() / "config.yml"),
                          "--resolution", "32", "--output", str(out)]) == 0
    # one owner of the run folder: every call goes down, report -> sharpness_report -> run_reader (the loader and
    # the loaded run's frame) -> checkpoint (the checkpoint files); nothing calls back up, the trainer (it only
    # writes) and the resume logic are never entered
    edges = {(caller, callee) for caller, callee, _ in calls}
    assert edges == {("casa_plugin.cli.report", "casa_plugin.ns.sharpness_report"),
                     ("casa_plugin.ns.sharpness_report", "casa_plugin.ns.run_reader"),
                     ("casa_plugin.ns.run_reader", "casa_plugin.ns.checkpoint")}, calls
    assert {f for _, callee, f in calls if callee == "casa_plugin.ns.run_reader"} == {"load_run", "field_to_gt"}
    assert {f for _, callee, f in calls if callee == "casa_plugin.ns.checkpoint"} == {"newest_readable_checkpoint",
                                                                                      "non_finite_tensors"}
    summary = json.loads(out.with_suffix(".json").read_text())
    assert out.is_file() and out.with_suffix(".ply").is_file()
    assert summary["step"] == 9 and summary["num_vertices"] > 0
    # the gate is open at step 9 of 10 (tau_1 = 0.5): Psi_H >= 1, and > 1 on curved parts
    assert summary["s_min"] >= summary["inv_s"] * (1 - 1e-5)
    assert summary["psi_max"] > 1.0
    import trimesh

    mesh = trimesh.load(out.with_suffix(".ply"), process=False)
    assert len(np.unique(np.asarray(mesh.visual.vertex_colors)[:, :3], axis=0)) > 1
