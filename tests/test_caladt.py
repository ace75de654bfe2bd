"""CALADT: the curvature proxy on analytic SDFs, xi, the band, the gate, the stop-gradient,
exact recovery of the baseline, and checkpoints that load strictly both ways."""

from __future__ import annotations

import math

import pytest
import torch

from casa_plugin.core.caladt import (
    ConstantXi,
    CurvatureXi,
    LatticeXi,
    PerRayXi,
    PixelXi,
    XiLattice,
    caladt_modulation,
    curvature_proxy,
    curvature_proxy_framed,
    progress_gate,
    sharpness_modulation,
    tangent_basis,
    xi_from_curvature,
)
from casa_plugin.core.neus import neus_alpha

# ----------------------------------------------------------------------------- analytic SDFs


def sphere(center, r):
    center = torch.tensor(center)
    return lambda x: (x - center).norm(dim=-1) - r, lambda x: torch.nn.functional.normalize(x - center, dim=-1)


def z_cylinder(r):
    def normal(x):
        n = x.clone()
        n[:, 2] = 0
        return torch.nn.functional.normalize(n, dim=-1)

    return lambda x: x[:, :2].norm(dim=-1) - r, normal


def random_directions(n, seed=0, horizontal=False):
    d = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    if horizontal:
        d[:, 2] = 0
    return torch.nn.functional.normalize(d, dim=-1)


@pytest.mark.parametrize("r", [0.05, 0.2, 1.0])
def test_sphere_curvature_is_one_over_r(r):
    _, normal = sphere([0.1, -0.2, 0.3], r)
    dirs = random_directions(500)
    points = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64) + r * dirs
    h = curvature_proxy(points, normal(points), normal, delta=0.01 * r)
    assert torch.allclose(h, torch.full_like(h, 1.0 / r), rtol=0.05)


@pytest.mark.parametrize("r", [0.01, 0.1, 0.5])
def test_vertical_cylinder_curvature_is_one_over_2r(r):
    """t_2 is along the axis of a vertical cylinder (see tangent_basis): |H_est| = 1/(2r) = |H|."""
    _, normal = z_cylinder(r)
    dirs = random_directions(500, horizontal=True)
    points = r * dirs + torch.tensor([0.0, 0.0, 0.7], dtype=torch.float64)
    h = curvature_proxy(points, normal(points), normal, delta=0.01 * r)
    assert torch.allclose(h, torch.full_like(h, 1.0 / (2 * r)), rtol=0.05)


def test_plane_gives_zero():
    normal = lambda x: torch.tensor([0.0, 0.6, 0.8], dtype=torch.float64).expand_as(x)  # noqa: E731
    points = torch.randn(100, 3, dtype=torch.float64)
    h = curvature_proxy(points, normal(points), normal, delta=0.01)
    assert h.abs().max() < 1e-12
    assert xi_from_curvature(h, 1.0).abs().max() < 1e-12


def test_tangent_basis_is_orthonormal():
    n = random_directions(300, seed=4)
    n[:5] = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)  # the helper-axis switch
    t1, t2 = tangent_basis(n)
    for a, b in [(t1, t2), (t1, n), (t2, n)]:
        assert (a * b).sum(-1).abs().max() < 1e-9
    assert torch.allclose(t1.norm(dim=-1), torch.ones(300, dtype=torch.float64))
    assert torch.allclose(t2.norm(dim=-1), torch.ones(300, dtype=torch.float64))


def test_xi_and_psi_hand_values():
    assert xi_from_curvature(torch.tensor([2.0]), 0.5).item() == pytest.approx(math.tanh(1.0))
    psi = sharpness_modulation(torch.tensor([0.0, 0.5, 1.0]), gate=1.0, lambda_h=1.0, alpha_h=2.0)
    assert psi.tolist() == pytest.approx([1.0, 1.25, 2.0])
    assert sharpness_modulation(torch.tensor([0.5]), gate=0.5, lambda_h=2.0, alpha_h=1.0).item() == pytest.approx(1.5)


def test_progress_gate():
    assert [progress_gate(t) for t in (0.0, 0.3, 0.45, 0.6, 0.9)] == pytest.approx([0, 0, 0.5, 1, 1])
    with pytest.raises(ValueError):
        progress_gate(0.5, 0.6, 0.6)


