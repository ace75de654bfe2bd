"""Vertex colours of an extracted mesh from the field's colour head.

The host's ``SDFField.get_colors(points, directions, normals, geo_features, camera_indices)``
is the radiance of ``points`` seen along ``directions``; at training time it receives the raw
SDF gradient as ``normals`` and the ray direction as ``directions``. A mesh vertex has no
viewing ray, so it is looked at head-on: ``direction = -n``, ``n = grad f / |grad f|`` the
outward normal (a ray that hits the surface perpendicularly). The appearance embedding is the
host's evaluation-mode choice (the average embedding, or zeros), so the colours do not depend
on a training image.
"""

from __future__ import annotations

import numpy as np
import torch


def field_vertex_colors(field, vertices: np.ndarray, chunk: int = 65536, device=None) -> np.ndarray:
    """(N, 3) uint8 RGB of field-frame points (N, 3) seen along their negated SDF normal.

    ``field``: a host ``SDFField`` (``forward_geonetwork``, ``get_colors``, ``config.geo_feat_dim``).
    Queried in chunks of ``chunk`` points with autograd only for the normal; the field's
    train/eval mode is restored afterwards.
    """
    if device is None:
        device = next(field.parameters()).device
    was_training = field.training
    field.eval()
    out = []
    try:
        pts_all = torch.as_tensor(np.asarray(vertices, dtype=np.float32))
        for start in range(0, len(pts_all), chunk):
            x = pts_all[start:start + chunk].to(device).requires_grad_(True)
            with torch.enable_grad():
                hidden = field.forward_geonetwork(x)
                sdf, feat = torch.split(hidden, [1, field.config.geo_feat_dim], dim=-1)
                grad = torch.autograd.grad(sdf, x, torch.ones_like(sdf))[0]
            with torch.no_grad():
                direction = -torch.nn.functional.normalize(grad, dim=-1)
                cams = torch.zeros(len(x), dtype=torch.long, device=device)
                rgb = field.get_colors(x.detach(), direction, grad, feat.detach(), cams)
            out.append(rgb.reshape(-1, 3).float().clamp(0.0, 1.0).cpu())
    finally:
        field.train(was_training)
    if not out:
        return np.zeros((0, 3), dtype=np.uint8)
    return np.round(torch.cat(out).numpy() * 255.0).astype(np.uint8)
