"""Zero-level-set extraction of an SDF in bounded memory (block-wise marching cubes).

The grid of ``resolution^3`` points over an axis-aligned box is cut into blocks of
``block^3`` cells. Each block's SDF values (``(block+1)^3`` points, one shared layer with
each neighbour so no triangle is lost at the seams) are queried in chunks; blocks without
a sign change produce nothing; the others are meshed with ``skimage.measure.marching_cubes``
at level 0 and offset into place; seam vertices are merged at the end. Peak memory is one
block of SDF values plus the output mesh, whatever the resolution.

Faces are oriented so that their normals point towards positive SDF (free space).

Coarse-to-fine (``levels > 1``, bounded memory at 512^3 and up): within each block the SDF
is first queried on the grid of stride ``S = 2^(levels-1)`` fine cells. A cell of edge ``s``
(in fine cells) is *active* when its corners change sign or

    min_corners |sdf| <= tau(s) = margin * s * |h| / 2,     |h| = length of a fine cell's diagonal,

i.e. when the surface may cross it: for an SDF with |grad| <= margin, a surface point
inside the cell is at most half the cell diagonal from one of its corners (``margin`` = 2
tolerates learned SDFs whose gradient norm reaches 2). Only the points of active cells are
queried at the next level (stride s/2) and only their children are tested again; points
outside active cells take the value of the coarser grid point at their floor (same sign: an
inactive cell's corners share one sign). At stride 1 the block is meshed as in the dense
path: every active fine cell has all 8 corners queried, so the mesh equals the dense one
wherever no crossing cell was missed.
"""

from __future__ import annotations

from typing import Callable, Dict, Optional, Sequence, Tuple

import numpy as np
import torch

SdfFn = Callable[[torch.Tensor], torch.Tensor]
"""Maps points (N,3) to SDF values (N,) or (N,1), no gradient needed."""


def query_sdf(sdf_fn: SdfFn, points: torch.Tensor, chunk: int = 100_000) -> torch.Tensor:
    """Evaluate ``sdf_fn`` on (N,3) points in chunks; returns (N,) float32 on CPU."""
    out = []
    with torch.no_grad():
        for start in range(0, points.shape[0], chunk):
            out.append(sdf_fn(points[start:start + chunk].contiguous()).reshape(-1).float().cpu())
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
    levels: int = 1,
    margin: float = 2.0,
    stats: Optional[Dict] = None,
) -> Tuple[np.ndarray, np.ndarray]:
    """Marching cubes of ``sdf_fn`` on a ``resolution^3`` grid over [bounds_min, bounds_max].

    Args:
        sdf_fn: SDF of points (N,3) -> (N,) on ``device``.
        bounds_min, bounds_max: (3,) box corners, in the SDF's frame.
        resolution: grid points per axis (>= 2); cell size = (max - min) / (resolution - 1).
        block: cells per block edge (memory knob: (block+1)^3 SDF values at a time).
        chunk: points per ``sdf_fn`` call.
        progress: optional callback(done_blocks, total_blocks).
        levels: 1 = dense (every grid point queried); L > 1 = coarse-to-fine over an L-level
            pyramid (module docstring); ``block`` must be a multiple of 2^(L-1).
        margin: coarse-to-fine safety factor (assumed bound on |grad sdf|).
        stats: optional dict, filled with ``queries`` (SDF evaluations), ``dense_queries``
            (= resolution^3), ``fraction`` and ``blocks_meshed``.
    Returns:
        vertices (V,3) float64 in the SDF's frame, faces (F,3) int64. Empty arrays if the
        zero level set does not cross the box.
    """
    from skimage import measure

    if resolution < 2:
        raise ValueError(f"resolution must be >= 2, got {resolution}")
    if levels < 1:
        raise ValueError(f"levels must be >= 1, got {levels}")
    if levels > 1 and block % (1 << (levels - 1)):
        raise ValueError(f"block ({block}) must be a multiple of 2^(levels-1) = {1 << (levels - 1)}")
    lo = np.asarray(bounds_min, dtype=np.float64)
    hi = np.asarray(bounds_max, dtype=np.float64)
    spacing = (hi - lo) / (resolution - 1)
    axes = [np.linspace(lo[i], hi[i], resolution) for i in range(3)]
    starts = list(range(0, resolution - 1, block))
    total = len(starts) ** 3
    verts_all, faces_all, offset, done = [], [], 0, 0
    counter = {"queries": 0, "blocks_meshed": 0}
    for i0 in starts:
        for j0 in starts:
            for k0 in starts:
                sl = [slice(s, min(s + block + 1, resolution)) for s in (i0, j0, k0)]
                if levels == 1:
                    gx, gy, gz = np.meshgrid(axes[0][sl[0]], axes[1][sl[1]], axes[2][sl[2]], indexing="ij")
                    shape = gx.shape
                    pts = torch.from_numpy(np.stack([gx, gy, gz], -1).reshape(-1, 3)).float().to(device)
                    values = query_sdf(sdf_fn, pts, chunk).numpy().reshape(shape)
                    counter["queries"] += int(np.prod(shape))
                else:
                    values = _coarse_to_fine_block(sdf_fn, lo, spacing, (i0, j0, k0), block, levels, margin, chunk,
                                                   device, counter)
                    if values is not None:
                        values = values[:sl[0].stop - i0, :sl[1].stop - j0, :sl[2].stop - k0]
                done += 1
                if progress is not None:
                    progress(done, total)
                if values is None:
                    continue
                shape = values.shape
                if min(shape) < 2 or not (values.min() < 0.0 < values.max()):
                    continue
                counter["blocks_meshed"] += 1
                verts, faces, _, _ = measure.marching_cubes(values, level=0.0, spacing=tuple(spacing))
                verts += lo + np.array([i0, j0, k0]) * spacing
                verts_all.append(verts)
                faces_all.append(faces + offset)  # skimage winding: normals towards +SDF
                offset += len(verts)
    if stats is not None:
        stats.update(counter)
        stats["dense_queries"] = resolution ** 3
        stats["fraction"] = counter["queries"] / float(resolution ** 3)
        stats["levels"] = levels
    if not verts_all:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    vertices = np.concatenate(verts_all).astype(np.float64)
    faces = np.concatenate(faces_all).astype(np.int64)
    return merge_duplicate_vertices(vertices, faces, tol=1e-6 * float(np.max(hi - lo)))