def test_near_surface_band():
    sdf_fn, normal = sphere([0.0, 0.0, 0.0], 0.1)
    points = torch.tensor([[0.1, 0, 0], [0.13, 0, 0], [0.5, 0, 0]], dtype=torch.float64)
    psi, xi = caladt_modulation(points, sdf_fn(points), normal(points), normal, band=0.05, delta=0.001, radius=0.05,
                                gate=1.0)
    # on the surface: |H| = 1/r = 10, R = 0.05: xi = tanh(0.5), unsaturated, so a wrong |H_est| would show
    assert xi[0] == pytest.approx(math.tanh(0.5), rel=0.02)
    assert psi[0] == pytest.approx(1.0 + math.tanh(0.5) ** 2, rel=0.02)
    assert xi[1] > 0  # |f| = 0.03 < band
    assert xi[2] == 0 and psi[2] == 1  # |f| = 0.4: outside the band
    psi0, _ = caladt_modulation(points, sdf_fn(points), normal(points), normal, band=0.05, delta=0.001, radius=1.0,
                                gate=0.0)
    assert torch.equal(psi0, torch.ones(3, dtype=torch.float64))
    # the 'angmf' signal: xi = the given per-sample value at the near samples, 0 elsewhere
    _, xi_pixel = caladt_modulation(points, sdf_fn(points), normal(points), normal, band=0.05, delta=0.001,
                                    radius=1.0, gate=1.0, signal=PixelXi(torch.full((3,), 0.7, dtype=torch.float64)))
    assert xi_pixel.tolist() == [pytest.approx(0.7), pytest.approx(0.7), 0.0]
    with pytest.raises(ValueError, match="xi_constant"):
        ConstantXi(1.5)


# ----------------------------------------------------------------------------- the field head


def small_caladt_field():
    from nerfstudio.field_components.spatial_distortions import SceneContraction

    from casa_plugin.ns.caladt import CaladtConfig, CaladtSDFFieldConfig

    torch.manual_seed(0)
    field = CaladtSDFFieldConfig(num_layers=2, hidden_dim=64, geo_feat_dim=15, num_layers_color=2,
                                 hidden_dim_color=32).setup(
        aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]), num_images=2, spatial_distortion=SceneContraction(order=float("inf")))
    field.configure_caladt(CaladtConfig(), radius=1.0, band=10.0)  # every sample is "near" here
    return field


def test_stop_gradient_matches_a_detached_constant_sharpness():
    from tests_helpers import ray_samples

    from nerfstudio.field_components.field_heads import FieldHeadNames

    field = small_caladt_field()
    field.set_progress(1.0)
    assert field.modulation_active
    samples = ray_samples()

    out = field(samples, return_alphas=True)
    alpha = out[FieldHeadNames.ALPHA]
    psi = out["sharpness"] / field.deviation_network.get_variance().detach()
    assert (psi > 1.0 + 1e-4).any() and (psi >= 1.0).all()
    field.zero_grad()
    (alpha * torch.linspace(0, 1, alpha.numel()).reshape(alpha.shape)).sum().backward()
    grads = {k: p.grad.clone() for k, p in field.named_parameters() if p.grad is not None}
    assert grads["deviation_network.variance"].abs() > 0  # s_base keeps its gradient

    # reference: the same forward with s = inv_s * (a detached constant equal to Psi_H)
    field.zero_grad()
    out2 = field.get_outputs(samples, return_alphas=False)
    sdf, grad = out2[FieldHeadNames.SDF], out2[FieldHeadNames.GRADIENT]
    cos = (samples.frustums.directions * grad).sum(-1, keepdim=True)
    const = psi.detach().clone()
    alpha_ref = neus_alpha(sdf, cos, samples.deltas, field.deviation_network.get_variance() * const,
                           field._cos_anneal_ratio)
    assert torch.equal(alpha_ref, alpha.detach())
    (alpha_ref * torch.linspace(0, 1, alpha.numel()).reshape(alpha.shape)).sum().backward()
    for name, p in field.named_parameters():
        if name in grads:
            assert torch.equal(p.grad, grads[name]), name


