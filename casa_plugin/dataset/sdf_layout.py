"""Writing the sdfstudio / MonoSDF layout: what the converters share.

The converters (``convert_monosdf``, ``convert_nerfstudio``) and the prior import
(``priors_import``) produce a dataset folder that ``casa-data`` reads:

    meta_data.json     cameras (OpenCV axes, normalised frame), worldtogt, scene_box, pairs
    pairs.txt          "ref src1 src2 ..." per line, sources ranked by co-visibility

This module holds the pieces they have in common: the atomic ``meta_data.json`` write,
linking or copying files, the co-visibility ``pairs``, principal-point checks and the
"what was written / what to run next" report. numpy and cv2 only (no torch, no nerfstudio).
"""

from __future__ import annotations

import json
import math
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from casa_plugin.dataset.paths import DataFormatError
from casa_plugin.dataset.validate import META_NAME, load_meta_json

PAIRS_NAME = "pairs.txt"
#: pairs: at most this many source views per reference view, each seeing at least this
#: fraction of the reference view's sample points
MAX_PAIRS, MIN_COVISIBILITY = 8, 0.05
#: a point is hidden from a view when its z-depth exceeds (1 + this) x the view's depth at its pixel
OCCLUSION_TOLERANCE = 0.05
#: the scene box of MonoSDF-normalised indoor scenes (the scene fits the unit cube; sdfstudio writes the same)
DEFAULT_SCENE_BOX = {"aabb": [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], "near": 0.05, "far": 2.5, "radius": 1.0,
                     "collider_type": "box"}


class ConversionError(ValueError):
    """Input that cannot be converted; the message names the file and how to fix it."""


Log = Callable[[str], None]


def jsonable(obj, number: Callable[[float], float] = float):
    """``obj`` with numpy arrays, scalars and paths turned into JSON types (what ``write_meta`` writes);
    finite floats pass through ``number`` (e.g. a rounding for stable bytes), non-finite ones are refused."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v, number) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v, number) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist(), number)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        if not math.isfinite(float(obj)):
            raise ConversionError(f"non-finite value {obj} in meta data")
        return number(float(obj))
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_meta(folder: Path, meta: Dict) -> Path:
    """Write ``folder/meta_data.json`` atomically (temporary sibling + ``os.replace``).

    Floats are written with Python's shortest round-trip repr, so matrices survive a
    write/read exactly. Returns the path written.
    """
    from casa_plugin.fileio import atomic_write_bytes

    path = Path(folder) / META_NAME
    atomic_write_bytes(path, (json.dumps(jsonable(meta), indent=2, sort_keys=True) + "\n").encode())
    return path


def read_meta_json(folder: Path) -> Dict:
    """``meta_data.json`` as a dict (``validate.load_meta_json``: the one decoder of the file), its errors as a
    converter's ConversionError."""
    try:
        return load_meta_json(Path(folder))
    except DataFormatError as err:
        raise ConversionError(str(err)) from None


def begin_output(output: Path, force: bool) -> Tuple[Path, Path]:
    """(final folder, hidden staging sibling to write into) for a converter's output.

    The final folder must be absent or empty, or (with ``force``) hold a dataset. Everything is
    written into the staging folder and :func:`commit_output` renames it into place, so an
    interrupted or failed conversion never leaves a half-written dataset (nor removes the old one).
    """
    final = Path(output).expanduser().absolute()
    if final.exists() and not final.is_dir():
        raise ConversionError(f"output {final} exists and is not a folder; choose another --output")
    if final.is_dir() and any(final.iterdir()):
        if not force:
            raise ConversionError(f"output folder {final} is not empty; pass --force to replace the dataset "
                                  "in it, or choose another --output")
        if not (final / META_NAME).is_file():
            raise ConversionError(f"refusing to replace {final}: it is not empty and has no {META_NAME}; "
                                  "empty it yourself or choose another --output")
    final.parent.mkdir(parents=True, exist_ok=True)
    stage = final.parent / f".{final.name}.convert-tmp-{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir()
    return final, stage


def commit_output(stage: Path, final: Path) -> None:
    """Move the staged dataset to ``final`` (replacing a previous dataset there)."""
    if final.exists():
        old = final.parent / f".{final.name}.convert-old-{os.getpid()}"
        os.replace(final, old)
        os.replace(stage, final)
        shutil.rmtree(old)
    else:
        os.replace(stage, final)


def abort_output(stage: Path) -> None:
    shutil.rmtree(stage, ignore_errors=True)


