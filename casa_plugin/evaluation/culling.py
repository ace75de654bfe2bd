"""Culling a predicted mesh to what the training cameras saw (the evaluation protocols' rules).

Three rules, all with the training views of the sdfstudio dataset moved into the metric GT
frame (``load_views``):

* ``frustum`` (Replica protocol, NICE-SLAM): vertex v is *seen* by view c when it is in front
  of the camera (z > 0) and projects inside the image, 0 <= u <= W, 0 <= v <= H. A face is
  removed only if none of its vertices is seen by any view.
* ``frustum-depth``: as ``frustum``, and a vertex also counts as hidden from view c when it is
  behind the sensor depth there, z > D_c(u, v) + tolerance (nearest pixel). Pixels without
  depth (D = 0) do not hide anything (no evidence). A face is removed only if each of its
  vertices is outside or hidden in every view.
* ``refuse`` (ScanNet protocol, MonoSDF): the mesh's own depth is rendered into every training
  view (z-buffer, ``geometry.raster``) and the depths are fused into a TSDF (``geometry.tsdf``,
  voxel 0.01 m, truncation 0.03 m, depth truncation 5 m), whose zero level set replaces the
  mesh. Surfaces no camera saw, and the insides of closed parts, disappear; the result is
  re-meshed at the voxel size.

Frames: dataset cameras are normalised (``camtoworld``, OpenCV axes) and ``worldtogt`` maps
normalised -> metric. Writing ``worldtogt = [sigma R0 | t0]`` (a similarity), a camera's
metric pose is ``[R0 R | worldtogt(c)]`` and metric depth = normalised depth x sigma.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from casa_plugin.dataset.frames import dataset_frames
from casa_plugin.dataset.validate import MAX_IMAGE_SIDE, META_NAME, DataFormatError, check_prior_header, read_meta
from casa_plugin.geometry.camera import View


def load_depth(view: View) -> np.ndarray:
    """A view's sensor z-depth (H,W) float32 in the view's units (file values x ``depth_scale``); 0 where
    missing or non-finite. The file is checked first (type, float dtype, shape, truncation), never unpickled."""
    if view.depth_path is None:
        raise ValueError("this view has no sensor depth")
    check_prior_header(Path(view.depth_path), "sensor_depth_path", (view.height, view.width), "sensor depth")
    depth = np.load(view.depth_path, allow_pickle=False).astype(np.float32)
    negative = int(np.count_nonzero(depth < 0))
    if negative:
        raise DataFormatError(f"{view.depth_path}: sensor depth has {negative} negative value(s) (min "
                              f"{float(np.nanmin(depth)):.4g}): the layout stores depth >= 0 with 0 = no reading; set "
                              "invalid pixels to 0")
    depth = np.where(np.isfinite(depth), depth, 0.0) * view.depth_scale
    return depth.astype(np.float32)


def similarity_parts(worldtogt: np.ndarray) -> Tuple[float, np.ndarray, np.ndarray]:
    """Split a 4x4 similarity ``x -> sigma R0 x + t0`` into (sigma, R0, t0); ValueError otherwise."""
    m = np.asarray(worldtogt, dtype=np.float64)
    a = m[:3, :3]
    det = np.linalg.det(a)
    if det <= 0:
        raise ValueError(f"worldtogt must be a proper similarity (det > 0), det = {det:.4g}")
    sigma = det ** (1.0 / 3.0)
    r0 = a / sigma
    if not np.allclose(r0 @ r0.T, np.eye(3), atol=1e-5):
        raise ValueError("worldtogt is not a similarity (scale x rotation + translation): "
                         "non-uniform scaling is not supported")
    return float(sigma), r0, m[:3, 3].copy()


def load_views(data_dir: Path, scale: float = 1.0, allow_external_paths: bool = False
               ) -> Tuple[List[View], np.ndarray]:
    """Training views of an sdfstudio-layout dataset, in the metric GT frame.

    Args:
        data_dir: folder with ``meta_data.json``.
        scale: image resolution factor (intrinsics and size scaled; used to render depth
            finer than the training images). Sensor depth keeps its own resolution (scale 1).
    Returns (views, worldtogt (4,4); identity when the dataset has none).

    The dataset goes through the shared validator (``casa_plugin.dataset.validate``: cameras,
    image sizes, file headers, paths; ``DataFormatError``, a ValueError). Image sides, scaled,
    are at most ``MAX_IMAGE_SIDE``: they size every buffer of the culling paths.
    """
    data_dir = Path(data_dir)
    if not (data_dir / META_NAME).is_file():
        raise FileNotFoundError(f"{data_dir / META_NAME} not found (expected an sdfstudio-layout dataset)")
    meta = read_meta(data_dir, allow_external_paths=allow_external_paths)
    worldtogt = np.asarray(meta.get("worldtogt", np.eye(4)), dtype=np.float64)
    sigma, r0, t0 = similarity_parts(worldtogt)
    views = []
    for frame in dataset_frames(data_dir, meta):
        view = frame.view.in_frame(sigma, r0, t0)
        if scale != 1.0:
            view = view.scaled(scale)
        if not (0 < view.height <= MAX_IMAGE_SIDE and 0 < view.width <= MAX_IMAGE_SIDE):
            raise ValueError(f"{data_dir / META_NAME}: rendering {view.width}x{view.height} pixels per view exceeds "
                             f"{MAX_IMAGE_SIDE} per side (image size x render scale); use a smaller --render-scale")
        views.append(view)
    return views, worldtogt


def vertices_seen(vertices: np.ndarray, views: Sequence[View], depth_tolerance: Optional[float] = None,
                  chunk: int = 2_000_000) -> np.ndarray:
    """(V,) bool: the vertex is seen by at least one view (rules in the module docstring).

    ``depth_tolerance`` None = frustum test only; a number = also the sensor-depth test.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    seen = np.zeros(len(vertices), dtype=bool)
    valid_depth = 0
    for view in views:
        depth = load_depth(view) if depth_tolerance is not None else None
        valid_depth += int(np.count_nonzero(depth > 0)) if depth is not None else 0
        for s in range(0, len(vertices), chunk):
            todo = np.nonzero(~seen[s:s + chunk])[0] + s
            if len(todo) == 0:
                continue
            uv, z = view.project(vertices[todo])
            ok = view.sees(uv, z)
            u, v = np.where(ok, uv[:, 0], 0.0), np.where(ok, uv[:, 1], 0.0)
            if depth is not None:
                dh, dw = depth.shape
                # depth may have another resolution than the (scaled) view
                j = np.clip(np.floor(u * dw / view.width).astype(np.int64), 0, dw - 1)
                i = np.clip(np.floor(v * dh / view.height).astype(np.int64), 0, dh - 1)
                d = np.where(ok, depth[i * ok, j * ok], 0.0)
                ok &= (d <= 0) | (z <= d + depth_tolerance)
            seen[todo[ok]] = True
    if depth_tolerance is not None and views and valid_depth == 0:
        raise DataFormatError(f"the sensor depth of all {len(views)} views has no valid pixel (every value is 0 = no "
                              "reading): frustum-depth culling would be frustum culling; use --cull frustum, or fix "
                              "the sensor depth")
    return seen


