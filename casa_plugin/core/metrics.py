"""Point-set reconstruction metrics (the definitions of MonoSDF / Manhattan-SDF evaluation).

For predicted points P and ground-truth points G (metres) and threshold t (5 cm):
    Acc    = mean_{p in P} min_{g in G} |p - g|          (accuracy, lower is better)
    Comp   = mean_{g in G} min_{p in P} |g - p|          (completeness, lower is better)
    Prec   = mean_{p in P} [d(p, G) < t]
    Recall = mean_{g in G} [d(g, P) < t]
    F      = 2 Prec Recall / (Prec + Recall)             (0 when both are 0)
Plain means, never medians. Which points (mesh vertices after voxel down-sampling for
ScanNet, 200k surface samples for Replica) is the protocol's business, not this module's.
"""

from __future__ import annotations

from typing import Dict

import numpy as np


def nearest_distances(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Euclidean distance from each query point (N,3) to its nearest reference point (M,3)."""
    from scipy.spatial import cKDTree

    if len(reference) == 0:
        return np.full(len(query), np.inf)
    distances, _ = cKDTree(reference).query(query, k=1, workers=-1)
    return distances


def precision_recall_fscore(pred_points: np.ndarray, gt_points: np.ndarray, threshold: float = 0.05) -> Dict[str, float]:
    """Acc, Comp, Prec, Recall, F-score (definitions in the module docstring).

    Example: P = {(0,0,0)}, G = {(0,0,0.03)}, t = 0.05 -> Acc = Comp = 0.03, F = 1;
    with t = 0.02 -> F = 0.
    """
    if len(pred_points) == 0 or len(gt_points) == 0:
        raise ValueError(f"empty point set (pred {len(pred_points)}, gt {len(gt_points)} points)")
    d_pred = nearest_distances(pred_points, gt_points)
    d_gt = nearest_distances(gt_points, pred_points)
    prec = float(np.mean(d_pred < threshold))
    recall = float(np.mean(d_gt < threshold))
    fscore = 2 * prec * recall / (prec + recall) if prec + recall > 0 else 0.0
    return {"acc": float(np.mean(d_pred)), "comp": float(np.mean(d_gt)), "prec": prec, "recall": recall,
            "fscore": fscore, "threshold": threshold}


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """``count`` points uniformly on a triangle mesh's surface (area-weighted), reproducible by ``seed``."""
    return sample_surface_with_normals(vertices, faces, count, seed)[0]


def distance_metrics(d_pred: np.ndarray, d_gt: np.ndarray, threshold: float = 0.05) -> Dict[str, float]:
    """The five metrics (plus Chamfer-L1) from precomputed nearest distances.

    Args:
        d_pred: (N,) distances pred -> GT, d(p, G).
        d_gt: (M,) distances GT -> pred, d(g, P).
    Returns ``acc, comp, prec, recall, fscore, chamfer_l1 = (acc + comp) / 2, threshold``.
    ``precision_recall_fscore`` is this function applied to ``nearest_distances`` both ways.
    Example: d_pred = [0.01, 0.1], d_gt = [0.02], t = 0.05 -> Acc 0.055, Prec 0.5, Recall 1,
    F = 2/3.
    """
    d_pred = np.asarray(d_pred, dtype=np.float64)
    d_gt = np.asarray(d_gt, dtype=np.float64)
    if len(d_pred) == 0 or len(d_gt) == 0:
        raise ValueError(f"empty point set (pred {len(d_pred)}, gt {len(d_gt)} points)")
    acc, comp = float(np.mean(d_pred)), float(np.mean(d_gt))
    prec = float(np.mean(d_pred < threshold))
    recall = float(np.mean(d_gt < threshold))
    return {"acc": acc, "comp": comp, "prec": prec, "recall": recall, "fscore": fscore_of(prec, recall),
            "chamfer_l1": 0.5 * (acc + comp), "threshold": threshold}


def fscore_of(prec: float, recall: float) -> float:
    """F = 2 P R / (P + R), 0 when P + R = 0."""
    return 2 * prec * recall / (prec + recall) if prec + recall > 0 else 0.0


def nearest_neighbours(query: np.ndarray, reference: np.ndarray):
    """(distances (N,), indices (N,)) of each query point's nearest reference point (KD-tree, all cores)."""
    from scipy.spatial import cKDTree

    if len(reference) == 0:
        raise ValueError("empty reference point set")
    distances, index = cKDTree(reference).query(query, k=1, workers=-1)
    return distances, index


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Replace the points of each occupied voxel by their centroid (Open3D's ``voxel_down_sample``).

    Voxel of point p: ``floor((p - o) / voxel)`` with origin ``o = min(points) - voxel / 2``
    (the convention of the reference, so the same points fall into the same voxels).
    Returns (K,3) float64 centroids, K = number of occupied voxels, ordered by voxel index.
    Example: voxel 1, points (0,0,0), (0.2,0,0), (2,0,0) -> o = (-0.5,...): voxels 0, 0, 2
    -> centroids (0.1,0,0), (2,0,0).
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return pts.reshape(0, 3)
    if voxel <= 0:
        raise ValueError(f"voxel size must be > 0, got {voxel}")
    origin = pts.min(axis=0) - 0.5 * voxel
    idx = np.floor((pts - origin) / voxel).astype(np.int64)
    dims = idx.max(axis=0) + 1
    if np.prod(dims.astype(np.float64)) < 2 ** 62:
        key = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    else:  # pragma: no cover - astronomically large extents
        _, inverse, counts = np.unique(idx, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    out = np.empty((len(counts), 3))
    for k in range(3):
        out[:, k] = np.bincount(inverse, weights=pts[:, k], minlength=len(counts)) / counts
    return out


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals (F,3) of triangles, right-hand rule on the vertex order; zero for degenerate faces."""
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def sample_surface_with_normals(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int = 0):
    """Like ``sample_surface`` (same points for the same seed) plus each sample's face normal and face.

    Returns (points (count,3), normals (count,3), face_index (count,)).
    """
    rng = np.random.default_rng(seed)
    vertices = np.asarray(vertices, dtype=np.float64)
    tri = vertices[faces]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if areas.sum() <= 0:
        raise ValueError("mesh has zero surface area")
    idx = rng.choice(len(faces), size=count, p=areas / areas.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    points = np.einsum("nk,nkd->nd", w, tri[idx])
    return points, face_normals(vertices, faces[idx]), idx


def normal_consistency(pred_normals: np.ndarray, gt_normals: np.ndarray, pred_to_gt: np.ndarray,
                       gt_to_pred: np.ndarray) -> Dict[str, float]:
    """Normal consistency of the Replica protocol (orientation-free).

        NC_acc  = mean_p |n_p . n_{NN_G(p)}|,   NC_comp = mean_g |n_g . n_{NN_P(g)}|,
        NC      = (NC_acc + NC_comp) / 2

    Args: unit normals (N,3) / (M,3); ``pred_to_gt`` (N,) index of each prediction point's
    nearest GT point, ``gt_to_pred`` (M,) the reverse. Example: identical point sets with
    flipped normals -> NC = 1.
    """
    acc = float(np.mean(np.abs(np.sum(pred_normals * gt_normals[pred_to_gt], axis=1))))
    comp = float(np.mean(np.abs(np.sum(gt_normals * pred_normals[gt_to_pred], axis=1))))
    return {"normal_acc": acc, "normal_comp": comp, "nc": 0.5 * (acc + comp)}