@contextmanager
def staged_output(output: Path, force: bool) -> Iterator[Tuple[Path, Path]]:
    """``with staged_output(OUT, force) as (final, stage):`` write the dataset into ``stage``; on success
    it is moved onto ``final`` (:func:`commit_output`), on any failure the stage is removed and ``final``
    is as it was (:func:`begin_output` says what ``final`` may hold)."""
    final, stage = begin_output(output, force)
    try:
        yield final, stage
    except BaseException:
        abort_output(stage)
        raise
    commit_output(stage, final)


def place_file(src: Path, dst: Path, copy: bool) -> None:
    """Put ``src`` at ``dst``: a hard link (no space, and inside the dataset for its path checks, which a symbolic
    link to the source would leave), a copy where the two are on different file systems, or a copy (``copy``)."""
    src = Path(src).absolute()
    dst = Path(dst)
    if dst.is_symlink() or dst.exists():
        dst.unlink()
    if not copy:
        try:
            os.link(src, dst)
            return
        except OSError:  # another file system (EXDEV), or links not allowed: copy
            pass
    shutil.copyfile(src, dst)


def check_principal_point(K: np.ndarray, width: int, height: int, where: str, hint: str = "") -> None:
    """Refuse intrinsics whose principal point lies outside the image (a wrong crop/resize)."""
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if not (0.0 < cx < width and 0.0 < cy < height):
        raise ConversionError(f"{where}: principal point (cx, cy) = ({cx:.2f}, {cy:.2f}) lies outside the "
                              f"{width}x{height} image; the intrinsics do not belong to these images{hint}")
    fx, fy = float(K[0, 0]), float(K[1, 1])
    if not (fx > 0 and fy > 0):
        raise ConversionError(f"{where}: focal lengths must be positive, got fx={fx}, fy={fy}")


def intrinsics4(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    k = np.eye(4)
    k[0, 0], k[1, 1], k[0, 2], k[1, 2] = fx, fy, cx, cy
    return k


def pixel_rays(K: np.ndarray, c2w: np.ndarray, width: int, height: int, stride: int):
    """World-frame ray origins (3,) and unit directions (N, 3) through a grid of pixel centres
    (column j, row i at (j + 0.5, i + 0.5)), with their camera-z components (N,)."""
    u, v = np.meshgrid(np.arange(0, width, stride) + 0.5, np.arange(0, height, stride) + 0.5)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    d_cam = pix @ np.linalg.inv(np.asarray(K, dtype=np.float64)[:3, :3]).T
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    d_world = d_cam @ np.asarray(c2w, dtype=np.float64)[:3, :3].T
    return np.asarray(c2w, dtype=np.float64)[:3, 3], d_world, d_cam[:, 2]


def box_exit_points(K: np.ndarray, c2w: np.ndarray, width: int, height: int, aabb, stride: int = 8) -> np.ndarray:
    """Where the rays of a pixel grid leave the box ``aabb`` (2, 3): (N, 3) world points.

    For an indoor scene normalised into its box the walls are near the box, so these points
    stand in for the visible surface when nothing better (sensor depth, sparse points) is known.
    For a camera outside the box (object-centric scans) the far side of the box is used;
    rays that miss the box are dropped.
    """
    origin, dirs, _ = pixel_rays(K, c2w, width, height, stride)
    lo, hi = np.asarray(aabb, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo[None] - origin[None]) / dirs
        t2 = (hi[None] - origin[None]) / dirs
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    ok = np.isfinite(t_far) & (t_far > 0) & (t_near <= t_far)
    return origin[None] + t_far[ok, None] * dirs[ok]


def visible_fraction(points: np.ndarray, K: np.ndarray, c2w: np.ndarray, width: int, height: int,
                     depth: Optional[np.ndarray] = None, rel_tol: Optional[float] = None) -> float:
    """Fraction of world points (N, 3) that project in front of and inside a view.

    With the view's own z-depth map ``depth`` (H, W) a point also has to pass
    ``z <= (1 + rel_tol) depth[pixel]`` (not hidden behind the visible surface).
    """
    if len(points) == 0:
        return 0.0
    rel_tol = OCCLUSION_TOLERANCE if rel_tol is None else rel_tol
    w2c = np.linalg.inv(np.asarray(c2w, dtype=np.float64))
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    front = z > 1e-6
    uv = cam[front] @ np.asarray(K, dtype=np.float64)[:3, :3].T
    u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    if depth is not None and np.any(inside):
        zz = z[front][inside]
        d = depth[np.floor(v[inside]).astype(int), np.floor(u[inside]).astype(int)]
        seen = ~((d > 0) & (zz > (1.0 + rel_tol) * d))
        return float(np.count_nonzero(seen)) / float(len(points))
    return float(np.count_nonzero(inside)) / float(len(points))


def covisibility_pairs(Ks: Sequence[np.ndarray], c2ws: Sequence[np.ndarray], width: int, height: int,
                       points: Sequence[np.ndarray], depths: Optional[Sequence[np.ndarray]] = None,
                       max_pairs: int = MAX_PAIRS, min_covisibility: float = MIN_COVISIBILITY,
                       max_points: int = 1024) -> List[List[int]]:
    """Source views per reference view, ranked by co-visibility.

    ``points[i]`` are world points (N_i, 3) on what view i sees (at most ``max_points`` of them,
    evenly subsampled, are used); view j's score for reference i is the fraction of them that j
    sees (:func:`visible_fraction`'s rule, with j's depth map when ``depths`` is given). Views
    scoring below ``min_covisibility`` are left out; ties are broken by index. Returns
    ``pairs[i] = [j, ...]`` (at most ``max_pairs``). All views j are scored at once per i.
    """
    n = len(c2ws)
    w2c = np.linalg.inv(np.stack([np.asarray(c, dtype=np.float64) for c in c2ws]))  # (n, 4, 4)
    K = np.stack([np.asarray(k, dtype=np.float64)[:3, :3] for k in Ks])  # (n, 3, 3)
    pairs: List[List[int]] = []
    for i in range(n):
        pts = np.asarray(points[i], dtype=np.float64).reshape(-1, 3)
        if len(pts) > max_points:
            pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(np.int64)]
        if len(pts) == 0:
            pairs.append([])
            continue
        cam = np.einsum("vab,nb->vna", w2c[:, :3, :3], pts) + w2c[:, None, :3, 3]  # (n, N, 3)
        z = cam[..., 2]
        uvw = np.einsum("vab,vnb->vna", K, cam)
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = uvw[..., 0] / uvw[..., 2], uvw[..., 1] / uvw[..., 2]
        seen = (z > 1e-6) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        if depths is not None:
            for j in range(n):
                ok = seen[j]
                if np.any(ok):
                    d = depths[j][np.floor(v[j, ok]).astype(int), np.floor(u[j, ok]).astype(int)]
                    hidden = (d > 0) & (z[j, ok] > (1.0 + OCCLUSION_TOLERANCE) * d)
                    seen[j, np.flatnonzero(ok)[hidden]] = False
        score = seen.mean(axis=1)
        order = [j for j in np.lexsort((np.arange(n), -np.round(score, 9))) if j != i and score[j] >= min_covisibility]
        pairs.append([int(j) for j in order[:max_pairs]])
    return pairs


