"""The batched pure-PyTorch hash grid (casa_plugin.core.hashgrid) against nerfstudio's torch HashEncoding."""

from __future__ import annotations

import io

import pytest
import torch

from nerfstudio.field_components.encodings import HashEncoding
from nerfstudio.field_components.spatial_distortions import SceneContraction

from casa_plugin.core import hashgrid
from casa_plugin.core.hashgrid import HashGrid
from casa_plugin.ns.field import CasaSDFField, CasaSDFFieldConfig, _GridFeature

CPU_GRID = dict(num_levels=8, min_res=16, max_res=256, log2_hashmap_size=15, features_per_level=2)  # `cpu` recipe


def pair(seed: int = 0, **kw):
    """(host HashEncoding, HashGrid) built from the same seed: the same table."""
    torch.manual_seed(seed)
    host = HashEncoding(implementation="torch", **kw)
    torch.manual_seed(seed)
    ours = HashGrid(**kw)
    return host, ours


def points(n: int, seed: int = 1) -> torch.Tensor:
    x = torch.rand(n, 3, generator=torch.Generator().manual_seed(seed))
    x[:8] = torch.tensor([0.5, 0.25, 0.75])  # lattice points of every level: ceil == floor
    x[8:16, 0] = 0.0
    return x


def eikonal_like(encoding, x: torch.Tensor, weights: torch.Tensor):
    """Features, their x-gradient (create_graph) and the gradients of a loss on both, as in a NeuS step."""
    x = x.clone().requires_grad_(True)
    feats = encoding(x)
    sdf = (feats * weights).sum(-1)
    (grad_x,) = torch.autograd.grad(sdf.sum(), x, create_graph=True)
    loss = ((grad_x.norm(dim=-1) - 1) ** 2).mean() + sdf.square().mean()
    encoding.hash_table.grad = None
    loss.backward()
    return feats.detach(), grad_x.detach(), encoding.hash_table.grad.clone(), x.grad.clone()


def close(a: torch.Tensor, b: torch.Tensor, rel: float = 1e-5) -> bool:
    """Equal up to float32 rounding: max |a - b| <= rel x max |b|."""
    return bool((a - b).abs().max() <= rel * b.abs().max())


def test_same_table_and_resolutions_as_the_host():
    host, ours = pair(**CPU_GRID)
    assert torch.equal(host.hash_table, ours.hash_table)
    assert torch.equal(host.scalings, ours._scalings)
    assert ours.get_out_dim() == host.get_out_dim() == 16


@pytest.mark.parametrize("kw", [CPU_GRID, dict(num_levels=4, min_res=4, max_res=64, log2_hashmap_size=10,
                                               features_per_level=1),
                                dict(num_levels=3, min_res=8, max_res=32, log2_hashmap_size=8, features_per_level=4)])
def test_features_are_the_hosts_bit_for_bit(kw):
    host, ours = pair(**kw)
    with torch.no_grad():
        host.hash_table.normal_()  # non-trivial values
        ours.hash_table.copy_(host.hash_table)
    x = points(3000)
    assert torch.equal(ours(x), host(x))
    # few points (fewer corner rows than the table: the gather copies only those rows) and many (the table's
    # transposed copy): both paths
    assert torch.equal(ours(x[:20]), host(x[:20]))
    assert torch.equal(ours(points(40000)), host(points(40000)))
    # any batch shape
    assert torch.equal(ours(x.view(30, 100, 3)), host(x.view(30, 100, 3)))


def test_first_and_second_derivatives_match_the_host():
    host, ours = pair(**CPU_GRID)
    with torch.no_grad():
        host.hash_table.normal_(std=0.1)
        ours.hash_table.copy_(host.hash_table)
    weights = torch.randn(16, generator=torch.Generator().manual_seed(2))
    x = points(4000)
    ref = eikonal_like(host, x, weights)
    new = eikonal_like(ours, x, weights)
    assert torch.equal(new[0], ref[0])
    for name, a, b in zip(["d features / dx", "d loss / d table", "d loss / dx"], new[1:], ref[1:]):
        # float32 rounding of sums taken in another order: relative to the largest entry
        assert close(a, b), (name, (a - b).abs().max().item(), b.abs().max().item())
    assert new[2].abs().sum() > 0  # the table does get a gradient through the eikonal term


