"""Simulated AngMF concentration kappa for ``casa synth`` (a SIMULATION, not AngMF).

SAUA's semantic uncertainty is U_sem = exp(-kappa / kappa_0), and how well SAUA can work depends on how
well kappa ranks the pixels whose monocular prior is wrong. A real estimator (AngMF, Bae et al. 2021)
sees only the image, so its kappa can only follow what the image shows. Two simulations:

``visible`` (the default): kappa from what an estimator can see, never from the prior's realised error.
Per pixel, with the resolution factor ``r = W / 160`` (lengths below are quoted at 160 px width),
every feature in [0, 1]:

* ``f_edge  = exp(-dist / (edge_radius_px r))``, ``dist`` the pixel distance to the nearest depth
  discontinuity (relative jump > 4 %) or crease (> 15 deg) of the imaged surface: object outlines and
  corners, which the image shows;
* ``f_thin  = clip((thin_max_px r - width) / ((thin_max_px - thin_min_px) r), 0, 1)``, ``width`` the
  image-space width of the surface the pixel shows (twice the largest distance to the outline of its
  object's image region within ``thin_max_px r``): thin in image space, whatever its size in metres;
* ``f_tex   = exp(-std_L / texture_std)``, ``std_L`` the standard deviation of the image luminance in a
  ``texture_window_px r`` box: weak texture;
* ``f_graze = (1 - |cos theta|)^2``, theta the angle between the viewing ray and the surface normal;
* ``f_far   = clip((z - far_start_m) / far_span_m, 0, 1)`` of the metric z-depth.

``log kappa = log kappa_top - sum_k w_k f_k + sigma_smooth g(u, v) + sigma_pixel e(u, v)``, with ``g`` a
smooth standard-normal field (bicubic upsampling of a ``noise_grid`` grid) and ``e ~ N(0, 1)`` per
pixel, clipped to ``[kappa_min, kappa_max]``. The level ``--kappa-quality`` sets the two noise scales:
``published`` (ROC AUC of U_sem for the wrong-prior pixels ~0.75: no ROC AUC or AUSE for this use is
published for AngMF that we could find, so 0.75 is an assumed figure for a published
uncertainty-aware normal estimator) and ``strong`` (~0.85). The AUC actually reached is measured on
every dataset and written to ``meta_data.json`` (``casa_synth.kappa``).

``oracle`` (the model of datasets written before the ``visible`` model existed; ``--kappa-model
oracle``): ``kappa = clip(2 / max(e, 0.02) exp(0.25 z) m_edge, 1.01, 100)`` from the prior's REALISED
angular error ``e`` (rad), so U_sem knows the answer (its AUC for wrong priors is ~0.95 by
construction); ``m_edge = 0.3 + 0.7 min(dist / (3 r), 1)``.

All draws come from the view's own RNG stream; the priors themselves do not depend on the kappa model,
so datasets of one seed that differ in their kappa model hold the same images and priors.
"""

from __future__ import annotations

import math
from typing import Dict, Tuple

import numpy as np

from .noise import smooth_field

#: the kappa simulations (the first is the default)
KAPPA_MODELS: Tuple[str, ...] = ("visible", "oracle")
#: the quality levels of the visible model (the first is the default)
KAPPA_QUALITIES: Tuple[str, ...] = ("published", "strong")

#: the visible model's parameters, quoted at 160 px image width (see the module docstring)
VISIBLE_PARAMS: Dict[str, float] = {
    "kappa_top": 60.0,
    "edge_radius_px": 2.0,
    "thin_min_px": 2.0,
    "thin_max_px": 8.0,
    "texture_window_px": 5.0,
    "texture_std": 0.03,
    "far_start_m": 1.5,
    "far_span_m": 4.0,
    "w_edge": 2.5,
    "w_thin": 2.5,
    "w_texture": 0.5,
    "w_grazing": 1.5,
    "w_far": 0.5,
    "noise_grid_rows": 6,
    "noise_grid_cols": 8,
    "kappa_min": 1.01,
    "kappa_max": 100.0,
}
#: noise scales per quality level (log-kappa units)
QUALITY_NOISE: Dict[str, Dict[str, float]] = {
    "published": {"sigma_smooth": 1.4, "sigma_pixel": 1.4},
    "strong": {"sigma_smooth": 0.8, "sigma_pixel": 0.8},
}

