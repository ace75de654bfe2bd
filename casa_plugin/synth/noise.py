"""Low-frequency random fields, the noise both the prior simulator (:mod:`.priors`) and the concentration
simulator (:mod:`.kappa`) are built from."""

from __future__ import annotations

import numpy as np


def smooth_field(rng: np.random.Generator, height: int, width: int, rows: int, cols: int, channels: int = 1,
                 unit: str = "maxabs") -> np.ndarray:
    """Low-frequency random field (channels, H, W): bicubic upsampling of a rows x cols grid.

    ``unit="maxabs"``: U(-1, 1) grid, each channel divided by its max |.| -> values in [-1, 1].
    ``unit="std"``: N(0, 1) grid, each channel standardised to zero mean, unit std.
    """
    import cv2

    out = np.empty((channels, height, width))
    for c in range(channels):
        if unit == "maxabs":
            grid = rng.uniform(-1.0, 1.0, (rows, cols))
        else:
            grid = rng.normal(0.0, 1.0, (rows, cols))
        up = cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
        if unit == "maxabs":
            up = up / max(float(np.max(np.abs(up))), 1e-12)
        else:
            up = (up - up.mean()) / max(float(up.std()), 1e-12)
        out[c] = up
    return out
