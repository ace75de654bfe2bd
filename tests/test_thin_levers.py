"""The three thin-structure levers (ours, each a flag, off by default): a xi that measures curvature on a field
that is not yet smooth (CALADT xi-scale metric | quantile), uncertainty-guided rays (the pixel sampler's guide),
and a release that starts where the prior is wrong (SAUA schedule early-release)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from casa_plugin.core.caladt import (CurvatureScale, CurvatureXi, LatticeXi, PerRayXi, caladt_modulation,
                                     curvature_proxy, xi_from_curvature)
from casa_plugin.core.saua import matched_lambda_base, prior_mass, prior_weight


# ----------------------------------------------------------------------------- 1. the xi scale
def test_curvature_scale_by_hand():
    h = torch.tensor([0.0, 5.0, 20.0])
    metric = CurvatureScale("metric", radius=1.0, length=0.1)
    torch.testing.assert_close(metric(h), torch.tanh(torch.tensor([0.0, 0.5, 2.0])))
    assert CurvatureScale("radius", radius=2.0)(h)[1] == pytest.approx(math.tanh(10.0))
    quantile = CurvatureScale("quantile", radius=1.0, quantile=0.5, momentum=0.5)
    assert quantile.value == 1.0  # R until the first samples
    quantile.observe(torch.tensor([1.0, 2.0, 3.0]))  # median 2
    assert quantile.value == pytest.approx(0.5)
    quantile.observe(torch.tensor([4.0, 6.0, 8.0]))  # median 6: q = 0.5 * 2 + 0.5 * 6 = 4
    assert quantile.value == pytest.approx(0.25)
    assert quantile.frozen(torch.tensor([4.0]))[0] == pytest.approx(math.tanh(1.0))
    assert quantile.value == pytest.approx(0.25)  # frozen: no update
    with pytest.raises(ValueError, match="metric xi scale needs a length"):
        CurvatureScale("metric", radius=1.0)


def _cylinder_normals(radius: float, noise_deg: float = 0.0, seed: int = 0):
    """Unit normals of a vertical cylinder of ``radius`` at its axis (0, 0), with an optional random wobble."""
    gen = torch.Generator().manual_seed(seed)

    def normal_fn(p: torch.Tensor) -> torch.Tensor:
        n = torch.nn.functional.normalize(torch.stack([p[:, 0], p[:, 1], torch.zeros_like(p[:, 0])], -1), dim=-1)
        if noise_deg:
            n = n + math.radians(noise_deg) * torch.randn(n.shape, generator=gen)
        return torch.nn.functional.normalize(n, dim=-1)

    return normal_fn


def _plane_normals(noise_deg: float, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)

    def normal_fn(p: torch.Tensor) -> torch.Tensor:
        n = torch.zeros_like(p)
        n[:, 0] = 1.0
        return torch.nn.functional.normalize(n + math.radians(noise_deg) * torch.randn(n.shape, generator=gen), dim=-1)

    return normal_fn


def test_the_metric_scale_tells_a_rod_from_a_noisy_wall():
    """On a 1 cm-radius rod and on a wall whose normals wobble by ~1 degree (the fields of a short training run):
    the paper's xi (L = R, here R = 2.2 m, delta = 0.01 R) saturates on both; the metric scale (L = 4 cm, the default)
    gives the rod ~0.75 and the wall ~0.06 (metres here: one field unit = 1 m)."""
    radius, delta = 2.2, 0.022
    rod = torch.tensor([[0.01, 0.0, 0.5]] * 64)  # on the cylinder r = 1 cm
    wall = torch.tensor([[0.0, 0.3, 0.5]] * 256)
    rod_fn, wall_fn = _cylinder_normals(0.01), _plane_normals(1.0)
    h_rod = curvature_proxy(rod, rod_fn(rod), rod_fn, delta)
    h_wall = curvature_proxy(wall, wall_fn(wall), wall_fn, delta)
    paper = lambda h: xi_from_curvature(h, radius)  # noqa: E731
    metric = CurvatureScale("metric", radius=radius, length=0.04)
    assert float(paper(h_wall).median()) > 0.9 and float(paper(h_rod).median()) > 0.99  # saturated: no contrast
    assert 0.6 < float(metric(h_rod).median()) < 0.9
    assert float(metric(h_wall).median()) < 0.1


def test_lambda_h_zero_is_the_host_whatever_the_xi_scale(tiny_dataset, tmp_path):
    """The exactness contract holds for the new scales: lambda_H = 0 gives casa-monosdf's outputs, losses and
    gradients bit for bit."""
    from test_casa_sdf import assert_identical, harness, one_step

    base = harness("casa-monosdf", tiny_dataset, tmp_path)
    for scale in ("metric", "quantile"):
        full = harness("casa-sdf", tiny_dataset, tmp_path, ["--pipeline.model.caladt.lambda-h", "0.0",
                                                            "--pipeline.model.caladt.xi-scale", scale])
        assert_identical(one_step(base, 60, seed=4), one_step(full, 60, seed=4))


def test_modulation_uses_the_scale_in_every_xi_mode():
    """per-sample, per-ray and lattice all pass |H_est| through the given scale."""
    from casa_plugin.core.caladt import XiLattice

    points = torch.tensor([[0.01, 0.0, 0.5], [0.0, 0.01, 0.4]])
    normal_fn = _cylinder_normals(0.01)
    normals = normal_fn(points)
    sdf = torch.zeros(2)
    common = dict(band=0.05, delta=0.022, radius=2.2, gate=1.0)
    metric = CurvatureScale("metric", radius=2.2, length=0.04)
    _, xi_sample = caladt_modulation(points, sdf, normals, normal_fn, xi_of=metric.frozen, **common)
    _, xi_ray = caladt_modulation(points, sdf.reshape(2, 1), normals, normal_fn, signal=CurvatureXi(PerRayXi(2, 1)),
                                  xi_of=metric.frozen, **common)
    _, xi_paper = caladt_modulation(points, sdf, normals, normal_fn, **common)
    torch.testing.assert_close(xi_sample, xi_ray)
    assert float(xi_sample.max()) < 0.99 < float(xi_paper.min())
    lattice = XiLattice(-1.0, 1.0, 400, 10)
    _, xi_lattice = caladt_modulation(points, sdf, normals, normal_fn, signal=CurvatureXi(LatticeXi(lattice)),
                                      xi_of=metric.frozen, **common)
    assert float(xi_lattice.max()) < 0.99


def test_xi_points_is_one_strategy_value():
    from casa_plugin.core.caladt import PER_SAMPLE, XiLattice, xi_points_strategy

    lattice = XiLattice(-1.0, 1.0, 8, 10)
    assert xi_points_strategy("per-sample", (4, 5, 1)) is PER_SAMPLE
    assert xi_points_strategy("per-ray", (4, 5, 1)) == PerRayXi(4, 5)
    assert xi_points_strategy("per-ray", (7, 1)) is PER_SAMPLE  # e.g. mesh vertices: no rays
    assert xi_points_strategy("lattice", (4, 5, 1), lattice).lattice is lattice
    with pytest.raises(ValueError, match="needs the field's XiLattice"):
        xi_points_strategy("lattice", (4, 5, 1))
    with pytest.raises(ValueError, match="unknown xi-points 'grid'"):
        xi_points_strategy("grid")


def test_the_sharpness_report_uses_the_runs_xi_scale(tiny_dataset, tmp_path):
    """s(x) at mesh vertices follows the run's xi scale (metric, with a length that keeps xi unsaturated), not the
    paper's tanh(|H_est| R)."""
    from test_casa_sdf import harness

    from casa_plugin.ns.casa_sdf import field_units_per_metre
    from casa_plugin.ns.sharpness_report import vertex_sharpness

    flags = ["--pipeline.model.caladt.lambda-h", "1.0", "--pipeline.model.caladt.signal", "curvature"]
    per_scale = {}
    for scale in ("radius", "metric"):
        model = harness("casa-sdf", tiny_dataset, tmp_path, flags + [
            "--pipeline.model.caladt.xi-scale", scale, "--pipeline.model.caladt.curvature-scale-m", "0.0005"]
        ).pipeline.model
        model.field.set_progress(1.0)
        sdf_zero = torch.tensor([[0.0, 0.0, 0.0]])
        points = (sdf_zero + 0.01 * torch.randn(64, 3, generator=torch.Generator().manual_seed(0))).numpy()
        field = model.field
        field.caladt_band = 1e9  # every point counts as near the surface of the untrained field
        per_scale[scale] = vertex_sharpness(model, points)
        inv_s = float(field.deviation_network.get_variance().detach())
        h = curvature_proxy(torch.as_tensor(points), field.normals_no_graph(torch.as_tensor(points)),
                            field.normals_no_graph, field.caladt.delta_rel * field.caladt_radius)
        # the length in xi = tanh(|H_est| L), written out: the scene radius R (the paper's), or 0.0005 m in field
        # units (the metric scale); gate open (tau = 1), lambda_H = 1: s = inv_s (1 + xi^alpha_H)
        metre = field_units_per_metre(dict(model.kwargs.get("metadata") or {}))
        length = field.caladt_radius if scale == "radius" else 0.0005 * metre
        expected = inv_s * (1.0 + torch.tanh(h * length) ** 2.0)
        assert field.caladt.alpha_h == 2.0  # the default the formula above writes out
        np.testing.assert_allclose(per_scale[scale], expected.numpy(), rtol=1e-4)
    assert not np.allclose(per_scale["radius"], per_scale["metric"])


