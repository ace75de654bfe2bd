"""`casa report sharpness`: the mesh coloured by s(x) of a trained casa-sdf run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from casa_plugin.cli.train import build_config, trainer_argv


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
    assert casa_main(["report", "sharpness", "--load-config", str(config.get_base_dir() / "config.yml"),
                      "--resolution", "32", "--output", str(out)]) == 0
    summary = json.loads(out.with_suffix(".json").read_text())
    assert out.is_file() and out.with_suffix(".ply").is_file()
    assert summary["step"] == 9 and summary["num_vertices"] > 0
    # the gate is open at step 9 of 10 (tau_1 = 0.5): Psi_H >= 1, and > 1 on curved parts
    assert summary["s_min"] >= summary["inv_s"] * (1 - 1e-5)
    assert summary["psi_max"] > 1.0
    import trimesh

    mesh = trimesh.load(out.with_suffix(".ply"), process=False)
    assert len(np.unique(np.asarray(mesh.visual.vertex_colors)[:, :3], axis=0)) > 1