def cull_faces(vertices: np.ndarray, faces: np.ndarray, views: Sequence[View],
               depth_tolerance: Optional[float] = None) -> Tuple[np.ndarray, np.ndarray, Dict]:
    """Remove the faces none of whose vertices is seen (``frustum`` / ``frustum-depth`` rules).

    Returns (vertices, faces, stats) with unreferenced vertices dropped; stats has the counts
    before/after.
    """
    from casa_plugin.geometry.tsdf import remove_unreferenced

    seen = vertices_seen(vertices, views, depth_tolerance)
    keep = seen[faces].any(axis=1)
    new_v, new_f = remove_unreferenced(vertices, faces[keep])
    stats = {"faces_before": int(len(faces)), "faces_after": int(len(new_f)),
             "vertices_before": int(len(vertices)), "vertices_after": int(len(new_v)),
             "removed_face_fraction": float(1 - keep.mean()) if len(faces) else 0.0}
    return new_v, new_f, stats


def refuse(vertices: np.ndarray, faces: np.ndarray, views: Sequence[View], voxel: float = 0.01,
           trunc: float = 0.03, depth_trunc: float = 5.0,
           interpolation: str = "bilinear") -> Tuple[np.ndarray, np.ndarray, Dict]:
    """``refuse`` rule: render the mesh's depth into every view, TSDF-fuse, re-extract.

    Returns (vertices, faces, stats) of the fused mesh, metric frame.
    """
    from casa_plugin.geometry.raster import render_depth
    from casa_plugin.geometry.tsdf import extract_mesh, tsdf_fuse

    depths = [render_depth(vertices, faces, v.world_to_camera(), v.K, v.height, v.width) for v in views]
    volume = tsdf_fuse(depths, [v.K for v in views], [v.cam_to_world for v in views], voxel=voxel,
                       trunc=trunc, depth_trunc=depth_trunc, interpolation=interpolation)
    new_v, new_f = extract_mesh(volume)
    stats = {"faces_before": int(len(faces)), "faces_after": int(len(new_f)),
             "vertices_before": int(len(vertices)), "vertices_after": int(len(new_v)),
             "tsdf_blocks": int(len(volume.keys)), "tsdf_observed_points": volume.num_observed,
             "rendered_pixel_fraction": float(np.mean([np.mean(d > 0) for d in depths])) if depths else 0.0}
    return new_v, new_f, stats
