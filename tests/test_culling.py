"""Culling rules on a hand-made camera/mesh setup, the rasteriser, TSDF fusion and refusion."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from casa_plugin.evaluation.culling import cull_faces, load_depth, load_views, refuse, vertices_seen
from casa_plugin.geometry.camera import View
from casa_plugin.core.metrics import nearest_distances, sample_surface
from casa_plugin.geometry.raster import rasterize, render_depth
from casa_plugin.geometry.tsdf import backproject, extract_mesh, tsdf_fuse

K = np.array([[50.0, 0, 50], [0, 50, 40], [0, 0, 1]])  # 100 x 80 image, camera at the origin looking +z


def tri(centre, size=0.1):
    c = np.asarray(centre, dtype=np.float64)
    return np.array([c, c + [size, 0, 0], c + [0, size, 0]])


def scene():
    """Faces: A in view at z=2; B behind the camera; C straddling the image border (one vertex in);
    D at z=2 far to the side; E in view at z=0.5."""
    a = tri([0, 0, 2])
    b = tri([0, 0, -2])
    c = np.array([[1.9, 0, 2], [2.5, 0, 2], [2.5, 0.3, 2]])  # u = 50 + 50*1.9/2 = 97.5 in, the others out
    d = tri([5, 0, 2])
    e = tri([0, 0, 0.5], 0.05)
    vertices = np.concatenate([a, b, c, d, e])
    faces = np.arange(15).reshape(5, 3)
    return vertices, faces


def view(tmp_path, depth_value=None):
    path = None
    if depth_value is not None:
        depth = np.full((80, 100), depth_value, dtype=np.float32)
        depth[:, :10] = 0.0  # missing depth on the left columns
        path = tmp_path / "depth.npy"
        np.save(path, depth)
    return View(cam_to_world=np.eye(4), K=K, height=80, width=100, depth_path=path)


def test_frustum_rule(tmp_path):
    v, f = scene()
    seen = vertices_seen(v, [view(tmp_path)])
    assert seen[[0, 1, 2]].all() and not seen[3:6].any()
    assert seen[6] and not seen[7:9].any() and not seen[9:12].any() and seen[12:15].all()
    new_v, new_f, stats = cull_faces(v, f, [view(tmp_path)])
    kept = {tuple(np.round(new_v[face].mean(0), 3)) for face in new_f}
    expected = {tuple(np.round(v[face].mean(0), 3)) for face in f[[0, 2, 4]]}
    assert kept == expected  # A, C (one vertex in view suffices), E
    assert stats["faces_before"] == 5 and stats["faces_after"] == 3 and len(new_v) == 9


def test_frustum_depth_rule(tmp_path):
    v, f = scene()
    wall = view(tmp_path, depth_value=1.0)  # a wall at z = 1 hides A (z = 2), not E (z = 0.5)
    new_v, new_f, stats = cull_faces(v, f, [wall], depth_tolerance=0.05)
    assert stats["faces_after"] == 1 and np.allclose(new_v[:, 2], 0.5)  # only E: A and C are behind the wall
    assert vertices_seen(v, [wall], 0.05)[[12, 13, 14]].all()
    assert not vertices_seen(v, [wall], 0.05)[[0, 1, 2, 6]].any()
    assert vertices_seen(v, [wall], 1.5)[0]  # within the tolerance
    # missing depth hides nothing: move A to the left columns (u < 10)
    left = tri([-1.85, 0, 2])
    assert vertices_seen(left, [wall], 0.05).any()
    # a vertex counts as seen when ANY view sees it
    other = View(cam_to_world=np.eye(4), K=K, height=80, width=100, depth_path=None)
    assert vertices_seen(v, [wall, other], None)[0]


def test_rasteriser_example_and_depth_render():
    depth, fid = rasterize(np.array([[0, 0, 2], [4, 0, 2], [0, 4, 2.0]]), np.array([[0, 1, 2]]), 4, 4)
    assert np.isfinite(depth).sum() == 10 and np.all(depth[np.isfinite(depth)] == 2.0)
    assert fid[0, 0] == 0 and fid[3, 3] == -1
    # a tilted plane z = 2 + 0.5 x: the rendered z-depth matches ray casting at pixel centres
    x, y = np.meshgrid(np.linspace(-3, 3, 31), np.linspace(-3, 3, 31), indexing="ij")
    verts = np.stack([x.ravel(), y.ravel(), 2 + 0.5 * x.ravel()], 1)
    idx = np.arange(31 * 31).reshape(31, 31)
    faces = np.concatenate([np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()], 1),
                            np.stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1)])
    d = render_depth(verts, faces, np.eye(4), K, 80, 100)
    jj, ii = np.meshgrid(np.arange(100), np.arange(80))
    rx = (jj + 0.5 - 50) / 50  # ray direction x / z
    expected = 2 / (1 - 0.5 * rx)  # z = 2 + 0.5 * (rx z)
    valid = d > 0
    assert valid.mean() > 0.9
    assert np.allclose(d[valid], expected[valid], atol=1e-9)
    # nearest surface wins: a second plane in front
    front = verts.copy()
    front[:, 2] = 1.0
    both_v = np.concatenate([verts, front])
    both_f = np.concatenate([faces, faces + len(verts)])
    d2 = render_depth(both_v, both_f, np.eye(4), K, 80, 100)
    assert np.allclose(d2[d2 > 0], 1.0)


def look_at(eye, target=(0.0, 0.0, 0.0)):
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.array([0, 0, 1.0]) if abs(z[2]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, np.cross(z, x), z, eye
    return c2w


def orbit_views(radius=0.9, height=120, width=160, f=120.0):
    k = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    views = []
    for el in (-0.6, 0.1, 0.8):
        for az in np.linspace(0, 2 * np.pi, 6, endpoint=False):
            eye = radius * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
            views.append(View(cam_to_world=look_at(eye), K=k, height=height, width=width))
    return views


def test_tsdf_fuses_a_plane_exactly():
    # a fronto-parallel wall at z = 1.234 seen by one camera: the fused surface sits on it
    depth = np.full((80, 100), 1.234, dtype=np.float32)
    vol = tsdf_fuse([depth], [K], [np.eye(4)], voxel=0.01, trunc=0.03)
    v, f = extract_mesh(vol)
    assert len(f) > 100
    assert np.allclose(v[:, 2], 1.234, atol=1e-4)
    pts = backproject(depth, K, np.eye(4))
    assert len(pts) == 8000 and np.allclose(pts[:, 2], 1.234)


def test_refusion_reproduces_a_mesh_within_a_voxel():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.3)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    views = orbit_views()
    new_v, new_f, stats = refuse(v, f, views, voxel=0.01, trunc=0.03, depth_trunc=5.0)
    assert stats["faces_after"] > 1000
    radial = np.abs(np.linalg.norm(new_v, axis=1) - 0.3)
    assert np.percentile(radial, 99) < 0.01 and radial.mean() < 0.002  # within a voxel
    comp = nearest_distances(sample_surface(v, f, 20000, 0), new_v)
    assert np.percentile(comp, 99) < 0.01


def test_refusion_removes_what_no_camera_sees():
    outer = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    inner = trimesh.creation.icosphere(subdivisions=3, radius=0.1)  # enclosed: invisible
    mesh = trimesh.util.concatenate([outer, inner])
    new_v, _, _ = refuse(np.asarray(mesh.vertices), np.asarray(mesh.faces), orbit_views())
    r = np.linalg.norm(new_v, axis=1)
    assert r.min() > 0.25  # nothing of the inner sphere is left


def test_load_views_puts_sensor_depth_on_the_metric_gt(tiny_dataset):
    views, worldtogt = load_views(tiny_dataset)
    meta = json.loads((tiny_dataset / "meta_data.json").read_text())
    assert len(views) == len(meta["frames"])
    c_norm = np.asarray(meta["frames"][0]["camtoworld"])[:3, 3]
    assert np.allclose(views[0].cam_to_world[:3, 3], worldtogt[:3, :3] @ c_norm + worldtogt[:3, 3])
    gt = trimesh.load(tiny_dataset / "gt_mesh.ply", process=False)
    gt_pts = sample_surface(np.asarray(gt.vertices), np.asarray(gt.faces), 300_000, 0)
    for vw in views[:3]:
        pts = vw.backproject(load_depth(vw))
        d = nearest_distances(pts, gt_pts)
        assert np.median(d) < 0.01, np.median(d)


def test_casa_eval_cli_culling_modes(tiny_dataset, tmp_path):
    from casa_plugin.cli import main

    gt = str(tiny_dataset / "gt_mesh.ply")
    base = ["eval", "--mesh", gt, "--gt", gt, "--data", str(tiny_dataset), "--protocol", "scannet"]
    results = {}
    for mode, extra in (("frustum", []), ("frustum-depth", ["--depth-tolerance", "0.05"]),
                        ("refuse", ["--tsdf-voxel", "0.03", "--tsdf-trunc", "0.09"])):
        out = tmp_path / f"{mode}.json"
        assert main(base + ["--cull", mode, *extra, "--output", str(out)]) == 0
        results[mode] = json.loads(out.read_text())
        assert results[mode]["culling"]["mode"] == mode and results[mode]["parameters"]["cull"] == mode
    fr, fd, rf = results["frustum"], results["frustum-depth"], results["refuse"]
    # the depth test removes at least what the frustum test removes (hidden faces on top)
    assert fd["culling"]["faces_after"] < fr["culling"]["faces_after"] < fr["culling"]["faces_before"]
    # a culled GT is a subset of the GT: precision 1; what was culled lowers the recall
    assert fr["metrics"]["prec"] == 1.0 and fd["metrics"]["prec"] == 1.0
    assert fd["metrics"]["recall"] <= fr["metrics"]["recall"] < 1.0
    # refusion re-meshes at the voxel: what it keeps lies on the GT, within about a voxel
    assert rf["culling"]["voxel"] == 0.03 and rf["culling"]["tsdf_blocks"] > 0
    assert rf["metrics"]["acc"] < 0.03 and rf["metrics"]["prec"] > 0.95
    # --cull-gt culls the GT the same way: a culled GT against itself is perfect again
    out = tmp_path / "both.json"
    assert main(base + ["--cull", "frustum", "--cull-gt", "--output", str(out)]) == 0
    both = json.loads(out.read_text())
    assert both["culling_gt"]["faces_after"] == fr["culling"]["faces_after"]
    assert both["metrics"]["fscore"] == 1.0
