"""How wrong a dataset's monocular depth prior is, and in what way: against its sensor depth.

Monocular depth is known only up to scale and shift, so each image's prior D_p is first aligned
to the sensor depth D_s by least squares over the pixels with a measurement (D_s > 0), as
MonoSDF aligns it to rendered depth, then refitted TRIM_ITERATIONS times on the pixels whose
|e| is within the (1 - TRIM) quantile, so that a few gross errors (a pole the prior misses,
right in front of the camera) cannot tilt the fit and pass for a global error:

    (a, b) = argmin sum_k (a D_p,k + b - D_s,k)^2,    e = a D_p + b - D_s   (metres, metric frame)

The residual e of each image is then split into a smooth part and a local part,

    e_low = the bivariate polynomial of total degree <= LOW_FREQUENCY_DEGREE in the pixel
            coordinates (u, v) that fits e best (least squares over the valid pixels),
    e_local = e - e_low,

and the dataset's **low-frequency share** is sum e_low^2 / sum e^2 over all valid pixels: near 1 for a
prior whose error is a smooth global bias (a tilted or bent room), near 0 for one whose error
sits at edges and thin parts. The per-scene study reads these numbers beside its results
(docs/results, section 4). Example, one image with D_s = (1, 2, 3, 5) and D_p = (0, 1, 2, 3), no
trimming: a = 1.3, b = 0.8, e = (-0.2, 0.1, 0.4, -0.3), median |e| = 0.25 m.

Without a depth sensor, the reference can be a reconstruction instead: the z-depth of a mesh in the
dataset's metric frame (``casa extract-mesh`` of a MonoSDF run) rendered into every view. That mesh
was trained with the prior and is pulled toward it, so it tends to under-read the largest errors, and
its own errors count too (on three simulated scenes it read the median within 0.5 cm and the p90
0.5-2.4 cm low; docs/results, section 4).
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from casa_plugin.core.scale_shift import affine_fit

#: total degree of the per-image polynomial that is counted as a smooth, global error
LOW_FREQUENCY_DEGREE = 3
#: share of the pixels (largest |e|) left out of each refit of the scale and shift, and the number of refits
TRIM = 0.2
TRIM_ITERATIONS = 3


@dataclass
class PriorDepthError:
    """Summary of one dataset's aligned prior-depth residual e (metres)."""

    images: int             # images with a prior and a sensor depth
    pixels: int             # valid pixels (D_s > 0) over those images
    median_m: float         # median |e|
    p90_m: float            # 90th percentile of |e|
    rms_m: float            # sqrt(mean e^2)
    low_frequency_rms_m: float
    local_rms_m: float
    low_frequency_share: float  # sum e_low^2 / sum e^2
    wrong_prior_share: Optional[float] = None  # simulated wrong-prior pixels, recorded by casa synth (else None)

    def as_dict(self) -> Dict[str, float]:
        """The numbers as a dict; ``wrong_prior_share`` only where the dataset records it."""
        out = asdict(self)
        if out["wrong_prior_share"] is None:
            del out["wrong_prior_share"]
        return out


def align_scale_shift(prior: np.ndarray, sensor: np.ndarray, trim: float = TRIM,
                      iterations: int = TRIM_ITERATIONS) -> np.ndarray:
    """Residual e = a prior + b - sensor of the least-squares (a, b) over the pixels with sensor > 0 (NaN
    elsewhere), refitted ``iterations`` times without the ``trim`` share of largest |e| (``trim`` 0: plain
    least squares). ValueError when fewer than two valid pixels or a constant prior leave (a, b) undefined."""
    prior = np.asarray(prior, dtype=np.float64)
    sensor = np.asarray(sensor, dtype=np.float64)
    valid = sensor > 0
    x, y = prior[valid], sensor[valid]
    if x.size < 2 or np.ptp(x) == 0:
        raise ValueError(f"{int(valid.sum())} pixels with sensor depth and a prior of range {np.ptp(x) if x.size else 0:g}: "
                         "scale and shift cannot be fitted")
    keep = np.ones(x.shape, dtype=bool)
    for step in range(1 + (iterations if trim > 0 else 0)):
        if step:
            keep = np.abs(e) <= np.quantile(np.abs(e), 1.0 - trim)
            if np.ptp(x[keep]) == 0:
                break
        a, b = affine_fit(x[keep], y[keep])
        e = a * x + b - y
    residual = np.full(prior.shape, np.nan)
    residual[valid] = e
    return residual


def low_frequency(residual: np.ndarray, degree: int = LOW_FREQUENCY_DEGREE) -> np.ndarray:
    """The smooth part of one image's ``residual`` (NaN = no value): the least-squares bivariate polynomial of
    total degree <= ``degree`` in (u, v) scaled to [-1, 1], evaluated at the valid pixels (NaN elsewhere)."""
    h, w = residual.shape
    v, u = np.mgrid[0:h, 0:w]
    u = 2.0 * u / max(w - 1, 1) - 1.0
    v = 2.0 * v / max(h - 1, 1) - 1.0
    mask = np.isfinite(residual)
    basis = np.stack([u[mask] ** i * v[mask] ** j for i in range(degree + 1) for j in range(degree + 1 - i)], axis=1)
    coeffs, *_ = np.linalg.lstsq(basis, residual[mask], rcond=None)
    out = np.full(residual.shape, np.nan)
    out[mask] = basis @ coeffs
    return out


