"""Reading and validating an sdfstudio / MonoSDF-layout dataset: one validator for every reader.

The dataparser (``casa-data``), ``casa precompute``, ``casa eval --data`` and ``casa train`` all
read ``meta_data.json`` through :func:`read_meta`, so a dataset is accepted or refused the same
way everywhere. Every refusal is a :class:`DataFormatError` whose message is ONE line: what is
wrong, where (file, ``frames[i]``, key) and how to fix it.

``pairs`` are read by :func:`casa_plugin.dataset.pairs.read_pairs`.

What :func:`read_meta` checks (nothing is loaded beyond file headers):

* top level: ``height``/``width`` positive integers of at most :data:`MAX_IMAGE_SIDE` pixels
  (every per-image buffer of training and of the culling paths is sized by them),
  ``camera_model`` OPENCV (alias OPEN_CV) or PINHOLE, ``frames`` non-empty, ``scene_box``,
  ``worldtogt`` a finite 4x4 when present; unknown keys are listed once as ignored;
* per frame: ``camtoworld`` 4x4 (3x4 accepted and completed), finite, its rotation orthonormal
  within :data:`ROTATION_TOLERANCE` with det +1; ``intrinsics`` 3x3/4x4, finite, fx, fy > 0 and
  the principal point inside the image, no skew (training's cameras have none); every camera centre within
  :data:`CAMERA_RANGE` half-diagonals of the scene box; the RGB file's size equals ``width`` x ``height``;
  prior files are ``.npy`` with a float dtype, the expected shape and a complete data block;
* paths stay inside the dataset root (no absolute paths, no ``..`` escaping it, no symbolic link leading
  out of it) unless ``allow_external_paths``; the external ones are then recorded in ``meta["external_paths"]``;
* RGB files are read by the one image reader's rules (:mod:`casa_plugin.dataset.images`: size, EXIF
  orientation, channels, integrity), each frame has its own, and every field of view is within 1-179 deg;
  ``worldtogt`` is a similarity transform; ``scene_box``'s numbers are finite.

Values (NaN/Inf, normals stored in [-1, 1], normals of no length, negative sensor depth; a sensor depth
with no valid pixel in any frame) are checked when an array is loaded
(:func:`load_prior`), or for the whole dataset up front by :func:`validate_dataset`.

numpy and Pillow only: no torch, no nerfstudio (``casa precompute`` and ``casa eval`` use it).
"""

from __future__ import annotations

import json
import os
import shlex
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from casa_plugin.dataset.pairs import read_pairs
from casa_plugin.dataset.paths import META_NAME, DataFormatError, dataset_path, require

#: largest accepted image side, pixels: bounds every per-image allocation (a 16k x 16k float32
#: depth buffer is 1 GiB; a mistyped size would otherwise ask for tens of GB)
MAX_IMAGE_SIDE = 16384
#: max |R R^T - I| of a camtoworld rotation
ROTATION_TOLERANCE = 1e-4
#: max |K[0][1]| (and the other off-pinhole entries) relative to the focal length; |K[2][2] - 1| likewise
INTRINSICS_TOLERANCE = 1e-6
#: a camera centre farther than this many scene_box half-diagonals from the box's centre is not of this scene
CAMERA_RANGE = 10.0
#: a decoded normal (2 a - 1) shorter than this has no direction (a map of 0.5 stores the zero vector)
MIN_NORMAL_LENGTH = 0.5
#: below this, a normal map stored in [0, 1] is evidently in [-1, 1] instead
NORMAL_MIN_STORED = -0.05
CAMERA_MODELS = {"OPENCV": "OPENCV", "OPEN_CV": "OPENCV", "PINHOLE": "PINHOLE"}

TOP_LEVEL_KEYS = {
    "camera_model", "height", "width", "has_mono_prior", "has_sensor_depth", "has_foreground_mask",
    "has_sparse_sfm_points", "pairs", "pairs_sorted_ascending", "worldtogt", "scene_box", "frames",
    "casa_synth", "casa_convert", "casa_priors", "external_paths",
}
FRAME_KEYS = {
    "rgb_path", "camtoworld", "intrinsics", "mono_depth_path", "mono_normal_path", "sensor_depth_path",
    "kappa_path", "prior_error_mask_path", "primitive_id_path", "gt_normal_path", "foreground_mask",
    "sfm_sparse_points_view", "height", "width",
}
#: prior arrays: key -> (what, shape as a function of (H, W))
PRIOR_KEYS = {
    "mono_depth_path": ("mono depth prior", lambda h, w: (h, w)),
    "mono_normal_path": ("mono normal prior", lambda h, w: (3, h, w)),
    "sensor_depth_path": ("sensor depth", lambda h, w: (h, w)),
    "kappa_path": ("kappa", lambda h, w: (h, w)),
    # MonoSDF's *_mask.npy: the depth/normal prior losses apply where mask > 0.5 (bool, int or float)
    "foreground_mask": ("prior mask", lambda h, w: (h, w)),
}
PATH_KEYS = ("rgb_path",) + tuple(PRIOR_KEYS)