#: the oracle model's parameters (the model of the datasets written before ``visible``)
ORACLE_PARAMS: Dict[str, float] = {
    "kappa_numerator": 2.0,
    "kappa_min_error_rad": 0.02,
    "kappa_lognormal_sigma": 0.25,
    "kappa_edge_floor": 0.3,
    "kappa_edge_radius_px": 3.0,
    "kappa_min": 1.01,
    "kappa_max": 100.0,
}


def describe(model: str, quality: str) -> Dict:
    """The kappa model as written to ``meta_data.json`` (``casa_synth.kappa``), before its measured quality."""
    if model == "oracle":
        return {"model": "oracle", "quality": None, "parameters": dict(ORACLE_PARAMS),
                "description": "ORACLE simulation of AngMF's kappa: 2/max(e,0.02) for the prior's realised angular "
                               "error e (rad), times log-normal noise (sigma 0.25), times 0.3..1 near GT depth/normal "
                               "edges, clipped to [1.01,100]. U_sem knows where the prior is wrong by construction."}
    check(model, quality)
    return {"model": "visible", "quality": quality, "parameters": {**VISIBLE_PARAMS, **QUALITY_NOISE[quality]},
            "description": "SIMULATED AngMF-like kappa from what an estimator can see (never the prior's realised "
                           "error): log kappa = log 60 - 2.5 f_edge - 2.5 f_thin - 0.5 f_texture - 1.5 f_grazing "
                           "- 0.5 f_far + smooth and per-pixel Gaussian noise (level '" + quality + "'), clipped to "
                           "[1.01, 100]; f_edge near depth/normal discontinuities, f_thin where the imaged surface "
                           "is under 2-8 px wide, f_texture where the luminance is flat, f_grazing at grazing "
                           "angles, f_far with distance."}


def check(model: str, quality: str) -> None:
    if model not in KAPPA_MODELS:
        raise ValueError(f"unknown kappa model {model!r}; choose one of {', '.join(KAPPA_MODELS)}")
    if model == "visible" and quality not in KAPPA_QUALITIES:
        raise ValueError(f"unknown kappa quality {quality!r}; choose one of {', '.join(KAPPA_QUALITIES)}")


def oracle_kappa(angular_error: np.ndarray, edge_dist: np.ndarray, res: float, rng: np.random.Generator) -> np.ndarray:
    """The oracle model (see the module docstring): (H, W) kappa from the realised angular error (rad)."""
    p = ORACLE_PARAMS
    edge_factor = p["kappa_edge_floor"] + (1.0 - p["kappa_edge_floor"]) * np.clip(
        edge_dist / (p["kappa_edge_radius_px"] * res), 0.0, 1.0)
    kappa = p["kappa_numerator"] / np.maximum(angular_error, p["kappa_min_error_rad"])
    kappa = kappa * np.exp(rng.normal(0.0, p["kappa_lognormal_sigma"], angular_error.shape)) * edge_factor
    return np.clip(kappa, p["kappa_min"], p["kappa_max"])


