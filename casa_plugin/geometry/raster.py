"""A z-buffer triangle rasteriser in numpy/torch (depth renders for TSDF re-fusion, error-map images).

Screen convention (nerfstudio's, as ``frames.project_points``): a vertex projects to
continuous pixel coordinates (x, y) = (column, row) where the centre of pixel (row i,
column j) is (j + 0.5, i + 0.5). A pixel is covered by a triangle when its centre lies inside
the projected triangle (edge functions; both windings are accepted — cull back faces before
calling when wanted). Depth is interpolated with the screen-space barycentrics b:

    perspective:  1/z = sum_k b_k / z_k      (z-depth is not linear in the image, 1/z is)
    orthographic:   z = sum_k b_k z_k

and the nearest triangle wins. Triangles with a vertex at z <= ``near`` are dropped (no
near-plane clipping; at the scales used here such triangles are tiny and rare).

Cost: every triangle is expanded into the pixel centres of its bounding box, in chunks of
at most ``max_candidates`` candidates, so memory is bounded whatever the mesh and image
size; sub-pixel triangles that cover no pixel centre cost almost nothing.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np
import torch


def project_perspective(vertices: np.ndarray, world_to_camera: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Vertices (V,3) -> (V,3) = (x, y, z): pixel coordinates and z-depth of a pinhole OpenCV camera.

    ``world_to_camera`` (4,4) rigid, ``intrinsics`` (3,3) or (4,4). z <= 0 gives x, y = nan.
    """
    w2c = np.asarray(world_to_camera, dtype=np.float64)
    k = np.asarray(intrinsics, dtype=np.float64)[:3, :3]
    cam = np.asarray(vertices, dtype=np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (k[0, 0] * cam[:, 0] + k[0, 1] * cam[:, 1]) / z + k[0, 2]
        y = k[1, 1] * cam[:, 1] / z + k[1, 2]
    bad = z <= 0
    x[bad] = np.nan
    y[bad] = np.nan
    return np.stack([x, y, z], axis=1)


def rasterize(screen: np.ndarray, faces: np.ndarray, height: int, width: int, perspective: bool = True,
              near: float = 1e-6, max_candidates: int = 4_000_000) -> Tuple[np.ndarray, np.ndarray]:
    """Z-buffer of triangles given in screen space.

    Args:
        screen: (V,3) per-vertex (x, y, z): pixel coordinates (column, row; pixel centres at
            +0.5) and depth (z-depth for ``perspective``, any monotone depth otherwise).
        faces: (F,3) int vertex indices.
        height, width: image size in pixels.
        perspective: interpolate 1/z (True) or z (False) with the screen barycentrics.
        near: triangles with any vertex depth <= near (or a non-finite coordinate) are dropped.
        max_candidates: pixel-candidate budget per chunk (memory knob).
    Returns:
        depth (H,W) float64, ``inf`` where no triangle covers the pixel centre;
        face_index (H,W) int64, -1 where empty.

    Example: the triangle (0,0,2), (4,0,2), (0,4,2) in a 4x4 image covers the 10 pixel
    centres with x + y <= 4 (edges are inclusive): 4, 3, 2, 1 in rows 0-3, each at depth 2.
    """
    screen = np.asarray(screen, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    zbuf = torch.full((height * width,), float("inf"), dtype=torch.float64)
    fbuf = torch.full((height * width,), -1, dtype=torch.int64)
    if len(faces) == 0:
        return zbuf.reshape(height, width).numpy(), fbuf.reshape(height, width).numpy()
    tri = screen[faces]  # (F,3,3)
    ok = np.all(np.isfinite(tri), axis=(1, 2)) & np.all(tri[:, :, 2] > near, axis=1)
    keep = np.nonzero(ok)[0]
    tri = tri[keep]
    xs, ys = tri[:, :, 0], tri[:, :, 1]
    x0 = np.clip(np.ceil(xs.min(axis=1) - 0.5), 0, width)
    x1 = np.clip(np.floor(xs.max(axis=1) - 0.5), -1, width - 1)
    y0 = np.clip(np.ceil(ys.min(axis=1) - 0.5), 0, height)
    y1 = np.clip(np.floor(ys.max(axis=1) - 0.5), -1, height - 1)
    nx = (x1 - x0 + 1).astype(np.int64)
    ny = (y1 - y0 + 1).astype(np.int64)
    sel = np.nonzero((nx > 0) & (ny > 0))[0]
    if len(sel) == 0:
        return zbuf.reshape(height, width).numpy(), fbuf.reshape(height, width).numpy()
    counts = nx[sel] * ny[sel]
    ends = np.cumsum(counts)
    start = 0
    while start < len(sel):
        base = ends[start - 1] if start > 0 else 0
        stop = int(np.searchsorted(ends, base + max_candidates, side="right"))
        stop = max(stop, start + 1)
        _raster_chunk(sel[start:stop], counts[start:stop], tri, x0, y0, nx, width, perspective, zbuf, fbuf)
        start = stop
    hit = fbuf >= 0
    fbuf[hit] = torch.from_numpy(keep)[fbuf[hit]]  # chunk face ids index the kept faces
    return zbuf.reshape(height, width).numpy(), fbuf.reshape(height, width).numpy()


def _raster_chunk(fids, counts, tri, x0, y0, nx, width, perspective, zbuf, fbuf) -> None:
    total = int(counts.sum())
    rep = np.repeat(np.arange(len(fids)), counts)
    local = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    f = fids[rep]
    w = nx[f]
    jj = x0[f] + local % w
    ii = y0[f] + local // w
    px, py = jj + 0.5, ii + 0.5
    t = tri[f]
    ax, ay, bx, by, cx, cy = t[:, 0, 0], t[:, 0, 1], t[:, 1, 0], t[:, 1, 1], t[:, 2, 0], t[:, 2, 1]
    area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    w0 = (cx - bx) * (py - by) - (cy - by) * (px - bx)  # opposite vertex a
    w1 = (ax - cx) * (py - cy) - (ay - cy) * (px - cx)  # opposite vertex b
    w2 = (bx - ax) * (py - ay) - (by - ay) * (px - ax)  # opposite vertex c
    sign = np.sign(area)
    inside = (area != 0) & (w0 * sign >= 0) & (w1 * sign >= 0) & (w2 * sign >= 0)
    if not inside.any():
        return
    with np.errstate(divide="ignore", invalid="ignore"):
        b0, b1, b2 = w0 / area, w1 / area, w2 / area
        za, zb, zc = t[:, 0, 2], t[:, 1, 2], t[:, 2, 2]
        if perspective:
            depth = 1.0 / (b0 / za + b1 / zb + b2 / zc)
        else:
            depth = b0 * za + b1 * zb + b2 * zc
    inside &= np.isfinite(depth)
    pix = torch.from_numpy((ii * width + jj).astype(np.int64)[inside])
    d = torch.from_numpy(depth[inside])
    fid = torch.from_numpy(f[inside])
    zbuf.scatter_reduce_(0, pix, d, reduce="amin")
    win = d <= zbuf[pix]
    fbuf[pix[win]] = fid[win]


def render_depth(vertices: np.ndarray, faces: np.ndarray, world_to_camera: np.ndarray, intrinsics: np.ndarray,
                 height: int, width: int, max_candidates: int = 4_000_000) -> np.ndarray:
    """Z-depth image (H,W) of a mesh seen by a pinhole OpenCV camera; 0 where nothing is hit.

    Faces entirely outside the view frustum (all vertices beyond one image border, Cohen-
    Sutherland out-codes) or with a vertex behind the camera are skipped before rasterisation.
    """
    screen = project_perspective(vertices, world_to_camera, intrinsics)
    x, y, z = screen[:, 0], screen[:, 1], screen[:, 2]
    with np.errstate(invalid="ignore"):
        code = ((x < 0).astype(np.uint8) | ((x > width) << 1).astype(np.uint8) | ((y < 0) << 2).astype(np.uint8)
                | ((y > height) << 3).astype(np.uint8) | ((~(z > 1e-6)) << 4).astype(np.uint8))
    fc = code[faces]
    outside = (fc[:, 0] & fc[:, 1] & fc[:, 2]) != 0
    behind = ((fc[:, 0] | fc[:, 1] | fc[:, 2]) & 16) != 0
    depth, _ = rasterize(screen, faces[~outside & ~behind], height, width, perspective=True,
                         max_candidates=max_candidates)
    depth[~np.isfinite(depth)] = 0.0
    return depth