def test_inactive_head_is_the_host_alpha():
    from tests_helpers import ray_samples

    from nerfstudio.field_components.field_heads import FieldHeadNames
    from nerfstudio.fields.sdf_field import SDFField

    field = small_caladt_field()
    samples = ray_samples()
    for tau in (0.0, 0.3):  # gate closed
        field.set_progress(tau)
        assert not field.modulation_active
        out = field(samples, return_alphas=True)
        host = SDFField.get_alpha(field, samples, out[FieldHeadNames.SDF], out[FieldHeadNames.GRADIENT])
        assert torch.equal(out[FieldHeadNames.ALPHA], host)
        assert "sharpness" not in out


def test_normals_without_graph_match_autograd_normals():
    field = small_caladt_field()
    x = torch.rand(20, 3) - 0.5
    n = field.normals_no_graph(x)
    assert not n.requires_grad
    xr = x.clone().requires_grad_(True)
    g = torch.autograd.grad(field.forward_geonetwork(xr)[:, 0].sum(), xr)[0]
    assert torch.allclose(n, torch.nn.functional.normalize(g, dim=-1), atol=1e-6)


def test_normals_at_the_origin_are_finite_and_those_beside_it():
    """The contraction's norm has a 0/0 gradient at x = 0 exactly: the origin is queried NORMAL_NUDGE away, every
    other point where it is."""
    from casa_plugin.ns.caladt import NORMAL_NUDGE

    field = small_caladt_field()
    x = torch.tensor([[0.0, 0.0, 0.0], [0.1, -0.2, 0.05]])
    n = field.normals_no_graph(x)
    assert torch.isfinite(n).all()
    nudged = field.normals_no_graph(torch.full((1, 3), NORMAL_NUDGE))
    torch.testing.assert_close(n[:1], nudged)
    torch.testing.assert_close(n[1:], field.normals_no_graph(x[1:]))


def test_per_ray_xi_uses_the_sample_closest_to_the_surface():
    sdf_fn, normal = sphere([0.0, 0.0, 0.0], 0.2)
    # 2 rays x 3 samples along +x through the sphere surface at x = 0.2; ray 2 is far away
    xs = torch.tensor([[0.17, 0.2, 0.26], [0.9, 0.95, 1.0]], dtype=torch.float64)
    points = torch.zeros(6, 3, dtype=torch.float64)
    points[:, 0] = xs.reshape(-1)
    kwargs = dict(band=0.05, delta=0.002, radius=1.0, gate=1.0)
    psi_s, xi_s = caladt_modulation(points, sdf_fn(points), normal(points), normal, **kwargs)
    psi_r, xi_r = caladt_modulation(points, sdf_fn(points), normal(points), normal, signal=CurvatureXi(PerRayXi(2, 3)),
                                    **kwargs)
    expected = math.tanh(1 / 0.2)
    assert xi_r[:2].tolist() == pytest.approx([expected, expected], rel=0.02)  # shared by the near samples
    assert xi_r[2] == 0 and (xi_r[3:] == 0).all()  # |f| = 0.06 > band; ray 2 has no near sample
    assert float(xi_s[1]) == pytest.approx(float(xi_r[1]), rel=1e-6)  # at the closest sample both modes agree


# ----------------------------------------------------------------------------- the xi lattice


def test_lattice_is_exact_on_a_linear_field_and_caches_its_corners():
    lattice = XiLattice(-1.0, 1.0, resolution=2, refresh_every=10)
    calls = []

    def xi(p):
        calls.append(len(p))
        return 0.25 + 0.1 * p[:, 0] - 0.05 * p[:, 1] + 0.2 * p[:, 2]  # trilinear interpolation reproduces it

    pts = torch.tensor([[0.5, 0.0, 0.0], [0.25, 0.3, -0.2], [-0.9, 0.99, 0.1]])
    assert torch.allclose(lattice.lookup(pts, xi), xi(pts), atol=1e-6)
    first = sum(calls[:-1])
    assert first == lattice.exact_evaluations == len(lattice) <= 27
    calls.clear()
    lattice.lookup(pts[:2], xi)  # every corner is cached: no exact evaluation
    assert calls == []
    lattice.begin_step(5)  # same refresh period (0..9)
    lattice.lookup(pts[:1], xi)
    assert calls == []
    lattice.begin_step(10)  # a new period: the lattice was cleared
    assert len(lattice) == 0
    lattice.lookup(pts[:1], xi)
    assert calls == [8]


