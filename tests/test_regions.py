"""Region partition by GT curvature, regional metrics, `casa regions fit` and error maps."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from casa_plugin.evaluation import regions as reg


def box_with_pole():
    box = trimesh.creation.box(extents=[2, 2, 2]).subdivide_to_size(0.05)
    pole = trimesh.creation.cylinder(radius=0.02, height=1.0, sections=24)
    pole.apply_translation([0, 0, 1.5])  # standing on the box's top face
    v = np.vstack([box.vertices, pole.vertices])
    f = np.vstack([box.faces, pole.faces + len(box.vertices)])
    return v, f, len(box.faces)


def test_mean_curvature_of_sphere_and_plane():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    h = reg.mean_curvature(sphere.vertices, sphere.faces)
    err = np.abs(h - 2.0) / 2.0
    assert np.percentile(err, 95) < 0.03 and err.max() < 0.2  # the 12 valence-5 vertices are the worst
    plane = trimesh.creation.box(extents=[1, 1, 1]).subdivide_to_size(0.1)
    v, f = reg.merge_vertices(plane.vertices, plane.faces)
    h = reg.mean_curvature(v, f)
    face_interior = np.all(np.abs(np.abs(v) - 0.5) > 0.01, axis=1) | (np.sum(np.abs(np.abs(v) - 0.5) < 0.01, axis=1) == 1)
    assert np.allclose(h[face_interior], 0.0, atol=1e-9)


def test_scores_are_scale_invariant():
    v, f, _ = box_with_pole()
    s1, a1 = reg.triangle_scores(v, f)
    s2, a2 = reg.triangle_scores(v * 7.3 + 2.0, f)
    assert np.allclose(s1, s2, rtol=1e-6, atol=1e-9)
    assert np.allclose(a2, a1 * 7.3 ** 2)


def test_box_with_thin_cylinder_partition():
    v, f, n_box = box_with_pole()
    scores, areas = reg.triangle_scores(v, f)
    thresholds = reg.fit_thresholds([scores], [areas])
    labels = reg.label_triangles(scores, thresholds)
    pole = np.arange(len(f)) >= n_box
    tri = v[f]
    centroids = tri.mean(1)
    side = pole & (np.abs(centroids[:, 2] - 1.5) < 0.45)  # the cylinder's lateral surface
    assert np.all(labels[side] == reg.HIGH_FREQUENCY)
    # the box faces, away from the box edges (and the pole's foot), are planar
    dist_to_edge = np.sort(np.abs(np.abs(centroids) - 1.0), axis=1)[:, 1]
    interior = ~pole & (dist_to_edge > 0.1) & (np.linalg.norm(centroids[:, :2], axis=1) > 0.15)
    assert np.all(labels[interior] == reg.PLANAR)
    fr = reg.area_fractions(labels[~pole], areas[~pole])
    assert fr["planar"] > 0.9
    assert sum(reg.area_fractions(labels, areas).values()) == pytest.approx(1.0)


def test_fit_thresholds_percentages_on_a_continuous_distribution():
    rng = np.random.default_rng(0)
    scores = [rng.random(20000), rng.random(5000) * 3]
    areas = [rng.random(20000), rng.random(5000)]
    th = reg.fit_thresholds(scores, areas, planar_percent=60, high_percent=20)
    labels = reg.label_triangles(np.concatenate(scores), th)
    fr = reg.area_fractions(labels, np.concatenate(areas))
    assert fr["planar"] == pytest.approx(0.6, abs=0.002)
    assert fr["high_frequency"] == pytest.approx(0.2, abs=0.002)
    assert fr["transitional"] == pytest.approx(0.2, abs=0.004)
    with pytest.raises(ValueError):
        reg.fit_thresholds(scores, areas, planar_percent=95, high_percent=10)


def test_nearest_triangles_match_brute_force():
    v, f, _ = box_with_pole()
    rng = np.random.default_rng(1)
    p = rng.random((500, 3)) * 3 - 1.5
    _, d = reg.nearest_triangles(p, v, f)
    mesh = trimesh.Trimesh(v, f, process=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, p)
    assert np.allclose(d, dist, atol=1e-6)


def test_region_metrics_by_hand():
    d_pred = np.array([0.01, 0.10, 0.02, 0.2])
    pred_labels = np.array([0, 0, 2, 2])
    d_gt = np.array([0.0, 0.01, 0.3, 0.02])
    gt_labels = np.array([0, 0, 2, 2])
    out = reg.region_metrics(d_pred, d_gt, pred_labels, gt_labels, {"planar": 0.8, "high_frequency": 0.2}, 0.05)
    assert out["planar"]["acc"] == pytest.approx(0.055) and out["planar"]["prec"] == 0.5
    assert out["planar"]["recall"] == 1.0 and out["planar"]["fscore"] == pytest.approx(2 / 3)
    assert out["high_frequency"]["comp"] == pytest.approx(0.16) and out["high_frequency"]["recall"] == 0.5
    assert out["transitional"]["fscore"] is None and out["transitional"]["num_gt_points"] == 0


def test_regions_fit_and_eval_with_error_map(tiny_dataset, tmp_path):
    from casa_plugin.cli import main

    gt = tiny_dataset / "gt_mesh.ply"
    th_path = tmp_path / "thresholds.json"
    assert main(["regions", "fit", "--gt", str(gt), str(gt), "--output", str(th_path)]) == 0
    fit = json.loads(th_path.read_text())
    assert fit["planar_percent"] == 75 and fit["high_frequency_percent"] == 10
    assert fit["pooled_area_fractions"]["planar"] >= 0.75
    assert len(fit["scenes"]) == 2

    # prediction = GT without the pole (the thin part): the high-frequency recall drops, planar stays
    mesh = trimesh.load(gt, process=False)
    meta = json.loads((tiny_dataset / "meta_data.json").read_text())
    pole = [p for p in meta["casa_synth"]["primitives"] if p["name"] == "pole"][0]["params"]
    centre = np.asarray(pole["centre_xy"], dtype=np.float64)
    c = np.asarray(mesh.vertices)[mesh.faces].mean(1)
    keep = np.linalg.norm(c[:, :2] - centre[:2], axis=1) > 0.1
    pred = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
    pred_path = tmp_path / "no_pole.ply"
    pred.export(pred_path)
    out = tmp_path / "m.json"
    em = tmp_path / "errors"
    assert main(["eval", "--mesh", str(pred_path), "--gt", str(gt), "--protocol", "scannet", "--regions",
                 str(th_path), "--error-map", str(em), "--output", str(out)]) == 0
    result = json.loads(out.read_text())
    r = result["regions"]
    assert sum(x["area_fraction"] for x in r.values()) == pytest.approx(1.0)
    assert r["planar"]["fscore"] > 0.99
    assert r["high_frequency"]["recall"] < r["planar"]["recall"] - 0.02
    assert result["metrics"]["recall"] < 1.0
    for name in ("error_map.ply", "error_map.png", "regions.png"):
        assert (em / name).stat().st_size > 1000
    coloured = trimesh.load(em / "error_map.ply", process=False)
    colours = np.asarray(coloured.visual.vertex_colors)[:, :3].astype(int)
    # the pole's vertices are far from the prediction: capped -> dark red; the floor is blue
    vz = np.asarray(coloured.vertices)
    on_pole = (np.linalg.norm(vz[:, :2] - centre[:2], axis=1) < 0.05) & (vz[:, 2] > 0.5)
    assert on_pole.any()
    assert np.all(colours[on_pole, 0] > colours[on_pole, 2])
    floor = vz[:, 2] < 0.01
    assert np.median(colours[floor, 2]) > np.median(colours[floor, 0])


def test_eval_parts_scores_the_thin_parts(tiny_dataset, tmp_path):
    """A prediction without the thin pole: the thin parts' recall collapses, the rest stays complete."""
    import json

    import numpy as np
    import trimesh

    from casa_plugin.cli import main as casa_main

    gt = trimesh.load(tiny_dataset / "gt_mesh.ply", process=False)
    with np.load(tiny_dataset / "gt_mesh_parts.npz", allow_pickle=False) as parts:
        thin = parts["thin"]
    assert thin.any()
    pred = gt.copy()
    pred.update_faces(~thin)
    pred.remove_unreferenced_vertices()
    pred.export(tmp_path / "pred.ply")
    out = tmp_path / "metrics.json"
    assert casa_main(["eval", "--mesh", str(tmp_path / "pred.ply"), "--gt", str(tiny_dataset / "gt_mesh.ply"),
                      "--parts", str(tiny_dataset / "gt_mesh_parts.npz"), "--protocol", "scannet", "--output", str(out)]) == 0
    result = json.loads(out.read_text())["parts"]
    assert result["other"]["recall"] > 0.99 and result["other"]["prec"] > 0.99
    assert result["thin"]["recall"] < 0.2
    assert 0 < result["thin"]["area_fraction"] < 0.2
    # labels of another mesh are refused
    np.savez(tmp_path / "bad.npz", thin=thin[:-1])
    assert casa_main(["eval", "--mesh", str(tmp_path / "pred.ply"), "--gt", str(tiny_dataset / "gt_mesh.ply"),
                      "--parts", str(tmp_path / "bad.npz"), "--protocol", "scannet", "--output", str(out)]) != 0
