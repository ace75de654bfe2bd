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
    rng = np.random.default_rng(seed)
    tri = vertices[faces]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if areas.sum() <= 0:
        raise ValueError("mesh has zero surface area")
    idx = rng.choice(len(faces), size=count, p=areas / areas.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return np.einsum("nk,nkd->nd", w, tri[idx])