@pytest.mark.parametrize("features", [1, 2, 3])
def test_explicit_derivatives_pass_gradcheck_and_gradgradcheck(features):
    """float64: the hand-written backward and its backward against finite differences."""
    grid = HashGrid(num_levels=3, min_res=4, max_res=16, log2_hashmap_size=6, features_per_level=features,
                    hash_init_scale=1.0).double()
    x = torch.rand(6, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3)).requires_grad_(True)
    table = torch.randn(grid.hash_table.shape, dtype=torch.float64, requires_grad=True)
    scalings = grid._scalings.double().view(-1, 1)

    def encode(points, table):
        scaled = points.reshape(-1, 1, 3) * scalings
        rows = grid.corner_rows(scaled.reshape(-1, 3).detach())
        feats = hashgrid._Gather.apply(table, rows.reshape(-1)).view(features, *rows.shape)
        return hashgrid._Interp.apply((scaled - torch.floor(scaled)).reshape(-1, 3).t().contiguous(), feats)

    assert torch.autograd.gradcheck(encode, (x, table))
    assert torch.autograd.gradgradcheck(encode, (x, table))


def test_a_break_in_the_second_derivative_is_caught():
    """The comparison above can fail: dropping the offsets' cross terms changes d loss / dx."""
    host, ours = pair(**CPU_GRID)
    with torch.no_grad():
        host.hash_table.normal_(std=0.1)
        ours.hash_table.copy_(host.hash_table)
    weights = torch.randn(16, generator=torch.Generator().manual_seed(2))
    x = points(500)
    ref = eikonal_like(host, x, weights)
    original = hashgrid._contract

    def no_cross(x_, offset, diff_axes=(), dim=0):
        return torch.zeros_like(original(x_, offset, diff_axes, dim)) if len(diff_axes) == 2 else \
            original(x_, offset, diff_axes, dim)

    hashgrid._contract = no_cross
    try:
        broken = eikonal_like(ours, x, weights)
    finally:
        hashgrid._contract = original
    assert close(eikonal_like(ours, x, weights)[3], ref[3])
    assert not close(broken[3], ref[3])


def _host_grid(field) -> _GridFeature:
    """The grid as the field built it before: nerfstudio's torch HashEncoding."""
    cfg = field._grid_config
    return _GridFeature(HashEncoding(num_levels=cfg.num_levels, min_res=cfg.base_res, max_res=cfg.max_res,
                                     log2_hashmap_size=cfg.log2_hashmap_size,
                                     features_per_level=cfg.features_per_level, implementation="torch"))


def _field(old_grid: bool, monkeypatch=None):
    if old_grid:
        monkeypatch.setattr(CasaSDFField, "_build_grid", _host_grid)
    torch.manual_seed(0)
    field = CasaSDFFieldConfig(use_grid_feature=True, grid_implementation="torch", num_layers=2, hidden_dim=32,
                               geo_feat_dim=15, num_levels=4, log2_hashmap_size=10).setup(
        aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]), num_images=2, spatial_distortion=SceneContraction(order=float("inf")))
    if old_grid:
        monkeypatch.undo()
    return field


def test_the_recipe_field_uses_the_batched_grid():
    assert isinstance(_field(old_grid=False).encoding.grid, HashGrid)


def test_same_seed_same_field_with_either_grid(monkeypatch):
    """The grid draws its table exactly as the host did: every parameter of the field is the same."""
    old, new = _field(True, monkeypatch), _field(False)
    assert isinstance(old.encoding.grid, HashEncoding)
    old_state, new_state = old.state_dict(), new.state_dict()
    assert set(old_state) == set(new_state)
    assert all(torch.equal(old_state[k], new_state[k]) for k in old_state)
    x = torch.rand(512, 3) * 2 - 1
    with torch.no_grad():
        assert torch.equal(new.forward_geonetwork(x), old.forward_geonetwork(x))


def test_checkpoints_load_across_the_two_grids(monkeypatch):
    old, new = _field(True, monkeypatch), _field(False)
    with torch.no_grad():
        old.encoding.grid.hash_table.normal_(std=0.1)
        for p in old.parameters():
            p.add_(0.01 * torch.randn_like(p))
    buffer = io.BytesIO()
    torch.save(old.state_dict(), buffer)  # a checkpoint of the old field
    buffer.seek(0)
    new.load_state_dict(torch.load(buffer, weights_only=True), strict=True)
    x = torch.rand(256, 3) * 2 - 1
    with torch.no_grad():
        assert torch.equal(new.forward_geonetwork(x), old.forward_geonetwork(x))
    # and back
    buffer = io.BytesIO()
    torch.save(new.state_dict(), buffer)
    buffer.seek(0)
    fresh_old = _field(True, monkeypatch)
    fresh_old.load_state_dict(torch.load(buffer, weights_only=True), strict=True)
    assert torch.equal(fresh_old.encoding.grid.hash_table, new.encoding.grid.hash_table)
