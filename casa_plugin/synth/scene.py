"""Analytic primitive scenes for ``casa synth``: layouts, exact ray casting, GT mesh.

Frame and units
---------------
Everything in this module lives in the metric *GT frame*: metres, z up, the floor
at z = 0. A scene is a list of :class:`Primitive`; its index in that list is the
primitive id that the renderer writes per pixel and that ``meta_data.json`` lists
under ``casa_synth/primitives``.

Primitive shapes (``Primitive.shape``)
--------------------------------------
``"room"``      the INSIDE of an axis-aligned box: walls, floor and ceiling. Rays start
                inside it and hit it where they leave it; normals point into the room.
``"box"``       a solid box with centre ``c`` (3,), half-sizes ``h`` (3,) and a yaw
                ``psi`` about z. Local coordinates: ``p_l = R_z(-psi) (p - c)``; the box
                is ``|p_l| <= h`` per axis.
``"cylinder"``  a solid vertical cylinder: axis through ``c_xy``, radius ``r``,
                ``z_min <= z <= z_max``. Stored as ``centre = (c_x, c_y, (z_min+z_max)/2)``,
                ``half = (r, r, (z_max-z_min)/2)``.

Kinds (``Primitive.kind``): ``"planar"`` (walls, floor, ceiling, large boards) and
``"thin"`` (legs, poles, thin frame bars). Only ``thin`` primitives are damaged in the
monocular-prior scene (see :mod:`casa_plugin.synth.priors`).

Ray casting
-----------
Rays are ``x(t) = o + t d`` with ``d`` NOT necessarily unit length: the renderer passes
``d = R_c2w (K^-1 [u, v, 1]^T)`` so that the returned ``t`` is directly the camera
z-depth. Intersections are exact (slab test for boxes, quadratic + caps for
cylinders); there is no sphere tracing.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

#: rays hitting closer than this (metres along ``d``) are ignored (self-intersection guard)
T_EPS = 1e-9
#: subdivision edge length of the GT mesh (metres)
GT_MESH_MAX_EDGE = 0.05
#: a face centroid is "strictly inside" another primitive if it is at least this deep
INSIDE_MARGIN = 1e-6


@dataclasses.dataclass
class Primitive:
    """One analytic primitive in the GT frame (see the module docstring for shapes).

    Attributes:
        name: unique human-readable name, e.g. ``"table/leg_0"``.
        kind: ``"planar"`` or ``"thin"``.
        shape: ``"room"``, ``"box"`` or ``"cylinder"``.
        centre: (3,) centre in metres.
        half: (3,) half-sizes; for cylinders ``(r, r, half_height)``.
        yaw: rotation about +z in radians (boxes only; 0 for room and cylinders).
        material: texture description consumed by :mod:`casa_plugin.synth.render`.
        group: the furniture item the primitive belongs to (camera placement keeps
            cameras out of each group's inflated bounding box); ``"room"`` for the room.
        parent: id of the GT primitive this one was cut from (prior scenes); for GT
            primitives their own id.
    """

    name: str
    kind: str
    shape: str
    centre: np.ndarray
    half: np.ndarray
    yaw: float = 0.0
    material: Dict = dataclasses.field(default_factory=dict)
    group: str = ""
    parent: int = -1

    # ------------------------------------------------------------------ geometry
    def _rot(self) -> Tuple[float, float]:
        return math.cos(self.yaw), math.sin(self.yaw)

    def to_local(self, v: np.ndarray, is_point: bool) -> np.ndarray:
        """``R_z(-yaw) (v - c)`` for points, ``R_z(-yaw) v`` for directions; v: (..., 3)."""
        if is_point:
            v = v - self.centre
        c, s = self._rot()
        if self.yaw == 0.0:
            return np.array(v, dtype=np.float64, copy=True)
        out = np.empty(np.shape(v), dtype=np.float64)
        out[..., 0] = c * v[..., 0] + s * v[..., 1]
        out[..., 1] = -s * v[..., 0] + c * v[..., 1]
        out[..., 2] = v[..., 2]
        return out

    def to_world_dir(self, v: np.ndarray) -> np.ndarray:
        """``R_z(yaw) v`` for directions (normals); v: (..., 3)."""
        if self.yaw == 0.0:
            return v
        c, s = self._rot()
        out = np.empty_like(v)
        out[..., 0] = c * v[..., 0] - s * v[..., 1]
        out[..., 1] = s * v[..., 0] + c * v[..., 1]
        out[..., 2] = v[..., 2]
        return out

    def aabb(self) -> np.ndarray:
        """World axis-aligned bounding box, (2, 3) = [min, max]."""
        if self.shape == "box" and self.yaw != 0.0:
            c, s = abs(math.cos(self.yaw)), abs(math.sin(self.yaw))
            ext = np.array(
                [c * self.half[0] + s * self.half[1], s * self.half[0] + c * self.half[1], self.half[2]]
            )
        else:
            ext = np.asarray(self.half, dtype=np.float64)
        return np.stack([self.centre - ext, self.centre + ext])

    def intersect(self, o: np.ndarray, d: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """First hit of rays ``o + t d`` (t > T_EPS).

        Args:
            o: (3,) common ray origin (a camera centre) or (N, 3).
            d: (N, 3) ray directions (any length).
        Returns:
            t: (N,) ray parameter of the hit, ``inf`` where the ray misses.
            n: (N, 3) unit surface normal at the hit (outward for solids, into the room
               for the room), undefined where ``t`` is ``inf``.
        """
        if self.shape in ("box", "room"):
            return self._intersect_box(o, d, inside=self.shape == "room")
        if self.shape == "cylinder":
            return self._intersect_cylinder(o, d)
        raise ValueError(f"unknown primitive shape {self.shape!r}")

    def _intersect_box(self, o, d, inside: bool):
        ol = self.to_local(np.broadcast_to(o, d.shape), is_point=True)
        dl = self.to_local(d, is_point=False)
        # avoid 0 * inf = nan for rays parallel to a slab: a tiny direction gives
        # +-huge slab parameters with the correct sign instead
        dl = np.where(np.abs(dl) < 1e-30, 1e-30, dl)
        inv = 1.0 / dl
        t1 = (-self.half - ol) * inv
        t2 = (self.half - ol) * inv
        tmin = np.minimum(t1, t2)
        tmax = np.maximum(t1, t2)
        n_local = np.zeros_like(dl)
        rows = np.arange(dl.shape[0])
        if inside:
            # leaving the room box: the exit face is the slab whose far plane comes first
            axis = np.argmin(tmax, axis=1)
            t = tmax[rows, axis]
            hit = t > T_EPS
        else:
            axis = np.argmax(tmin, axis=1)
            t = tmin[rows, axis]
            hit = (t <= np.min(tmax, axis=1)) & (t > T_EPS)
        # the normal opposes the ray's direction along the hit axis in both cases:
        # entering a solid through its -x face (d_x > 0) gives -x; leaving the room
        # through its +x wall (d_x > 0) gives -x, i.e. pointing back into the room
        n_local[rows, axis] = -np.sign(dl[rows, axis])
        t = np.where(hit, t, np.inf)
        return t, self.to_world_dir(n_local)

    def _intersect_cylinder(self, o, d):
        o = np.broadcast_to(o, d.shape)
        r = self.half[0]
        z0 = self.centre[2] - self.half[2]
        z1 = self.centre[2] + self.half[2]
        ox = o[:, 0] - self.centre[0]
        oy = o[:, 1] - self.centre[1]
        oz = o[:, 2]
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        # side: |o_xy + t d_xy - c_xy|^2 = r^2  ->  a t^2 + b t + c = 0
        a = dx * dx + dy * dy
        b = 2.0 * (ox * dx + oy * dy)
        c = ox * ox + oy * oy - r * r
        disc = b * b - 4.0 * a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            sq = np.sqrt(np.maximum(disc, 0.0))
            # numerically stable roots: q = -(b + sign(b) sqrt(disc)) / 2, t = q/a, c/q
            q = -0.5 * (b + np.where(b >= 0, sq, -sq))
            r1 = q / a
            r2 = c / q
        near = np.minimum(r1, r2)
        t_side = np.where((disc >= 0) & (a > 1e-300) & (near > T_EPS), near, np.inf)
        z_side = oz + t_side * dz
        t_side = np.where((z_side >= z0) & (z_side <= z1), t_side, np.inf)

        # caps: the planes z = z0 (normal -z) and z = z1 (normal +z)
        dz_safe = np.where(np.abs(dz) < 1e-30, 1e-30, dz)
        caps = []
        for zc in (z0, z1):
            tc = (zc - oz) / dz_safe
            px = ox + tc * dx
            py = oy + tc * dy
            ok = (tc > T_EPS) & (px * px + py * py <= r * r)
            caps.append(np.where(ok, tc, np.inf))
        t_all = np.stack([t_side, caps[0], caps[1]], axis=1)
        which = np.argmin(t_all, axis=1)
        t = t_all[np.arange(len(which)), which]

        n = np.zeros_like(d)
        side = (which == 0) & np.isfinite(t)
        px = ox[side] + t[side] * dx[side]
        py = oy[side] + t[side] * dy[side]
        # the hit radius is r up to rounding: normalise by the actual radius
        rr = np.sqrt(px * px + py * py)
        n[side, 0] = px / rr
        n[side, 1] = py / rr
        n[which == 1, 2] = -1.0
        n[which == 2, 2] = 1.0
        return t, n

    def contains_strict(self, p: np.ndarray, margin: float = INSIDE_MARGIN) -> np.ndarray:
        """(N,) bool: points (N, 3) strictly inside the primitive's *solid*.

        For the room the solid is everything OUTSIDE the room box (the wall's material):
        a face of an object that pokes through the floor is hidden there.
        """
        if self.shape == "cylinder":
            dx = p[:, 0] - self.centre[0]
            dy = p[:, 1] - self.centre[1]
            rr = np.sqrt(dx * dx + dy * dy)
            dz = np.abs(p[:, 2] - self.centre[2])
            return (rr < self.half[0] - margin) & (dz < self.half[2] - margin)
        pl = self.to_local(p, is_point=True)
        if self.shape == "box":
            return np.all(np.abs(pl) < self.half - margin, axis=1)
        if self.shape == "room":
            return np.any(np.abs(pl) > self.half + margin, axis=1)
        raise ValueError(f"unknown primitive shape {self.shape!r}")

    # ----------------------------------------------------------------- thin cuts
    def length_axis(self) -> int:
        """The local axis along which a thin primitive is long (z for cylinders)."""
        if self.shape == "cylinder":
            return 2
        return int(np.argmax(self.half))

    def cut(self, keep_from: float, keep_to: float, suffix: str, parent: int) -> "Primitive":
        """The part of this primitive between fractions [keep_from, keep_to] of its length.

        Fractions run from 0 at the local ``-h`` end to 1 at the ``+h`` end of
        :meth:`length_axis`.
        """
        axis = self.length_axis()
        h = float(self.half[axis])
        lo = -h + 2.0 * h * keep_from
        hi = -h + 2.0 * h * keep_to
        offset_local = np.zeros(3)
        offset_local[axis] = 0.5 * (lo + hi)
        half = np.array(self.half, dtype=np.float64)
        half[axis] = 0.5 * (hi - lo)
        centre = self.centre + self.to_world_dir(offset_local[None, :])[0]
        return dataclasses.replace(
            self, name=f"{self.name}{suffix}", centre=centre, half=half, parent=parent
        )

    def piece_aabb(self, frac_from: float, frac_to: float) -> np.ndarray:
        """World AABB (2, 3) of the part between fractions [frac_from, frac_to]."""
        return self.cut(frac_from, frac_to, "", self.parent).aabb()

    # ------------------------------------------------------------------ records
    def params(self) -> Dict:
        """JSON-ready shape parameters (metres, radians)."""
        if self.shape == "cylinder":
            return {
                "centre_xy": [float(self.centre[0]), float(self.centre[1])],
                "radius": float(self.half[0]),
                "z_min": float(self.centre[2] - self.half[2]),
                "z_max": float(self.centre[2] + self.half[2]),
            }
        return {
            "centre": [float(x) for x in self.centre],
            "half_size": [float(x) for x in self.half],
            "yaw": float(self.yaw),
        }

    def mesh(self, max_edge: float = GT_MESH_MAX_EDGE):
        """trimesh mesh of the surface, subdivided to ``max_edge``; room normals inward."""
        import trimesh

        if self.shape == "cylinder":
            r = float(self.half[0])
            # enough sides that the chord sag r (1 - cos(pi / n)) stays below 1 mm
            sag_ok = math.acos(max(1.0 - 1e-3 / r, -1.0))
            sections = int(min(96, max(16, math.ceil(math.pi / sag_ok))))
            transform = np.eye(4)
            transform[:3, 3] = self.centre
            m = trimesh.creation.cylinder(radius=r, height=2.0 * float(self.half[2]), sections=sections, transform=transform)
        else:
            transform = np.eye(4)
            c, s = self._rot()
            transform[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
            transform[:3, 3] = self.centre
            m = trimesh.creation.box(extents=2.0 * np.asarray(self.half), transform=transform)
            if self.shape == "room":
                m.invert()  # we look at the room from inside
        return m.subdivide_to_size(max_edge=max_edge, max_iter=12)


# --------------------------------------------------------------------------- casting
def cast_rays(prims: Sequence[Primitive], o: np.ndarray, d: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit over all primitives.

    Args:
        prims: the scene.
        o: (3,) common origin or (N, 3).
        d: (N, 3) directions.
    Returns:
        t (N,), normal (N, 3) oriented against ``d`` (n . d <= 0), prim index (N,) int
        (-1 where nothing is hit, which cannot happen from inside a room).
    """
    n_rays = d.shape[0]
    best_t = np.full(n_rays, np.inf)
    best_n = np.zeros((n_rays, 3))
    best_id = np.full(n_rays, -1, dtype=np.int64)
    for pid, prim in enumerate(prims):
        t, n = prim.intersect(o, d)
        closer = t < best_t
        best_t[closer] = t[closer]
        best_n[closer] = n[closer]
        best_id[closer] = pid
    # analytic normals already face the camera (cameras are inside the room and
    # outside every solid); the flip only guards against degenerate grazing hits
    flip = np.einsum("ij,ij->i", best_n, d) > 0
    best_n[flip] *= -1.0
    return best_t, best_n, best_id


# --------------------------------------------------------------------------- GT mesh
def gt_mesh(prims: Sequence[Primitive], max_edge: float = GT_MESH_MAX_EDGE):
    """Union of the primitives' surfaces (metric GT frame), hidden faces removed (see :func:`gt_mesh_with_parts`)."""
    return gt_mesh_with_parts(prims, max_edge)[0]


def gt_mesh_with_parts(prims: Sequence[Primitive], max_edge: float = GT_MESH_MAX_EDGE):
    """Union of the primitives' surfaces (metric GT frame), hidden faces removed, and each face's primitive.

    Each primitive is meshed and subdivided to ``max_edge``; a face is dropped when its
    centroid lies strictly inside another primitive's solid (for the room: strictly
    outside the room box). Returns ``(trimesh.Trimesh, face_primitive)`` with
    ``face_primitive`` (F,) int32 = the index in ``prims`` of the primitive each face belongs to.
    """
    import trimesh

    pieces = []
    for i, prim in enumerate(prims):
        m = prim.mesh(max_edge)
        centroids = m.triangles_center
        hidden = np.zeros(len(centroids), dtype=bool)
        for j, other in enumerate(prims):
            if j != i:
                hidden |= other.contains_strict(centroids)
        m.update_faces(~hidden)
        m.remove_unreferenced_vertices()
        pieces.append(m)
    verts = []
    faces = []
    owner = []
    offset = 0
    for i, m in enumerate(pieces):
        verts.append(np.asarray(m.vertices, dtype=np.float64))
        faces.append(np.asarray(m.faces, dtype=np.int64) + offset)
        owner.append(np.full(len(m.faces), i, dtype=np.int32))
        offset += len(m.vertices)
    # process=False: keep the vertex order deterministic (no merging/sorting)
    mesh = trimesh.Trimesh(vertices=np.concatenate(verts), faces=np.concatenate(faces), process=False)
    return mesh, np.concatenate(owner)


# --------------------------------------------------------------------------- layouts
@dataclasses.dataclass
class SceneLayout:
    """A generated scene: primitives plus the room box used for normalisation."""

    primitives: List[Primitive]
    room_min: np.ndarray  # (3,)
    room_max: np.ndarray  # (3,)

    @property
    def room_centre(self) -> np.ndarray:
        return 0.5 * (self.room_min + self.room_max)

    @property
    def room_extent(self) -> np.ndarray:
        return self.room_max - self.room_min

    def group_aabbs(self) -> Dict[str, np.ndarray]:
        """World AABB (2, 3) of every furniture group (the room excluded)."""
        out: Dict[str, np.ndarray] = {}
        for p in self.primitives:
            if p.shape == "room":
                continue
            bb = p.aabb()
            if p.group in out:
                out[p.group] = np.stack([np.minimum(out[p.group][0], bb[0]), np.maximum(out[p.group][1], bb[1])])
            else:
                out[p.group] = bb
        return out


def _jit(rng: np.random.Generator, amount: float, n: Optional[int] = None):
    return rng.uniform(-amount, amount, size=n)


def _colour(rng: np.random.Generator, base: Sequence[float], amount: float = 0.03) -> List[float]:
    return [float(np.clip(c + rng.uniform(-amount, amount), 0.0, 1.0)) for c in base]


def _room_material(rng: np.random.Generator) -> Dict:
    return {
        "pattern": "room",
        "wall": {"pattern": "plaster", "colour": _colour(rng, [0.80, 0.78, 0.72]), "amplitude": 0.03, "frequency": 1.2},
        "ceiling": {"pattern": "plaster", "colour": _colour(rng, [0.90, 0.90, 0.88]), "amplitude": 0.03, "frequency": 1.0},
        "floor": {
            "pattern": "wood_floor",
            "colour": _colour(rng, [0.58, 0.42, 0.26]),
            "colour2": _colour(rng, [0.42, 0.28, 0.16]),
            "board_width": 0.16,
        },
    }


def _box(name, kind, group, centre, half, yaw, material) -> Primitive:
    return Primitive(name=name, kind=kind, shape="box", centre=np.asarray(centre, dtype=np.float64),
                     half=np.asarray(half, dtype=np.float64), yaw=float(yaw), material=material, group=group)


def _cyl(name, kind, group, cx, cy, radius, z0, z1, material) -> Primitive:
    return Primitive(name=name, kind=kind, shape="cylinder",
                     centre=np.array([cx, cy, 0.5 * (z0 + z1)], dtype=np.float64),
                     half=np.array([radius, radius, 0.5 * (z1 - z0)], dtype=np.float64),
                     material=material, group=group)


def _rotz2(yaw: float, x: float, y: float) -> Tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return c * x - s * y, s * x + c * y


#: floor-standing parts start this far below the floor so that the floor patch they
#: stand on is strictly inside them (and their bottom faces strictly outside the room),
#: which keeps the GT mesh free of hidden coplanar faces
SINK = 0.005


def _table(group: str, x: float, y: float, yaw: float, top_z: float, top_half: Tuple[float, float, float],
           leg_offset: Tuple[float, float], leg_half: float, top_material: Dict, leg_material: Dict) -> List[Primitive]:
    """A table: its top (half extents ``top_half``) centred at height ``top_z`` and turned by ``yaw``, on four
    square legs (half width ``leg_half``) at (+-leg_offset[0], +-leg_offset[1]) in the top's frame, from below
    the floor to the top's mid-plane (i.e. ending strictly inside it)."""
    parts = [_box(f"{group}/top", "planar", group, (x, y, top_z), top_half, yaw, top_material)]
    for k, (lx, ly) in enumerate([(-1, -1), (1, -1), (-1, 1), (1, 1)]):
        ox, oy = _rotz2(yaw, lx * leg_offset[0], ly * leg_offset[1])
        parts.append(_box(f"{group}/leg_{k}", "thin", group, (x + ox, y + oy, 0.5 * (top_z - SINK)),
                          (leg_half, leg_half, 0.5 * (top_z + SINK)), yaw, leg_material))
    return parts


def _frame_bars(group: str, x: float, y: float, z: float, hw: float, hh: float, bar: float,
                material: Dict) -> List[Primitive]:
    """The four square bars (half thickness ``bar``) framing a wall panel of half width ``hw`` and half
    height ``hh`` centred at (x, y, z) on an x = const wall: left and right bars (``bar_v0``, ``bar_v1``)
    overlap the top and bottom ones (``bar_h0``, ``bar_h1``) at the corners."""
    parts = []
    for k, side in enumerate((-1, 1)):
        parts.append(_box(f"{group}/bar_v{k}", "thin", group, (x, y + side * hw, z), (bar, bar, hh + bar), 0.0, material))
        parts.append(_box(f"{group}/bar_h{k}", "thin", group, (x, y, z + side * hh), (bar, hw + bar, bar), 0.0, material))
    return parts


def _chair(name: str, x: float, y: float, yaw: float, material: Dict, leg_material: Dict) -> List[Primitive]:
    """Chair whose front (+y local) faces direction ``yaw + pi/2``: seat, 4 legs, back."""
    seat_h, seat_half = 0.45, (0.21, 0.20, 0.015)
    leg_half = 0.01  # 2 cm square legs
    back_top = 0.92
    parts = [_box(f"{name}/seat", "planar", name, (x, y, seat_h), seat_half, yaw, material)]
    for k, (lx, ly) in enumerate([(-1, -1), (1, -1), (-1, 1), (1, 1)]):
        ox, oy = _rotz2(yaw, lx * (seat_half[0] - 0.02), ly * (seat_half[1] - 0.02))
        top = back_top if ly < 0 else seat_h  # rear legs continue up as the back posts
        parts.append(_box(f"{name}/leg_{k}", "thin", name, (x + ox, y + oy, 0.5 * (top - SINK)),
                          (leg_half, leg_half, 0.5 * (top + SINK)), yaw, leg_material))
    bx, by = _rotz2(yaw, 0.0, -(seat_half[1] - 0.02))
    parts.append(_box(f"{name}/back", "planar", name, (x + bx, y + by, 0.76), (seat_half[0] - 0.02, 0.008, 0.14),
                      yaw, material))
    return parts


def room_layout(rng: np.random.Generator) -> SceneLayout:
    """The ``room`` preset: 4.0 x 3.6 x 2.6 m room with table, 2 chairs, lamp, shelf, frame."""
    size = np.array([4.0, 3.6, 2.6])
    prims: List[Primitive] = [
        Primitive(name="room", kind="planar", shape="room", centre=size / 2, half=size / 2,
                  material=_room_material(rng), group="room")
    ]
    # --- table: 1.2 x 0.7 x 0.03 top at 0.75 m, four 2.5 cm legs whose tops end inside the top
    tx, ty = 2.0 + _jit(rng, 0.04), 1.55 + _jit(rng, 0.04)
    tyaw = 0.12 + _jit(rng, 0.05)
    top_mat = {"pattern": "wood", "colour": _colour(rng, [0.62, 0.40, 0.22]), "colour2": _colour(rng, [0.30, 0.17, 0.08]),
               "frequency": 9.0}
    leg_mat = {"pattern": "bands", "colour": _colour(rng, [0.20, 0.18, 0.17]), "colour2": _colour(rng, [0.75, 0.72, 0.66]),
               "period": 0.10}
    prims += _table("table", tx, ty, tyaw, 0.735, (0.60, 0.35, 0.015), (0.54, 0.29), 0.0125, top_mat, leg_mat)
    # --- two chairs facing the table from its long sides
    chair_mat = {"pattern": "checker", "colour": _colour(rng, [0.75, 0.18, 0.12]), "colour2": _colour(rng, [0.95, 0.85, 0.55]),
                 "cell": 0.06}
    chair_leg_mat = {"pattern": "bands", "colour": _colour(rng, [0.10, 0.10, 0.12]), "colour2": _colour(rng, [0.85, 0.85, 0.80]),
                     "period": 0.08}
    for name, (lx, ly), dyaw in (("chair_0", (-0.15, -0.66), 0.0), ("chair_1", (0.22, 0.66), math.pi)):
        ox, oy = _rotz2(tyaw, lx + _jit(rng, 0.04), ly + _jit(rng, 0.03))
        prims += _chair(name, tx + ox, ty + oy, tyaw + dyaw + _jit(rng, 0.08), chair_mat, chair_leg_mat)
    # --- floor lamp in the back-left corner: base disc, 1.6 cm pole, drum shade
    lx, ly = 0.45 + _jit(rng, 0.03), 3.12 + _jit(rng, 0.03)
    metal = {"pattern": "bands", "colour": _colour(rng, [0.15, 0.15, 0.16]), "colour2": _colour(rng, [0.70, 0.68, 0.62]),
             "period": 0.12}
    shade_mat = {"pattern": "fabric", "colour": _colour(rng, [0.95, 0.88, 0.68]), "amplitude": 0.15, "frequency": 14.0}
    prims.append(_cyl("lamp/base", "planar", "lamp", lx, ly, 0.14, -SINK, 0.025, metal))
    prims.append(_cyl("lamp/pole", "thin", "lamp", lx, ly, 0.008, 0.02, 1.62, metal))
    prims.append(_cyl("lamp/shade", "planar", "lamp", lx, ly, 0.20, 1.50, 1.78, shade_mat))
    # --- shelf against the back wall (y = 3.6): two side panels and four boards
    sx = 3.0 + _jit(rng, 0.04)
    sy = 3.6 - 0.02 - 0.15
    shelf_mat = {"pattern": "wood", "colour": _colour(rng, [0.85, 0.80, 0.70]), "colour2": _colour(rng, [0.45, 0.35, 0.25]),
                 "frequency": 12.0}
    for k, side in enumerate((-1, 1)):
        prims.append(_box(f"shelf/side_{k}", "planar", "shelf", (sx + side * 0.5, sy, 0.5 * (1.8 - SINK)),
                          (0.01, 0.15, 0.5 * (1.8 + SINK)), 0.0, shelf_mat))
    for k, z in enumerate((0.10, 0.55, 1.00, 1.45)):
        # boards end at the panels' mid-planes, i.e. strictly inside them
        prims.append(_box(f"shelf/board_{k}", "planar", "shelf", (sx, sy, z + _jit(rng, 0.01)), (0.5, 0.145, 0.01), 0.0,
                          shelf_mat))
    # --- picture frame on the left wall (x = 0), 1.2 cm off the wall
    fy, fz = 1.65 + _jit(rng, 0.04), 1.55 + _jit(rng, 0.03)
    hw, hh = 0.38, 0.27  # half width / height of the picture
    canvas_mat = {"pattern": "painting", "colour": _colour(rng, [0.15, 0.35, 0.65]), "colour2": _colour(rng, [0.95, 0.75, 0.20]),
                  "colour3": _colour(rng, [0.85, 0.25, 0.20]), "frequency": 5.0}
    frame_mat = {"pattern": "solid_noise", "colour": _colour(rng, [0.12, 0.08, 0.05]), "amplitude": 0.2, "frequency": 30.0}
    prims.append(_box("frame/canvas", "planar", "frame", (0.017, fy, fz), (0.005, hw, hh), 0.0, canvas_mat))
    prims += _frame_bars("frame", 0.027, fy, fz, hw, hh, 0.015, frame_mat)
    return SceneLayout(primitives=prims, room_min=np.zeros(3), room_max=size)


def _slatted_chair(name: str, x: float, y: float, yaw: float, material: Dict, leg_material: Dict) -> List[Primitive]:
    """Chair with a slatted back, front (+y local) facing ``yaw + pi/2``: seat, 4 legs (1.8 cm), a top rail
    and four 1.2 cm x 0.8 cm vertical slats between the rear posts."""
    seat_h, seat_half = 0.46, (0.22, 0.21, 0.015)
    leg_half, back_top = 0.009, 0.95
    parts = [_box(f"{name}/seat", "planar", name, (x, y, seat_h), seat_half, yaw, material)]
    for k, (lx, ly) in enumerate([(-1, -1), (1, -1), (-1, 1), (1, 1)]):
        ox, oy = _rotz2(yaw, lx * (seat_half[0] - 0.02), ly * (seat_half[1] - 0.02))
        top = back_top if ly < 0 else seat_h
        parts.append(_box(f"{name}/leg_{k}", "thin", name, (x + ox, y + oy, 0.5 * (top - SINK)),
                          (leg_half, leg_half, 0.5 * (top + SINK)), yaw, leg_material))
    back_y = -(seat_half[1] - 0.02)
    rx, ry = _rotz2(yaw, 0.0, back_y)
    rail_z0, rail_z1 = back_top - 0.06, back_top - 0.01
    parts.append(_box(f"{name}/rail", "planar", name, (x + rx, y + ry, 0.5 * (rail_z0 + rail_z1)),
                      (seat_half[0] - 0.02, 0.009, 0.5 * (rail_z1 - rail_z0)), yaw, leg_material))
    for k, sx in enumerate((-0.105, -0.035, 0.035, 0.105)):
        ox, oy = _rotz2(yaw, sx, back_y)
        # from inside the seat to inside the rail
        z0, z1 = seat_h, rail_z0 + 0.01
        parts.append(_box(f"{name}/slat_{k}", "thin", name, (x + ox, y + oy, 0.5 * (z0 + z1)),
                          (0.006, 0.004, 0.5 * (z1 - z0)), yaw, leg_material))
    return parts


def lounge_layout(rng: np.random.Generator) -> SceneLayout:
    """The ``lounge`` preset: 5.0 x 4.0 x 2.7 m room with a sofa, a low coffee table on 1.5 cm legs, a coat
    stand (2.4 cm pole, 1 cm hooks), two slatted-back chairs, a window frame with mullions, a 1.2 cm curtain
    rod and a pendant lamp on a 6 mm cable: thin parts of other kinds than ``room``'s."""
    size = np.array([5.0, 4.0, 2.7])
    prims: List[Primitive] = [
        Primitive(name="room", kind="planar", shape="room", centre=size / 2, half=size / 2,
                  material=_room_material(rng), group="room")
    ]
    fabric = {"pattern": "fabric", "colour": _colour(rng, [0.30, 0.42, 0.55]), "amplitude": 0.18, "frequency": 16.0}
    # --- sofa against the back wall (y = 4.0): base, backrest, two arms
    sx = 2.2 + _jit(rng, 0.05)
    prims.append(_box("sofa/base", "planar", "sofa", (sx, 3.55, 0.5 * (0.42 - SINK)), (0.95, 0.40, 0.5 * (0.42 + SINK)),
                      0.0, fabric))
    prims.append(_box("sofa/back", "planar", "sofa", (sx, 3.85, 0.5 * (0.85 - SINK)), (0.95, 0.12, 0.5 * (0.85 + SINK)),
                      0.0, fabric))
    for k, side in enumerate((-1, 1)):
        prims.append(_box(f"sofa/arm_{k}", "planar", "sofa", (sx + side * 1.02, 3.55, 0.5 * (0.62 - SINK)),
                          (0.10, 0.42, 0.5 * (0.62 + SINK)), 0.0, fabric))
    # --- low coffee table in front of the sofa: 1.0 x 0.55 top at 0.42 m, 1.5 cm square legs
    cx, cy, cyaw = sx + _jit(rng, 0.05), 2.45 + _jit(rng, 0.04), _jit(rng, 0.06)
    glass_mat = {"pattern": "checker", "colour": _colour(rng, [0.85, 0.82, 0.75]), "colour2": _colour(rng, [0.25, 0.22, 0.20]),
                 "cell": 0.08}
    leg_mat = {"pattern": "bands", "colour": _colour(rng, [0.12, 0.12, 0.13]), "colour2": _colour(rng, [0.80, 0.78, 0.72]),
               "period": 0.07}
    prims += _table("coffee", cx, cy, cyaw, 0.41, (0.50, 0.275, 0.012), (0.46, 0.24), 0.0075, glass_mat, leg_mat)
    # --- coat stand near the door corner: base disc, 2.4 cm pole, four 1 cm hooks
    hx, hy = 0.45 + _jit(rng, 0.03), 0.50 + _jit(rng, 0.03)
    metal = {"pattern": "bands", "colour": _colour(rng, [0.18, 0.16, 0.15]), "colour2": _colour(rng, [0.72, 0.70, 0.64]),
             "period": 0.11}
    prims.append(_cyl("coat_stand/base", "planar", "coat_stand", hx, hy, 0.18, -SINK, 0.02, metal))
    prims.append(_cyl("coat_stand/pole", "thin", "coat_stand", hx, hy, 0.012, 0.015, 1.78, metal))
    for k in range(4):
        yaw = k * math.pi / 2 + 0.4
        ox, oy = _rotz2(yaw, 0.07, 0.0)
        # from inside the pole outwards, 12 cm long, 1 cm square
        prims.append(_box(f"coat_stand/hook_{k}", "thin", "coat_stand", (hx + ox, hy + oy, 1.66), (0.065, 0.005, 0.005),
                          yaw, metal))
    # --- two slatted-back chairs at the sides of the coffee table
    wood = {"pattern": "wood", "colour": _colour(rng, [0.70, 0.52, 0.32]), "colour2": _colour(rng, [0.35, 0.22, 0.10]),
            "frequency": 10.0}
    slat_mat = {"pattern": "bands", "colour": _colour(rng, [0.30, 0.18, 0.08]), "colour2": _colour(rng, [0.92, 0.88, 0.78]),
                "period": 0.06}
    for name, dx, yaw in (("chair_0", -1.05, -math.pi / 2), ("chair_1", 1.05, math.pi / 2)):
        prims += _slatted_chair(name, cx + dx + _jit(rng, 0.04), cy + _jit(rng, 0.05), yaw + _jit(rng, 0.1),
                                wood, slat_mat)
    # --- window on the right wall (x = 5.0): a view panel inside a 2.4 cm frame with a 1.6 cm cross
    wy, wz = 2.0 + _jit(rng, 0.05), 1.45 + _jit(rng, 0.03)
    hw, hh = 0.55, 0.45
    view_mat = {"pattern": "painting", "colour": _colour(rng, [0.55, 0.75, 0.95]), "colour2": _colour(rng, [0.30, 0.55, 0.25]),
                "colour3": _colour(rng, [0.95, 0.95, 0.90]), "frequency": 3.0}
    frame_mat = {"pattern": "solid_noise", "colour": _colour(rng, [0.92, 0.92, 0.90]), "amplitude": 0.1, "frequency": 25.0}
    wx = 5.0 - 0.005
    prims.append(_box("window/view", "planar", "window", (wx, wy, wz), (0.005, hw, hh), 0.0, view_mat))
    prims += _frame_bars("window", wx - 0.02, wy, wz, hw, hh, 0.012, frame_mat)
    prims.append(_box("window/mullion_v", "thin", "window", (wx - 0.016, wy, wz), (0.008, 0.008, hh), 0.0, frame_mat))
    prims.append(_box("window/mullion_h", "thin", "window", (wx - 0.016, wy, wz), (0.008, hw, 0.008), 0.0, frame_mat))
    # --- curtain rod above the window, 1.2 cm square, 8 cm off the wall, on two brackets
    rod_z = wz + hh + 0.15
    prims.append(_box("curtain/rod", "thin", "curtain", (5.0 - 0.08, wy, rod_z), (0.006, hw + 0.25, 0.006), 0.0, metal))
    for k, side in enumerate((-1, 1)):
        prims.append(_box(f"curtain/bracket_{k}", "thin", "curtain", (5.0 - 0.045, wy + side * (hw + 0.15), rod_z),
                          (0.045, 0.005, 0.005), 0.0, metal))
    # --- pendant lamp over the coffee table: 6 mm cable from the ceiling, drum shade
    shade_mat = {"pattern": "fabric", "colour": _colour(rng, [0.96, 0.90, 0.70]), "amplitude": 0.12, "frequency": 12.0}
    px, py = cx + _jit(rng, 0.05), cy + _jit(rng, 0.05)
    prims.append(_cyl("pendant/cable", "thin", "pendant", px, py, 0.003, 1.95, 2.7 + SINK, metal))
    prims.append(_cyl("pendant/shade", "planar", "pendant", px, py, 0.22, 1.75, 1.97, shade_mat))
    return SceneLayout(primitives=prims, room_min=np.zeros(3), room_max=size)


def tiny_layout(rng: np.random.Generator) -> SceneLayout:
    """The ``tiny`` preset: 3 x 3 x 2.5 m room, one table-like block, one thin pole."""
    size = np.array([3.0, 3.0, 2.5])
    prims: List[Primitive] = [
        Primitive(name="room", kind="planar", shape="room", centre=size / 2, half=size / 2,
                  material=_room_material(rng), group="room")
    ]
    block_mat = {"pattern": "checker", "colour": _colour(rng, [0.20, 0.35, 0.70]), "colour2": _colour(rng, [0.92, 0.90, 0.80]),
                 "cell": 0.12}
    prims.append(_box("block", "planar", "block", (1.75 + _jit(rng, 0.04), 1.25 + _jit(rng, 0.04), 0.5 * (0.8 - SINK)),
                      (0.4, 0.3, 0.5 * (0.8 + SINK)), 0.35 + _jit(rng, 0.05), block_mat))
    pole_mat = {"pattern": "bands", "colour": _colour(rng, [0.10, 0.10, 0.10]), "colour2": _colour(rng, [0.90, 0.60, 0.20]),
                "period": 0.15}
    prims.append(_cyl("pole", "thin", "pole", 0.95 + _jit(rng, 0.04), 2.05 + _jit(rng, 0.04), 0.015, -SINK, 1.9, pole_mat))
    return SceneLayout(primitives=prims, room_min=np.zeros(3), room_max=size)


#: preset -> (layout builder, default width, default height, default number of views)
PRESET_LAYOUTS = {
    "tiny": (tiny_layout, 64, 48, 10),
    "room": (room_layout, 160, 120, 40),
    "lounge": (lounge_layout, 160, 120, 40),
}
