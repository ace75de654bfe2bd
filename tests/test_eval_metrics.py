"""Evaluation metrics and protocols on meshes with known answers, the frame check, and `casa eval`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from casa_plugin.evaluation.protocols import (FrameError, check_mesh_frame, diagnose_frame, markdown_row,
                                         replica_protocol, scannet_protocol)
from casa_plugin.core.metrics import (distance_metrics, nearest_distances, normal_consistency,
                                      precision_recall_fscore, sample_surface, sample_surface_with_normals,
                                      voxel_downsample)


def grid_plane(size=2.0, step=0.01, z=0.0, x0=0.0, y0=0.0):
    """A horizontal square (size x size) triangulated on a regular grid of ``step``."""
    n = int(round(size / step)) + 1
    xs = np.linspace(x0, x0 + size, n)
    ys = np.linspace(y0, y0 + size, n)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, f


def test_voxel_downsample_example_and_centroids():
    out = voxel_downsample(np.array([[0, 0, 0], [0.2, 0, 0], [2, 0, 0.0]]), 1.0)
    assert np.allclose(out, [[0.1, 0, 0], [2, 0, 0]])
    # 1000 points in 8 voxels of a 2x2x2 lattice -> 8 centroids
    rng = np.random.default_rng(0)
    pts = rng.random((1000, 3)) * 0.01 + rng.integers(0, 2, (1000, 3)) * 1.0
    assert len(voxel_downsample(pts, 0.5)) == 8


def test_distance_metrics_example_and_consistency():
    m = distance_metrics([0.01, 0.1], [0.02], 0.05)
    assert m["acc"] == pytest.approx(0.055) and m["prec"] == 0.5 and m["recall"] == 1.0
    assert m["fscore"] == pytest.approx(2 / 3) and m["chamfer_l1"] == pytest.approx(0.0375)
    p = precision_recall_fscore(np.zeros((1, 3)), np.array([[0, 0, 0.03]]), 0.05)
    assert p["acc"] == pytest.approx(0.03) and p["fscore"] == 1.0
    assert precision_recall_fscore(np.zeros((1, 3)), np.array([[0, 0, 0.03]]), 0.02)["fscore"] == 0.0
    with pytest.raises(ValueError):
        distance_metrics([], [0.1])


def test_scannet_mesh_against_itself():
    v, _ = grid_plane()
    m, pts = scannet_protocol(v, v)
    assert m["acc"] == 0.0 and m["comp"] == 0.0 and m["fscore"] == 1.0
    # vertices are down-sampled at 2 cm: a 1 cm grid of 2 m -> ~101^2 points
    assert 95 ** 2 < m["num_pred_points"] < 105 ** 2


def test_scannet_shifted_copy():
    v, _ = grid_plane()
    shifted = v + [0, 0, 0.03]
    m5, _ = scannet_protocol(shifted, v, threshold=0.05)
    assert m5["acc"] == pytest.approx(0.03, abs=1e-6) and m5["comp"] == pytest.approx(0.03, abs=1e-6)
    assert m5["fscore"] == 1.0
    m2, _ = scannet_protocol(shifted, v, threshold=0.02)
    assert m2["fscore"] == 0.0 and m2["prec"] == 0.0 and m2["recall"] == 0.0


def test_scannet_part_removed_changes_comp_and_recall_by_its_share():
    floor, _ = grid_plane(2.0)
    shelf, _ = grid_plane(1.0, z=1.0, x0=0.5, y0=0.5)  # 1 m right above the floor
    gt = np.concatenate([floor, shelf])
    m, pts = scannet_protocol(floor, gt)
    share = np.mean(pts.gt[:, 2] > 0.5)  # GT points on the removed shelf
    assert 0.15 < share < 0.25
    assert m["recall"] == pytest.approx(1 - share, abs=1e-9)
    assert m["comp"] == pytest.approx(share * 1.0, abs=1e-4)  # 1 m away (to grid-centroid offsets)
    assert m["acc"] == 0.0 and m["prec"] == 1.0


def test_replica_sphere_offset_3cm_and_normal_consistency():
    gt = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    pred = trimesh.creation.icosphere(subdivisions=5, radius=1.03)
    m, pts = replica_protocol(pred.vertices, pred.faces, gt.vertices, gt.faces, threshold=0.05,
                              num_samples=50_000, seed=3)
    assert m["acc"] == pytest.approx(0.03, abs=0.004) and m["comp"] == pytest.approx(0.03, abs=0.004)
    assert m["fscore"] == 1.0 and m["chamfer_l1"] == pytest.approx(0.5 * (m["acc"] + m["comp"]))
    assert m["nc"] > 0.99
    assert m["seed_pred"] == 3 and m["seed_gt"] == 4
    m2, _ = replica_protocol(pred.vertices, pred.faces, gt.vertices, gt.faces, threshold=0.02,
                             num_samples=50_000, seed=3)
    assert m2["fscore"] == 0.0
    # the same seed gives the same numbers
    again, _ = replica_protocol(pred.vertices, pred.faces, gt.vertices, gt.faces, num_samples=50_000, seed=3)
    assert again["acc"] == m["acc"]
    # returned points are in the GT frame (not the OBB frame)
    assert np.allclose(np.linalg.norm(pts.gt, axis=1), 1.0, atol=2e-3)


def test_replica_crops_to_gt_box_and_self_is_near_zero():
    gt = trimesh.creation.box(extents=[2, 1, 1]).subdivide_to_size(0.1)
    far = trimesh.creation.box(extents=[0.2, 0.2, 0.2])
    far.apply_translation([3.0, 0, 0])  # outside the GT box x1.05: cropped away
    pred = trimesh.util.concatenate([gt, far])
    m, _ = replica_protocol(pred.vertices, pred.faces, gt.vertices, gt.faces, num_samples=50_000)
    assert m["prec"] == 1.0 and m["fscore"] == 1.0 and m["acc"] < 0.01 and m["comp"] < 0.01


def test_normal_consistency_is_orientation_free():
    pts, n, _ = sample_surface_with_normals(*grid_plane(0.5, 0.05), 1000, seed=0)
    idx = np.arange(1000)
    assert normal_consistency(n, -n, idx, idx)["nc"] == pytest.approx(1.0)
    tilted = np.tile([1.0, 0, 0], (1000, 1))
    assert normal_consistency(tilted, n, idx, idx)["nc"] == pytest.approx(0.0)


def test_sample_surface_with_normals_matches_sample_surface():
    v, f = grid_plane(0.5, 0.05)
    a = sample_surface(v, f, 500, seed=7)
    b, _, _ = sample_surface_with_normals(v, f, 500, seed=7)
    assert np.array_equal(a, b)


# --- frames -------------------------------------------------------------------------------------

WORLDTOGT = np.array([[1.65, 0, 0, 1.5], [0, 1.65, 0, 1.5], [0, 0, 1.65, 1.25], [0, 0, 0, 1.0]])


def room_vertices():
    rng = np.random.default_rng(0)
    return rng.random((5000, 3)) * [3.0, 3.0, 2.5]


def test_normalised_mesh_is_refused_and_mapped_when_declared():
    gt = room_vertices()
    normalised = (gt - WORLDTOGT[:3, 3]) / 1.65
    assert diagnose_frame(normalised, gt)[0] == "normalized"
    with pytest.raises(FrameError, match="normalised frame"):
        check_mesh_frame(normalised, gt, "gt", WORLDTOGT)
    with pytest.raises(FrameError, match="normalised frame"):
        check_mesh_frame(normalised, gt, "gt", None)  # even without --data (bbox rule)
    mapped, info = check_mesh_frame(normalised, gt, "normalized", WORLDTOGT)
    assert np.allclose(mapped, gt) and info["applied"] == "worldtogt"
    with pytest.raises(FrameError, match="needs --data"):
        check_mesh_frame(normalised, gt, "normalized", None)


def test_double_transform_is_refused():
    gt = room_vertices()
    twice = gt @ WORLDTOGT[:3, :3].T + WORLDTOGT[:3, 3]
    with pytest.raises(FrameError, match="twice"):
        check_mesh_frame(twice, gt, "gt", WORLDTOGT)
    # declaring a metric mesh 'normalized' would apply worldtogt a second time
    with pytest.raises(FrameError, match="already in the metric GT frame"):
        check_mesh_frame(gt, gt, "normalized", WORLDTOGT)
    ok, info = check_mesh_frame(gt + 0.01, gt, "gt", WORLDTOGT)
    assert info["applied"] == "none"


def test_markdown_row_is_in_paper_order():
    header, row = markdown_row("m", {"acc": 0.033, "comp": 0.035, "prec": 0.827, "recall": 0.81, "fscore": 0.818})
    assert header.splitlines()[0].split("|")[2:7] == [" Acc ↓ ", " Comp ↓ ", " Prec ↑ ", " Recall ↑ ", " F-score ↑ "]
    assert row == "| m | 0.033 | 0.035 | 0.827 | 0.810 | 0.818 |"


# --- the command ----------------------------------------------------------------------------------

def test_casa_eval_cli_scannet_and_replica(tiny_dataset, tmp_path, capsys):
    from casa_plugin.cli import main

    gt = tiny_dataset / "gt_mesh.ply"
    out = tmp_path / "self.json"
    assert main(["eval", "--mesh", str(gt), "--gt", str(gt), "--protocol", "scannet", "--output", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["metrics"]["fscore"] == 1.0 and result["metrics"]["acc"] == 0.0
    assert result["parameters"]["cull"] == "none" and result["seed"] is None
    assert out.with_suffix(".md").read_text().splitlines()[-1] == "| gt_mesh | 0.000 | 0.000 | 1.000 | 1.000 | 1.000 |"
    assert "| gt_mesh | 0.000 | 0.000 | 1.000 | 1.000 | 1.000 |" in capsys.readouterr().out

    out = tmp_path / "replica.json"
    assert main(["eval", "--mesh", str(gt), "--gt", str(gt), "--data", str(tiny_dataset), "--protocol", "replica",
                 "--seed", "5", "--num-samples", "50000", "--output", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["seed"] == 5 and result["parameters"]["seed_gt"] == 6
    assert result["parameters"]["cull"] == "frustum" and result["culling"]["faces_after"] < result["culling"]["faces_before"]
    assert result["metrics"]["prec"] > 0.99 and 0.0 < result["metrics"]["nc"] <= 1.0  # 50k samples: sparse
    assert any("without a seed" in note for note in result["notes"])


def test_casa_eval_cli_refuses_normalised_mesh(tiny_dataset, tmp_path, capsys):
    from casa_plugin.cli import main

    gt = trimesh.load(tiny_dataset / "gt_mesh.ply", process=False)
    meta = json.loads((tiny_dataset / "meta_data.json").read_text())
    worldtogt = np.asarray(meta["worldtogt"])
    normalised = trimesh.Trimesh((np.asarray(gt.vertices) - worldtogt[:3, 3]) / worldtogt[0, 0], gt.faces,
                                 process=False)
    path = tmp_path / "normalised.ply"
    normalised.export(path)
    out = tmp_path / "m.json"
    args = ["eval", "--mesh", str(path), "--gt", str(tiny_dataset / "gt_mesh.ply"), "--protocol", "scannet",
            "--output", str(out)]
    assert main(args) == 2
    assert "--mesh-frame normalized" in capsys.readouterr().err
    assert not out.exists()
    assert main(args + ["--mesh-frame", "normalized", "--data", str(tiny_dataset), "--cull", "none"]) == 0
    result = json.loads(out.read_text())
    assert result["frame"]["applied"] == "worldtogt"
    assert result["metrics"]["acc"] < 1e-4 and result["metrics"]["fscore"] == 1.0