# ----------------------------------------------------------------------------- 3. early release
def test_early_release_by_hand():
    u = torch.tensor([0.0, 0.5, 0.9])
    w0 = prior_weight(u, 0.0, "early-release", lambda_base=2.0, release_power=2.0)
    torch.testing.assert_close(w0, torch.tensor([2.0, 0.5, 0.02]))  # lambda (1 - U)^2 at tau = 0
    w = prior_weight(u, 0.5, "early-release", lambda_base=1.0, release_power=1.0)
    expected = (1 - u) * torch.exp(-4.0 * 0.5 / (1.0 - u + 1e-3))
    torch.testing.assert_close(w, expected)


def test_early_release_mass_is_the_time_integral_and_matches():
    u = torch.linspace(0.0, 0.95, 20)
    taus = np.linspace(0.0, 1.0, 20001)
    numeric = np.trapz([float(prior_weight(u, float(t), "early-release", lambda_base=1.5).mean()) for t in taus],
                       taus)
    assert prior_mass(u, "early-release", lambda_base=1.5) == pytest.approx(numeric, rel=1e-6)
    lam = matched_lambda_base(u, 1.0, schedule="early-release")
    assert prior_mass(u, "early-release", lambda_base=lam) == pytest.approx(1.0, rel=1e-9)
    assert lam > matched_lambda_base(u, 1.0)  # the same mass needs a larger lambda once high-U pixels start low


