"""Vectorised ray-cast renderer for ``casa synth``: depth, normals, ids and shaded RGB.

Per view (all arrays row-major, H rows x W columns):

* ``depth``  (H, W) float64: metric camera z-depth of the centre ray of each pixel
  (``u = j + 0.5, v = i + 0.5``). ``sensor_depth = depth * s`` (normalisation scale).
* ``normal`` (H, W, 3) float64: world-space unit normal, facing the camera.
* ``ids``    (H, W) int64: primitive index hit by the centre ray.
* ``rgb``    (H, W, 3) float64 in [0, 1]: the box-filtered mean of S x S sub-pixel rays at
  ``u = j + (k + 0.5)/S`` (S odd, so the middle one is the centre ray), so thin structures
  get partial coverage.

Shading is view independent, so the images are multi-view consistent:
``rgb = albedo(x) * (AMBIENT + DIFFUSE * max(n.l, 0) + BOUNCE * max(-n.l, 0))`` with a fixed
directional light ``l`` and ``albedo`` a procedural texture of the 3D world point ``x``
(value noise, stripes, checkers; see :func:`albedo`). No shadows.
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from .cameras import Camera
from .scene import Primitive

#: fixed light direction (towards the light), world frame
LIGHT_DIR = np.array([0.35, -0.25, 0.90]) / np.linalg.norm([0.35, -0.25, 0.90])
AMBIENT, DIFFUSE, BOUNCE = 0.45, 0.55, 0.15


class ValueNoise:
    """Smooth 3D value noise from a seeded lattice: ``noise(p)`` in [-1, 1].

    Lattice values are ``table[hash(i, j, k)]`` with ``table`` drawn once from the
    layout RNG; between lattice points they are blended trilinearly with the smoothstep
    weights ``w = f^2 (3 - 2 f)`` so the field is C1 and multi-view consistent.
    """

    TABLE_SIZE = 4096

    def __init__(self, rng: np.random.Generator):
        self.table = rng.uniform(-1.0, 1.0, self.TABLE_SIZE)

    def _lattice(self, ix, iy, iz):
        h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791)
        return self.table[h & (self.TABLE_SIZE - 1)]

    def value(self, p: np.ndarray) -> np.ndarray:
        """Noise at points p (N, 3) (already scaled to lattice units) -> (N,)."""
        base = np.floor(p)
        f = p - base
        i = base.astype(np.int64)
        w = f * f * (3.0 - 2.0 * f)
        out = np.zeros(p.shape[0])
        for dx in (0, 1):
            wx = w[:, 0] if dx else 1.0 - w[:, 0]
            for dy in (0, 1):
                wy = w[:, 1] if dy else 1.0 - w[:, 1]
                for dz in (0, 1):
                    wz = w[:, 2] if dz else 1.0 - w[:, 2]
                    out += wx * wy * wz * self._lattice(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz)
        return out

    def fbm(self, p: np.ndarray, frequency: float, octaves: int = 3) -> np.ndarray:
        """Fractal sum ``sum_k 0.5^k noise(2^k freq p + o_k) / sum_k 0.5^k`` in [-1, 1]."""
        total = np.zeros(p.shape[0])
        norm = 0.0
        for k in range(octaves):
            amp = 0.5**k
            # per-octave offsets decorrelate the octaves at the lattice origin
            total += amp * self.value(p * (frequency * 2.0**k) + 17.31 * (k + 1))
            norm += amp
        return total / norm

    def hash1(self, i: np.ndarray) -> np.ndarray:
        """A random value in [-1, 1] per integer (e.g. per floor board)."""
        return self._lattice(i, i * 7 + 3, i * 13 + 5)


def _mix(a, b, w):
    return np.asarray(a)[None, :] * (1.0 - w[:, None]) + np.asarray(b)[None, :] * w[:, None]


def albedo(material: Dict, p: np.ndarray, n: np.ndarray, noise: ValueNoise) -> np.ndarray:
    """Procedural albedo (M, 3) in [0, 1] at world points p (M, 3) with normals n (M, 3).

    Patterns (``material["pattern"]``):
      ``plaster``     colour * (1 + A fbm(F p)), A ~ 0.03: weakly textured walls/ceiling
      ``wood_floor``  boards of width b along x; per-board tint, grain stripes, dark seams
      ``wood``        high-contrast grain stripes ``0.5 + 0.5 sin(2 pi F (x + 0.3 y) + 3 fbm)``
      ``bands``       alternating colour bands along z (period P): textured legs/poles
      ``checker``     3D checkerboard of cell size c plus mild noise
      ``fabric`` / ``solid_noise``  colour * (1 + A fbm(F p))
      ``painting``    three colours blended by two fbm fields (high contrast)
      ``room``        dispatches to ``floor`` (n_z > 0.5), ``ceiling`` (n_z < -0.5), ``wall``
    """
    pat = material["pattern"]
    m = p.shape[0]
    if m == 0:
        return np.zeros((0, 3))
    if pat == "room":
        out = np.empty((m, 3))
        floor = n[:, 2] > 0.5
        ceil = n[:, 2] < -0.5
        wall = ~(floor | ceil)
        for mask, key in ((floor, "floor"), (ceil, "ceiling"), (wall, "wall")):
            if np.any(mask):
                out[mask] = albedo(material[key], p[mask], n[mask], noise)
        return out
    col = np.asarray(material["colour"], dtype=np.float64)
    if pat in ("plaster", "fabric", "solid_noise"):
        amp = material["amplitude"]
        g = noise.fbm(p, material["frequency"])
        out = col[None, :] * (1.0 + amp * g)[:, None]
    elif pat == "wood_floor":
        bw = material["board_width"]
        board = np.floor(p[:, 1] / bw).astype(np.int64)
        tint = 0.5 + 0.5 * noise.hash1(board)
        grain = 0.5 + 0.5 * np.sin(2.0 * math.pi * (2.5 * p[:, 0] + 1.5 * noise.fbm(p * np.array([1.0, 4.0, 1.0]), 1.5)))
        w = np.clip(0.55 * tint + 0.35 * grain, 0.0, 1.0)
        out = _mix(col, material["colour2"], w)
        seam = (p[:, 1] / bw - board) < 0.05
        out[seam] *= 0.65
    elif pat == "wood":
        phase = 2.0 * math.pi * material["frequency"] * (p[:, 0] + 0.3 * p[:, 1] + 0.2 * p[:, 2])
        w = 0.5 + 0.5 * np.sin(phase + 3.0 * noise.fbm(p, 3.0))
        out = _mix(col, material["colour2"], w**1.5)
    elif pat == "bands":
        w = (np.floor(p[:, 2] / material["period"]).astype(np.int64) % 2).astype(np.float64)
        out = _mix(col, material["colour2"], w)
    elif pat == "checker":
        c = material["cell"]
        parity = np.floor(p / c).astype(np.int64).sum(axis=1) % 2
        out = _mix(col, material["colour2"], parity.astype(np.float64))
        out *= (1.0 + 0.08 * noise.fbm(p, 8.0))[:, None]
    elif pat == "painting":
        f = material["frequency"]
        w1 = np.clip(0.5 + 0.9 * noise.fbm(p, f), 0.0, 1.0)
        w2 = np.clip(0.5 + 1.2 * noise.fbm(p + 31.7, 2.0 * f), 0.0, 1.0)
        out = _mix(_mix(col, material["colour2"], w1), material["colour3"], w2 * (w2 > 0.6))
    else:
        raise ValueError(f"unknown texture pattern {pat!r}")
    return np.clip(out, 0.0, 1.0)


def shade(alb: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Lambertian + ambient + weak bounce light: (M, 3) albedo, (M, 3) normals -> (M, 3)."""
    ndl = n @ LIGHT_DIR
    k = AMBIENT + DIFFUSE * np.maximum(ndl, 0.0) + BOUNCE * np.maximum(-ndl, 0.0)
    return np.clip(alb * k[:, None], 0.0, 1.0)


