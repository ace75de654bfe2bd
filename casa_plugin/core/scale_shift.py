"""The least-squares scale and shift that aligns a monocular depth to a metric one (numpy only).

Monocular depth is known only up to an affine map, so every comparison of a depth prior with a
measured depth first solves

    (alpha, beta) = argmin sum_k weight_k^2 (alpha x_k + beta - y_k)^2

over the pixels that have both. The simulator (``synth/priors.py``) weights by 1 / y to fit the
relative error its wrong-prior mask thresholds; ``casa report priors`` (``evaluation/prior_error.py``)
uses weight 1 to measure the error in metres. Each trims its own outliers around this one solve.
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np


def affine_fit(x: np.ndarray, y: np.ndarray, weight: Optional[np.ndarray] = None) -> Tuple[float, float]:
    """Weighted least squares ``y ~ alpha x + beta`` over 1-D arrays:
    ``min sum_k weight_k^2 (alpha x_k + beta - y_k)^2`` (weight None = 1)."""
    w = np.ones_like(x) if weight is None else weight
    a = np.stack([x * w, w], axis=1)
    (alpha, beta), *_ = np.linalg.lstsq(a, y * w, rcond=None)
    return float(alpha), float(beta)


__all__ = ["affine_fit"]
