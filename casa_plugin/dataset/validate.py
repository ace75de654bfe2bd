"""Reading and validating an sdfstudio / MonoSDF-layout dataset: one validator for every reader.

The dataparser (``casa-data``), ``casa precompute``, ``casa eval --data`` and ``casa train`` all
read ``meta_data.json`` through :func:`read_meta`, so a dataset is accepted or refused the same
way everywhere. Every refusal is a :class:`DataFormatError` whose message is ONE line: what is
wrong, where (file, ``frames[i]``, key) and how to fix it.

What :func:`read_meta` checks (nothing is loaded beyond file headers):

* top level: ``height``/``width`` positive integers of at most :data:`MAX_IMAGE_SIDE` pixels
  (every per-image buffer of training and of the culling paths is sized by them),
  ``camera_model`` OPENCV (alias OPEN_CV) or PINHOLE, ``frames`` non-empty, ``scene_box``,
  ``worldtogt`` a finite 4x4 when present; unknown keys are listed once as ignored;
* per frame: ``camtoworld`` 4x4 (3x4 accepted and completed), finite, its rotation orthonormal
  within :data:`ROTATION_TOLERANCE` with det +1; ``intrinsics`` 3x3/4x4, finite, fx, fy > 0 and
  the principal point inside the image; the RGB file's size equals ``width`` x ``height``;
  prior files are ``.npy`` with a float dtype, the expected shape and a complete data block;
* paths stay inside the dataset root (no absolute paths, no ``..`` escaping it) unless
  ``allow_external_paths``; the external ones are then recorded in ``meta["external_paths"]``.

Values (NaN/Inf, normals stored in [-1, 1]) are checked when an array is loaded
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

META_NAME = "meta_data.json"
#: largest accepted image side, pixels: bounds every per-image allocation (a 16k x 16k float32
#: depth buffer is 1 GiB; a mistyped size would otherwise ask for tens of GB)
MAX_IMAGE_SIDE = 16384
#: max |R R^T - I| of a camtoworld rotation
ROTATION_TOLERANCE = 1e-4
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


class DataFormatError(ValueError):
    """The dataset on disk does not match the sdfstudio layout; the message says where and how to fix."""


def require(condition: bool, message: str) -> None:
    """Raise a DataFormatError with ``message`` unless ``condition``."""
    if not condition:
        raise DataFormatError(message)


def _note_once(message: str) -> None:
    if message not in _already_noted:
        _already_noted.add(message)
        print(f"casa-data: note: {message}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- paths
def dataset_path(data_dir: Path, value, where: str, allow_external: bool, external: Optional[List[str]] = None
                 ) -> Path:
    """The file a path entry of meta_data.json names, refusing one outside the dataset root.

    A relative path that stays inside ``data_dir`` is always fine (symbolic links inside the
    folder are followed as usual). An absolute path, or one whose ``..`` leave the root, is
    refused unless ``allow_external``; then it is appended to ``external``.
    """
    require(isinstance(value, str) and value.strip() != "", f"{where}: expected a file name, got {value!r}")
    rel = Path(value)
    root = os.path.normpath(os.path.abspath(data_dir))
    full = os.path.normpath(os.path.join(root, value))
    inside = not rel.is_absolute() and (full == root or full.startswith(root + os.sep))
    if not inside:
        require(allow_external, f"{where} = {value!r} points outside the dataset root {root}: move the file into "
                 "the dataset and use a relative path, or pass --allow-external-paths to accept it")
        if external is not None:
            external.append(f"{where} = {full}")
    return Path(full)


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
    require(0 <= cx <= width and 0 <= cy <= height,
             f"{where}: principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {width}x{height} image; the "
             "intrinsics do not match height/width (resized or cropped images?)")
    return k


def image_size(path: Path, where: str) -> Tuple[int, int]:
    """(width, height) of an image from its header."""
    from PIL import Image

    try:
        with Image.open(path) as img:
            return int(img.size[0]), int(img.size[1])
    except Exception as err:  # noqa: BLE001 - any decoder failure is the user's file
        raise DataFormatError(f"{where}: cannot read the image {path} ({err})") from None


# ---------------------------------------------------------------------------- meta
def _positive_int(meta: Dict, key: str, where: str) -> int:
    value = meta[key]
    require(isinstance(value, int) and not isinstance(value, bool) and value > 0,
             f"{where}: '{key}' must be a positive integer, got {value!r}")
    require(value <= MAX_IMAGE_SIDE, f"{where}: '{key}' = {value} exceeds {MAX_IMAGE_SIDE} pixels per side; "
             "downscale the images (and intrinsics) first")
    return value


def read_meta(data_dir: Path, allow_external_paths: bool = False, check_files: bool = True) -> dict:
    """Read and validate ``meta_data.json`` (module docstring). Returns the dict, normalised:
    ``camera_model`` canonical, every ``camtoworld`` 4x4, ``external_paths`` (list) added.

    ``check_files``: also check that the referenced files exist, the RGB sizes and the prior headers.
    """
    data_dir = Path(data_dir)
    meta_path = data_dir / META_NAME
    require(meta_path.is_file(), f"{meta_path} not found: expected an sdfstudio-layout dataset "
             f"(create one with `casa synth --output {shlex.quote(str(data_dir))}`)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise DataFormatError(f"{meta_path} is not valid JSON: {err}") from None
    require(isinstance(meta, dict), f"{meta_path}: expected a JSON object at the top level")
    for key in ("height", "width", "frames", "scene_box"):
        require(key in meta, f"{meta_path}: missing top-level key '{key}'")
    height, width = _positive_int(meta, "height", str(meta_path)), _positive_int(meta, "width", str(meta_path))
    require(isinstance(meta["frames"], list) and len(meta["frames"]) > 0, f"{meta_path}: 'frames' is empty")
    model = meta.get("camera_model", "OPENCV")
    require(model in CAMERA_MODELS, f"{meta_path}: camera_model {model!r} unsupported; casa-data reads undistorted "
             "pinhole images (OPENCV, OPEN_CV or PINHOLE): undistort the images first")
    meta["camera_model"] = CAMERA_MODELS[model]
    require(isinstance(meta["scene_box"], dict), f"{meta_path}: 'scene_box' must be an object with 'aabb'")
    if "aabb" in meta["scene_box"]:
        aabb = np.asarray(meta["scene_box"]["aabb"], dtype=np.float64)
        require(aabb.shape == (2, 3) and bool(np.all(np.isfinite(aabb))) and bool(np.all(aabb[1] > aabb[0])),
                 f"{meta_path}: scene_box.aabb must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min < max")
    if "worldtogt" in meta:
        wtg = np.asarray(meta["worldtogt"], dtype=np.float64)
        require(wtg.shape == (4, 4), f"{meta_path}: worldtogt is not 4x4")
        require(bool(np.all(np.isfinite(wtg))), f"{meta_path}: worldtogt has NaN/Inf entries")

    unknown_top = sorted(set(meta) - TOP_LEVEL_KEYS)
    unknown_frame: Dict[str, int] = {}
    external: List[str] = []
    for i, frame in enumerate(meta["frames"]):
        where = f"{meta_path}: frames[{i}]"
        require(isinstance(frame, dict), f"{where} is not an object")
        for key in ("rgb_path", "camtoworld", "intrinsics"):
            require(key in frame, f"{where} has no '{key}'")
        for key in set(frame) - FRAME_KEYS:
            unknown_frame[key] = unknown_frame.get(key, 0) + 1
        frame["camtoworld"] = check_camtoworld(frame["camtoworld"], f"{where}.camtoworld").tolist()
        check_intrinsics(frame["intrinsics"], width, height, f"{where}.intrinsics")
        for key in PATH_KEYS:
            if key not in frame:
                continue
            path = dataset_path(data_dir, frame[key], f"frames[{i}].{key}", allow_external_paths, external)
            if not check_files:
                continue
            require(path.is_file(), f"{meta_path}: frames[{i}].{key} -> {path} does not exist")
            if key == "rgb_path":
                w, h = image_size(path, f"{where}.rgb_path")
                require((w, h) == (width, height),
                         f"{where}.rgb_path: {path} is {w}x{h}, {META_NAME} says {width}x{height} (width x height); "
                         "resize the image (and scale its intrinsics), or fix height/width")
            else:
                check_prior_header(path, key, PRIOR_KEYS[key][1](height, width), f"{where}.{key}")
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


# ---------------------------------------------------------------------------- pairs
def _frame_of_name(token: str, by_name: Dict[str, int], num: int, where: str) -> int:
    """Frame index of a pairs token: an index, an RGB file name of the dataset, or (sdfstudio's
    rule) an image name whose part before the first '.' is the frame index (``000032.png``)."""
    if token.lstrip("-").isdigit():
        return int(token)
    if token in by_name:
        return by_name[token]
    stem = token.split(".")[0]
    require(stem.isdigit(), f"{where}: {token!r} is neither a frame index nor an image name of the dataset")
    return int(stem)


def read_pairs(data_dir: Path, meta: dict, allow_external_paths: bool = False) -> Optional[List[List[int]]]:
    """Source views per image from ``meta['pairs']``: ``pairs[ref] = [src, ...]`` best first, or None.

    Accepted forms:

    * ``null`` or absent: no pairs;
    * a file name, one line per reference view: ``ref src1 src2 ...``. Tokens are frame indices
      (``3`` or ``000003``, casa's own files) or image names (``000003.png``, sdfstudio's
      ``pairs.txt``; a name is matched against the frames' RGB file names, else its part before
      the first '.' is the frame index, as sdfstudio reads it). Order: index files are read best
      first; name files follow sdfstudio's ``pairs_sorted_ascending`` (sources sorted by
      ascending similarity, the best last) and are flipped. ``"pairs_sorted_ascending"`` in
      meta_data.json overrides either default. (sdfstudio's own flip, ``[:1:-1]``, also drops
      the least similar source; casa keeps it, last.)
    * an inline list, one row per frame (row i = the sources of frame i, best first): lists of
      ints, or strings of space-separated ints.

    Refused, each with one line: ``pairs: true`` or other types, negative or out-of-range
    indices, a source equal to its reference, a row for a frame that does not exist, two rows
    for the same frame.
    """
    if "pairs" not in meta or meta["pairs"] is None:
        return None
    pairs = meta["pairs"]
    num = len(meta["frames"])
    meta_path = Path(data_dir) / META_NAME
    ascending = meta.get("pairs_sorted_ascending")
    require(ascending is None or isinstance(ascending, bool),
             f"{meta_path}: pairs_sorted_ascending must be true or false, got {ascending!r}")
    rows: Dict[int, List[int]] = {}
    if isinstance(pairs, str):
        path = dataset_path(data_dir, pairs, "pairs", allow_external_paths)
        require(path.is_file(), f"{meta_path}: pairs -> {path} does not exist")
        by_name = {Path(f["rgb_path"]).name: i for i, f in enumerate(meta["frames"]) if isinstance(f, dict)}
        names = False
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            tokens = line.split()
            if not tokens:
                continue
            where = f"{path}: line {lineno}"
            names = names or any(not t.lstrip("-").isdigit() for t in tokens)
            row = [_frame_of_name(t, by_name, num, where) for t in tokens]
            ref = row[0]
            require(0 <= ref < num, f"{where}: reference {tokens[0]!r} is not a frame of the dataset "
                     f"(it has {num} frames, 0..{num - 1}); remove the line or add the frame")
            require(ref not in rows, f"{where}: a second row for frame {ref}; keep one line per reference view")
            rows[ref] = _checked_sources(row[1:], ref, num, where, tokens[1:])
        if ascending if ascending is not None else names:
            rows = {ref: src[::-1] for ref, src in rows.items()}
    elif isinstance(pairs, list):
        require(len(pairs) <= num, f"{meta_path}: pairs has {len(pairs)} rows for {num} frames; row i holds the "
                 "sources of frame i")
        for ref, row in enumerate(pairs):
            where = f"{meta_path}: pairs[{ref}]"
            if isinstance(row, str):
                tokens = row.split()
            elif isinstance(row, list):
                tokens = row
            else:
                raise DataFormatError(f"{where}: expected a list of frame indices or a string of space-separated "
                                      f"indices, got {row!r}")
            values = []
            for t in tokens:
                ok = (isinstance(t, int) and not isinstance(t, bool)) or (isinstance(t, str) and t.lstrip("-").isdigit())
                require(ok, f"{where}: {t!r} is not a frame index")
                values.append(int(t))
            rows[ref] = _checked_sources(values, ref, num, where, tokens)
            if ascending:
                rows[ref] = rows[ref][::-1]
    else:
        raise DataFormatError(f"{meta_path}: pairs must be null, a file name (pairs.txt) or a list of rows, got "
                              f"{pairs!r}")
    return [rows.get(i, []) for i in range(num)]


def _checked_sources(values: Sequence[int], ref: int, num: int, where: str, tokens: Sequence) -> List[int]:
    for v, t in zip(values, tokens):
        require(0 <= v < num, f"{where}: source {t!r} is out of range (frames 0..{num - 1}); fix or drop it")
        require(v != ref, f"{where}: frame {ref} lists itself as a source")
    require(len(set(values)) == len(values), f"{where}: a source is listed twice ({list(values)})")
    return list(values)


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
        for i, frame in enumerate(meta["frames"]):
            for key in keys:
                if key in frame:
                    path = dataset_path(data_dir, frame[key], f"frames[{i}].{key}", True)
                    load_prior(path, key, PRIOR_KEYS[key][1](h, w), f"{Path(data_dir) / META_NAME}: frames[{i}].{key}")
    return meta


def camera_fingerprint(meta: dict, index: int) -> List:
    """What a frame's camera is for the SAUA cache: [K 3x3, camtoworld 4x4] as plain floats."""
    frame = meta["frames"][index]
    k = np.asarray(frame["intrinsics"], dtype=np.float64)[:3, :3]
    c2w = np.asarray(frame["camtoworld"], dtype=np.float64)
    return [k.tolist(), c2w.tolist()]


__all__ = [
    "CAMERA_MODELS", "DataFormatError", "MAX_IMAGE_SIDE", "META_NAME", "ROTATION_TOLERANCE", "camera_fingerprint",
    "check_camtoworld", "check_intrinsics", "check_prior_header", "dataset_path", "load_prior", "npy_header",
    "read_meta", "read_pairs", "require", "validate_dataset",
]
