"""The plugin's SDF field: paper architecture, host NeuS density path, CPU without tinycudann."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nerfstudio.field_components.spatial_distortions import SceneContraction
from nerfstudio.fields.sdf_field import SDFField

from casa_plugin.core.neus import neus_alpha
from casa_plugin.ns.field import CasaSDFField, CasaSDFFieldConfig
from tests_helpers import ray_samples

AABB = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def make_field(**overrides) -> CasaSDFField:
    torch.manual_seed(0)
    return CasaSDFFieldConfig(**overrides).setup(
        aabb=AABB, num_images=4, spatial_distortion=SceneContraction(order=float("inf"))
    )


def test_paper_architecture_layout():
    field = make_field()
    linear = [name for name, _ in field.named_children() if name.startswith("glin")]
    assert len(linear) == 9  # 8 hidden layers of 256 + output layer
    assert field.skip_in == [4]
    assert field.softplus.beta == 100
    state = field.state_dict()
    # weight norm: each linear layer stores a direction and a magnitude
    assert any(k.startswith("glin0") and ("weight_g" in k or "original0" in k) for k in state)
    out_layer = field.glin8
    assert (out_layer.weight if hasattr(out_layer, "weight") else None).shape[0] == 1 + 256
    assert field.position_encoding.num_frequencies == 6
    assert field.direction_encoding.num_frequencies == 4
    color = [name for name, _ in field.named_children() if name.startswith("clin")]
    assert len(color) == 5  # 4 hidden layers + output
    assert field.encoding.n_output_dims == 0  # MonoSDF-MLP: no feature grid


def test_inside_outside_geometric_init():
    """Indoor init (SAL-style, the host's): positive around the centre (the room's free space),
    decreasing outwards, zero level near the init radius. Finite width makes it only roughly radial."""
    field = make_field()
    dirs = torch.nn.functional.normalize(torch.randn(64, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    radii = torch.linspace(0.0, 1.2, 25)
    with torch.no_grad():
        sdf = torch.stack([field.forward_geonetwork(dirs * r)[:, 0] for r in radii], dim=1)  # (dirs, radii)
    assert (sdf[:, 0] > 0.4).all() and (sdf[:, -1] < 0).float().mean() > 0.8
    assert (sdf.mean(0).diff() < 0).all()  # decreasing outwards on average
    assert (sdf.diff(dim=1) < 0).float().mean() > 0.95  # and along almost every direction
    crossing = radii[(sdf.mean(0) < 0).nonzero()[0, 0]]
    assert 0.6 <= crossing <= 1.0
    assert field.deviation_network.get_variance().item() == pytest.approx(np.exp(3.0), rel=1e-5)


def test_alpha_is_the_host_neus_alpha():
    """Our field's alpha = the host SDFField.get_alpha = the reference formula, bit for bit."""
    field = make_field()
    field.set_cos_anneal_ratio(0.3)
    samples = ray_samples()
    out = field(samples, return_alphas=True)
    from nerfstudio.field_components.field_heads import FieldHeadNames

    sdf, grad = out[FieldHeadNames.SDF], out[FieldHeadNames.GRADIENT]
    host_alpha = SDFField.get_alpha(field, samples, sdf, grad)
    ours = out[FieldHeadNames.ALPHA]
    cos = (samples.frustums.directions * grad).sum(-1, keepdim=True)
    reference = neus_alpha(sdf, cos, samples.deltas, field.deviation_network.get_variance(), 0.3)
    assert torch.equal(ours, host_alpha)
    assert torch.equal(ours, reference)
    assert ours.shape == (6, 16, 1) and (ours >= 0).all() and (ours <= 1).all()


def test_neus_alpha_worked_example():
    alpha = neus_alpha(torch.tensor([[0.0]]), torch.tensor([[-1.0]]), torch.tensor([[0.1]]), 20.0, 1.0)
    prev, nxt = torch.sigmoid(torch.tensor(1.0)), torch.sigmoid(torch.tensor(-1.0))
    assert alpha.item() == pytest.approx(((prev - nxt + 1e-5) / (prev + 1e-5)).item(), abs=1e-7)
    assert alpha.item() == pytest.approx(0.632, abs=1e-3)


def test_torch_hash_grid_trains_on_cpu():
    field = make_field(use_grid_feature=True, grid_implementation="torch", num_levels=4, log2_hashmap_size=10,
                       num_layers=2, hidden_dim=32, geo_feat_dim=15)
    assert field.encoding.n_output_dims == 8
    x = torch.rand(32, 3) * 2 - 1
    optimizer = torch.optim.Adam(field.parameters(), lr=1e-3)
    grads = []
    for _ in range(2):  # geometric init zeroes the first layer's grid columns: step once first
        optimizer.zero_grad()
        field.forward_geonetwork(x)[:, 0].square().mean().backward()
        grads.append(field.encoding.grid.hash_table.grad.abs().sum().item())
        optimizer.step()
    assert grads[0] == 0.0 and grads[1] > 0.0


def test_tcnn_request_without_tcnn_is_a_clear_error():
    from casa_plugin.ns.field import tcnn_available

    if tcnn_available():
        pytest.skip("tinycudann is installed here")
    with pytest.raises(RuntimeError, match="grid-implementation torch"):
        make_field(use_grid_feature=True, grid_implementation="tcnn")