def _coarse_to_fine_block(sdf_fn: SdfFn, lo: np.ndarray, spacing: np.ndarray, start: Tuple[int, int, int],
                          block: int, levels: int, margin: float, chunk: int, device: str,
                          counter: Dict) -> Optional[np.ndarray]:
    """SDF values (block+1)^3 of one block by the coarse-to-fine rule (module docstring); None if no
    cell of the block can hold surface. Grid points beyond the box are evaluated like the others
    (the caller crops), so every level's grid is aligned with the block."""
    n = block + 1
    values = np.full((n, n, n), np.nan, dtype=np.float32)
    origin = lo + np.asarray(start, dtype=np.float64) * spacing
    half_diag = 0.5 * float(np.linalg.norm(spacing))

    def query(stride: int, mask: np.ndarray) -> None:
        idx = np.argwhere(mask)
        if len(idx) == 0:
            return
        pts = torch.from_numpy(np.ascontiguousarray(origin + idx * stride * spacing)).float().to(device)
        vals = query_sdf(sdf_fn, pts, chunk).numpy()
        view = values[::stride, ::stride, ::stride]
        view[idx[:, 0], idx[:, 1], idx[:, 2]] = vals
        counter["queries"] += len(idx)

    stride = 1 << (levels - 1)
    m = block // stride  # cells per axis at this level
    query(stride, np.ones((m + 1,) * 3, dtype=bool))
    active = None
    while True:
        grid = values[::stride, ::stride, ::stride]
        corners = [grid[a:a + m, b:b + m, c:c + m] for a in (0, 1) for b in (0, 1) for c in (0, 1)]
        stack = np.stack(corners)
        near = (np.min(np.abs(stack), axis=0) <= margin * stride * half_diag)
        near |= (stack.min(axis=0) < 0) & (stack.max(axis=0) > 0)
        active = near if active is None else near & np.repeat(np.repeat(np.repeat(active, 2, 0), 2, 1), 2, 2)
        if not active.any():
            return None
        if stride == 1:
            return values
        # next level: query the points of the active cells' children, fill the rest from the coarse grid
        stride //= 2
        m *= 2
        need = np.zeros((m + 1,) * 3, dtype=bool)
        for a in (0, 1, 2):
            for b in (0, 1, 2):
                for c in (0, 1, 2):
                    need[a:a + m:2, b:b + m:2, c:c + m:2] |= active
        view = values[::stride, ::stride, ::stride]
        query(stride, need & np.isnan(view))
        missing = np.isnan(view)
        if missing.any():
            q = np.argwhere(missing)
            f = (q // 2) * 2
            view[q[:, 0], q[:, 1], q[:, 2]] = view[f[:, 0], f[:, 1], f[:, 2]]


def merge_duplicate_vertices(vertices: np.ndarray, faces: np.ndarray, tol: float) -> Tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` (block seams) and drop faces that became degenerate."""
    keys = np.round(vertices / tol).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    new_faces = inverse[faces]
    keep = (new_faces[:, 0] != new_faces[:, 1]) & (new_faces[:, 1] != new_faces[:, 2]) & (new_faces[:, 0] != new_faces[:, 2])
    return vertices[first], new_faces[keep]