def summarise(residuals: List[np.ndarray], degree: int = LOW_FREQUENCY_DEGREE) -> PriorDepthError:
    """The dataset summary of per-image residuals (metres, NaN = no sensor depth)."""
    errors, lows = [], []
    for e in residuals:
        mask = np.isfinite(e)
        errors.append(e[mask])
        lows.append(low_frequency(e, degree)[mask])
    e, low = np.concatenate(errors), np.concatenate(lows)
    local = e - low
    total = float(np.sum(e * e))
    return PriorDepthError(
        images=len(residuals), pixels=int(e.size), median_m=float(np.median(np.abs(e))),
        p90_m=float(np.percentile(np.abs(e), 90)), rms_m=float(np.sqrt(np.mean(e * e))),
        low_frequency_rms_m=float(np.sqrt(np.mean(low * low))), local_rms_m=float(np.sqrt(np.mean(local * local))),
        low_frequency_share=float(np.sum(low * low) / total) if total > 0 else 0.0)


def dataset_prior_depth_error(data_dir: Path, degree: int = LOW_FREQUENCY_DEGREE,
                              allow_external_paths: bool = False,
                              reference_mesh: Optional[Path] = None) -> PriorDepthError:
    """Aligned prior-depth error of a dataset, in metres (the ``worldtogt`` scale), against its sensor depth or,
    with ``reference_mesh``, against the z-depth of that mesh rendered into every view.

    ``reference_mesh`` is a reconstruction in the dataset's metric frame (what ``casa extract-mesh`` writes), for
    captures without a depth sensor. A mesh trained with the prior is pulled toward it, so it tends to under-read the
    prior's largest errors (module docstring). Every frame with a depth prior and a reference depth counts;
    ValueError (naming the fix) when none has both."""
    from casa_plugin.dataset.frames import dataset_frames
    from casa_plugin.dataset.validate import META_NAME, load_prior, read_meta
    from casa_plugin.evaluation.culling import load_depth, similarity_parts

    data_dir = Path(data_dir)
    meta = read_meta(data_dir, allow_external_paths=allow_external_paths)
    sigma, r0, t0 = similarity_parts(np.asarray(meta.get("worldtogt", np.eye(4)), dtype=np.float64))
    mesh = None
    if reference_mesh is not None:
        from casa_plugin.evaluation.meshes import load_mesh
        from casa_plugin.geometry.raster import render_depth

        mesh = load_mesh(Path(reference_mesh), "reference")  # MeshFileError is a ValueError naming the file
        if len(mesh[1]) == 0:
            raise ValueError(f"reference mesh {reference_mesh} has no faces: its depth cannot be rendered")
    residuals = []
    for frame in dataset_frames(data_dir, meta):
        if frame.mono_depth is None or (mesh is None and frame.sensor_depth is None):
            continue
        view = frame.view.in_frame(sigma, r0, t0)  # metres: the sensor depth's and the GT mesh's frame
        prior = load_prior(frame.mono_depth, "mono_depth_path", (view.height, view.width),
                           f"frames[{frame.index}].mono_depth_path")
        if mesh is None:
            reference = load_depth(view)
        else:
            reference = render_depth(mesh[0], mesh[1], view.world_to_camera(), view.K, view.height, view.width)
        try:
            residuals.append(align_scale_shift(prior, reference))
        except ValueError as err:
            where = "" if mesh is None else f" (reference mesh {reference_mesh}: is it in the dataset's metric frame?)"
            raise ValueError(f"{data_dir / META_NAME}: frames[{frame.index}]: {err}{where}") from None
    if not residuals:
        raise ValueError(f"{data_dir / META_NAME}: no frame has both a depth prior (mono_depth_path) and a sensor "
                         "depth (sensor_depth_path): without a depth sensor, measure the prior against a "
                         "reconstruction (--reference-mesh, e.g. the mesh of a MonoSDF run from casa extract-mesh); "
                         "or convert a capture with depth (casa convert nerfstudio reads frames[].depth_file_path)")
    return dataclasses.replace(summarise(residuals, degree), wrong_prior_share=wrong_prior_share(meta))


def wrong_prior_share(meta: Dict) -> Optional[float]:
    """The share of pixels whose simulated prior is wrong (``casa synth`` records it), else None."""
    measured = meta.get("casa_synth", {}).get("kappa", {}).get("measured", {})
    value = measured.get("wrong_prior_share")
    return None if value is None else float(value)


__all__ = ["LOW_FREQUENCY_DEGREE", "TRIM", "TRIM_ITERATIONS", "PriorDepthError", "align_scale_shift", "dataset_prior_depth_error",
           "low_frequency", "summarise", "wrong_prior_share"]
