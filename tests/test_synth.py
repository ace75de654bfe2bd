"""Tests of ``casa synth`` (the synthetic dataset generator), on the fast ``tiny`` preset.

Geometry checks are written against the RECORDED files only (meta_data.json, .npy, .ply)
with their own small re-implementations (projection, containment), so that they test the
conventions other components rely on rather than re-running the generator's code.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

import casa_plugin.cli as cli
from casa_plugin.synth import PRESETS, DatasetExistsError, SynthConfigError, generate_dataset

FRAME_KEYS = {
    "rgb_path", "camtoworld", "intrinsics", "mono_depth_path", "mono_normal_path", "sensor_depth_path",
    "kappa_path", "prior_error_mask_path",
}


# ----------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> Path:
    return generate_dataset(tmp_path_factory.mktemp("synth") / "tiny0", preset="tiny", seed=0, verbose=False)


@pytest.fixture(scope="module")
def meta(ds) -> dict:
    return json.loads((ds / "meta_data.json").read_text())


def _frame(ds: Path, frame: dict, key: str) -> np.ndarray:
    return np.load(ds / frame[key])


def _pixel_rays_cam(meta: dict, frame: dict) -> np.ndarray:
    """Camera-frame rays K^-1 [u, v, 1] of the pixel centres (u, v) = (j + .5, i + .5): (H, W, 3)."""
    k = np.array(frame["intrinsics"])[:3, :3]
    u, v = np.meshgrid(np.arange(meta["width"]) + 0.5, np.arange(meta["height"]) + 0.5)
    return np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], axis=-1)


def _backproject_metric(meta: dict, frame: dict, sensor_depth: np.ndarray) -> np.ndarray:
    """Pixel centres at their sensor depth -> metric GT-frame points (H, W, 3)."""
    c2w = np.array(frame["camtoworld"])
    pts_n = (_pixel_rays_cam(meta, frame) * sensor_depth[..., None]) @ c2w[:3, :3].T + c2w[:3, 3]
    w2g = np.array(meta["worldtogt"])
    return pts_n @ w2g[:3, :3].T + w2g[:3, 3]


def _strictly_inside(prim: dict, p: np.ndarray, margin: float) -> np.ndarray:
    """Independent containment test from the recorded primitive params (see scene.py docs)."""
    par = prim["params"]
    if prim["type"] == "cylinder":
        r = np.hypot(p[:, 0] - par["centre_xy"][0], p[:, 1] - par["centre_xy"][1])
        return (r < par["radius"] - margin) & (p[:, 2] > par["z_min"] + margin) & (p[:, 2] < par["z_max"] - margin)
    c, s = math.cos(par["yaw"]), math.sin(par["yaw"])
    q = p - np.array(par["centre"])
    local = np.stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]], axis=1)
    half = np.array(par["half_size"])
    if prim["type"] == "room":  # the room's "solid" is everything outside it
        return np.any(np.abs(local) > half + margin, axis=1)
    return np.all(np.abs(local) < half - margin, axis=1)


def _primitive_aabb(prim: dict) -> np.ndarray:
    par = prim["params"]
    if prim["type"] == "cylinder":
        r = par["radius"]
        cx, cy = par["centre_xy"]
        return np.array([[cx - r, cy - r, par["z_min"]], [cx + r, cy + r, par["z_max"]]])
    c, s = abs(math.cos(par["yaw"])), abs(math.sin(par["yaw"]))
    hx, hy, hz = par["half_size"]
    ext = np.array([c * hx + s * hy, s * hx + c * hy, hz])
    return np.stack([np.array(par["centre"]) - ext, np.array(par["centre"]) + ext])


def _all_files(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


# ------------------------------------------------------------------- determinism
def test_same_seed_same_bytes_other_seed_differs(ds, tmp_path):
    again = generate_dataset(tmp_path / "again", preset="tiny", seed=0, verbose=False)
    other = generate_dataset(tmp_path / "other", preset="tiny", seed=1, verbose=False)
    a, b, c = _all_files(ds), _all_files(again), _all_files(other)
    assert sorted(a) == sorted(b) == sorted(c)
    for name in a:
        assert a[name] == b[name], f"{name} differs between two runs with the same seed"
    # continuous-valued files must change with the seed; integer maps (ids, error masks,
    # pairs) may coincide by chance, e.g. a view that sees only walls
    varying = [n for n in a if not n.endswith(("_primitive_id.npy", "_prior_error.npy", "pairs.txt",
                                               "gt_mesh_parts.npz"))]
    assert len(varying) == 2 + 6 * len(json.loads(a["meta_data.json"])["frames"])
    for name in varying:
        assert a[name] != c[name], f"{name} is identical for seeds 0 and 1"


# ------------------------------------------------------------------------ format
def test_meta_data_format(ds, meta):
    d = PRESETS["tiny"]
    assert meta["camera_model"] == "OPENCV"
    assert (meta["width"], meta["height"]) == (d["width"], d["height"])
    assert meta["has_mono_prior"] is True and meta["has_sensor_depth"] is True
    assert meta["pairs"] == "pairs.txt" and (ds / "pairs.txt").is_file() and (ds / "gt_mesh.ply").is_file()
    assert meta["scene_box"] == {"aabb": [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], "near": 0.05, "far": 2.5,
                                 "radius": 1.0, "collider_type": "box"}
    assert len(meta["frames"]) == d["num_views"]
    cs = meta["casa_synth"]
    for key in ("generator_version", "preset", "seed", "width", "height", "num_views", "normalisation",
                "error_model", "primitives"):
        assert key in cs
    assert cs["preset"] == "tiny" and cs["seed"] == 0
    assert "description" in cs["error_model"] and len(cs["error_model"]["description"]) > 200
    assert {p["kind"] for p in cs["primitives"]} == {"planar", "thin"}

    # normalisation: c = room centre, s = 2 / (1.1 * max extent), worldtogt = normalised -> metric
    room = cs["room"]
    extent = np.subtract(room["max"], room["min"])
    scale = cs["normalisation"]["scale"]
    centre = np.array(cs["normalisation"]["centre"])
    assert scale == pytest.approx(2.0 / (1.1 * extent.max()), rel=1e-10)
    np.testing.assert_allclose(centre, 0.5 * np.add(room["min"], room["max"]))
    expected = np.diag([1.0 / scale] * 3 + [1.0])
    expected[:3, 3] = centre
    np.testing.assert_allclose(np.array(meta["worldtogt"]), expected, rtol=1e-10)
    # the room fits in [-1, 1]^3 with margin after normalisation
    assert np.all(np.abs(scale * (np.array([room["min"], room["max"]]) - centre)) < 0.95)

    h, w = meta["height"], meta["width"]
    for frame in meta["frames"]:
        assert FRAME_KEYS <= set(frame)
        k = np.array(frame["intrinsics"])
        assert k.shape == (4, 4) and k[3, 3] == 1.0 and k[0, 0] == k[1, 1]
        assert (k[0, 2], k[1, 2]) == (w / 2, h / 2)
        hfov = 2 * math.degrees(math.atan(0.5 * w / k[0, 0]))
        assert hfov == pytest.approx(70.0, abs=0.01)
        c2w = np.array(frame["camtoworld"])
        assert c2w.shape == (4, 4)
        np.testing.assert_allclose(c2w[:3, :3].T @ c2w[:3, :3], np.eye(3), atol=1e-9)
        assert np.linalg.det(c2w[:3, :3]) == pytest.approx(1.0, abs=1e-9)

        rgb = cv2.imread(str(ds / frame["rgb_path"]), cv2.IMREAD_UNCHANGED)
        assert rgb.shape == (h, w, 3) and rgb.dtype == np.uint8
        for key, shape, dtype in (("sensor_depth_path", (h, w), np.float32), ("mono_depth_path", (h, w), np.float32),
                                  ("mono_normal_path", (3, h, w), np.float32), ("kappa_path", (h, w), np.float32),
                                  ("prior_error_mask_path", (h, w), np.uint8)):
            arr = _frame(ds, frame, key)
            assert arr.shape == shape and arr.dtype == dtype, key
            assert np.all(np.isfinite(arr)), key
        sd = _frame(ds, frame, "sensor_depth_path")
        assert sd.min() > 0.05 and sd.max() < 2.5  # inside the scene box's near/far
        assert _frame(ds, frame, "mono_depth_path").min() > 0
        kappa = _frame(ds, frame, "kappa_path")
        assert kappa.min() >= 1.01 - 1e-6 and kappa.max() <= 100.0 + 1e-4
        assert set(np.unique(_frame(ds, frame, "prior_error_mask_path"))) <= {0, 1}

        enc = _frame(ds, frame, "mono_normal_path")
        assert enc.min() >= 0.0 and enc.max() <= 1.0
        n = (2.0 * enc - 1.0).transpose(1, 2, 0)
        np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-4)
        assert np.all(np.sum(n * _pixel_rays_cam(meta, frame), axis=-1) < 0), "normal prior must face the camera"


def test_rgb_channel_order(ds, meta):
    """The wooden floor (brown: R > G > B) must read back as brown after BGR -> RGB."""
    reds, blues = [], []
    for frame in meta["frames"]:
        ids = _frame(ds, frame, "primitive_id_path")
        n = _frame(ds, frame, "gt_normal_path")
        rgb = cv2.cvtColor(cv2.imread(str(ds / frame["rgb_path"])), cv2.COLOR_BGR2RGB).astype(float)
        floor = (ids == 0) & (n[2] > 0.9)
        reds.append(rgb[..., 0][floor])
        blues.append(rgb[..., 2][floor])
    assert np.concatenate(reds).size > 100
    assert np.mean(np.concatenate(reds)) > np.mean(np.concatenate(blues)) + 30


def test_pairs(ds, meta):
    lines = (ds / "pairs.txt").read_text().splitlines()
    assert len(lines) == len(meta["frames"])
    h, w = meta["height"], meta["width"]
    for i, line in enumerate(lines):
        idx = [int(x) for x in line.split()]
        assert idx[0] == i and i not in idx[1:] and len(idx) <= 9
        assert len(set(idx)) == len(idx) and all(0 <= j < len(lines) for j in idx)
        # recompute co-visibility of the listed sources: >= 0.05 and ranked (non-increasing)
        ref = meta["frames"][i]
        sd = _frame(ds, ref, "sensor_depth_path")[::2, ::2]
        c2w = np.array(ref["camtoworld"])
        pts = (_pixel_rays_cam(meta, ref)[::2, ::2] * sd[..., None]).reshape(-1, 3) @ c2w[:3, :3].T + c2w[:3, 3]
        covis = []
        for j in idx[1:]:
            src = meta["frames"][j]
            w2c = np.linalg.inv(np.array(src["camtoworld"]))
            pc = pts @ w2c[:3, :3].T + w2c[:3, 3]
            k = np.array(src["intrinsics"])
            z = pc[:, 2]
            u = k[0, 0] * pc[:, 0] / z + k[0, 2]
            v = k[1, 1] * pc[:, 1] / z + k[1, 2]
            ok = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            dsrc = _frame(ds, src, "sensor_depth_path")[np.floor(v[ok]).astype(int), np.floor(u[ok]).astype(int)]
            # the generator's depth test: |z - z_src| <= 3 % z + 1 cm (metric; here normalised)
            tol = 0.03 * z[ok] + 0.01 * meta["casa_synth"]["normalisation"]["scale"]
            covis.append(np.sum(np.abs(dsrc - z[ok]) <= tol) / len(pts))
        assert all(c >= 0.045 for c in covis), (i, covis)
        assert all(a >= b - 0.01 for a, b in zip(covis, covis[1:])), (i, covis)


def test_cameras_placement(meta):
    cs = meta["casa_synth"]
    lo, hi = np.array(cs["room"]["min"]), np.array(cs["room"]["max"])
    groups = {}
    for prim in cs["primitives"]:
        if prim["type"] != "room":
            bb = _primitive_aabb(prim)
            g = groups.get(prim["group"], bb)
            groups[prim["group"]] = np.stack([np.minimum(g[0], bb[0]), np.maximum(g[1], bb[1])])
    g2w = np.array(meta["worldtogt"])
    for frame in meta["frames"]:
        c2w = np.array(frame["camtoworld"])
        centre = g2w[:3, :3] @ c2w[:3, 3] + g2w[:3, 3]
        assert np.all(centre[:2] >= lo[:2] + 0.4 - 1e-6) and np.all(centre[:2] <= hi[:2] - 0.4 + 1e-6)
        assert 1.2 - 1e-6 <= centre[2] <= 1.7 + 1e-6
        for bb in groups.values():
            assert not (np.all(centre > bb[0] - 0.3) and np.all(centre < bb[1] + 0.3))
        assert abs(c2w[2, 0]) < 1e-9, "zero roll: the camera x axis is horizontal"


# -------------------------------------------------------------------- geometry
def test_projection_round_trip(ds, meta):
    """GT mesh vertices on the room's walls, projected with the recorded worldtogt^-1, camtoworld
    and intrinsics, must meet the rendered sensor depth at the pixel-centre convention."""
    mesh = trimesh.load(ds / "gt_mesh.ply", process=False)
    verts = np.asarray(mesh.vertices)
    room = meta["casa_synth"]["room"]
    on_room = np.any(np.isclose(verts, room["min"], atol=1e-9) | np.isclose(verts, room["max"], atol=1e-9), axis=1)
    verts = verts[on_room]
    g2w = np.linalg.inv(np.array(meta["worldtogt"]))
    verts_n = verts @ g2w[:3, :3].T + g2w[:3, 3]
    h, w = meta["height"], meta["width"]
    errs, errs_shifted, nearest = [], [], []
    for frame in meta["frames"]:
        w2c = np.linalg.inv(np.array(frame["camtoworld"]))
        pc = verts_n @ w2c[:3, :3].T + w2c[:3, 3]
        k = np.array(frame["intrinsics"])
        z = pc[:, 2]
        front = z > 1e-3
        u = k[0, 0] * pc[front, 0] / z[front] + k[0, 2]
        v = k[1, 1] * pc[front, 1] / z[front] + k[1, 2]
        z = z[front]
        sd = _frame(ds, frame, "sensor_depth_path").astype(np.float64)
        ids = _frame(ds, frame, "primitive_id_path")
        gn = _frame(ds, frame, "gt_normal_path")
        for shift, out in ((0.0, errs), (0.5, errs_shifted)):
            # pixel (i, j) has its centre at (j + 0.5, i + 0.5): continuous index x = u - 0.5
            x, y = u - 0.5 + shift, v - 0.5 + shift
            ok = (x >= 0) & (x < w - 1) & (y >= 0) & (y < h - 1)
            x, y, zz = x[ok], y[ok], z[ok]
            j0, i0 = np.floor(x).astype(int), np.floor(y).astype(int)
            fx, fy = x - j0, y - i0
            quad = [(i0, j0), (i0, j0 + 1), (i0 + 1, j0), (i0 + 1, j0 + 1)]
            # all four centre rays hit the room on the same plane as the vertex
            same = np.ones(len(x), dtype=bool)
            for (a, b) in quad:
                same &= (ids[a, b] == 0) & np.all(np.abs(gn[:, a, b] - gn[:, i0, j0]) < 1e-4, axis=0)
            # 1/z is affine in (u, v) on a plane, so bilinear interpolation of 1/z is exact there
            inv = ((1 - fx) * (1 - fy) / sd[i0, j0] + fx * (1 - fy) / sd[i0, j0 + 1]
                   + (1 - fx) * fy / sd[i0 + 1, j0] + fx * fy / sd[i0 + 1, j0 + 1])
            out.append((np.abs(1.0 / inv - zz) / zz)[same])
            if shift == 0.0:
                # and the vertex's own pixel (floor(u), floor(v)) holds (nearly) its z-depth
                nearest.append((np.abs(sd[np.floor(v[ok]).astype(int), np.floor(u[ok]).astype(int)] - zz) / zz)[same])
    errs, errs_shifted, nearest = map(np.concatenate, (errs, errs_shifted, nearest))
    assert errs.size > 2000
    assert np.percentile(errs, 99) < 1e-4 and np.median(errs) < 1e-5
    assert np.percentile(nearest, 95) < 0.03
    # a half-pixel convention error would be clearly detected by this test
    assert np.median(errs_shifted) > 20 * np.median(errs) and np.percentile(errs_shifted, 99) > 1e-3


def test_sensor_depth_is_metric_z_depth_times_scale(ds, meta):
    """Back-projected room pixels (z-depth along K^-1 [u, v, 1]) land on the metric room walls."""
    room = meta["casa_synth"]["room"]
    lo, hi = np.array(room["min"]), np.array(room["max"])
    for frame in meta["frames"]:
        ids = _frame(ds, frame, "primitive_id_path")
        sd = _frame(ds, frame, "sensor_depth_path").astype(np.float64)
        pts = _backproject_metric(meta, frame, sd)[ids == 0]
        dist = np.min(np.concatenate([np.abs(pts - lo), np.abs(pts - hi)], axis=1), axis=1)
        assert pts.shape[0] > 100
        assert np.max(dist) < 2e-5 * np.max(hi - lo)
        assert np.all(pts > lo - 1e-4) and np.all(pts < hi + 1e-4)
        # the same depths read as metric (forgetting the scale) would miss the walls by decimetres
        wrong = _backproject_metric(meta, frame, sd / meta["casa_synth"]["normalisation"]["scale"])[ids == 0]
        wrong_dist = np.min(np.concatenate([np.abs(wrong - lo), np.abs(wrong - hi)], axis=1), axis=1)
        assert np.median(wrong_dist) > 0.05


def test_gt_mesh_metric_and_no_hidden_faces(ds, meta):
    mesh = trimesh.load(ds / "gt_mesh.ply", process=False)
    assert (ds / "gt_mesh.ply").read_bytes().startswith(b"ply\nformat binary")
    room = meta["casa_synth"]["room"]
    np.testing.assert_allclose(mesh.bounds, [room["min"], room["max"]], atol=0.01)
    assert np.max(mesh.extents) > 2.5  # metres, not the normalised [-1, 1] cube
    edges = np.linalg.norm(mesh.vertices[mesh.edges_unique[:, 0]] - mesh.vertices[mesh.edges_unique[:, 1]], axis=1)
    assert edges.max() <= 0.05 * 1.001  # subdivided to ~5 cm
    centroids = mesh.triangles_center
    for prim in meta["casa_synth"]["primitives"]:
        margin = 1e-4
        if prim["type"] == "cylinder":
            # a cylinder's own facets (>= 16 sides) lie up to r (1 - cos(pi/16)) inside its analytic solid
            margin += prim["params"]["radius"] * (1.0 - math.cos(math.pi / 16))
        inside = _strictly_inside(prim, centroids, margin=margin)
        assert not np.any(inside), f"{np.count_nonzero(inside)} GT faces strictly inside {prim['name']}"
    # every primitive still contributes visible surface (faces on its boundary)
    for prim in meta["casa_synth"]["primitives"]:
        near = ~_strictly_inside(prim, centroids, margin=-2e-4) if prim["type"] == "room" else \
            _strictly_inside(prim, centroids, margin=-2e-4)
        assert np.count_nonzero(near) > 10, prim["name"]


def test_gt_mesh_parts_label_every_face_with_its_primitive(ds, meta):
    mesh = trimesh.load(ds / "gt_mesh.ply", process=False)
    with np.load(ds / "gt_mesh_parts.npz", allow_pickle=False) as parts:
        thin, owner = parts["thin"], parts["face_primitive"]
        names, kinds = list(parts["primitive_names"]), list(parts["primitive_kinds"])
    prims = meta["casa_synth"]["primitives"]
    assert thin.shape == owner.shape == (len(mesh.faces),) and thin.dtype == bool
    assert names == [p["name"] for p in prims] and kinds == [p["kind"] for p in prims]
    np.testing.assert_array_equal(thin, np.array([p["kind"] == "thin" for p in prims])[owner])
    assert 0 < thin.mean() < 0.5
    centroids = mesh.triangles_center
    for pid, prim in enumerate(prims):
        if prim["type"] == "room":
            continue
        mine = owner == pid
        assert mine.any(), prim["name"]
        # a face labelled with a primitive lies on that primitive's boundary (within 2 mm)
        assert _strictly_inside(prim, centroids[mine], margin=-2e-3).all(), prim["name"]


def test_lounge_preset_has_other_thin_parts(tmp_path):
    root = generate_dataset(tmp_path / "lounge", preset="lounge", seed=0, width=48, height=36, num_views=4,
                            verbose=False)
    meta = json.loads((root / "meta_data.json").read_text())
    prims = {p["name"]: p for p in meta["casa_synth"]["primitives"]}
    for name in ("coat_stand/pole", "coat_stand/hook_0", "chair_0/slat_0", "window/mullion_v", "curtain/rod",
                 "pendant/cable"):
        assert prims[name]["kind"] == "thin", name
    # rods and cables of 0.5 - 1.5 cm, a 2.4 cm pole
    assert prims["pendant/cable"]["params"]["radius"] * 2 == pytest.approx(0.006)
    assert min(prims["curtain/rod"]["params"]["half_size"]) * 2 == pytest.approx(0.012)
    assert min(prims["chair_0/slat_0"]["params"]["half_size"]) * 2 == pytest.approx(0.008)
    for prim in prims.values():
        if prim["kind"] == "thin" and prim["type"] == "box":
            assert sorted(prim["params"]["half_size"])[1] * 2 <= 0.03, prim["name"]  # thin in two directions
    # its own layout and its own seed stream: not the room preset's
    assert meta["casa_synth"]["room"]["max"] == [5.0, 4.0, 2.7]
    assert (root / "gt_mesh_parts.npz").is_file()


# ------------------------------------------------------------------ error model
def test_error_mask_covers_removed_thin_parts(ds, meta):
    cs = meta["casa_synth"]
    prims = cs["primitives"]
    covered, total, farther = 0, 0, []
    for frame, rec in zip(meta["frames"], cs["frames"]):
        mask = _frame(ds, frame, "prior_error_mask_path").astype(bool)
        ids = _frame(ds, frame, "primitive_id_path")
        pts = _backproject_metric(meta, frame, _frame(ds, frame, "sensor_depth_path").astype(np.float64))
        for edit in rec["removed_parts"]:
            prim = prims[edit["primitive_id"]]
            assert prim["kind"] == "thin"
            lo, hi = np.array(edit["removed_aabb"])
            assert prim["type"] == "cylinder"  # tiny: a vertical pole, its length axis is z
            sel = (ids == edit["primitive_id"]) & np.all((pts[..., :2] > lo[:2] - 1e-3) & (pts[..., :2] < hi[:2] + 1e-3),
                                                          axis=-1) & (pts[..., 2] > lo[2] + 2e-3) & (pts[..., 2] < hi[2] - 2e-3)
            total += np.count_nonzero(sel)
            covered += np.count_nonzero(mask[sel])
            # the depth prior really lacks the part there: it sees the background behind it
            alpha, beta, mono, sd, _ = _planar_affine_fit(ds, meta, frame)
            farther.append(((mono - beta) / alpha / sd)[sel])
    assert total > 0, "no visible removed thin part in this dataset"
    assert covered == total
    assert np.median(np.concatenate(farther)) > 1.2


def test_kappa_low_where_prior_is_wrong(ds, meta):
    planar = np.array([p["kind"] == "planar" for p in meta["casa_synth"]["primitives"]])
    bad, good = [], []
    for frame in meta["frames"]:
        kappa = _frame(ds, frame, "kappa_path")
        mask = _frame(ds, frame, "prior_error_mask_path").astype(bool)
        ids = _frame(ds, frame, "primitive_id_path")
        bad.append(kappa[mask])
        good.append(kappa[planar[ids] & ~mask])
    bad, good = np.concatenate(bad), np.concatenate(good)
    assert bad.size > 50 and good.size > 1000
    assert np.median(bad) < 0.2 * np.median(good)
    assert np.median(good) > 20


def test_normal_prior_matches_gt_on_planar_pixels(ds, meta):
    planar = np.array([p["kind"] == "planar" for p in meta["casa_synth"]["primitives"]])
    angles = []
    for frame in meta["frames"]:
        mask = _frame(ds, frame, "prior_error_mask_path").astype(bool)
        ids = _frame(ds, frame, "primitive_id_path")
        r = np.array(frame["camtoworld"])[:3, :3]
        gt_cam = (_frame(ds, frame, "gt_normal_path").transpose(1, 2, 0)) @ r  # R^T n_world
        prior = 2.0 * _frame(ds, frame, "mono_normal_path").transpose(1, 2, 0) - 1.0
        sel = planar[ids] & ~mask
        angles.append(np.degrees(np.arccos(np.clip(np.sum(gt_cam * prior, axis=-1)[sel], -1, 1))))
    angles = np.concatenate(angles)
    assert 1.0 < np.median(angles) < 5.0  # a few degrees of simulated noise, in the camera frame


def _planar_affine_fit(ds: Path, meta: dict, frame: dict):
    """Least-squares ``mono ~ alpha * sensor_depth + beta`` on planar pixels at least 2 px away
    from any primitive boundary (the blur's reach). Returns alpha, beta, mono, sd, sel."""
    planar = np.array([p["kind"] == "planar" for p in meta["casa_synth"]["primitives"]])
    ids = _frame(ds, frame, "primitive_id_path")
    sd = _frame(ds, frame, "sensor_depth_path").astype(np.float64)
    mono = _frame(ds, frame, "mono_depth_path").astype(np.float64)
    boundary = np.zeros(ids.shape, dtype=np.uint8)
    boundary[:, 1:] |= ids[:, 1:] != ids[:, :-1]
    boundary[1:, :] |= ids[1:, :] != ids[:-1, :]
    near_boundary = cv2.dilate(boundary, np.ones((5, 5), np.uint8)).astype(bool)
    sel = planar[ids] & ~near_boundary
    a = np.stack([sd[sel], np.ones(np.count_nonzero(sel))], axis=1)
    (alpha, beta), *_ = np.linalg.lstsq(a, mono[sel], rcond=None)
    return alpha, beta, mono, sd, sel


def test_mono_depth_is_affine_in_gt_depth(ds, meta):
    for frame in meta["frames"]:
        alpha, beta, mono, sd, sel = _planar_affine_fit(ds, meta, frame)
        rel = np.abs(mono[sel] - (alpha * sd[sel] + beta)) / mono[sel]
        # what is left is the low-frequency distortion (1 + 0.04 f), |f| <= 1
        assert np.median(rel) < 0.03 and np.sqrt(np.mean(rel**2)) < 0.05 and np.max(rel) < 0.15
        assert 0.2 < alpha < 0.7 and abs(beta) < 0.1  # affine-invariant: not metric
        assert abs(alpha - 1.0) > 0.2


# ---------------------------------------------------------------------- CLI / IO
def test_help_exits_zero(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["synth", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--preset" in out and "--force" in out and "--num-views" in out


def test_refuses_to_overwrite_without_force(tmp_path, capsys):
    target = tmp_path / "data"
    target.mkdir()
    (target / "notes.txt").write_text("keep me")
    with pytest.raises(DatasetExistsError, match="--force"):
        generate_dataset(target, preset="tiny", seed=0, num_views=2, width=32, verbose=False)
    rc = cli.main(["synth", "--output", str(target), "--preset", "tiny", "--num-views", "2"])
    assert rc == 2 and "--force" in capsys.readouterr().err
    # --force replaces datasets only, never an arbitrary folder
    with pytest.raises(DatasetExistsError, match="meta_data.json"):
        generate_dataset(target, preset="tiny", seed=0, num_views=2, width=32, force=True, verbose=False)
    assert (target / "notes.txt").read_text() == "keep me"

    # an existing dataset is replaced atomically with --force; stale files disappear
    rc = cli.main(["synth", "-o", str(tmp_path / "ds"), "--preset", "tiny", "--seed", "2",
                                 "--num-views", "2", "--width", "32"])
    assert rc == 0
    assert "[5/5]" in capsys.readouterr().out
    (tmp_path / "ds" / "stale.txt").write_text("old")
    with pytest.raises(DatasetExistsError):
        generate_dataset(tmp_path / "ds", preset="tiny", seed=3, num_views=2, width=32, verbose=False)
    generate_dataset(tmp_path / "ds", preset="tiny", seed=3, num_views=3, width=32, force=True, verbose=False)
    meta = json.loads((tmp_path / "ds" / "meta_data.json").read_text())
    assert len(meta["frames"]) == 3 and (meta["width"], meta["height"]) == (32, 24)
    assert not (tmp_path / "ds" / "stale.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "ds"], "temporary folders left behind"


def test_bad_arguments(tmp_path, capsys):
    with pytest.raises(SynthConfigError):
        generate_dataset(tmp_path / "x", preset="castle", verbose=False)
    with pytest.raises(SynthConfigError):
        generate_dataset(tmp_path / "x", preset="tiny", width=4, verbose=False)
    rc = cli.main(["synth", "-o", str(tmp_path / "x"), "--preset", "tiny", "--num-views", "0"])
    assert rc == 2 and "num_views" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_prior_error_override_changes_only_the_priors(ds, tmp_path, capsys):
    target = tmp_path / "biased"
    assert cli.main(["synth", "--output", str(target), "--preset", "tiny", "--seed", "0",
                     "--prior-error", "depth_distortion_amplitude=0.2", "--prior-error", "distortion_grid_rows=2"]) == 0
    meta = json.loads((target / "meta_data.json").read_text())
    params = meta["casa_synth"]["error_model"]["parameters"]
    assert params["depth_distortion_amplitude"] == 0.2 and params["distortion_grid_rows"] == 2
    assert "times (1 + 0.2 f(u,v))" in meta["casa_synth"]["error_model"]["description"]
    base = json.loads((ds / "meta_data.json").read_text())
    assert params["thin_remove_probability"] == base["casa_synth"]["error_model"]["parameters"]["thin_remove_probability"]
    frame = base["frames"][0]
    for key in ("rgb_path", "sensor_depth_path"):  # the scene, the cameras and the images are the preset's
        assert (target / frame[key]).read_bytes() == (ds / frame[key]).read_bytes()
    assert not np.array_equal(np.load(target / frame["mono_depth_path"]), np.load(ds / frame["mono_depth_path"]))


@pytest.mark.parametrize("item, message", [("no_such_parameter=1", "unknown prior-error parameter 'no_such_parameter'"),
                                           ("depth_distortion_amplitude", "expected NAME=VALUE"),
                                           ("depth_distortion_amplitude=big", "expected NAME=VALUE"),
                                           ("depth_distortion_amplitude=-0.1", "must be a finite number >= 0"),
                                           ("distortion_grid_rows=0", "must be a whole number >= 1"),
                                           ("distortion_grid_cols=1.5", "must be a whole number >= 1"),
                                           ("thin_remove_probability=2", "must be a share in [0, 1]"),
                                           ("reference_width_px=0", "must be > 0"),
                                           ("depth_alpha_min=0.9", "exceeds depth_alpha_max")])
def test_prior_error_refuses_bad_overrides(tmp_path, capsys, item, message):
    target = tmp_path / "bad"
    assert cli.main(["synth", "--output", str(target), "--preset", "tiny", "--prior-error", item]) == 2
    assert message in capsys.readouterr().err
    assert not target.exists()
