"""Zero-level-set extraction of an SDF in bounded memory (block-wise marching cubes).

The grid of ``resolution^3`` points over an axis-aligned box is cut into blocks of
``block^3`` cells. Each block's SDF values (``(block+1)^3`` points, one shared layer with
each neighbour so no triangle is lost at the seams) are queried in chunks; blocks without
a sign change produce nothing; the others are meshed with ``skimage.measure.marching_cubes``
at level 0 and offset into place; seam vertices are merged at the end. Peak memory is one
block of SDF values plus the output mesh, whatever the resolution.

Faces are oriented so that their normals point towards positive SDF (free space).
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence, Tuple

import numpy as np
import torch

SdfFn = Callable[[torch.Tensor], torch.Tensor]
"""Maps points (N,3) to SDF values (N,) or (N,1), no gradient needed."""


def query_sdf(sdf_fn: SdfFn, points: torch.Tensor, chunk: int = 100_000) -> torch.Tensor:
    """Evaluate ``sdf_fn`` on (N,3) points in chunks; returns (N,) float32 on CPU."""
    out = []
    with torch.no_grad():
        for start in range(0, points.shape[0], chunk):
            out.append(sdf_fn(points[start:start + chunk]).reshape(-1).float().cpu())
    return torch.cat(out) if out else torch.zeros(0)


def extract_mesh(
    sdf_fn: SdfFn,
    bounds_min: Sequence[float],
    bounds_max: Sequence[float],
    resolution: int,
    block: int = 64,
    chunk: int = 100_000,
    device: str = "cpu",
    progress: Optional[Callable[[int, int], None]] = None,
) -> Tuple[np.ndarray, np.ndarray]:
    """Marching cubes of ``sdf_fn`` on a ``resolution^3`` grid over [bounds_min, bounds_max].

    Args:
        sdf_fn: SDF of points (N,3) -> (N,) on ``device``.
        bounds_min, bounds_max: (3,) box corners, in the SDF's frame.
        resolution: grid points per axis (>= 2); cell size = (max - min) / (resolution - 1).
        block: cells per block edge (memory knob: (block+1)^3 SDF values at a time).
        chunk: points per ``sdf_fn`` call.
        progress: optional callback(done_blocks, total_blocks).
    Returns:
        vertices (V,3) float64 in the SDF's frame, faces (F,3) int64. Empty arrays if the
        zero level set does not cross the box.
    """
    from skimage import measure

    if resolution < 2:
        raise ValueError(f"resolution must be >= 2, got {resolution}")
    lo = np.asarray(bounds_min, dtype=np.float64)
    hi = np.asarray(bounds_max, dtype=np.float64)
    spacing = (hi - lo) / (resolution - 1)
    axes = [np.linspace(lo[i], hi[i], resolution) for i in range(3)]
    starts = list(range(0, resolution - 1, block))
    total = len(starts) ** 3
    verts_all, faces_all, offset, done = [], [], 0, 0
    for i0 in starts:
        for j0 in starts:
            for k0 in starts:
                sl = [slice(s, min(s + block + 1, resolution)) for s in (i0, j0, k0)]
                gx, gy, gz = np.meshgrid(axes[0][sl[0]], axes[1][sl[1]], axes[2][sl[2]], indexing="ij")
                shape = gx.shape
                pts = torch.from_numpy(np.stack([gx, gy, gz], -1).reshape(-1, 3)).float().to(device)
                values = query_sdf(sdf_fn, pts, chunk).numpy().reshape(shape)
                done += 1
                if progress is not None:
                    progress(done, total)
                if min(shape) < 2 or not (values.min() < 0.0 < values.max()):
                    continue
                verts, faces, _, _ = measure.marching_cubes(values, level=0.0, spacing=tuple(spacing))
                verts += lo + np.array([i0, j0, k0]) * spacing
                verts_all.append(verts)
                faces_all.append(faces + offset)  # skimage winding: normals towards +SDF
                offset += len(verts)
    if not verts_all:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    vertices = np.concatenate(verts_all).astype(np.float64)
    faces = np.concatenate(faces_all).astype(np.int64)
    return merge_duplicate_vertices(vertices, faces, tol=1e-6 * float(np.max(hi - lo)))


def merge_duplicate_vertices(vertices: np.ndarray, faces: np.ndarray, tol: float) -> Tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` (block seams) and drop faces that became degenerate."""
    keys = np.round(vertices / tol).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    new_faces = inverse[faces]
    keep = (new_faces[:, 0] != new_faces[:, 1]) & (new_faces[:, 1] != new_faces[:, 2]) & (new_faces[:, 0] != new_faces[:, 2])
    return vertices[first], new_faces[keep]
