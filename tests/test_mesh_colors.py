"""Vertex colours (`casa extract-mesh --vertex-colors`): the colour head is queried at each vertex
along the negated SDF normal, with the host's evaluation-mode appearance."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch

from casa_plugin.ns.mesh_colors import field_vertex_colors


class SphereField(torch.nn.Module):
    """SDF of a sphere of radius 0.5 (2 feature channels); 'colour' = (direction + 1) / 2, and it
    records what it was given."""

    def __init__(self):
        super().__init__()
        self.config = SimpleNamespace(geo_feat_dim=2)
        self.dummy = torch.nn.Parameter(torch.zeros(1))
        self.seen = {}

    def forward_geonetwork(self, x):
        sdf = x.norm(dim=-1, keepdim=True) - 0.5
        return torch.cat([sdf, torch.zeros(len(x), 2)], dim=-1)

    def get_colors(self, points, directions, normals, geo_features, camera_indices):
        self.seen.update(training=self.training, normals=normals, cams=camera_indices)
        return (directions + 1.0) / 2.0


def test_colours_are_queried_along_minus_the_normal():
    field = SphereField().train()
    rng = np.random.default_rng(0)
    v = rng.normal(size=(100, 3))
    v = 0.5 * v / np.linalg.norm(v, axis=1, keepdims=True)
    rgb = field_vertex_colors(field, v, chunk=32)
    assert rgb.shape == (100, 3) and rgb.dtype == np.uint8
    n = v / 0.5  # outward unit normals of the sphere
    assert np.abs(rgb.astype(float) - np.round((-n + 1) / 2 * 255)).max() <= 1
    # the host's inputs: the raw gradient as `normals`, camera 0, evaluation mode; mode restored
    assert field.seen["training"] is False and field.training is True
    assert torch.allclose(field.seen["normals"].norm(dim=-1), torch.ones(100 % 32 or 32), atol=1e-5)
    assert int(field.seen["cams"].abs().sum()) == 0
    assert field_vertex_colors(field, np.zeros((0, 3))).shape == (0, 3)
