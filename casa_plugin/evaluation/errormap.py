"""Completeness error maps on the GT mesh (paper Fig. "Region-aware decoupled evaluation").

Each GT vertex g is coloured by its completeness distance d(g, P) to the prediction's
evaluation points, capped at ``cap`` (5 cm = the F-score threshold: red means >= 5 cm), with
the ``jet`` colour map (blue = 0). Outputs:

* ``error_map.ply``: the GT mesh with RGBA vertex colours (metric GT frame);
* ``error_map.png``: two orthographic renders, top-down and oblique (azimuth 45 deg,
  elevation 50 deg), flat-shaded faces coloured by the mean of their vertices, with a colour
  bar in cm;
* ``regions.png`` (with a region partition): the same two views coloured by region.

Renders assume z is up (true for ScanNet, Replica and ``casa synth`` GT meshes) and cull
back faces: GT meshes have normals towards free space (into the room for walls), so the
ceiling and the near walls, seen from outside, are hidden and the room's inside shows.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

REGION_COLOURS = np.array([[0.62, 0.72, 0.85], [0.98, 0.66, 0.22], [0.85, 0.12, 0.12]])


def colour_by_distance(distances: np.ndarray, cap: float = 0.05, cmap: str = "jet") -> np.ndarray:
    """RGBA uint8 (N,4) of distances (N,) mapped linearly from 0 (blue) to ``cap`` and beyond (red)."""
    import matplotlib

    rgba = matplotlib.colormaps[cmap](np.clip(np.asarray(distances) / cap, 0.0, 1.0))
    return (rgba * 255).round().astype(np.uint8)


def view_basis(view: str) -> np.ndarray:
    """(3,3) rows = screen right, screen up, viewing direction (into the scene) for 'top' or 'oblique'."""
    if view == "top":
        d = np.array([0.0, 0.0, -1.0])
        right = np.array([1.0, 0.0, 0.0])
    elif view == "oblique":
        az, el = np.radians(45.0), np.radians(50.0)
        d = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        right = np.cross(d, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
    else:
        raise ValueError(f"view must be 'top' or 'oblique', got {view!r}")
    up = np.cross(right, d)
    return np.stack([right, up / np.linalg.norm(up), d])


def render_faces(vertices: np.ndarray, faces: np.ndarray, face_rgb: np.ndarray, view: str, size: int = 900,
                 cull_backfaces: bool = True) -> np.ndarray:
    """Orthographic flat-shaded render (H,W,4) float in [0,1] (alpha 0 = background) of coloured faces.

    The longer image side has ``size`` pixels; shading = 0.55 + 0.45 |n . view|.
    """
    from casa_plugin.core.metrics import face_normals
    from casa_plugin.geometry.raster import rasterize

    basis = view_basis(view)
    v = np.asarray(vertices, dtype=np.float64)
    proj = v @ basis.T  # right, up, depth
    normals = face_normals(v, faces)
    facing = -(normals @ basis[2])
    keep = facing > 0 if cull_backfaces else np.ones(len(faces), dtype=bool)
    lo, hi = proj[:, :2].min(axis=0), proj[:, :2].max(axis=0)
    extent = np.maximum(hi - lo, 1e-9)
    pix = (size - 8) / extent.max()
    width, height = int(np.ceil(extent[0] * pix)) + 8, int(np.ceil(extent[1] * pix)) + 8
    screen = np.stack([(proj[:, 0] - lo[0]) * pix + 4, (hi[1] - proj[:, 1]) * pix + 4,
                       proj[:, 2] - proj[:, 2].min() + 1.0], axis=1)
    sel = np.nonzero(keep)[0]
    _, fid = rasterize(screen, faces[sel], height, width, perspective=False)
    image = np.ones((height, width, 4))
    image[..., 3] = 0.0
    hit = fid >= 0
    f = sel[fid[hit]]
    shade = 0.55 + 0.45 * np.abs(facing[f])
    image[hit, :3] = np.clip(face_rgb[f, :3] * shade[:, None], 0, 1)
    image[hit, 3] = 1.0
    return image


def write_error_map(out_dir: Path, vertices: np.ndarray, faces: np.ndarray, distances: np.ndarray,
                    cap: float = 0.05, face_labels: Optional[np.ndarray] = None,
                    fractions: Optional[Dict[str, float]] = None, title: str = "",
                    size: int = 900) -> Dict[str, str]:
    """Write ``error_map.ply``, ``error_map.png`` and (with ``face_labels``) ``regions.png`` to ``out_dir``.

    Args:
        vertices (V,3), faces (F,3): GT mesh (metric). distances (V,): d(GT vertex, prediction).
        face_labels (F,): region per face (0 planar, 1 transitional, 2 high-frequency).
        fractions: region area shares, for the legend.
    Returns the written paths by name.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import trimesh
    from matplotlib.colors import Normalize
    from matplotlib.patches import Patch

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rgba = colour_by_distance(distances, cap)
    paths = {}
    mesh = trimesh.Trimesh(vertices, faces, vertex_colors=rgba, process=False)
    ply = out_dir / "error_map.ply"
    mesh.export(ply, file_type="ply")
    paths["ply"] = str(ply)
    face_d = np.asarray(distances)[faces].mean(axis=1)
    face_rgb = colour_by_distance(face_d, cap)[:, :3] / 255.0
    fig, axes = plt.subplots(1, 2, figsize=(13, 6), constrained_layout=True)
    for ax, view in zip(axes, ("top", "oblique")):
        ax.imshow(render_faces(vertices, faces, face_rgb, view, size))
        ax.set_title(f"{view}-down" if view == "top" else "oblique")
        ax.axis("off")
    sm = plt.cm.ScalarMappable(norm=Normalize(0, cap * 100), cmap="jet")
    bar = fig.colorbar(sm, ax=axes, shrink=0.8)
    bar.set_label(f"completeness distance d(GT -> pred) [cm], capped at {cap * 100:g}")
    fig.suptitle(title or "completeness error on the GT mesh")
    png = out_dir / "error_map.png"
    fig.savefig(png, dpi=100)
    plt.close(fig)
    paths["png"] = str(png)
    if face_labels is not None:
        from casa_plugin.evaluation.regions import REGION_NAMES

        colours = REGION_COLOURS[np.asarray(face_labels, dtype=np.int64)]
        fig, axes = plt.subplots(1, 2, figsize=(13, 6), constrained_layout=True)
        for ax, view in zip(axes, ("top", "oblique")):
            ax.imshow(render_faces(vertices, faces, colours, view, size))
            ax.axis("off")
        fractions = fractions or {}
        handles = [Patch(color=REGION_COLOURS[r], label=f"{name} ({100 * fractions.get(name, 0):.1f}% area)")
                   for r, name in enumerate(REGION_NAMES)]
        fig.legend(handles=handles, loc="lower center", ncol=3)
        fig.suptitle("GT curvature partition")
        png = out_dir / "regions.png"
        fig.savefig(png, dpi=100)
        plt.close(fig)
        paths["regions_png"] = str(png)
    return paths