@pytest.mark.parametrize("shape, r, delta, radius", [("sphere", 2.0, 0.01, 1.0), ("sphere", 0.3, 0.01, 0.2),
                                                     ("cylinder", 0.5, 0.01, 1.0), ("cylinder", 0.05, 0.005, 0.06)])
def test_lattice_matches_the_exact_xi_on_analytic_sdfs(shape, r, delta, radius):
    """Near-surface samples of a sphere / vertical cylinder (|f| < band): lattice xi within 2 % (median) and
    5 % (95th percentile) of the exact per-sample xi, at 128 cells over [-1, 1] (h = 0.0156). R is chosen so that
    xi = tanh(|H| R) lies in (0.2, 0.8), where an error in |H_est| shows in xi (tanh saturates above ~2)."""
    if shape == "sphere":
        sdf_fn, normal_fn = sphere([0.0, 0.0, 0.0] if r < 1 else [0.0, 0.0, -2.5], r)
    else:
        sdf_fn, normal_fn = z_cylinder(r)
    gen = torch.Generator().manual_seed(3)
    dirs = torch.nn.functional.normalize(torch.randn(4000, 3, generator=gen), dim=-1)
    if shape == "cylinder":
        dirs[:, 2] = 0
        dirs = torch.nn.functional.normalize(dirs, dim=-1)
    offset = (torch.rand(4000, generator=gen) - 0.5) * 0.04  # |f| < 0.02 = the band
    centre = torch.tensor([0.0, 0.0, -2.5]) if (shape == "sphere" and r >= 1) else torch.zeros(3)
    pts = centre + dirs * (r + offset)[:, None]
    if shape == "cylinder":
        pts[:, 2] = (torch.rand(4000, generator=gen) - 0.5) * 1.6
    keep = pts.abs().max(dim=1).values < 0.98
    pts = pts[keep]
    sdf = sdf_fn(pts)
    kwargs = dict(band=0.02, delta=delta, radius=radius, gate=1.0, lambda_h=1.0, alpha_h=2.0)
    _, xi_exact = caladt_modulation(pts, sdf, normal_fn(pts), normal_fn, **kwargs)
    assert 0.2 < float(xi_exact.median()) < 0.8  # unsaturated: the comparison can fail
    lattice = XiLattice(-1.0, 1.0, resolution=128, refresh_every=100)
    _, xi_lat = caladt_modulation(pts, sdf, normal_fn(pts), normal_fn, signal=CurvatureXi(LatticeXi(lattice)), **kwargs)
    rel = ((xi_lat - xi_exact).abs() / xi_exact.clamp_min(1e-6))
    assert float(rel.median()) < 0.02 and float(rel.quantile(0.95)) < 0.05, (float(rel.median()), float(rel.max()))
    assert len(lattice) < 8 * len(pts)  # corners are shared by the samples


def test_lattice_state_round_trips_through_a_checkpoint(tmp_path):
    """A restored lattice answers from its saved corners (no exact evaluation) and keeps its refresh
    period; a state written for another lattice is refused and leaves the lattice empty."""
    lattice = XiLattice(-1.0, 1.0, resolution=4, refresh_every=10)
    lattice.begin_step(13)
    pts = torch.tensor([[0.1, -0.3, 0.7], [0.6, 0.6, -0.2]])
    before = lattice.lookup(pts, lambda p: torch.sigmoid(p.sum(dim=-1)))
    torch.save({"caladt_xi_lattice": lattice.state_dict()}, tmp_path / "step.ckpt")
    saved = torch.load(tmp_path / "step.ckpt", weights_only=True)["caladt_xi_lattice"]
    assert saved["ids"].numel() == len(lattice) == 16 and saved["epoch"] == 1

    restored = XiLattice(-1.0, 1.0, resolution=4, refresh_every=10)
    assert restored.load_state_dict(saved)

    def no_exact(p):
        raise AssertionError("a restored corner was recomputed")

    restored.begin_step(19)  # the same refresh period (10..19): nothing is cleared
    assert torch.equal(restored.lookup(pts, no_exact), before)
    restored.begin_step(20)
    assert len(restored) == 0  # the next period refreshes as usual

    other = XiLattice(-1.0, 1.0, resolution=8, refresh_every=10)
    assert not other.load_state_dict(saved) and len(other) == 0
    saved["ids"][0] = 5 ** 3
    with pytest.raises(ValueError, match="corner ids outside"):
        XiLattice(-1.0, 1.0, resolution=4, refresh_every=10).load_state_dict(saved)