_already_noted: set = set()


def _note_once(message: str) -> None:
    if message not in _already_noted:
        _already_noted.add(message)
        print(f"casa-data: note: {message}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- arrays
def npy_header(path: Path, where: str = "") -> Tuple[Tuple[int, ...], np.dtype]:
    """(shape, dtype) of a .npy file from its header; DataFormatError when the header is broken or the
    file is shorter than the header announces (a truncated write)."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
            offset = f.tell()
    except (OSError, ValueError, EOFError) as err:
        raise DataFormatError(f"{where}{path}: not a readable .npy file ({err}); regenerate it with numpy.save") from None
    if dtype.hasobject:
        raise DataFormatError(f"{where}{path}: .npy holds Python objects (dtype {dtype}), which are not read (no pickle); "
                              "save a float32 array instead")
    expected = offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    size = os.path.getsize(path)
    require(size >= expected, f"{where}{path}: truncated .npy ({size} bytes, the header announces {expected}); "
             "the file was cut short, regenerate it")
    return tuple(int(v) for v in shape), dtype


def check_prior_header(path: Path, key: str, shape: Tuple[int, ...], where: str = "") -> None:
    """Refuse a prior file that is not a float .npy of ``shape`` (checked from the header only).
    Messages read ``WHERE: FILE: what is wrong; how to fix`` (``where`` e.g. ``frames[3].mono_depth_path``)."""
    what = PRIOR_KEYS.get(key, (key, None))[0]
    at = f"{where}: " if where else ""
    suffix = path.suffix.lower()
    if suffix != ".npy":
        hint = ""
        if key == "sensor_depth_path" and suffix in (".png", ".tif", ".tiff", ".exr"):
            out = shlex.quote(str(path.with_suffix(".npy")))
            src = shlex.quote(str(path))
            hint = (f"; convert it to a (H,W) float32 .npy of metric depth x the normalisation scale, e.g. for "
                    f"ScanNet's 16-bit millimetre PNGs: python -c \"import sys, cv2, numpy as np; "
                    f"np.save(sys.argv[2], cv2.imread(sys.argv[1], -1).astype(np.float32) / 1000 * float(sys.argv[3]))\" "
                    f"{src} {out} SCALE, and point {key} at the .npy")
        raise DataFormatError(f"{at}{path}: {what} file is {suffix or 'without extension'}: unsupported, only .npy "
                              f"is read{hint}")
    file_shape, dtype = npy_header(path, at)
    require(dtype.kind == "f" or (key == "foreground_mask" and dtype.kind in "biu"),
             f"{at}{path}: {what} has dtype {dtype}, expected a float array (float32); convert "
             "it, e.g. array.astype(numpy.float32) in the right units")
    require(file_shape == tuple(shape), f"{at}{path}: {what} has shape {file_shape}, expected {tuple(shape)} "
             f"(from height/width in {META_NAME})")


def load_prior(path: Path, key: str, shape: Tuple[int, ...], where: str = "") -> np.ndarray:
    """Load a prior array with every check (header, dtype, shape, finite values, normal range) -> float32.

    ``key`` is its meta_data.json key (``mono_depth_path``, ...); ``where`` names the frame
    (``frames[3].mono_normal_path``) in the messages.
    """
    path = Path(path)
    what = PRIOR_KEYS.get(key, (key, None))[0]
    at = f"{where}: " if where else ""
    check_prior_header(path, key, shape, where)
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        raise DataFormatError(f"{at}{path}: cannot read the {what} ({err}); regenerate it") from None
    bad = int(np.count_nonzero(~np.isfinite(array)))
    require(bad == 0, f"{at}{path}: {what} has {bad} NaN/Inf values; fix or regenerate this file")
    if key == "mono_normal_path":
        low = float(array.min())
        require(low >= NORMAL_MIN_STORED,
                 f"{at}{path}: {what} has values down to {low:.3f}: normals look stored in [-1, 1], but the "
                 "sdfstudio layout stores (n + 1) / 2 in [0, 1]; convert the file with (array + 1) / 2")
        length = np.linalg.norm(2.0 * array.astype(np.float64) - 1.0, axis=0)
        short = int(np.count_nonzero(length < MIN_NORMAL_LENGTH))
        require(short == 0, f"{at}{path}: {what} has {short} pixel(s) whose normal (2 a - 1) is shorter than "
                 f"{MIN_NORMAL_LENGTH:g} (shortest {float(length.min()):.3g}; a map of 0.5 stores the zero vector): "
                 "they have no direction to supervise; regenerate the priors (casa priors) or drop "
                 "mono_normal_path")
    if key == "sensor_depth_path":
        negative = int(np.count_nonzero(array < 0))
        require(negative == 0, f"{at}{path}: {what} has {negative} negative value(s) (min {float(array.min()):.4g}): "
                 "the layout stores depth >= 0 with 0 = no reading; set invalid pixels to 0")
    return array.astype(np.float32, copy=False)


# ---------------------------------------------------------------------------- cameras
def _finite_matrix(value, shapes, name: str, expected: str, where: str, fix: str = "") -> np.ndarray:
    """``value`` as a float64 matrix of one of ``shapes`` with finite entries (``expected`` says the shapes
    in the messages, ``fix`` ends the NaN/Inf one)."""
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataFormatError(f"{where}: {name} must be a {expected} matrix of numbers") from None
    require(m.shape in shapes, f"{where}: {name} has shape {m.shape}, expected {expected}")
    require(bool(np.all(np.isfinite(m))), f"{where}: {name} has NaN/Inf entries{fix}")
    return m


def check_camtoworld(value, where: str) -> np.ndarray:
    """4x4 float64 camera-to-world (3x4 completed); refuses non-finite or non-rigid ones."""
    m = _finite_matrix(value, ((4, 4), (3, 4)), "camtoworld", "4x4 (or 3x4)", where,
                       "; fix this pose or drop the frame")
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    require(bool(np.allclose(m[3], [0, 0, 0, 1], atol=ROTATION_TOLERANCE)),
             f"{where}: camtoworld's last row is {m[3].tolist()}, expected [0, 0, 0, 1]")
    r = m[:3, :3]
    err = float(np.max(np.abs(r @ r.T - np.eye(3))))
    require(err <= ROTATION_TOLERANCE, f"{where}: camtoworld's rotation is not orthonormal (max |R R^T - I| = "
             f"{err:.2g} > {ROTATION_TOLERANCE:g}); the pose must be rigid (put scale into worldtogt, not the rotation)")
    det = float(np.linalg.det(r))
    require(det > 0, f"{where}: camtoworld's rotation has det {det:.3f} (a reflection); check the axis convention "
             "(OpenCV: x right, y down, z forward)")
    return m


def check_intrinsics(value, width: int, height: int, where: str) -> np.ndarray:
    """3x3 float64 K; refuses non-finite values, fx/fy <= 0 and a principal point outside the image."""
    k = _finite_matrix(value, ((3, 3), (4, 4)), "intrinsics", "3x3 or 4x4", where)[:3, :3]
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    require(fx > 0 and fy > 0, f"{where}: intrinsics fx = {fx:g}, fy = {fy:g}; both must be > 0")
    off = {"K[0][1] (skew)": k[0, 1], "K[1][0]": k[1, 0], "K[2][0]": k[2, 0], "K[2][1]": k[2, 1]}
    bad = {name: value for name, value in off.items() if abs(value) > INTRINSICS_TOLERANCE * max(fx, fy)}
    require(not bad and abs(k[2, 2] - 1.0) <= INTRINSICS_TOLERANCE,
             f"{where}: intrinsics must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (got "
             + (", ".join(f"{n} = {v:g}" for n, v in bad.items()) or f"K[2][2] = {k[2, 2]:g}")
             + "): training's cameras have no skew term; undistort/rectify the images to a zero-skew pinhole first")
    require(0 <= cx <= width and 0 <= cy <= height,
             f"{where}: principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {width}x{height} image; the "
             "intrinsics do not match height/width (resized or cropped images?)")
    return k


def check_rgb(path: Path, width: int, height: int, where: str) -> None:
    """The RGB file as the one image reader will read it (:mod:`casa_plugin.dataset.images`): its header, size,
    EXIF orientation, mode and integrity, without decoding it."""
    from casa_plugin.dataset.images import ImageError, check_image

    try:
        check_image(path, width, height, where)
    except ImageError as err:
        raise DataFormatError(str(err)) from None


#: the accepted field of view per axis (degrees): outside it, fx / fy are not those of these images
FOV_RANGE_DEG = (1.0, 179.0)
#: max relative deviation of worldtogt's linear part from a similarity (s R, R a rotation)
SIMILARITY_TOLERANCE = 1e-3


def check_field_of_view(k: np.ndarray, width: int, height: int, where: str) -> None:
    """Refuse intrinsics whose field of view 2 atan(W / 2 fx) (and for fy, H) lies outside :data:`FOV_RANGE_DEG`."""
    import math

    lo, hi = FOV_RANGE_DEG
    for axis, f, size in (("x", k[0, 0], width), ("y", k[1, 1], height)):
        fov = math.degrees(2.0 * math.atan(size / (2.0 * f)))
        require(lo <= fov <= hi, f"{where}: f{axis} = {f:g} px gives a {fov:.4g} deg field of view over {size} px "
                 f"(accepted: {lo:g}-{hi:g} deg); the focal length is not in pixels of these images")


def check_worldtogt(value, where: str) -> np.ndarray:
    """worldtogt (normalised -> metric GT) must be a finite similarity transform: [[s R, t], [0, 0, 0, 1]] with R a
    rotation and s > 0 (MonoSDF's scale_mat); a singular or skewed one would put meshes and metrics nowhere."""
    m = _finite_matrix(value, ((4, 4),), "worldtogt", "4x4", where)
    require(bool(np.allclose(m[3], [0, 0, 0, 1], atol=1e-9)), f"{where}: worldtogt's last row is {m[3].tolist()}, "
             "expected [0, 0, 0, 1]")
    a = m[:3, :3]
    det = float(np.linalg.det(a))
    require(det > 0, f"{where}: worldtogt's linear part has det {det:.3g}: it must be a similarity s R with s > 0 "
             "(singular or mirrored transforms map the scene to a point or a reflection)")
    scale = det ** (1.0 / 3.0)
    err = float(np.max(np.abs(a.T @ a / scale**2 - np.eye(3))))
    require(err <= SIMILARITY_TOLERANCE, f"{where}: worldtogt is not a similarity transform (max |AᵀA/s² - I| = "
             f"{err:.2g} > {SIMILARITY_TOLERANCE:g}, s = {scale:.4g}): it must be scale x rotation + translation")
    return m


def check_scene_box(box, where: str) -> None:
    """scene_box: ``aabb`` [[min], [max]] with min < max, and ``near``, ``far``, ``radius`` finite numbers (> 0 for
    far and radius) where given."""
    require(isinstance(box, dict), f"{where}: 'scene_box' must be an object with 'aabb'")
    if "aabb" in box:
        try:
            aabb = np.asarray(box["aabb"], dtype=np.float64)
        except (TypeError, ValueError):
            aabb = np.zeros(0)
        require(aabb.shape == (2, 3) and bool(np.all(np.isfinite(aabb))) and bool(np.all(aabb[1] > aabb[0])),
                 f"{where}: scene_box.aabb must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min < max")
    for key, positive in (("near", False), ("far", True), ("radius", True)):
        if key in box and box[key] is not None:
            value = box[key]
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and bool(np.isfinite(value))
            require(ok and (value > 0 if positive else value >= 0),
                     f"{where}: scene_box.{key} = {value!r}; it must be a finite number" + (" > 0" if positive else
                                                                                             " >= 0"))


def check_camera_range(meta: Dict, where: str) -> None:
    """Every camera centre within :data:`CAMERA_RANGE` half-diagonals of the scene box's centre (the box is the
    normalised scene, about the unit cube): a camera far outside it is not of this scene (a unit mix-up, a
    translation in millimetres)."""
    aabb = np.asarray(meta["scene_box"].get("aabb", [[-1.0] * 3, [1.0] * 3]), dtype=np.float64)
    centre, half = (aabb[0] + aabb[1]) / 2.0, float(np.linalg.norm(aabb[1] - aabb[0])) / 2.0
    for i, frame in enumerate(meta["frames"]):
        position = np.asarray(frame["camtoworld"], dtype=np.float64)[:3, 3]
        distance = float(np.linalg.norm(position - centre))
        require(distance <= CAMERA_RANGE * half,
                 f"{where}: frames[{i}].camtoworld puts the camera {distance:.4g} units from the scene box's centre, "
                 f"over {CAMERA_RANGE:g}x the box's half-diagonal ({half:.4g}): the poses are not in the scene's "
                 "normalised frame (units? a missing normalisation?); convert the capture again (casa convert)")


# ---------------------------------------------------------------------------- meta
def _positive_int(meta: Dict, key: str, where: str) -> int:
    value = meta[key]
    require(isinstance(value, int) and not isinstance(value, bool) and value > 0,
             f"{where}: '{key}' must be a positive integer, got {value!r}")
    require(value <= MAX_IMAGE_SIDE, f"{where}: '{key}' = {value} exceeds {MAX_IMAGE_SIDE} pixels per side; "
             "downscale the images (and intrinsics) first")
    return value


def load_meta_json(data_dir: Path) -> dict:
    """``meta_data.json`` of ``data_dir`` as it is on disk (a dict, not normalised): the one place the file is
    decoded. Raises DataFormatError (one line: what, where, how to fix it) when it is missing, not UTF-8, not JSON,
    nested absurdly deep, or not an object. :func:`read_meta` validates and normalises it; the writers that update
    the file (``casa priors``) read it here so that they write back what they read."""
    data_dir = Path(data_dir)
    meta_path = data_dir / META_NAME
    require(meta_path.is_file(), f"{meta_path} not found: expected an sdfstudio-layout dataset "
             f"(create one with `casa synth --output {shlex.quote(str(data_dir))}`)")
    try:
        meta = json.loads(meta_path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as err:
        raise DataFormatError(f"{meta_path} is not UTF-8 text (byte {err.start}: {err.reason}): JSON files are "
                              "UTF-8; re-save it as UTF-8") from None
    except json.JSONDecodeError as err:
        raise DataFormatError(f"{meta_path} is not valid JSON: {err}") from None
    except RecursionError:
        raise DataFormatError(f"{meta_path} is nested too deeply to be a dataset's meta_data.json") from None
    require(isinstance(meta, dict), f"{meta_path}: expected a JSON object at the top level")
    return meta


def read_meta(data_dir: Path, allow_external_paths: bool = False, check_files: bool = True) -> dict:
    """Read and validate ``meta_data.json`` (module docstring). Returns the dict, normalised:
    ``camera_model`` canonical, every ``camtoworld`` 4x4, ``external_paths`` (list) added.

    ``check_files``: also check that the referenced files exist, the RGB sizes and the prior headers.
    """
    data_dir = Path(data_dir)
    meta_path = data_dir / META_NAME
    meta = load_meta_json(data_dir)
    for key in ("height", "width", "frames", "scene_box"):
        require(key in meta, f"{meta_path}: missing top-level key '{key}'")
    height, width = _positive_int(meta, "height", str(meta_path)), _positive_int(meta, "width", str(meta_path))
    frames = meta["frames"]
    require(isinstance(frames, list), f"{meta_path}: 'frames' must be a list of frame objects, got a "
             f"{ {dict: 'JSON object', str: 'string'}.get(type(frames), type(frames).__name__) }")
    require(len(frames) > 0, f"{meta_path}: 'frames' is empty")
    model = meta.get("camera_model", "OPENCV")
    require(model in CAMERA_MODELS, f"{meta_path}: camera_model {model!r} unsupported; casa-data reads undistorted "
             "pinhole images (OPENCV, OPEN_CV or PINHOLE): undistort the images first")
    meta["camera_model"] = CAMERA_MODELS[model]
    check_scene_box(meta["scene_box"], str(meta_path))
    if "worldtogt" in meta:
        check_worldtogt(meta["worldtogt"], str(meta_path))

    unknown_top = sorted(set(meta) - TOP_LEVEL_KEYS)
    unknown_frame: Dict[str, int] = {}
    external: List[str] = []
    rgb_seen: Dict[str, int] = {}
    for i, frame in enumerate(meta["frames"]):
        where = f"{meta_path}: frames[{i}]"
        require(isinstance(frame, dict), f"{where} is not an object")
        for key in ("rgb_path", "camtoworld", "intrinsics"):
            require(key in frame, f"{where} has no '{key}'")
        for key in set(frame) - FRAME_KEYS:
            unknown_frame[key] = unknown_frame.get(key, 0) + 1
        frame["camtoworld"] = check_camtoworld(frame["camtoworld"], f"{where}.camtoworld").tolist()
        k = check_intrinsics(frame["intrinsics"], width, height, f"{where}.intrinsics")
        check_field_of_view(k, width, height, f"{where}.intrinsics")
        rgb = frame["rgb_path"]
        if isinstance(rgb, str):
            require(rgb not in rgb_seen, f"{where}.rgb_path = {rgb!r} is also frames[{rgb_seen.get(rgb)}].rgb_path: "
                     "every frame needs its own image (a duplicated entry trains one view on another's pixels)")
            rgb_seen[rgb] = i
        for key in PATH_KEYS:
            if key not in frame:
                continue
            path = dataset_path(data_dir, frame[key], f"frames[{i}].{key}", allow_external_paths, external)
            if not check_files:
                continue
            require(not path.is_dir(), f"{meta_path}: frames[{i}].{key} -> {path} is a directory, not a file")
            require(path.is_file(), f"{meta_path}: frames[{i}].{key} -> {path} does not exist")
            if key == "rgb_path":
                check_rgb(path, width, height, f"{where}.rgb_path")
            else:
                check_prior_header(path, key, PRIOR_KEYS[key][1](height, width), f"{where}.{key}")
    check_camera_range(meta, str(meta_path))
    if unknown_top or unknown_frame:
        parts = []
        if unknown_top:
            parts.append("top level: " + ", ".join(unknown_top))
        if unknown_frame:
            parts.append("frames: " + ", ".join(f"{k} (in {n})" for k, n in sorted(unknown_frame.items())))
        _note_once(f"{meta_path}: ignoring unknown keys ({'; '.join(parts)})")
    if external:
        _note_once(f"{meta_path}: using {len(external)} file(s) outside the dataset root (--allow-external-paths): "
                   + "; ".join(external[:3]) + (" ..." if len(external) > 3 else ""))
    meta["external_paths"] = external
    return meta


# ---------------------------------------------------------------------------- everything
def validate_dataset(data_dir: Path, allow_external_paths: bool = False, include_mono_prior: bool = True,
                     check_values: bool = True) -> dict:
    """Everything a training run reads, checked up front: :func:`read_meta`, :func:`read_pairs` and
    (``check_values``) every prior array's values. Returns the meta dict."""
    meta = read_meta(data_dir, allow_external_paths=allow_external_paths)
    read_pairs(data_dir, meta, allow_external_paths=allow_external_paths)
    if check_values:
        h, w = int(meta["height"]), int(meta["width"])
        keys = [k for k in PRIOR_KEYS if include_mono_prior or not k.startswith("mono_")]
        sensor_frames, sensor_valid = 0, 0
        for i, frame in enumerate(meta["frames"]):
            for key in keys:
                if key in frame:
                    path = dataset_path(data_dir, frame[key], f"frames[{i}].{key}", True)
                    array = load_prior(path, key, PRIOR_KEYS[key][1](h, w),
                                       f"{Path(data_dir) / META_NAME}: frames[{i}].{key}")
                    if key == "sensor_depth_path":
                        sensor_frames += 1
                        sensor_valid += int(np.count_nonzero(array > 0))
        require(sensor_frames == 0 or sensor_valid > 0,
                 f"{Path(data_dir) / META_NAME}: the sensor depth of all {sensor_frames} frame(s) has no valid pixel "
                 "(every value is 0 = no reading): remove sensor_depth_path from the frames (and has_sensor_depth); "
                 "evaluation then culls by the cameras' frustums alone, not by frustum and sensor depth")
    return meta


def camera_fingerprint(meta: dict, index: int) -> List:
    """What a frame's camera is for the SAUA cache: [K 3x3, camtoworld 4x4] as plain floats."""
    frame = meta["frames"][index]
    k = np.asarray(frame["intrinsics"], dtype=np.float64)[:3, :3]
    c2w = np.asarray(frame["camtoworld"], dtype=np.float64)
    return [k.tolist(), c2w.tolist()]


__all__ = [
    "CAMERA_MODELS", "DataFormatError", "MAX_IMAGE_SIDE", "META_NAME", "ROTATION_TOLERANCE", "camera_fingerprint",
    "check_camera_range", "check_camtoworld", "check_field_of_view", "check_intrinsics", "check_prior_header", "check_rgb",
    "check_scene_box", "check_worldtogt", "dataset_path", "load_prior", "npy_header",
    "read_meta", "require", "validate_dataset",
]
