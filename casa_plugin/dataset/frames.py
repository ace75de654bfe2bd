"""The frames of an sdfstudio-layout dataset as typed records: each frame's camera
(:class:`casa_plugin.geometry.camera.View` in the dataset's normalised frame) and its files.

Built from the dict :func:`casa_plugin.dataset.validate.read_meta` returns (already validated:
cameras, sizes, paths), so every reader of ``meta_data.json`` sees the same frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from casa_plugin.dataset.validate import dataset_path
from casa_plugin.geometry.camera import View


@dataclass
class Frame:
    """One frame: its index in ``frames``, the RGB file's stem, its files (None when absent) and its
    camera (normalised frame; ``view.depth_path`` is the sensor depth file)."""

    index: int
    stem: str
    rgb: Path
    view: View
    mono_depth: Optional[Path] = None
    mono_normal: Optional[Path] = None
    sensor_depth: Optional[Path] = None
    kappa: Optional[Path] = None

    @property
    def K(self) -> np.ndarray:
        return self.view.K

    @property
    def c2w(self) -> np.ndarray:
        return self.view.cam_to_world


_FILES = {"mono_depth": "mono_depth_path", "mono_normal": "mono_normal_path", "sensor_depth": "sensor_depth_path",
          "kappa": "kappa_path"}


def dataset_frames(data_dir: Path, meta: Dict) -> List[Frame]:
    """Every frame of a validated ``meta`` (paths resolved against ``data_dir``; external paths were
    accepted or refused by ``read_meta`` already)."""
    data_dir = Path(data_dir)
    height, width = int(meta["height"]), int(meta["width"])
    frames = []
    for i, f in enumerate(meta["frames"]):
        files = {name: dataset_path(data_dir, f[key], f"frames[{i}].{key}", True) if key in f else None
                 for name, key in _FILES.items()}
        view = View(K=np.asarray(f["intrinsics"], dtype=np.float64)[:3, :3].copy(),
                    cam_to_world=np.asarray(f["camtoworld"], dtype=np.float64),
                    height=int(f.get("height", height)), width=int(f.get("width", width)),
                    depth_path=files["sensor_depth"])
        rgb = dataset_path(data_dir, f["rgb_path"], f"frames[{i}].rgb_path", True)
        frames.append(Frame(index=i, stem=Path(f["rgb_path"]).stem, rgb=rgb, view=view, **files))
    return frames


__all__ = ["Frame", "dataset_frames"]