def test_framed_curvature_proxy_needs_one_query_and_matches_the_proxy():
    """curvature_proxy_framed: one normal query of 3N points; with the true normal as the frame it is the paper's
    proxy; a frame tilted by 10 degrees tilts one step out of the tangent plane (its tangential part is cos 10 degrees)
    and keeps the other in it, so a sphere's |H_est| scales by (1 + cos 10 degrees) / 2."""
    sdf_fn, normal_fn = sphere([0.0, 0.0, 0.0], 0.5)
    pts = torch.nn.functional.normalize(torch.tensor([[1.0, 0.2, 0.1], [0.0, 1.0, 0.3], [0.3, 0.3, 1.0]]), dim=-1) * 0.5
    calls = []

    def counted(p):
        calls.append(len(p))
        return normal_fn(p)

    exact = curvature_proxy(pts, normal_fn(pts), normal_fn, 0.005)
    framed = curvature_proxy_framed(pts, normal_fn(pts), counted, 0.005)
    assert calls == [9]
    assert torch.allclose(framed, exact, rtol=1e-5)
    assert exact.tolist() == pytest.approx([2.0] * 3, rel=1e-3)  # 1 / r
    n = normal_fn(pts)
    t1, _ = tangent_basis(n)
    tilted = math.cos(math.radians(10)) * n + math.sin(math.radians(10)) * t1
    assert curvature_proxy_framed(pts, tilted, normal_fn, 0.005).tolist() == pytest.approx(
        [1.0 + math.cos(math.radians(10))] * 3, rel=2e-3)


def test_lattice_hands_each_missing_corner_the_mean_normal_of_its_samples():
    lattice = XiLattice(-1.0, 1.0, resolution=2, refresh_every=10)
    seen = {}

    def xi(corners, frames):
        for c, f in zip(corners.tolist(), frames.tolist()):
            seen[tuple(c)] = f
        return torch.zeros(len(corners))

    pts = torch.tensor([[0.5, 0.5, 0.5], [0.25, 0.75, 0.5]])  # both in the cell [0, 1]^3
    normals = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    lattice.lookup(pts, xi, normals)
    assert len(seen) == 8
    mean = torch.nn.functional.normalize(torch.tensor([1.0, 1.0, 0.0]), dim=0)
    direction = torch.nn.functional.normalize(torch.tensor(seen[(1.0, 1.0, 1.0)]), dim=0)
    assert torch.allclose(direction, mean, atol=1e-6)


def test_deferred_filling_computes_the_queued_corners_in_one_call_at_the_fill_step():
    """fill_every 3: after the lattice's first lookup (computed at once), training lookups at steps 1 to 3 queue
    the unfilled corners, which count as 0 meanwhile; the end of step 3 (the trainer's step-end read hands the
    queue's size over) computes all of them in one call, after which every lookup equals an immediately filled
    lattice's."""
    calls = []

    def xi(corners, frames):
        calls.append(len(corners))
        return 0.25 + 0.1 * corners[:, 0] - 0.05 * corners[:, 1] + 0.2 * corners[:, 2]

    a = torch.tensor([[0.5, 0.5, 0.5]])
    b = torch.tensor([[-0.5, -0.25, 0.75]])
    normals = torch.tensor([[0.0, 0.0, 1.0]])
    c = torch.tensor([[0.5, -0.5, -0.5]])
    lattice = XiLattice(-1.0, 1.0, resolution=2, refresh_every=100, fill_every=3)
    lattice.begin_step(1)
    lattice.lookup(c, xi, normals, defer=True)  # the lattice's first lookup: computed at once
    assert calls == [8]
    assert lattice.lookup(a, xi, normals, defer=True).tolist() == [pytest.approx(0.075)]  # 2 of 8 corners known
    assert not lattice.due
    lattice.begin_step(2)
    lattice.lookup(b, xi, normals, defer=True)
    assert calls == [8] and lattice.pending == 12 and len(lattice) == 8  # 6 + 6 queued entries
    lattice.begin_step(3)
    both = torch.cat([a, b])
    queued_value = lattice.lookup(both, xi, torch.cat([normals, normals]), defer=True)
    assert calls == [8] and lattice.due  # still queued during the fill step
    assert int(lattice.queued_count()) == 11  # the two cells' corners not known yet
    lattice.fill_queued(count=11)  # the step's end
    assert calls == [8, 11] and lattice.pending == 0 and int(lattice.queued_count()) == 0
    value = lattice.lookup(both, xi, torch.cat([normals, normals]), defer=True)
    immediate = XiLattice(-1.0, 1.0, resolution=2, refresh_every=100)
    assert torch.allclose(value, immediate.lookup(both, xi, torch.cat([normals, normals])))
    assert not torch.allclose(queued_value, value)
    # not deferred (a render, an evaluation): computed at once whatever the step
    calls.clear()
    lattice.begin_step(4)
    lattice.lookup(torch.tensor([[-0.9, 0.9, -0.9]]), xi, normals)
    assert calls == [4]


