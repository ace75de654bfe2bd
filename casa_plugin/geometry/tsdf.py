"""Truncated signed distance fusion of depth maps (Curless & Levoy), block-sparse, numpy only.

Grid points sit at ``x = voxel * (i, j, k)`` (integers); they are stored in blocks of
``block^3`` points, allocated only where some depth sample lies within ``trunc`` (the
classic scalable-TSDF layout), so memory follows the surface area, not the room volume.
As in the reference's scalable volume, each view updates only the blocks its own depth
samples touch (``tsdf_fuse``); ``integrate`` can also update every allocated block in view.

For a view with camera-to-world ``T = [R | t]`` (rigid, OpenCV axes), intrinsics ``K`` and
z-depth image ``D`` (0 = no measurement), a grid point x with camera coordinates
``c = R^T (x - t)`` projecting to pixel (u, v) gets

    sdf = D(u, v) - c_z                     (projective z-distance, as in the reference)
    updated only if c_z > 0, 0 < D(u, v) <= depth_trunc and sdf >= -trunc,
    tsdf <- (w tsdf + min(1, sdf / trunc)) / (w + 1),    w <- w + 1.

``D(u, v)`` is read at the nearest pixel (``interpolation="nearest"``, the reference's rule)
or bilinearly between the four surrounding pixel centres when all four are valid and
within ``trunc`` of each other (``"bilinear"``, the default here: it removes the staircase
that nearest-pixel reads leave when pixels are larger than voxels, as with low-resolution
views); elsewhere nearest. ``extract_mesh`` runs marching cubes at tsdf = 0 and keeps a
triangle only if every one of its vertices lies on a grid edge whose two end points were
observed (w > 0), so unobserved space never makes surface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np


@dataclass
class TSDFVolume:
    """Block-sparse TSDF.

    Attributes:
        voxel: grid spacing (m). trunc: truncation distance (m). block: points per block edge.
        keys: (B,3) int64 block coordinates; block b holds grid points ``keys[b]*block + (0..block-1)``.
        tsdf: (B, block, block, block) float32 in [-1, 1] (sdf / trunc), 1 where unobserved.
        weight: (B, block, block, block) float32, number of updates.
    """

    voxel: float
    trunc: float
    block: int
    keys: np.ndarray
    tsdf: np.ndarray
    weight: np.ndarray

    @property
    def num_observed(self) -> int:
        return int(np.count_nonzero(self.weight))


def backproject(depth: np.ndarray, intrinsics: np.ndarray, cam_to_world: np.ndarray,
                depth_trunc: float = np.inf) -> np.ndarray:
    """World points (N,3) of the valid pixels (0 < D <= depth_trunc) of a z-depth image, at pixel centres."""
    k = np.asarray(intrinsics, dtype=np.float64)[:3, :3]
    c2w = np.asarray(cam_to_world, dtype=np.float64)
    ii, jj = np.nonzero((depth > 0) & (depth <= depth_trunc) & np.isfinite(depth))
    d = depth[ii, jj].astype(np.float64)
    y = (ii + 0.5 - k[1, 2]) / k[1, 1]
    x = (jj + 0.5 - k[0, 2] - k[0, 1] * y) / k[0, 0]
    cam = np.stack([x * d, y * d, d], axis=1)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def touched_blocks(depth: np.ndarray, intrinsics: np.ndarray, cam_to_world: np.ndarray, voxel: float,
                   trunc: float, depth_trunc: float, block: int) -> np.ndarray:
    """Packed keys (sorted, unique) of the blocks within ``trunc`` of some depth sample of one view."""
    size = voxel * block
    steps = np.unique(np.concatenate([np.arange(-trunc, trunc, size), [trunc]]))
    offsets = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), -1).reshape(-1, 3)
    pts = backproject(depth, intrinsics, cam_to_world, depth_trunc)
    if len(pts) == 0:
        return np.zeros(0, dtype=np.int64)
    # a point's trunc-cube: the blocks of its corners (and of the points between, if trunc > block)
    return np.unique(_pack(np.concatenate([np.floor((pts + off) / size).astype(np.int64) for off in offsets])))


_BITS = 21  # block coordinates in [-2^20, 2^20): +-10 km at 1 cm voxels and 8-point blocks
_OFF = 1 << (_BITS - 1)


def _pack(keys: np.ndarray) -> np.ndarray:
    """(N,3) int64 block coordinates -> (N,) int64 keys that sort as (x, y, z)."""
    if len(keys) and (keys.min() < -_OFF or keys.max() >= _OFF):
        raise ValueError("TSDF extent too large for the block index")
    k = keys + _OFF
    return (k[:, 0] << (2 * _BITS)) | (k[:, 1] << _BITS) | k[:, 2]


def _unpack(packed: np.ndarray) -> np.ndarray:
    mask = (1 << _BITS) - 1
    return np.stack([packed >> (2 * _BITS), (packed >> _BITS) & mask, packed & mask], axis=1) - _OFF


def _visible_blocks(keys: np.ndarray, block_size: float, w2c: np.ndarray, k: np.ndarray, h: int, w: int,
                    depth_max: float) -> np.ndarray:
    """Conservative mask of blocks whose bounding box can project into the image."""
    corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=np.float64)
    pts = (keys[:, None, :] + corners[None]) * block_size  # (B,8,3)
    cam = pts @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[..., 2]
    front = z > 1e-9
    any_front = front.any(axis=1)
    all_front = front.all(axis=1)
    zs = np.where(front, z, 1.0)
    u = (k[0, 0] * cam[..., 0] + k[0, 1] * cam[..., 1]) / zs + k[0, 2]
    v = k[1, 1] * cam[..., 1] / zs + k[1, 2]
    umin, umax = np.where(front, u, np.inf).min(axis=1), np.where(front, u, -np.inf).max(axis=1)
    vmin, vmax = np.where(front, v, np.inf).min(axis=1), np.where(front, v, -np.inf).max(axis=1)
    overlap = (umax >= 0) & (umin <= w) & (vmax >= 0) & (vmin <= h)
    near_enough = z.min(axis=1) <= depth_max
    # a box straddling the camera plane can project anywhere: keep it
    return any_front & near_enough & (overlap | ~all_front)


def integrate(volume: TSDFVolume, depth: np.ndarray, intrinsics: np.ndarray, cam_to_world: np.ndarray,
              depth_trunc: float = 5.0, interpolation: str = "bilinear", blocks: Optional[np.ndarray] = None) -> int:
    """Fuse one z-depth image (H,W) into ``volume`` in place (update rule in the module docstring).

    ``blocks``: indices of the blocks to update (default: every allocated block that can be in
    view). Returns the number of grid points updated.
    """
    if interpolation not in ("nearest", "bilinear"):
        raise ValueError(f"interpolation must be 'nearest' or 'bilinear', got {interpolation!r}")
    k = np.asarray(intrinsics, dtype=np.float64)[:3, :3]
    c2w = np.asarray(cam_to_world, dtype=np.float64)
    w2c = np.linalg.inv(c2w)
    h, w = depth.shape
    depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    b = volume.block
    trunc = volume.trunc
    if blocks is None:
        sel = np.nonzero(_visible_blocks(volume.keys, volume.voxel * b, w2c, k, h, w, depth_trunc + trunc))[0]
    else:
        sel = np.asarray(blocks, dtype=np.int64)
    if len(sel) == 0:
        return 0
    local = np.stack(np.meshgrid(np.arange(b), np.arange(b), np.arange(b), indexing="ij"), -1).reshape(-1, 3)
    flat_t = volume.tsdf.reshape(-1)  # views: updated in place
    flat_w = volume.weight.reshape(-1)
    updated = 0
    step = max(1, 2_000_000 // (b ** 3))  # blocks per chunk: bounded temporaries
    rot = (w2c[:3, :3] * volume.voxel).astype(np.float32)
    for s in range(0, len(sel), step):
        blocks = sel[s:s + step]
        origin = (volume.keys[blocks[0]] * b).astype(np.float64)
        rel = (volume.keys[blocks, None, :] * b + local[None]).reshape(-1, 3) - origin.astype(np.int64)
        # camera coordinates: float64 for the chunk origin, float32 for the (exact, small) offsets
        cam = rel.astype(np.float32) @ rot.T + (w2c[:3, :3] @ (origin * volume.voxel) + w2c[:3, 3]).astype(np.float32)
        z = cam[:, 2]
        front = z > 1e-6
        zs = np.where(front, z, 1.0)
        u = (k[0, 0] * cam[:, 0] + k[0, 1] * cam[:, 1]) / zs + k[0, 2]
        v = k[1, 1] * cam[:, 1] / zs + k[1, 2]
        sub = np.nonzero(front & (u >= 0) & (u < w) & (v >= 0) & (v < h))[0]
        if len(sub) == 0:
            continue
        us, vs, zsub = u[sub], v[sub], z[sub]
        d = depth[vs.astype(np.int64), us.astype(np.int64)]  # nearest pixel (u, v >= 0: truncation = floor)
        sdf = d - zsub
        # a bilinear read differs from the nearest one by < trunc: points with nearest sdf < -2 trunc
        # are skipped either way, and those beyond +2 trunc get tsdf = 1 either way
        keep = (d > 0) & (d <= depth_trunc) & (sdf >= -2 * trunc)
        sub, us, vs, zsub, d, sdf = sub[keep], us[keep], vs[keep], zsub[keep], d[keep], sdf[keep]
        if interpolation == "bilinear":
            band = np.nonzero(np.abs(sdf) <= 2 * trunc)[0]
            d[band] = _bilinear_depth(depth, us[band], vs[band], d[band], trunc)
            sdf = d - zsub
        ok = (d > 0) & (d <= depth_trunc) & (sdf >= -trunc)
        if not ok.any():
            continue
        sub = sub[ok]
        gidx = blocks[sub // (b ** 3)] * (b ** 3) + sub % (b ** 3)
        t_new = np.minimum(1.0, sdf[ok] / trunc).astype(np.float32)
        wt = flat_w[gidx]
        flat_t[gidx] = (flat_t[gidx] * wt + t_new) / (wt + 1.0)
        flat_w[gidx] = wt + 1.0
        updated += len(gidx)
    return updated


def _bilinear_depth(depth: np.ndarray, u: np.ndarray, v: np.ndarray, nearest: np.ndarray, trunc: float) -> np.ndarray:
    """Bilinear depth between the 4 pixel centres around (u, v) where all 4 are valid and within
    ``trunc`` of each other; ``nearest`` elsewhere."""
    h, w = depth.shape
    x, y = u - 0.5, v - 0.5
    j0, i0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    out = nearest.copy()
    idx = np.nonzero((j0 >= 0) & (j0 + 1 < w) & (i0 >= 0) & (i0 + 1 < h))[0]
    a, c = i0[idx], j0[idx]
    d00, d01, d10, d11 = depth[a, c], depth[a, c + 1], depth[a + 1, c], depth[a + 1, c + 1]
    lo = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))
    hi = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
    good = (lo > 0) & (hi - lo < trunc)
    fx = (x[idx] - c).astype(np.float32)
    fy = (y[idx] - a).astype(np.float32)
    bil = (d00 * (1 - fx) * (1 - fy) + d01 * fx * (1 - fy) + d10 * (1 - fx) * fy + d11 * fx * fy)
    out[idx[good]] = bil[good]
    return out


def tsdf_fuse(depths: Sequence[np.ndarray], intrinsics: Sequence[np.ndarray], cam_to_world: Sequence[np.ndarray],
              voxel: float = 0.01, trunc: float = 0.03, depth_trunc: float = 5.0, block: int = 8,
              interpolation: str = "bilinear") -> TSDFVolume:
    """Fuse z-depth images (metres; 0 = none) taken by pinhole cameras (OpenCV axes) into a TSDF.

    Args:
        depths: per view (H_i, W_i) z-depth. intrinsics: per view (3,3)/(4,4).
        cam_to_world: per view (4,4) rigid camera-to-world.
        voxel, trunc, depth_trunc: grid spacing, truncation, farthest depth used (the reference's
            ScanNet values: 0.01, 0.03, 5.0 m). block: points per block edge.
    Returns the fused ``TSDFVolume`` (extract with ``extract_mesh``).
    """
    if trunc <= 0 or voxel <= 0:
        raise ValueError(f"voxel and trunc must be > 0 (got {voxel}, {trunc})")
    per_view = [touched_blocks(d, k, c, voxel, trunc, depth_trunc, block)
                for d, k, c in zip(depths, intrinsics, cam_to_world)]
    packed = np.unique(np.concatenate(per_view)) if per_view else np.zeros(0, dtype=np.int64)
    keys = _unpack(packed) if len(packed) else np.zeros((0, 3), dtype=np.int64)
    shape = (len(keys), block, block, block)
    volume = TSDFVolume(voxel=voxel, trunc=trunc, block=block, keys=keys,
                        tsdf=np.ones(shape, dtype=np.float32), weight=np.zeros(shape, dtype=np.float32))
    for depth, k, c2w, touched in zip(depths, intrinsics, cam_to_world, per_view):
        integrate(volume, depth, k, c2w, depth_trunc, interpolation, blocks=np.searchsorted(packed, touched))
    return volume


def extract_mesh(volume: TSDFVolume, min_weight: float = 1.0) -> Tuple[np.ndarray, np.ndarray]:
    """Marching cubes of the fused TSDF at 0, slab by slab of blocks (bounded memory).

    A triangle is kept only if each of its vertices lies on a grid edge with both end points
    observed (weight >= ``min_weight``). Normals point towards free space (positive tsdf).
    Returns vertices (V,3) float64 in the world frame and faces (F,3) int64.
    """
    from skimage import measure

    from casa_plugin.geometry.mesh import merge_duplicate_vertices

    b = volume.block
    keys = volume.keys
    if len(keys) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    kmin = keys.min(axis=0)
    ny = (keys[:, 1].max() - kmin[1] + 1) * b + 1
    nz = (keys[:, 2].max() - kmin[2] + 1) * b + 1
    verts_all, faces_all, offset = [], [], 0
    local = np.arange(b)
    for bx in np.unique(keys[:, 0]):
        tsdf = np.ones((b + 1, ny, nz), dtype=np.float32)
        weight = np.zeros((b + 1, ny, nz), dtype=np.float32)
        for layer_from, layers in ((bx, slice(0, b)), (bx + 1, slice(0, 1))):
            sel = np.nonzero(keys[:, 0] == layer_from)[0]
            if len(sel) == 0:
                continue
            nl = layers.stop
            gy = ((keys[sel, 1] - kmin[1]) * b)[:, None, None, None] + local[None, None, :, None]
            gz = ((keys[sel, 2] - kmin[2]) * b)[:, None, None, None] + local[None, None, None, :]
            gx = np.arange(nl)[None, :, None, None] + (0 if layer_from == bx else b)
            gx, gy, gz = np.broadcast_arrays(gx, gy, gz)
            tsdf[gx, gy, gz] = volume.tsdf[sel, :nl]
            weight[gx, gy, gz] = volume.weight[sel, :nl]
        observed = weight >= min_weight
        if not observed.any():
            continue
        values = np.where(observed, tsdf, 1.0)
        if not (values.min() < 0.0 < values.max()):
            continue
        verts, faces, _, _ = measure.marching_cubes(values, level=0.0)
        # end points of the grid edge each vertex lies on
        rounded = np.round(verts)
        on_grid = np.abs(verts - rounded) < 1e-5
        lo = np.where(on_grid, rounded, np.floor(verts)).astype(np.int64)
        hi = np.where(on_grid, rounded, np.ceil(verts)).astype(np.int64)
        for arr in (lo, hi):
            np.clip(arr, 0, np.array(values.shape) - 1, out=arr)
        good = observed[lo[:, 0], lo[:, 1], lo[:, 2]] & observed[hi[:, 0], hi[:, 1], hi[:, 2]]
        faces = faces[good[faces].all(axis=1)]
        if len(faces) == 0:
            continue
        origin = np.array([bx * b, kmin[1] * b, kmin[2] * b], dtype=np.float64)
        verts_all.append((verts + origin) * volume.voxel)
        faces_all.append(faces + offset)
        offset += len(verts)
    if not verts_all:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    vertices, faces = merge_duplicate_vertices(np.concatenate(verts_all), np.concatenate(faces_all),
                                               tol=1e-4 * volume.voxel)
    return remove_unreferenced(vertices, faces)


def remove_unreferenced(vertices: np.ndarray, faces: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Drop vertices no face uses; re-index faces."""
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces].astype(np.int64)