def image_width_px(ids: np.ndarray, reach: float) -> np.ndarray:
    """(H, W) image-space width of the region of equal ``ids`` each pixel lies in: twice the largest
    distance to the region's outline found within ``reach`` px of the pixel (capped at 2 reach)."""
    import cv2

    width = np.full(ids.shape, 2.0 * reach)
    k = max(1, int(math.ceil(reach)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
    for value in np.unique(ids):
        region = ids == value
        # distance of each region pixel to the nearest pixel outside it (the image border counts as outside:
        # a surface cut by the border is not known to be wider than what is seen)
        padded = np.pad(region, 1, constant_values=False).astype(np.uint8)
        inside = cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, 1:-1]
        local_max = cv2.dilate(np.where(region, inside, 0.0).astype(np.float32), kernel)
        width[region] = np.minimum(2.0 * local_max[region], 2.0 * reach)
    return width


def visible_features(rgb: np.ndarray, ids: np.ndarray, depth_m: np.ndarray, cos_view: np.ndarray,
                     edge_dist: np.ndarray, res: float) -> Dict[str, np.ndarray]:
    """The visible model's features (H, W) in [0, 1]: ``edge``, ``thin``, ``texture``, ``grazing``, ``far``.

    Args:
        rgb: (H, W, 3) image in [0, 1]; ids: (H, W) object id the pixel shows; depth_m: (H, W) metric
        z-depth; cos_view: (H, W) |cos| of the angle between the ray and the surface normal; edge_dist:
        (H, W) pixel distance to the nearest depth/normal discontinuity; res: W / 160.
    """
    import cv2

    p = VISIBLE_PARAMS
    lum = (0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]).astype(np.float64)
    win = max(3, int(round(p["texture_window_px"] * res)) | 1)
    mean = cv2.blur(lum, (win, win), borderType=cv2.BORDER_REFLECT_101)
    mean_sq = cv2.blur(lum * lum, (win, win), borderType=cv2.BORDER_REFLECT_101)
    std = np.sqrt(np.maximum(mean_sq - mean * mean, 0.0))
    width = image_width_px(ids, p["thin_max_px"] * res)
    thin_lo, thin_hi = p["thin_min_px"] * res, p["thin_max_px"] * res
    return {
        "edge": np.exp(-edge_dist / (p["edge_radius_px"] * res)),
        "thin": np.clip((thin_hi - width) / (thin_hi - thin_lo), 0.0, 1.0),
        "texture": np.exp(-std / p["texture_std"]),
        "grazing": (1.0 - np.clip(cos_view, 0.0, 1.0)) ** 2,
        "far": np.clip((depth_m - p["far_start_m"]) / p["far_span_m"], 0.0, 1.0),
    }


def visible_kappa(features: Dict[str, np.ndarray], quality: str, rng: np.random.Generator) -> np.ndarray:
    """The visible model (see the module docstring): (H, W) kappa from :func:`visible_features`."""
    check("visible", quality)
    p, noise = VISIBLE_PARAMS, QUALITY_NOISE[quality]
    h, w = features["edge"].shape
    log_kappa = np.full((h, w), math.log(p["kappa_top"]))
    for name, weight in (("edge", "w_edge"), ("thin", "w_thin"), ("texture", "w_texture"),
                         ("grazing", "w_grazing"), ("far", "w_far")):
        log_kappa -= p[weight] * features[name]
    smooth = smooth_field(rng, h, w, int(p["noise_grid_rows"]), int(p["noise_grid_cols"]), unit="std")[0]
    log_kappa += noise["sigma_smooth"] * smooth + noise["sigma_pixel"] * rng.normal(0.0, 1.0, (h, w))
    return np.clip(np.exp(log_kappa), p["kappa_min"], p["kappa_max"])


def quality_record(kappa: np.ndarray, wrong: np.ndarray, angular_error: np.ndarray) -> Dict[str, float]:
    """How well U_sem (any decreasing function of kappa) detects the realised wrong-prior pixels, over all
    pixels given: ROC AUC, and Spearman's rank correlation with the wrong-prior mask and with the prior's
    angular error."""
    from casa_plugin.core.detection import rank_correlation, roc_auc

    score = -np.asarray(kappa, dtype=np.float64).ravel()  # U_sem = exp(-kappa / kappa_0) ranks as -kappa

    def defined(value: float):
        return None if not math.isfinite(value) else value  # e.g. no wrong-prior pixel at all

    return {"u_sem_roc_auc_wrong_prior": defined(roc_auc(score, wrong.ravel())),
            "u_sem_rank_correlation_wrong_prior": defined(rank_correlation(score, wrong.ravel().astype(np.float64))),
            "u_sem_rank_correlation_angular_error": defined(rank_correlation(score, angular_error.ravel())),
            "pixels": int(score.size), "wrong_prior_share": float(np.mean(wrong))}