def test_only_the_near_samples_corners_are_queued():
    calls = []

    def xi(corners, frames):
        calls.append(len(corners))
        return torch.ones(len(corners))

    lattice = XiLattice(-1.0, 1.0, resolution=4, refresh_every=100, fill_every=2)
    points = torch.tensor([[0.1, 0.1, 0.1], [-0.9, -0.9, -0.9]])
    normals = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    lattice.lookup(points, xi, normals, near=torch.tensor([True, False]))  # at once: the near sample's cell only
    assert calls == [8] and len(lattice) == 8
    lattice.begin_step(2)
    later = torch.tensor([[0.6, 0.6, 0.6], [-0.9, -0.9, -0.9]])
    lattice.lookup(later, xi, normals, defer=True, near=torch.tensor([False, True]))
    assert calls == [8] and int(lattice.queued_count()) == 8  # the far sample's cell now; the other's not queued


def test_a_refreshed_corner_keeps_its_value_until_the_fill_step_and_the_queue_survives_a_checkpoint():
    values = {"v": 1.0}

    def xi(corners, frames):
        return torch.full((len(corners),), values["v"])

    pts, normals = torch.tensor([[0.5, 0.5, 0.5]]), torch.tensor([[1.0, 0.0, 0.0]])
    lattice = XiLattice(-1.0, 1.0, resolution=2, refresh_every=10, fill_every=4)
    lattice.begin_step(9)
    assert lattice.lookup(pts, xi, normals, defer=True).tolist() == [1.0]  # the first lookup: at once
    values["v"] = 0.5
    lattice.begin_step(10)  # a refresh: the mask is cleared, the values are not
    assert len(lattice) == 0
    assert lattice.lookup(pts, xi, normals, defer=True).tolist() == [1.0]  # the pre-refresh value, queued
    state = lattice.state_dict()
    restored = XiLattice(-1.0, 1.0, resolution=2, refresh_every=10, fill_every=4)
    assert restored.load_state_dict(state) and restored.pending == lattice.pending == 8
    torch.testing.assert_close(restored.frame_sums, lattice.frame_sums)
    for lat in (lattice, restored):
        lat.begin_step(11)
        assert lat.lookup(pts, xi, normals, defer=True).tolist() == [1.0]
        lat.begin_step(12)
        assert lat.lookup(pts, xi, normals, defer=True).tolist() == [1.0]  # queued until the fill step's end
        lat.fill_queued(count=int(lat.queued_count()))
        assert lat.lookup(pts, xi, normals, defer=True).tolist() == [0.5]  # recomputed at the fill step


def test_a_lattice_state_of_the_earlier_format_still_loads():
    """A checkpoint written before the fill queue (only the filled corners) restores them, with an empty queue."""
    lattice = XiLattice(-1.0, 1.0, resolution=4, refresh_every=10)
    lattice.lookup(torch.tensor([[0.1, 0.2, 0.3]]), lambda p: torch.sigmoid(p.sum(dim=-1)))
    state = {k: v for k, v in lattice.state_dict().items() if k in ("lo", "hi", "resolution", "refresh_every",
                                                                        "epoch", "ids", "values")}
    restored = XiLattice(-1.0, 1.0, resolution=4, refresh_every=10, fill_every=4)
    assert restored.load_state_dict(state) and len(restored) == 8 and restored.pending == 0 and restored.started
