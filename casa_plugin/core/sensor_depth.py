"""Sensor-depth supervision for RGB-D data (off by default; not part of the paper's recipe).

    L_sensor = sum_r v_r |D(r) - D_s(r)| / max(sum_r v_r, 1),   v_r = [D_s(r) > 0]

D(r) the rendered z-depth of ray r, D_s(r) the sensor z-depth at its pixel in the same (field)
units; holes (D_s = 0, what depth cameras write where they measure nothing) are masked.
This is sdfstudio's ``sensor_depth_l1_loss`` (it divides by ``sum(v + 1e-6)``; here a batch
without any valid pixel gives exactly 0). Example: D = (1.0, 2.0, 3.0), D_s = (1.5, 0, 2.0)
-> (0.5 + 1.0) / 2 = 0.75.
"""

from __future__ import annotations

import torch
from torch import Tensor


def sensor_depth_l1(depth: Tensor, sensor_depth: Tensor) -> Tensor:
    """Masked L1 of rendered vs sensor z-depth. ``depth``, ``sensor_depth``: (R,) or (R, 1). Returns a scalar."""
    d = depth.reshape(-1)
    s = sensor_depth.reshape(-1).to(d)
    valid = (s > 0).to(d.dtype)
    return (valid * (d - s).abs()).sum() / valid.sum().clamp_min(1.0)