# ----------------------------------------------------------------------------- 2. uncertainty-guided rays
def _sampler(share: float, weights: bool = False):
    from casa_plugin.ns.data import SingleImagePixelSamplerConfig

    config = SingleImagePixelSamplerConfig(guide="uncertainty", guided_share=share, importance_weights=weights)
    return config.setup(num_rays_per_batch=200)


def test_guided_draws_follow_the_uncertainty_map():
    """A 4x5 image: the guided share of the rays lands on pixels with frequency U / sum U (chi-square test), the
    rest uniformly; the importance weights undo the bias (their weighted pixel average is the uniform one)."""
    from scipy.stats import chisquare

    torch.manual_seed(0)
    u = torch.zeros(1, 4, 5)
    u[0, 1, 2], u[0, 3, 4], u[0, 0, 0] = 0.9, 0.3, 0.6
    sampler = _sampler(1.0)
    sampler.set_guide_maps(u)
    sampler._image_idx = torch.tensor([0])
    counts = torch.zeros(20)
    for _ in range(200):
        idx = sampler.sample_method(200, 1, 4, 5)
        counts += torch.bincount(idx[:, 1] * 5 + idx[:, 2], minlength=20).float()
    expected = (u.reshape(-1) / u.sum() * counts.sum()).numpy()
    keep = expected > 0
    assert counts.numpy()[~keep].sum() == 0  # never a pixel of U = 0
    assert chisquare(counts.numpy()[keep], expected[keep]).pvalue > 1e-3
    # a mixture and its weights: sum over the batch of w f / R estimates the image mean of any f
    mixed = _sampler(0.5, weights=True)
    mixed.set_guide_maps(u)
    mixed._image_idx = torch.tensor([0])
    f = torch.arange(20, dtype=torch.float32)
    estimates = []
    for _ in range(300):
        idx = mixed.sample_method(200, 1, 4, 5)
        estimates.append(float((mixed.last_weights * f[idx[:, 1] * 5 + idx[:, 2]]).mean()))
    assert np.mean(estimates) == pytest.approx(float(f.mean()), rel=0.02)


def test_share_zero_is_todays_sampler_bit_for_bit():
    from casa_plugin.ns.data import SingleImagePixelSamplerConfig

    plain = SingleImagePixelSamplerConfig().setup(num_rays_per_batch=64)
    zero = _sampler(0.0)
    zero.set_guide_maps(torch.rand(3, 6, 7))
    torch.manual_seed(3)
    a = plain.sample_method(64, 3, 6, 7)
    torch.manual_seed(3)
    b = zero.sample_method(64, 3, 6, 7)
    assert torch.equal(a, b) and zero.last_weights is None


def test_the_guide_needs_the_saua_cache(tiny_dataset, tmp_path):
    from test_casa_sdf import harness

    from casa_plugin.saua.cache import UncertaintyCacheError

    with pytest.raises(UncertaintyCacheError, match="guide uncertainty draws rays by U_total"):
        harness("casa-sdf", tiny_dataset, tmp_path, ["--pipeline.datamanager.pixel-sampler.guide", "uncertainty"])