def write_pairs(folder: Path, pairs: Sequence[Sequence[int]]) -> Path:
    """``pairs.txt``: one line per reference view, ``ref src1 src2 ...`` (what ``casa-data`` reads)."""
    from casa_plugin.fileio import atomic_write_bytes

    path = Path(folder) / PAIRS_NAME
    text = "".join(" ".join(str(v) for v in [i, *row]) + "\n" for i, row in enumerate(pairs))
    atomic_write_bytes(path, text.encode())
    return path


def add_pairs(folder: Path, meta: Dict, rows: Sequence[Sequence[int]], written: List[str], how: str) -> None:
    """Write ``pairs.txt``, point ``meta["pairs"]`` at it and say so in ``written`` (``how``: how the
    source views were chosen)."""
    write_pairs(folder, rows)
    meta["pairs"] = PAIRS_NAME
    written.append(f"{PAIRS_NAME}: {np.mean([len(r) for r in rows]):.1f} source views per view on average ({how})")


def validate_written(folder: Path) -> None:
    """Read the written dataset back through the project's dataset validator (cameras, image sizes,
    prior headers, pairs), so a converter never leaves a dataset that training would refuse."""
    from casa_plugin.dataset.pairs import read_pairs
    from casa_plugin.dataset.validate import DataFormatError, read_meta

    try:
        meta = read_meta(folder)
        read_pairs(folder, meta)
    except DataFormatError as err:
        raise ConversionError(f"the converted dataset in {folder} does not validate: {err}") from None


def report(log: Log, command: str, output: Path, written: Sequence[str], next_commands: Sequence[str]) -> None:
    """Print what a command wrote and the command(s) to run next."""
    log(f"casa {command}: wrote {output}")
    for line in written:
        log(f"  {line}")
    if next_commands:
        log("next:")
        for cmd in next_commands:
            log(f"  {cmd}")
