"""Coarse-to-fine mesh extraction equals dense extraction (analytic SDF and a trained checkpoint)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from casa_plugin.geometry.mesh import extract_mesh
from casa_plugin.core.metrics import nearest_distances


def analytic_sdf(p: torch.Tensor) -> torch.Tensor:
    """Union of a sphere, a thin rod (radius 1 cm) and a thin plate (8 mm): exact SDFs, 1-Lipschitz."""
    sphere = torch.linalg.norm(p - torch.tensor([0.2, 0.0, 0.0]), dim=1) - 0.5
    rod = torch.linalg.norm(p[:, :2] - torch.tensor([-0.6, 0.1]), dim=1) - 0.01
    rod = torch.maximum(rod, torch.abs(p[:, 2]) - 0.8)
    q = torch.abs(p - torch.tensor([0.0, -0.6, 0.0])) - torch.tensor([0.5, 0.004, 0.5])
    plate = torch.linalg.norm(torch.clamp(q, min=0), dim=1) + torch.clamp(q.max(dim=1).values, max=0)
    return torch.minimum(torch.minimum(sphere, rod), plate)


def chamfer(va, vb):
    return 0.5 * (nearest_distances(va, vb).mean() + nearest_distances(vb, va).mean())


def test_coarse_to_fine_equals_dense_on_analytic_sdf():
    lo, hi = [-1.0] * 3, [1.0] * 3
    dense_stats, c2f_stats = {}, {}
    vd, fd = extract_mesh(analytic_sdf, lo, hi, 97, block=32, stats=dense_stats)
    vc, fc = extract_mesh(analytic_sdf, lo, hi, 97, block=32, levels=4, stats=c2f_stats)
    diag = np.sqrt(3) * 2.0
    assert len(fd) > 5000
    assert chamfer(vd, vc) <= 1e-3 * diag
    assert len(vc) == len(vd) and len(fc) == len(fd)  # nothing missed, nothing spurious
    # the thin rod (radius < a coarse cell) survives
    assert np.sum(np.linalg.norm(vc[:, :2] - [-0.6, 0.1], axis=1) < 0.03) > 50
    assert dense_stats["fraction"] >= 1.0 and c2f_stats["fraction"] < 0.35
    assert c2f_stats["levels"] == 4 and c2f_stats["queries"] < dense_stats["queries"]


def test_default_is_dense_and_bad_levels_raise():
    a = extract_mesh(analytic_sdf, [-1] * 3, [1] * 3, 33, block=16)
    b = extract_mesh(analytic_sdf, [-1] * 3, [1] * 3, 33, block=16, levels=1)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    with pytest.raises(ValueError, match="multiple"):
        extract_mesh(analytic_sdf, [-1] * 3, [1] * 3, 33, block=12, levels=4)
    # an SDF whose zero set misses the box gives an empty mesh on both paths
    far = lambda p: torch.linalg.norm(p - 5.0, dim=1) - 0.1  # noqa: E731
    assert len(extract_mesh(far, [-1] * 3, [1] * 3, 33, block=16, levels=3)[1]) == 0


@pytest.mark.slow
def test_coarse_to_fine_equals_dense_on_trained_checkpoint(tiny_dataset, tmp_path):
    from casa_plugin.experiments.stages import build_config, trainer_argv
    from casa_plugin.ns.harness import Harness

    steps = 30
    flags = ["--pipeline.datamanager.train-num-rays-per-batch", "64",
             "--pipeline.model.num-samples", "8", "--pipeline.model.num-samples-importance", "8",
             "--steps-per-eval-image", "100000", "--steps-per-eval-batch", "100000",
             "--max-num-iterations", str(steps), "--optimizers.fields.scheduler.max-steps", str(steps)]
    config = build_config("casa-monosdf", trainer_argv("casa-monosdf", "cpu", tiny_dataset, tmp_path, "t", "run", flags))
    harness = Harness(config, seed=0)
    for step in range(steps):
        harness.step(step)
    model = harness.pipeline.model
    model.eval()
    aabb = model.scene_box.aabb.detach().cpu().numpy()

    def sdf_fn(points):
        return model.field.forward_geonetwork(points)[:, 0]

    dense_stats, c2f_stats = {}, {}
    vd, fd = extract_mesh(sdf_fn, aabb[0], aabb[1], 65, block=32, stats=dense_stats)
    vc, fc = extract_mesh(sdf_fn, aabb[0], aabb[1], 65, block=32, levels=3, stats=c2f_stats)
    assert len(fd) > 500
    diag = float(np.linalg.norm(aabb[1] - aabb[0]))
    assert chamfer(vd, vc) <= 1e-3 * diag
    assert abs(len(fc) - len(fd)) <= 0.01 * len(fd)
    assert c2f_stats["queries"] < 0.8 * dense_stats["queries"]
