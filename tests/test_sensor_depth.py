"""Sensor-depth loss for RGB-D data (`--pipeline.model.sensor-depth-loss-mult`, off by default)."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from casa_plugin.core.sensor_depth import sensor_depth_l1

FLAGS = ["--pipeline.datamanager.train-num-rays-per-batch", "64", "--pipeline.model.num-samples", "8",
         "--pipeline.model.num-samples-importance", "8", "--max-num-iterations", "3",
         "--optimizers.fields.scheduler.max-steps", "3"]


def test_masked_l1_worked_example():
    d = torch.tensor([1.0, 2.0, 3.0], requires_grad=True)
    loss = sensor_depth_l1(d, torch.tensor([1.5, 0.0, 2.0]))
    assert float(loss) == pytest.approx(0.75)
    loss.backward()
    assert torch.allclose(d.grad, torch.tensor([-0.5, 0.0, 0.5]))  # the hole gets no gradient
    assert float(sensor_depth_l1(d, torch.zeros(3))) == 0.0


def config(data, tmp_path, extra):
    from casa_plugin.cli.train import build_config, trainer_argv

    argv = trainer_argv("casa-monosdf", "cpu", data, tmp_path, "t", "run", FLAGS + extra)
    return build_config("casa-monosdf", argv)


def test_training_step_uses_the_sensor_depth_only_when_asked(tiny_dataset, tmp_path):
    from casa_plugin.ns.harness import Harness

    off = Harness(config(tiny_dataset, tmp_path, []), seed=0).step(0)
    assert "sensor_depth_loss" not in off.loss_dict  # the paper recipe is unchanged
    on = Harness(config(tiny_dataset, tmp_path, ["--pipeline.model.sensor-depth-loss-mult", "0.5"]), seed=0).step(0)
    assert on.loss_dict["sensor_depth_loss"] > 0 and torch.isfinite(torch.tensor(on.loss_dict["sensor_depth_loss"]))

    # a dataset without sensor depth: a clear error, not a silent no-op
    data = tmp_path / "nosensor"
    shutil.copytree(tiny_dataset, data)
    meta = json.loads((data / "meta_data.json").read_text())
    for f in meta["frames"]:
        del f["sensor_depth_path"]
    meta["has_sensor_depth"] = False
    (data / "meta_data.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="sensor_depth_path"):
        Harness(config(data, tmp_path, ["--pipeline.model.sensor-depth-loss-mult", "0.5"]), seed=0).step(0)
