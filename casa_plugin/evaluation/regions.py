"""Region-aware evaluation (paper Sec. "Analysis of Geometric Heterogeneity").

Partition of the GT surface by curvature:

1. Per-vertex mean curvature with the cotangent Laplacian (vertices merged by position
   first so the one-rings are closed):

       K_i = 1/(2 A_i) sum_{j in N(i)} (cot a_ij + cot b_ij) (x_j - x_i)     (= 2 H_i n_i)
       |H_i| = |K_i . n_i| / 2

   with A_i the barycentric area (1/3 of the incident triangle areas) and n_i the
   area-weighted vertex normal. Projecting on n_i removes the tangential part that the
   Laplacian has on open boundaries (GT meshes from TSDF fusion have holes), where the
   plain norm |K_i| would flag every boundary vertex as highly curved. Cotangents are
   clamped to [-1e3, 1e3] against degenerate triangles.
2. Normalisation for scene scale: ``kappa_i = |H_i| * L`` with L the diagonal of the scene's
   axis-aligned bounding box. kappa is dimensionless and invariant to the scene's unit
   and scale (a scene and its copy scaled by c get the same kappa), so thresholds pooled
   over scenes do not depend on how each one was scaled. kappa < ``FLAT_KAPPA`` = 0.01 (a
   radius of curvature above 50 scene diagonals) is set to 0: the float32 round-off of
   stored vertices otherwise makes a tilted plane "curved" (~3e-4) while an axis-aligned one
   is exactly 0, and where more than 75% of the area is exactly flat (synthetic scenes)
   that noise alone would decide the partition.
3. Triangle score = mean kappa of its three vertices.
4. Thresholds, pooled over scenes with area weights (``fit_thresholds``): ``t_planar`` = the
   area-weighted ``planar_percent`` percentile of the scores (default 75), ``t_high`` = the
   ``100 - high_percent`` percentile (default 90). Labels: planar (0) score <= t_planar,
   high-frequency (2) score > t_high, transitional (1) otherwise.

Regional metrics (``region_metrics``): Comp and Recall over the GT evaluation points of a
region, Acc and Prec over the predicted points whose nearest GT triangle is in the region,
F-score from that Prec and Recall, and the region's share of GT area.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

REGION_NAMES = ("planar", "transitional", "high_frequency")
FLAT_KAPPA = 0.01
PLANAR, TRANSITIONAL, HIGH_FREQUENCY = 0, 1, 2


def merge_vertices(vertices: np.ndarray, faces: np.ndarray, tol: Optional[float] = None) -> Tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` (default 1e-7 x bbox diagonal); keeps every face (indices remapped)."""
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) == 0:
        return v, np.asarray(faces, dtype=np.int64)
    if tol is None:
        tol = 1e-7 * max(float(np.linalg.norm(np.ptp(v, axis=0))), 1e-12)
    keys = np.round(v / tol).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    return v[first], inverse.reshape(-1)[np.asarray(faces, dtype=np.int64)]


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) triangle areas."""
    tri = np.asarray(vertices, dtype=np.float64)[faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def mean_curvature(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """|H_i| (V,) of a triangle mesh by the cotangent Laplacian projected on the vertex normal (1/length units).

    Example: a sphere of radius r gives |H| ~ 1/r at every vertex; a plane gives 0.
    Vertices must already be merged (``merge_vertices``); isolated vertices get 0.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = len(v)
    tri = v[f]  # (F,3,3)
    lap = np.zeros((n, 3))
    for k in range(3):
        # the angle at corner k is opposite the edge (k+1, k+2)
        a, b, c = tri[:, k], tri[:, (k + 1) % 3], tri[:, (k + 2) % 3]
        e1, e2 = b - a, c - a
        cross = np.linalg.norm(np.cross(e1, e2), axis=1)
        cot = np.clip(np.sum(e1 * e2, axis=1) / np.maximum(cross, 1e-30), -1e3, 1e3)
        i, j = f[:, (k + 1) % 3], f[:, (k + 2) % 3]
        w = cot[:, None] * (v[j] - v[i])
        for dim in range(3):
            lap[:, dim] += np.bincount(i, weights=w[:, dim], minlength=n)
            lap[:, dim] -= np.bincount(j, weights=w[:, dim], minlength=n)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # |fn| = 2 area
    area3 = np.zeros(n)
    normals = np.zeros((n, 3))
    farea = 0.5 * np.linalg.norm(fn, axis=1)
    for k in range(3):
        area3 += np.bincount(f[:, k], weights=farea, minlength=n)
        for dim in range(3):
            normals[:, dim] += np.bincount(f[:, k], weights=fn[:, dim], minlength=n)
    area = area3 / 3.0
    nn = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, nn, out=np.zeros_like(normals), where=nn > 0)
    # lap_i = sum_j cot_ij (x_j - x_i) over both triangles of each edge -> K_i = lap_i / (2 A_i)
    k_vec = np.divide(lap, 2.0 * area[:, None], out=np.zeros_like(lap), where=area[:, None] > 0)
    return 0.5 * np.abs(np.sum(k_vec * normals, axis=1))


