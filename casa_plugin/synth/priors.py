"""Simulated monocular priors for ``casa synth``: an Omnidata-like error model.

The model below is a SIMULATION. It imitates the typical failure modes of monocular
depth/normal estimators such as Omnidata (over-smoothing across edges, missing thin
structures, low-frequency bias, unknown per-image scale and shift) and a simulated
per-pixel normal concentration standing in for AngMF's kappa. It does not run Omnidata
or AngMF. The same text and all parameters are written to ``meta_data.json`` under
``casa_synth/error_model``.

Notation: H x W image, pixel centre (u, v) = (j + 0.5, i + 0.5); ``s`` the normalisation
scale; ``r = W / 160`` the resolution factor (parameters below are quoted at 160 px
width and scaled by ``r``); all random draws come from the view's own
``numpy.random.default_rng([seed, stream, view])`` stream.

1. Prior scene. Copy the GT scene; for each ``thin`` primitive, with probability
   ``p_remove = 0.5``, remove a contiguous part of fraction ``f ~ U(0.3, 1.0)`` of its
   length (long axis of a box, z for a cylinder), starting at fraction ``a ~ U(0, 1-f)``;
   the remaining 0, 1 or 2 pieces stay. Drawn independently per view, like an estimator
   that misses thin parts image by image. Render its centre-ray z-depth ``d_p`` (metric)
   and world normals ``n_p``.
2. Depth prior (H, W) float32:
   ``d_mono = alpha_i * (G_sd * (s d_p)) * (1 + a f_i(u, v)) + beta_i`` with ``G_sd`` a
   Gaussian blur of ``sigma_d = 1.5 r`` px (over-smooths depth edges), ``f_i`` a smooth
   random field in [-1, 1] (bicubic upsampling of a 3 x 4 grid of U(-1, 1), divided by
   its max |.|), ``a = 0.04``, ``alpha_i ~ U(0.3, 0.6)``, ``beta_i ~ U(0.01, 0.05)``
   (affine-invariant like Omnidata: values of order 0.05 .. 1, never exactly metric).
3. Normal prior (3, H, W) float32 in [0, 1]: camera-frame normals ``n_c = R^T n_p``
   (OpenCV axes), Gaussian-blurred per channel (``sigma_n = 1.5 r`` px) and renormalised,
   then rotated by a tangent perturbation ``delta = g_i(u, v) + e(u, v)`` projected on the
   tangent plane, ``n <- normalise(n + delta_t)``: ``g_i`` a smooth random 3-vector field
   (per-component std ``2 deg / sqrt 2``, i.e. ~2 deg RMS angle) and ``e`` per-pixel
   Gaussian noise (~1 deg RMS). Finally made to face the camera (``n . ray < 0``) and
   stored as ``(n + 1) / 2``.
4. Prior error mask (H, W) uint8 (1 = the prior is wrong): angle between the normal prior
   and the GT camera normal > 20 deg, OR relative depth error
   ``|sigma_i d_mono + tau_i - s d| / (s d) > 5 %`` after a per-image affine fit
   ``s d ~ sigma_i d_mono + tau_i`` (MonoSDF's scale-and-shift alignment direction), by
   trimmed least squares on the relative residual (weights ``1 / (s d)``; 5 rounds, each
   refitted on the pixels with relative error <= max(5 %, median)); OR the GT pixel shows
   a thin primitive that is missing in the prior scene.
5. Simulated kappa (H, W) float32, AngMF's concentration: :mod:`casa_plugin.synth.kappa` (the
   ``visible`` model from what the image shows, or the ``oracle`` model from the realised error),
   recorded under ``casa_synth/kappa``.

A preset may override any parameter below (``PRESET_ERROR_MODELS``): e.g. a strong global
low-frequency bias against errors local to edges and thin parts.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from casa_plugin.core.scale_shift import affine_fit

from . import kappa as kappa_sim
from .noise import smooth_field
from .cameras import Camera
from .scene import Primitive

#: parameters of the error model (quoted at 160 px image width; see the module docstring)
ERROR_MODEL_PARAMS: Dict[str, float] = {
    "thin_remove_probability": 0.5,
    "thin_remove_fraction_min": 0.3,
    "thin_remove_fraction_max": 1.0,
    "reference_width_px": 160.0,
    "depth_blur_sigma_px": 1.5,
    "depth_distortion_amplitude": 0.04,
    "distortion_grid_rows": 3,
    "distortion_grid_cols": 4,
    "depth_alpha_min": 0.3,
    "depth_alpha_max": 0.6,
    "depth_beta_min": 0.01,
    "depth_beta_max": 0.05,
    "normal_blur_sigma_px": 1.5,
    "normal_smooth_noise_deg": 2.0,
    "normal_pixel_noise_deg": 1.0,
    "mask_normal_error_deg": 20.0,
    "mask_relative_depth_error": 0.05,
    "edge_relative_depth_jump": 0.04,
    "edge_normal_jump_deg": 15.0,
}

def error_model_params(overrides: Optional[Dict[str, float]] = None) -> Dict[str, float]:
    """The error model's parameters: :data:`ERROR_MODEL_PARAMS` with a preset's ``overrides``."""
    unknown = sorted(set(overrides or {}) - set(ERROR_MODEL_PARAMS))
    if unknown:
        raise ValueError(f"unknown error-model parameters {unknown}; known: {sorted(ERROR_MODEL_PARAMS)}")
    return {**ERROR_MODEL_PARAMS, **(overrides or {})}


def error_model_description(p: Dict[str, float]) -> str:
    """The error model in words, with the numbers of ``p``."""
    return (
        "SIMULATED monocular priors imitating Omnidata-like estimators (not Omnidata, not AngMF). "
        f"Per view, a prior scene drops a random contiguous {100 * p['thin_remove_fraction_min']:.0f}-"
        f"{100 * p['thin_remove_fraction_max']:.0f}% of the length of each thin primitive with probability "
        f"{p['thin_remove_probability']:g}. Depth prior: the prior scene's normalised z-depth, Gaussian-blurred "
        f"(sigma {p['depth_blur_sigma_px']:g} px at 160 px width, scaled with width) so that it is over-smoothed "
        f"across depth edges, times (1 + {p['depth_distortion_amplitude']:g} f(u,v)) with f a smooth random field in "
        f"[-1,1] ({p['distortion_grid_rows']:g} x {p['distortion_grid_cols']:g} grid), then a per-image affine map "
        f"alpha*d + beta (alpha ~ U({p['depth_alpha_min']:g},{p['depth_alpha_max']:g}), beta ~ "
        f"U({p['depth_beta_min']:g},{p['depth_beta_max']:g})). Normal prior: the prior scene's normals in the OpenCV "
        f"camera frame, blurred per channel (sigma {p['normal_blur_sigma_px']:g} px) and renormalised, rotated by a "
        f"smooth ~{p['normal_smooth_noise_deg']:g} deg field plus ~{p['normal_pixel_noise_deg']:g} deg per-pixel "
        "noise, facing the camera, stored as (n+1)/2. Prior error mask: normal error > "
        f"{p['mask_normal_error_deg']:g} deg, or relative depth error > {100 * p['mask_relative_depth_error']:g}% "
        "after a per-image robust (trimmed, relative) least-squares scale-and-shift alignment of the prior to the GT "
        "depth, or a missing thin structure. Kappa: see casa_synth.kappa."
    )


def error_model_record(params: Optional[Dict[str, float]] = None) -> Dict:
    """The error model as written to ``meta_data.json`` (``casa_synth/error_model``)."""
    p = error_model_params() if params is None else params
    return {"description": error_model_description(p), "parameters": dict(p)}


# ---------------------------------------------------------------------- prior scene
def prior_scene(prims: Sequence[Primitive], rng: np.random.Generator,
                params: Optional[Dict[str, float]] = None) -> Tuple[List[Primitive], List[Dict]]:
    """Damage thin primitives (step 1 of the model; ``params``: :func:`error_model_params`).

    Returns the prior-scene primitives (``parent`` = GT id) and the list of edits
    ``{primitive_id, name, removed_fraction [a, b], removed_aabb [[min], [max]] (metric)}``.
    """
    p = ERROR_MODEL_PARAMS if params is None else params
    out: List[Primitive] = []
    edits: List[Dict] = []
    for pid, prim in enumerate(prims):
        if prim.kind != "thin":
            out.append(dataclasses.replace(prim, parent=pid))
            continue
        # always draw all three numbers so the stream does not depend on the outcome
        u, f, a01 = rng.uniform(), rng.uniform(p["thin_remove_fraction_min"], p["thin_remove_fraction_max"]), rng.uniform()
        if u >= p["thin_remove_probability"]:
            out.append(dataclasses.replace(prim, parent=pid))
            continue
        a = a01 * (1.0 - f)
        b = a + f
        if a > 1e-3:
            out.append(prim.cut(0.0, a, "#lo", pid))
        if b < 1.0 - 1e-3:
            out.append(prim.cut(b, 1.0, "#hi", pid))
        edits.append({
            "primitive_id": pid,
            "name": prim.name,
            "removed_fraction": [float(a), float(b)],
            "removed_aabb": prim.piece_aabb(a, b).tolist(),
        })
    return out, edits


# ------------------------------------------------------------------------- helpers
def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    import cv2

    if sigma <= 0:
        return img.copy()
    return cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT_101)


def camera_ray_dirs(cam: Camera) -> np.ndarray:
    """Unit camera-frame ray directions (H, W, 3) of the pixel centres."""
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    d = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def face_camera(n: np.ndarray, rays: np.ndarray, min_cos: float = 0.01) -> np.ndarray:
    """Make unit normals (H, W, 3) satisfy ``n . ray <= -min_cos`` (minimal change)."""
    dot = np.einsum("ijk,ijk->ij", n, rays)
    bad = dot > -min_cos
    if np.any(bad):
        n = n.copy()
        n[bad] -= (dot[bad] + min_cos)[:, None] * rays[bad]
        n[bad] /= np.linalg.norm(n[bad], axis=-1, keepdims=True)
    return n


def edge_distance(depth: np.ndarray, normal: np.ndarray, rel_jump: float, normal_jump_deg: float) -> np.ndarray:
    """Pixel distance (H, W) to the nearest depth/normal discontinuity of the GT."""
    import cv2

    edge = np.zeros(depth.shape, dtype=bool)
    cos_t = math.cos(math.radians(normal_jump_deg))
    for axis in (0, 1):
        d0 = np.take(depth, range(depth.shape[axis] - 1), axis=axis)
        d1 = np.take(depth, range(1, depth.shape[axis]), axis=axis)
        n0 = np.take(normal, range(normal.shape[axis] - 1), axis=axis)
        n1 = np.take(normal, range(1, normal.shape[axis]), axis=axis)
        jump = (np.abs(d1 - d0) > rel_jump * np.minimum(d0, d1)) | (np.sum(n0 * n1, axis=-1) < cos_t)
        if axis == 0:
            edge[:-1] |= jump
            edge[1:] |= jump
        else:
            edge[:, :-1] |= jump
            edge[:, 1:] |= jump
    if not np.any(edge):
        return np.full(depth.shape, np.inf)
    return cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float64)


def robust_scale_shift(d_mono: np.ndarray, d_gt: np.ndarray, threshold: float, iterations: int = 5):
    """Align a prior to the GT as MonoSDF aligns it to rendered depth: ``d_gt ~ fs d_mono + ft``.

    Least squares on the RELATIVE residual (weights ``1 / d_gt``, the quantity the mask
    thresholds), trimmed so that gross errors (a missing pole right in front of the
    camera) cannot drag the fit: each iteration refits on the pixels whose relative
    error is below ``max(threshold, median)``, so at least half of the image is used.
    Returns fs, ft and the relative error map ``|fs d_mono + ft - d_gt| / d_gt`` (H, W).
    """
    x, y = d_mono.ravel(), d_gt.ravel()
    sel = np.ones(x.shape, dtype=bool)
    for _ in range(iterations):
        fs, ft = affine_fit(x[sel], y[sel], 1.0 / y[sel])
        rel = np.abs(fs * x + ft - y) / y
        sel = rel <= max(threshold, float(np.median(rel)))
    return fs, ft, rel.reshape(d_gt.shape)


# -------------------------------------------------------------------------- priors
def make_priors(gt: Dict[str, np.ndarray], prior: Dict[str, np.ndarray], prior_parent_ids: np.ndarray,
                thin_ids: np.ndarray, cam: Camera, scale: float, rng: np.random.Generator,
                kappa_model: str = "visible", kappa_quality: str = "published",
                rng_kappa: Optional[np.random.Generator] = None, rgb: Optional[np.ndarray] = None,
                params: Optional[Dict[str, float]] = None) -> Dict:
    """Steps 2-5 of the error model for one view.

    Args:
        gt: GT render (``depth`` (H, W) metric, ``normal`` (H, W, 3) world, ``ids`` (H, W)).
        prior: prior-scene render, same keys (ids index the prior-scene primitives).
        prior_parent_ids: (P,) GT id of each prior-scene primitive.
        thin_ids: (N_prims,) bool, which GT primitives are thin.
        cam: the view's camera (R is the same in metric and normalised frames).
        scale: normalisation scale s.
        rng: this view's prior RNG stream (continued from :func:`prior_scene`).
        kappa_model, kappa_quality: the kappa simulation (:mod:`casa_plugin.synth.kappa`).
        rng_kappa: the view's kappa RNG stream (the visible model); rgb: (H, W, 3) the view's image in [0, 1].
        params: the error model's parameters (:func:`error_model_params`; default: :data:`ERROR_MODEL_PARAMS`).
    Returns:
        dict with ``mono_depth`` (H, W) float32, ``mono_normal`` (3, H, W) float32 in [0, 1],
        ``prior_error`` (H, W) uint8, ``kappa`` (H, W) float32, ``angular_error`` (H, W) float32 (rad, the
        normal prior's realised error; not written) and ``info`` (JSON-ready).
    """
    p = ERROR_MODEL_PARAMS if params is None else params
    h, w = gt["depth"].shape
    res = w / p["reference_width_px"]
    rays = camera_ray_dirs(cam)

    # --- depth prior
    d_gt = gt["depth"] * scale
    d_prior = prior["depth"] * scale
    d_blur = _blur(d_prior, p["depth_blur_sigma_px"] * res)
    field = smooth_field(rng, h, w, int(p["distortion_grid_rows"]), int(p["distortion_grid_cols"]))[0]
    alpha = rng.uniform(p["depth_alpha_min"], p["depth_alpha_max"])
    beta = rng.uniform(p["depth_beta_min"], p["depth_beta_max"])
    d_mono = alpha * d_blur * (1.0 + p["depth_distortion_amplitude"] * field) + beta

    # --- normal prior (camera frame: n_c = R^T n_w, i.e. n_w @ R for row vectors)
    n_gt_cam = gt["normal"] @ cam.R
    n_pr = prior["normal"] @ cam.R
    sig_n = p["normal_blur_sigma_px"] * res
    n_pr = np.stack([_blur(n_pr[..., c], sig_n) for c in range(3)], axis=-1)
    norm = np.linalg.norm(n_pr, axis=-1, keepdims=True)
    # blurring two opposite-facing neighbours could cancel; fall back to the unblurred normal there
    n_pr = np.where(norm > 1e-6, n_pr / np.maximum(norm, 1e-12), prior["normal"] @ cam.R)
    smooth = smooth_field(rng, h, w, 3, 4, channels=3, unit="std").transpose(1, 2, 0)
    delta = smooth * (math.radians(p["normal_smooth_noise_deg"]) / math.sqrt(2.0))
    delta = delta + rng.normal(0.0, math.radians(p["normal_pixel_noise_deg"]) / math.sqrt(2.0), (h, w, 3))
    delta -= np.sum(delta * n_pr, axis=-1, keepdims=True) * n_pr  # tangent part only
    n_pr = n_pr + delta
    n_pr /= np.linalg.norm(n_pr, axis=-1, keepdims=True)
    n_pr = face_camera(n_pr, rays)
    n_gt_cam = face_camera(n_gt_cam, rays, min_cos=0.0)

    # --- error mask
    ang_err = np.arccos(np.clip(np.sum(n_pr * n_gt_cam, axis=-1), -1.0, 1.0))
    fs, ft, rel = robust_scale_shift(d_mono, d_gt, p["mask_relative_depth_error"])
    gt_ids = gt["ids"]
    prior_parent = prior_parent_ids[prior["ids"]]
    thin_missing = thin_ids[gt_ids] & (prior_parent != gt_ids)
    wrong = (ang_err > math.radians(p["mask_normal_error_deg"])) | (rel > p["mask_relative_depth_error"]) | thin_missing

    # --- simulated kappa (casa_plugin.synth.kappa): drawn after every prior draw, so the priors do not
    # depend on the kappa model
    dist = edge_distance(d_gt, n_gt_cam, p["edge_relative_depth_jump"], p["edge_normal_jump_deg"])
    if kappa_model == "oracle":
        kappa = kappa_sim.oracle_kappa(ang_err, dist, res, rng)
    else:
        if rgb is None or rng_kappa is None:
            raise ValueError("the visible kappa model needs the view's image (rgb) and its own RNG stream (rng_kappa)")
        cos_view = np.abs(np.einsum("ijk,ijk->ij", n_gt_cam, rays))
        features = kappa_sim.visible_features(rgb, gt["ids"], gt["depth"], cos_view, dist, res)
        kappa = kappa_sim.visible_kappa(features, kappa_quality, rng_kappa)

    return {
        "mono_depth": d_mono.astype(np.float32),
        "mono_normal": ((n_pr.transpose(2, 0, 1) + 1.0) * 0.5).astype(np.float32),
        "prior_error": wrong.astype(np.uint8),
        "kappa": kappa.astype(np.float32),
        "angular_error": ang_err.astype(np.float32),
        "info": {
            "depth_alpha": float(alpha),
            "depth_beta": float(beta),
            "fitted_scale": fs,
            "fitted_shift": ft,
            "prior_error_fraction": float(np.mean(wrong)),
            "thin_missing_pixels": int(np.count_nonzero(thin_missing)),
        },
    }
