"""The one camera view type: a pinhole camera (K, pose, image size), OpenCV axes.

``cam_to_world`` maps camera coordinates (x right, y down, z forward) to the world frame; pixel
(row i, column j) has its centre at (u, v) = (j + 0.5, i + 0.5). A view may name the sensor
depth file recorded for it and the factor that brings that file's values into the view's world
units (``depth_scale``: the metric GT frame of the evaluation multiplies the dataset's
normalised depths by the scale of ``worldtogt``). Reading the file is the caller's (evaluation,
SAUA); this module does no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional, Tuple

import numpy as np


@dataclass
class View:
    """One camera: ``K`` (3,3), ``cam_to_world`` (4,4) rigid, ``height`` x ``width`` pixels, and
    optionally its sensor depth file (``depth_path``, values x ``depth_scale``)."""

    K: np.ndarray
    cam_to_world: np.ndarray
    height: int
    width: int
    depth_path: Optional[Path] = None
    depth_scale: float = 1.0

    def world_to_camera(self) -> np.ndarray:
        return np.linalg.inv(self.cam_to_world)

    def project(self, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """World points (N,3) -> (uv (N,2) pixel coordinates, z (N,) depth along the optical axis).
        ``uv`` is NaN where z <= 0 (behind the camera)."""
        from casa_plugin.geometry.raster import project_perspective

        p = project_perspective(points, self.world_to_camera(), self.K)
        return p[:, :2], p[:, 2]

    def sees(self, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
        """(N,) bool: in front of the camera and inside the image, 0 <= u <= W, 0 <= v <= H."""
        with np.errstate(invalid="ignore"):
            return (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= self.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= self.height)

    def backproject(self, depth: np.ndarray, depth_trunc: float = np.inf) -> np.ndarray:
        """World points (N,3) of the valid pixels (0 < D <= depth_trunc) of a z-depth image of this view."""
        from casa_plugin.geometry.tsdf import backproject

        return backproject(depth, self.K, self.cam_to_world, depth_trunc)

    def scaled(self, factor: float) -> "View":
        """The view rendered at ``factor`` x its resolution (K's first two rows and the size scaled);
        the sensor depth file keeps its own resolution."""
        k = np.array(self.K, dtype=np.float64)
        k[:2] *= factor
        return replace(self, K=k, height=int(round(self.height * factor)), width=int(round(self.width * factor)))

    def in_frame(self, sigma: float, rotation: np.ndarray, translation: np.ndarray) -> "View":
        """The view in the frame ``x -> sigma R x + t`` (a similarity): pose ``[R R_c | sigma R t_c + t]``,
        depth values scaled by ``sigma``."""
        pose = np.eye(4)
        pose[:3, :3] = rotation @ self.cam_to_world[:3, :3]
        pose[:3, 3] = sigma * (rotation @ self.cam_to_world[:3, 3]) + translation
        return replace(self, cam_to_world=pose, depth_scale=self.depth_scale * sigma)


__all__ = ["View"]