def scene_scale(vertices: np.ndarray) -> float:
    """L = diagonal of the axis-aligned bounding box (the normalisation length)."""
    return float(np.linalg.norm(np.ptp(np.asarray(vertices, dtype=np.float64), axis=0)))


def triangle_scores(vertices: np.ndarray, faces: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Normalised curvature score per triangle and triangle areas, on the mesh as given.

    kappa = |H| * L at the (merged) vertices (0 below ``FLAT_KAPPA``), score = mean over the
    triangle's vertices.
    Returns (scores (F,), areas (F,)), aligned with ``faces``.
    """
    mv, mf = merge_vertices(vertices, faces)
    kappa = mean_curvature(mv, mf) * scene_scale(mv)
    kappa[kappa < FLAT_KAPPA] = 0.0
    return kappa[mf].mean(axis=1), triangle_areas(mv, mf)


def weighted_percentile(values: np.ndarray, weights: np.ndarray, percent: float) -> float:
    """Smallest value v such that the weights of values <= v reach ``percent``% of the total."""
    order = np.argsort(values, kind="stable")
    cw = np.cumsum(np.asarray(weights, dtype=np.float64)[order])
    if cw[-1] <= 0:
        raise ValueError("total weight is zero")
    pos = int(np.searchsorted(cw, percent / 100.0 * cw[-1], side="left"))
    return float(np.asarray(values)[order][min(pos, len(order) - 1)])


def fit_thresholds(scores: Sequence[np.ndarray], areas: Sequence[np.ndarray], planar_percent: float = 75.0,
                   high_percent: float = 10.0) -> Dict[str, float]:
    """Thresholds on the pooled, area-weighted triangle scores of all scenes.

    Returns ``{"planar_max": t_planar, "high_frequency_min": t_high}``: planar = score <= t_planar
    (lowest ``planar_percent``% of area), high-frequency = score > t_high (top ``high_percent``%).
    """
    if not 0 < planar_percent < 100 or not 0 < high_percent < 100 or planar_percent + high_percent > 100:
        raise ValueError(f"need 0 < planar, 0 < high and planar + high <= 100 (got {planar_percent}, {high_percent})")
    s = np.concatenate([np.asarray(x, dtype=np.float64) for x in scores])
    a = np.concatenate([np.asarray(x, dtype=np.float64) for x in areas])
    t_planar = weighted_percentile(s, a, planar_percent)
    t_high = weighted_percentile(s, a, 100.0 - high_percent)
    return {"planar_max": t_planar, "high_frequency_min": max(t_high, t_planar)}


def label_triangles(scores: np.ndarray, thresholds: Dict[str, float]) -> np.ndarray:
    """(F,) int8 labels: 0 planar (score <= planar_max), 2 high-frequency (> high_frequency_min), 1 otherwise."""
    labels = np.full(len(scores), TRANSITIONAL, dtype=np.int8)
    labels[scores <= thresholds["planar_max"]] = PLANAR
    labels[scores > thresholds["high_frequency_min"]] = HIGH_FREQUENCY
    return labels


def area_fractions(labels: np.ndarray, areas: np.ndarray) -> Dict[str, float]:
    """Share of the total area per region name."""
    total = float(np.sum(areas))
    return {name: float(np.sum(areas[labels == r]) / total) if total > 0 else 0.0
            for r, name in enumerate(REGION_NAMES)}


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points (N,3) on triangles (a, b, c) (each (N,3)) to points p (N,3) (Voronoi-region test)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.sum(ab * ap, 1), np.sum(ac * ap, 1)
    bp = p - b
    d3, d4 = np.sum(ab * bp, 1), np.sum(ac * bp, 1)
    cp = p - c
    d5, d6 = np.sum(ab * cp, 1), np.sum(ac * cp, 1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
    out = a + ab * v[:, None] + ac * w[:, None]  # interior
    # edges (evaluated in reverse priority so vertex regions win)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        out[m] = (b + (c - b) * t_bc[:, None])[m]
        t_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = (a + ac * t_ac[:, None])[m]
        t_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = (a + ab * t_ab[:, None])[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    bad = ~np.all(np.isfinite(out), axis=1)  # degenerate triangles: nearest vertex
    if bad.any():
        cands = np.stack([a[bad], b[bad], c[bad]], 1)
        k = np.argmin(np.linalg.norm(cands - p[bad, None], axis=2), axis=1)
        out[bad] = cands[np.arange(len(k)), k]
    return out


def nearest_triangles(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, k_vertices: int = 3,
                      k_centroids: int = 3, chunk: int = 20_000) -> Tuple[np.ndarray, np.ndarray]:
    """Index (N,) of each point's nearest triangle and the distance (N,) to it.

    Candidates: the triangles incident to the point's ``k_vertices`` nearest vertices and the
    triangles of the ``k_centroids`` nearest *proxy points* (the centroids, plus a barycentric
    grid of points with spacing ~ the median edge on every triangle longer than twice the
    median edge, so long slivers are found too); the exact point-triangle distance decides
    among them.
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    nf, nv = len(faces), len(vertices)
    # vertex -> incident faces (CSR), capped at the 12 first per vertex
    order = np.argsort(faces.reshape(-1), kind="stable")
    vert_of = faces.reshape(-1)[order]
    face_of = order // 3
    starts = np.searchsorted(vert_of, np.arange(nv + 1))
    cap = 12
    inc = np.full((nv, cap), -1, dtype=np.int64)
    deg = np.minimum(np.diff(starts), cap)
    rows = np.repeat(np.arange(nv), deg)
    cols = np.arange(len(rows)) - np.repeat(np.cumsum(deg) - deg, deg)
    inc[rows, cols] = face_of[np.repeat(starts[:-1], deg) + cols]
    vtree = cKDTree(vertices)
    proxy_pts, proxy_face = _proxy_points(vertices, faces)
    ctree = cKDTree(proxy_pts)
    best = np.zeros(len(points), dtype=np.int64)
    best_d = np.zeros(len(points))
    kv, kc = min(k_vertices, nv), min(k_centroids, len(proxy_pts))
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk]
        _, vi = vtree.query(p, k=kv, workers=-1)
        _, ci = ctree.query(p, k=kc, workers=-1)
        cand = np.concatenate([inc[vi.reshape(len(p), -1)].reshape(len(p), -1),
                               proxy_face[ci.reshape(len(p), -1)]], axis=1)
        valid = cand >= 0
        cand_safe = np.where(valid, cand, cand.max(axis=1, keepdims=True).clip(0))
        m = cand_safe.shape[1]
        pr = np.repeat(p, m, axis=0)
        tri = vertices[faces[cand_safe.reshape(-1)]]
        q = closest_point_on_triangles(pr, tri[:, 0], tri[:, 1], tri[:, 2])
        d = np.linalg.norm(q - pr, axis=1).reshape(len(p), m)
        d[~valid] = np.inf
        j = np.argmin(d, axis=1)
        best[s:s + chunk] = cand_safe[np.arange(len(p)), j]
        best_d[s:s + chunk] = d[np.arange(len(p)), j]
    return best, best_d