def _screen_rect(prim: Primitive, cam: Camera) -> Optional[Tuple[float, float, float, float]]:
    """Conservative image-space bounds (u0, u1, v0, v1) of a primitive, None = whole image.

    The projection of a convex solid lies inside the 2D hull of its projected AABB
    corners when all corners are in front of the camera; otherwise we test every ray.
    """
    if prim.shape == "room":
        return None
    bb = prim.aabb()
    corners = np.array([[bb[i][0], bb[j][1], bb[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    u, v, z = cam.project(corners)
    if np.any(z <= 1e-6):
        return None
    return float(u.min()) - 1.0, float(u.max()) + 1.0, float(v.min()) - 1.0, float(v.max()) + 1.0


def cast_grid(prims: Sequence[Primitive], cam: Camera, us: np.ndarray, vs: np.ndarray):
    """Cast the rays of the image-point grid ``us`` (Ws,) x ``vs`` (Hs,) (both increasing).

    Each primitive is only tested on the sub-grid inside its screen rectangle, which
    makes small furniture parts cheap. Returns t (Hs, Ws) (= z-depth), normal
    (Hs, Ws, 3) (unit, facing the camera), ids (Hs, Ws) int64, dirs (Hs, Ws, 3).
    """
    uu, vv = np.meshgrid(us, vs)
    dirs = cam.rays(uu, vv)
    hs, ws = len(vs), len(us)
    best_t = np.full((hs, ws), np.inf)
    best_n = np.zeros((hs, ws, 3))
    best_id = np.full((hs, ws), -1, dtype=np.int64)
    for pid, prim in enumerate(prims):
        rect = _screen_rect(prim, cam)
        if rect is None:
            j0, j1, i0, i1 = 0, ws, 0, hs
        else:
            j0, j1 = np.searchsorted(us, rect[0], "left"), np.searchsorted(us, rect[1], "right")
            i0, i1 = np.searchsorted(vs, rect[2], "left"), np.searchsorted(vs, rect[3], "right")
            if j0 >= j1 or i0 >= i1:
                continue
        d = dirs[i0:i1, j0:j1].reshape(-1, 3)
        t, n = prim.intersect(cam.C, d)
        shape = (i1 - i0, j1 - j0)
        t = t.reshape(shape)
        closer = t < best_t[i0:i1, j0:j1]
        best_t[i0:i1, j0:j1][closer] = t[closer]
        best_n[i0:i1, j0:j1][closer] = n.reshape(shape + (3,))[closer]
        best_id[i0:i1, j0:j1][closer] = pid
    # analytic normals face the camera already; this only guards grazing round-off
    flip = np.einsum("ijk,ijk->ij", best_n, dirs) > 0
    best_n[flip] *= -1.0
    return best_t, best_n, best_id, dirs


def render_geometry(prims: Sequence[Primitive], cam: Camera) -> Dict[str, np.ndarray]:
    """Centre-ray depth (H, W), normal (H, W, 3), ids (H, W) only (no colour)."""
    us = np.arange(cam.width) + 0.5
    vs = np.arange(cam.height) + 0.5
    t, n, ids, _ = cast_grid(prims, cam, us, vs)
    return {"depth": t, "normal": n, "ids": ids}


def render_view(prims: Sequence[Primitive], cam: Camera, noise: ValueNoise, supersample: int = 3) -> Dict[str, np.ndarray]:
    """Full GT render of one view (see the module docstring for the outputs)."""
    s = int(supersample)
    if s < 1 or s % 2 == 0:
        raise ValueError("supersample must be a positive odd integer (the middle ray is the pixel centre)")
    # sub-pixel sample k of pixel j sits at j + (k + 0.5) / S
    us = (np.arange(cam.width * s) + 0.5) / s
    vs = (np.arange(cam.height * s) + 0.5) / s
    t, n, ids, dirs = cast_grid(prims, cam, us, vs)
    pts = cam.C[None, None, :] + t[..., None] * dirs
    col = np.zeros(t.shape + (3,))
    flat_ids = ids.reshape(-1)
    flat_pts = pts.reshape(-1, 3)
    flat_n = n.reshape(-1, 3)
    flat_col = col.reshape(-1, 3)
    order = np.argsort(flat_ids, kind="stable")
    bounds = np.searchsorted(flat_ids[order], np.arange(len(prims) + 1))
    for pid in range(len(prims)):
        sel = order[bounds[pid]:bounds[pid + 1]]
        if sel.size:
            flat_col[sel] = shade(albedo(prims[pid].material, flat_pts[sel], flat_n[sel], noise), flat_n[sel])
    rgb = col.reshape(cam.height, s, cam.width, s, 3).mean(axis=(1, 3))
    c = s // 2
    return {
        "rgb": rgb,
        "depth": t[c::s, c::s].copy(),
        "normal": n[c::s, c::s].copy(),
        "ids": ids[c::s, c::s].copy(),
    }
