"""What limits thin parts before any lever can: how many pixels wide each thin part is in the training views.

A part a view images less than about 2 pixels wide gives its rays little to fit: a field cannot recover from the
images what they do not resolve. :func:`part_pixel_widths` measures, on a ``casa synth`` dataset (its per-view
GT primitive-id maps and ``gt_mesh_parts.npz``), each thin part's width in pixels in every view that sees it:
its pixels' area over the length of their medial axis (:func:`stripe_width_px`: a 1-pixel stripe is 1 wide, a
3-pixel one 3). A part thinner than a pixel is rasterised as whole pixels where its
centre line crosses a pixel centre (or not at all), so widths below 1 read as 1: the measure is an upper bound
there. :func:`rod_pixel_width` is the pinhole width of a rod, fx d / z, for a part's known size and distance.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, List

import numpy as np

#: a part this many pixels wide or more counts as resolved by a view
RESOLVED_PX = 2.0


def rod_pixel_width(diameter_m: float, distance_m: float, fx_px: float) -> float:
    """Projected width in pixels of a rod of ``diameter_m`` seen side-on at ``distance_m`` by a pinhole camera of
    focal length ``fx_px`` pixels: fx d / z. Example: a 2 cm pole 2 m away, 160 px over an 85 degree field of view
    (fx = 80 / tan(42.5 deg) = 87.3): 0.87 px."""
    if not distance_m > 0:
        raise ValueError(f"the rod's distance must be > 0, got {distance_m}")
    return float(fx_px) * float(diameter_m) / float(distance_m)


def stripe_width_px(mask: np.ndarray) -> float:
    """The mean width in pixels of an elongated boolean mask (H, W): its area over the length of its medial axis
    (scikit-image's skeleton, in pixels); 0 for an empty mask. A w x L stripe reads w (its ends aside)."""
    from skimage.morphology import skeletonize

    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return 0.0
    return float(mask.sum()) / max(1, int(skeletonize(mask).sum()))


def part_pixel_widths(data_dir: Path) -> Dict[str, List[float]]:
    """{thin part name: [its width in pixels in each view that sees it]} of a ``casa synth`` dataset."""
    data_dir = Path(data_dir)
    parts = np.load(data_dir / "gt_mesh_parts.npz", allow_pickle=False)
    names, kinds = list(parts["primitive_names"]), list(parts["primitive_kinds"])
    thin_ids = [i for i, kind in enumerate(kinds) if kind == "thin"]
    meta = json.loads((data_dir / "meta_data.json").read_text())
    widths: Dict[str, List[float]] = {str(names[i]): [] for i in thin_ids}
    for frame in meta["frames"]:
        if "primitive_id_path" not in frame:
            raise ValueError(f"{data_dir}: frame {frame.get('rgb_path')} has no primitive_id_path (the GT id maps "
                             "`casa synth` writes); the pixel widths need them")
        ids = np.load(data_dir / frame["primitive_id_path"], allow_pickle=False)
        for i in thin_ids:
            width = stripe_width_px(ids == i)
            if width > 0:
                widths[str(names[i])].append(width)
    return widths


def pixel_summary(widths: Dict[str, List[float]]) -> Dict[str, float]:
    """Over every (thin part, view that sees it): the median width in pixels, the share of those at least
    :data:`RESOLVED_PX` wide, and how many there are."""
    every = [w for ws in widths.values() for w in ws]
    if not every:
        return {"median_px": 0.0, "share_resolved": 0.0, "part_views": 0}
    return {"median_px": float(np.median(every)), "share_resolved": float(np.mean(np.asarray(every) >= RESOLVED_PX)),
            "part_views": len(every)}


__all__ = ["RESOLVED_PX", "part_pixel_widths", "pixel_summary", "rod_pixel_width", "stripe_width_px"]