def _proxy_points(vertices: np.ndarray, faces: np.ndarray, budget: int = 2_000_000) -> Tuple[np.ndarray, np.ndarray]:
    """Centroids of all faces plus barycentric grids on faces longer than twice the median edge."""
    tri = vertices[faces]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    pts, owner = [tri.mean(axis=1)], [np.arange(len(faces))]
    ref = float(np.median(edges)) if len(edges) else 0.0
    long_faces = np.nonzero(edges > 2 * ref)[0] if ref > 0 else np.zeros(0, dtype=np.int64)
    if len(long_faces):
        m = np.ceil(edges[long_faces] / ref).astype(np.int64)
        total = ((m + 1) * (m + 2) // 2).sum()
        if total > budget:
            m = np.maximum(1, (m * np.sqrt(budget / total)).astype(np.int64))
        for mi in np.unique(m):
            sel = long_faces[m == mi]
            g = np.arange(mi + 1)
            ii, jj = np.meshgrid(g, g, indexing="ij")
            keep = ii + jj <= mi
            u, v = ii[keep] / mi, jj[keep] / mi
            t = tri[sel]
            grid = t[:, None, 0] + u[None, :, None] * (t[:, None, 1] - t[:, None, 0]) + \
                v[None, :, None] * (t[:, None, 2] - t[:, None, 0])
            pts.append(grid.reshape(-1, 3))
            owner.append(np.repeat(sel, len(u)))
    return np.concatenate(pts), np.concatenate(owner)


def region_metrics(d_pred: np.ndarray, d_gt: np.ndarray, pred_labels: np.ndarray, gt_labels: np.ndarray,
                   fractions: Dict[str, float], threshold: float = 0.05,
                   names: Sequence[str] = REGION_NAMES) -> Dict[str, Dict]:
    """Per-region Acc, Comp, Prec, Recall, F-score (definitions in the module docstring).

    Args:
        d_pred (N,), d_gt (M,): nearest distances pred -> GT and GT -> pred (global, not per region).
        pred_labels (N,): region of each predicted point's nearest GT triangle.
        gt_labels (M,): region of each GT evaluation point.
        fractions: GT area share per region name.
        names: the region names, label r = names[r] (default: the curvature regions; ``casa eval --parts``
            passes ("other", "thin")).
    A region without predicted points has Acc = Prec = None and F = 0; without GT points,
    Comp = Recall = None and F = None.
    """
    out = {}
    for r, name in enumerate(names):
        mp, mg = pred_labels == r, gt_labels == r
        acc = float(np.mean(d_pred[mp])) if mp.any() else None
        prec = float(np.mean(d_pred[mp] < threshold)) if mp.any() else None
        comp = float(np.mean(d_gt[mg])) if mg.any() else None
        recall = float(np.mean(d_gt[mg] < threshold)) if mg.any() else None
        if recall is None:
            f = None
        else:
            p = prec or 0.0
            f = 2 * p * recall / (p + recall) if p + recall > 0 else 0.0
        out[name] = {"acc": acc, "comp": comp, "prec": prec, "recall": recall, "fscore": f,
                     "area_fraction": fractions.get(name, 0.0), "num_pred_points": int(mp.sum()),
                     "num_gt_points": int(mg.sum())}
    return out
