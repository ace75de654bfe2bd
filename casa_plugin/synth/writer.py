"""``generate_dataset``: build a synthetic scene and write it in the sdfstudio/MonoSDF layout.

Output folder (all per-frame files are prefixed with the zero-padded frame index)::

    meta_data.json              cameras (normalised frame), scene box, casa_synth record
    pairs.txt                   "ref src1 src2 ..." (zero-padded indices), <= 8 sources
    gt_mesh.ply                 GT surface, METRIC GT frame, binary PLY
    gt_mesh_parts.npz           per-face part labels of gt_mesh.ply (thin: legs, poles, rods, slats, bars < 3 cm)
    000000_rgb.png              (H, W, 3) uint8 RGB (stored as cv2 BGR PNG)
    000000_sensor_depth.npy     (H, W) float32, z-depth in NORMALISED units (metric * s)
    000000_depth.npy            (H, W) float32, simulated monocular depth (affine-invariant)
    000000_normal.npy           (3, H, W) float32 in [0, 1], simulated normal, camera frame, (n+1)/2
    000000_kappa.npy            (H, W) float32 in [1.01, 100], simulated AngMF-like kappa
    000000_prior_error.npy      (H, W) uint8, 1 where the prior is wrong
    000000_primitive_id.npy     (H, W) int16, GT primitive id (index into casa_synth/primitives)
    000000_gt_normal.npy        (3, H, W) float32, GT unit normal, WORLD frame, facing the camera

Normalisation: ``x_n = s (x_gt - c)``, ``c`` the room centre, ``s = 2 / (1.1 max extent)``;
``worldtogt = [[1/s, 0, 0, c_x], [0, 1/s, 0, c_y], [0, 0, 1/s, c_z], [0, 0, 0, 1]]`` maps
normalised -> metric. ``camtoworld`` (OpenCV axes) is normalised: centre ``s (C - c)``,
rotation unchanged.

Determinism: every random draw comes from ``numpy.random.default_rng([seed, stream, ...])``
(independent named streams, so e.g. the layout does not depend on the number of views);
floats in JSON are rounded to 12 significant digits and keys sorted, and the renderer
uses the rounded camera values, so the same seed gives the same bytes for every file.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from casa_plugin.dataset.sdf_layout import commit_output, jsonable

from . import priors as priors_mod
from .cameras import HFOV_DEG, Camera, CameraPath, sample_cameras
from .render import ValueNoise, render_geometry, render_view
from . import kappa as kappa_sim
from .presets import PRESETS as PRESET_TABLE
from .scene import Primitive, SceneLayout, gt_mesh_with_parts

GENERATOR_VERSION = "casa-synth 1.0"

#: public preset table: name -> defaults and a one-line description (the presets themselves: presets.PRESETS)
PRESETS: Dict[str, Dict] = {name: {"description": p.description, "width": p.width, "height": p.height,
                                   "num_views": p.num_views} for name, p in PRESET_TABLE.items()}

#: the per-face part labels written beside gt_mesh.ply (read by `casa eval --parts`): arrays
#: thin (F,) bool, face_primitive (F,) int32, primitive_names (P,) str, primitive_kinds (P,) str
GT_PARTS_FILE = "gt_mesh_parts.npz"

# independent RNG streams: default_rng([seed, STREAM, ...])
STREAM_LAYOUT, STREAM_TEXTURE, STREAM_CAMERAS, STREAM_PRIOR, STREAM_IMAGE_NOISE, STREAM_KAPPA = 0, 1, 2, 3, 4, 5
#: std of the additive RGB noise (in [0, 1] units, ~1 grey level)
IMAGE_NOISE_STD = 0.004
#: RGB supersampling factor (S x S rays per pixel)
SUPERSAMPLE = 3
#: pairs.txt: at most this many sources, each with co-visibility >= MIN_COVISIBILITY
MAX_PAIRS, MIN_COVISIBILITY = 8, 0.05


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    """Like ``np.savez`` (readable with ``np.load(..., allow_pickle=False)``) but byte-deterministic: the zip
    entries carry a fixed time stamp instead of the time of writing."""
    import io
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as archive:
        for name, array in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asarray(array), allow_pickle=False)
            archive.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), buffer.getvalue())


class SynthConfigError(ValueError):
    """Invalid generator arguments (preset, sizes)."""


class DatasetExistsError(FileExistsError):
    """The output folder exists and must not be replaced."""


# ------------------------------------------------------------------------- helpers
def round12(x: float) -> float:
    """Round to 12 significant digits (and turn -0.0 into 0.0) for stable JSON bytes."""
    return float(f"{float(x):.12g}") + 0.0


def write_json(path: Path, obj) -> None:
    """Sorted keys, 2-space indent, 12-significant-digit floats, trailing newline."""
    path.write_text(json.dumps(jsonable(obj, number=round12), sort_keys=True, indent=2) + "\n")


def _round_matrix(m: np.ndarray) -> np.ndarray:
    return np.vectorize(round12)(np.asarray(m, dtype=np.float64))


def covisibility(points: np.ndarray, cam: Camera, depth: np.ndarray, rel_tol: float = 0.03,
                 abs_tol: float = 0.01) -> float:
    """Fraction of world points (N, 3) seen by ``cam``: inside the image and passing
    ``|z - depth[pixel]| <= rel_tol z + abs_tol`` against its GT z-depth (H, W) (metric).

    The tolerance absorbs the depth change within a pixel on grazing surfaces (the point
    is compared with the depth at the pixel centre); real occluders are much nearer.
    """
    u, v, z = cam.project(points)
    ok = (z > 1e-6) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    if not np.any(ok):
        return 0.0
    j = np.floor(u[ok]).astype(np.int64)
    i = np.floor(v[ok]).astype(np.int64)
    zz = z[ok]
    vis = np.abs(zz - depth[i, j]) <= rel_tol * zz + abs_tol
    return float(np.count_nonzero(vis)) / float(points.shape[0])


def compute_pairs(cams: Sequence[Camera], depths: Sequence[np.ndarray], stride: int = 2) -> List[List[int]]:
    """For each reference view, up to MAX_PAIRS sources ranked by co-visibility (desc)."""
    pairs = []
    for i, cam in enumerate(cams):
        u, v = np.meshgrid(np.arange(0, cam.width, stride) + 0.5, np.arange(0, cam.height, stride) + 0.5)
        t = depths[i][::stride, ::stride]
        pts = cam.C[None, :] + t.reshape(-1, 1) * cam.rays(u, v).reshape(-1, 3)
        scores = []
        for j, other in enumerate(cams):
            if j != i:
                c = covisibility(pts, other, depths[j])
                if c >= MIN_COVISIBILITY:
                    scores.append((-round(c, 9), j))
        pairs.append([j for _, j in sorted(scores)[:MAX_PAIRS]])
    return pairs


def _check_output(output: Path, force: bool) -> None:
    if output.exists() and not output.is_dir():
        raise DatasetExistsError(f"output path {output} exists and is not a folder; choose another output folder")
    if output.is_dir() and any(output.iterdir()):
        if not force:
            raise DatasetExistsError(
                f"output folder {output} is not empty; pass --force (force=True) to replace it, "
                "or choose another output folder")
        if not (output / "meta_data.json").is_file():
            # --force replaces datasets, never arbitrary folders (protects e.g. --output ~)
            raise DatasetExistsError(
                f"refusing to replace {output}: it is not empty and has no meta_data.json, so it does not look "
                "like a dataset; empty or remove it yourself, or choose another output folder")


def _resolve_size(preset: str, width: Optional[int], height: Optional[int], num_views: Optional[int]):
    d = PRESETS[preset]
    if width is None and height is None:
        width, height = d["width"], d["height"]
    elif height is None:
        height = int(round(width * d["height"] / d["width"]))
    elif width is None:
        width = int(round(height * d["width"] / d["height"]))
    if num_views is None:
        num_views = d["num_views"]
    for name, val, lo, hi in (("width", width, 16, 4096), ("height", height, 16, 4096), ("num_views", num_views, 1, 10000)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or not lo <= int(val) <= hi:
            raise SynthConfigError(f"{name} must be an integer in [{lo}, {hi}], got {val!r}")
    return int(width), int(height), int(num_views)


# --------------------------------------------------------------------------- main
def generate_dataset(output: Path, preset: str = "room", seed: int = 0, width: Optional[int] = None,
                     height: Optional[int] = None, num_views: Optional[int] = None, force: bool = False,
                     verbose: bool = True, kappa_model: str = kappa_sim.KAPPA_MODELS[0],
                     kappa_quality: str = kappa_sim.KAPPA_QUALITIES[0],
                     prior_error: Optional[Dict[str, float]] = None) -> Path:
    """Generate a synthetic indoor dataset in ``output`` and return its path.

    Args:
        output: dataset folder; must be absent or empty unless ``force`` (then it must be
            a previous dataset, i.e. contain ``meta_data.json``).
        preset: a name of :data:`PRESETS` (``tiny``, ``room``, ``lounge``, ``office``, ``studio``).
        seed: non-negative integer; the same seed gives byte-identical files.
        width, height: image size; if only one is given the other keeps the preset's
            aspect ratio. num_views: number of images.
        force: replace an existing dataset.
        verbose: print one progress line per stage / per batch of images.
        kappa_model, kappa_quality: the simulated AngMF kappa (:mod:`casa_plugin.synth.kappa`): ``visible``
            (from what the image shows; quality ``published`` or ``strong``) or ``oracle`` (from the prior's
            realised error, the model of datasets written before ``visible``).
        prior_error: error-model parameters that replace the preset's (names of
            :data:`casa_plugin.synth.priors.ERROR_MODEL_PARAMS`, e.g. ``{"depth_distortion_amplitude": 0.1}``);
            ``meta_data.json`` records the parameters used.
    Raises:
        SynthConfigError: bad preset/sizes/seed. DatasetExistsError: output not replaceable.
    """
    t_start = time.perf_counter()
    log = (lambda msg: print(f"casa synth: {msg}", flush=True)) if verbose else (lambda msg: None)
    if preset not in PRESETS:
        raise SynthConfigError(f"unknown preset {preset!r}; choose one of {', '.join(sorted(PRESETS))}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SynthConfigError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    try:
        kappa_sim.check(kappa_model, kappa_quality)
    except ValueError as err:
        raise SynthConfigError(str(err)) from None
    width, height, num_views = _resolve_size(preset, width, height, num_views)
    prior_error = _check_prior_error(prior_error, PRESET_TABLE[preset].error_model)
    output = Path(output).expanduser().absolute()
    _check_output(output, force)
    output.parent.mkdir(parents=True, exist_ok=True)

    # write into a hidden sibling and rename at the end, so that an interrupted run never
    # leaves a folder that looks like a complete dataset
    tmp = output.parent / f".{output.name}.synth-tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        meta = _generate_into(tmp, preset, seed, width, height, num_views, log, kappa_model, kappa_quality, prior_error)
        commit_output(tmp, output)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log(f"done: {len(meta['frames'])} views in {time.perf_counter() - t_start:.1f} s -> {output}")
    return output


@dataclass
class _Scene:
    """A generated scene: its layout and primitives, texture noise, thin-part flags, the RNG key of
    its streams, and the metric -> normalised map x_n = scale (x - centre)."""

    layout: SceneLayout
    prims: List[Primitive]
    noise: ValueNoise
    thin_ids: np.ndarray
    key: List[int]
    centre: np.ndarray
    scale: float
    camera_path: CameraPath
    error_model: Dict[str, float]


def _check_prior_error(prior_error: Optional[Dict[str, float]], preset_model: Dict[str, float]) -> Dict[str, float]:
    """Overrides of the preset's error model (``preset_model``): known names, finite non-negative numbers, whole grid
    sizes, shares in [0, 1], each min <= its max (SynthConfigError otherwise)."""
    out = {}
    for name, value in (prior_error or {}).items():
        if name not in priors_mod.ERROR_MODEL_PARAMS:
            raise SynthConfigError(f"unknown prior-error parameter {name!r}; known: "
                                   f"{', '.join(sorted(priors_mod.ERROR_MODEL_PARAMS))}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
            raise SynthConfigError(f"prior-error parameter {name} = {value!r}: must be a finite number >= 0")
        if name in _WHOLE_PARAMS and (value < 1 or value != int(value)):
            raise SynthConfigError(f"prior-error parameter {name} = {value!r}: must be a whole number >= 1")
        if name in _SHARE_PARAMS and value > 1:
            raise SynthConfigError(f"prior-error parameter {name} = {value!r}: must be a share in [0, 1]")
        if name == "reference_width_px" and value == 0:
            raise SynthConfigError("prior-error parameter reference_width_px = 0: must be > 0")
        out[name] = float(value)
    merged = {**priors_mod.ERROR_MODEL_PARAMS, **preset_model, **out}
    for low, high in (("thin_remove_fraction_min", "thin_remove_fraction_max"), ("depth_alpha_min", "depth_alpha_max"),
                      ("depth_beta_min", "depth_beta_max")):
        if (low in out or high in out) and merged[low] > merged[high]:
            raise SynthConfigError(f"prior-error parameters: {low} = {merged[low]:g} exceeds {high} = {merged[high]:g}")
    return out


#: error-model parameters that count (grid cells) or are shares of a length or a probability
_WHOLE_PARAMS = ("distortion_grid_rows", "distortion_grid_cols")
_SHARE_PARAMS = ("thin_remove_probability", "thin_remove_fraction_min", "thin_remove_fraction_max")


def _build_scene(preset: str, seed: int, prior_error: Optional[Dict[str, float]] = None) -> _Scene:
    spec = PRESET_TABLE[preset]
    key = [seed, *spec.stream]
    layout = spec.layout(np.random.default_rng([*key, STREAM_LAYOUT]))
    prims = layout.primitives
    for pid, prim in enumerate(prims):
        prim.parent = pid
    return _Scene(layout=layout, prims=prims, noise=ValueNoise(np.random.default_rng([*key, STREAM_TEXTURE])),
                  thin_ids=np.array([p.kind == "thin" for p in prims]), key=key,
                  centre=np.array([round12(x) for x in layout.room_centre]),
                  scale=round12(2.0 / (1.1 * float(np.max(layout.room_extent)))), camera_path=spec.camera_path,
                  error_model=priors_mod.error_model_params({**spec.error_model, **(prior_error or {})}))


def _cameras(scene: _Scene, num_views: int, width: int, height: int) -> Tuple[List[Camera], List[np.ndarray], float]:
    """Cameras sampled in the metric frame, recorded normalised (rounded) and rendered from the record:
    (cameras, normalised camtoworld matrices, focal length)."""
    raw = sample_cameras(scene.layout, num_views, width, height, np.random.default_rng([*scene.key, STREAM_CAMERAS]),
                         path=scene.camera_path)
    fx = round12(raw[0].fx)
    cams: List[Camera] = []
    c2w_norm: List[np.ndarray] = []
    for cam in raw:
        m = np.eye(4)
        m[:3, :3] = cam.R
        m[:3, 3] = scene.scale * (cam.C - scene.centre)
        m = _round_matrix(m)
        c2w_norm.append(m)
        cams.append(Camera(width, height, fx, fx, width / 2.0, height / 2.0, m[:3, :3].copy(),
                           m[:3, 3] / scene.scale + scene.centre))
    return cams, c2w_norm, fx


def _write_rgb(path: Path, rgb8: np.ndarray) -> None:
    """An (H, W, 3) uint8 RGB image as PNG (cv2 stores BGR)."""
    import cv2

    if not cv2.imwrite(str(path), cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")


def _write_view(folder: Path, scene: _Scene, k: int, cam: Camera, kappa_model: str,
                kappa_quality: str) -> Tuple[np.ndarray, Dict, Dict, Dict[str, np.ndarray]]:
    """Render view ``k`` (GT and simulated priors) and write its files; returns (GT depth, the file names
    of its meta_data.json frame, its record in ``casa_synth.frames``, its kappa / wrong-prior mask /
    angular error for the kappa quality record)."""
    gt = render_view(scene.prims, cam, scene.noise, supersample=SUPERSAMPLE)
    rng_img = np.random.default_rng([*scene.key, STREAM_IMAGE_NOISE, k])
    rgb = np.clip(gt["rgb"] + rng_img.normal(0.0, IMAGE_NOISE_STD, gt["rgb"].shape), 0.0, 1.0)
    rng_prior = np.random.default_rng([*scene.key, STREAM_PRIOR, k])
    prior_prims, edits = priors_mod.prior_scene(scene.prims, rng_prior, scene.error_model)
    prior = render_geometry(prior_prims, cam)
    parent_ids = np.array([p.parent for p in prior_prims], dtype=np.int64)
    pri = priors_mod.make_priors(gt, prior, parent_ids, scene.thin_ids, cam, scene.scale, rng_prior,
                                 kappa_model=kappa_model, kappa_quality=kappa_quality,
                                 rng_kappa=np.random.default_rng([*scene.key, STREAM_KAPPA, k]), rgb=rgb,
                                 params=scene.error_model)
    stem = f"{k:06d}"
    names = {
        "rgb_path": f"{stem}_rgb.png",
        "mono_depth_path": f"{stem}_depth.npy",
        "mono_normal_path": f"{stem}_normal.npy",
        "sensor_depth_path": f"{stem}_sensor_depth.npy",
        "kappa_path": f"{stem}_kappa.npy",
        "prior_error_mask_path": f"{stem}_prior_error.npy",
        "primitive_id_path": f"{stem}_primitive_id.npy",
        "gt_normal_path": f"{stem}_gt_normal.npy",
    }
    _write_rgb(folder / names["rgb_path"], np.round(rgb * 255.0).astype(np.uint8))
    np.save(folder / names["sensor_depth_path"], (gt["depth"] * scene.scale).astype(np.float32))
    np.save(folder / names["mono_depth_path"], pri["mono_depth"])
    np.save(folder / names["mono_normal_path"], pri["mono_normal"])
    np.save(folder / names["kappa_path"], pri["kappa"])
    np.save(folder / names["prior_error_mask_path"], pri["prior_error"])
    np.save(folder / names["primitive_id_path"], gt["ids"].astype(np.int16))
    np.save(folder / names["gt_normal_path"], gt["normal"].transpose(2, 0, 1).astype(np.float32))
    quality_inputs = {"kappa": pri["kappa"], "wrong": pri["prior_error"].astype(bool),
                      "angular_error": pri["angular_error"]}
    return gt["depth"], names, {"index": k, **pri["info"], "removed_parts": edits}, quality_inputs


def _write_pairs(folder: Path, cams: Sequence[Camera], depths: Sequence[np.ndarray]) -> List[List[int]]:
    """``pairs.txt``: ``ref src1 ...`` as zero-padded frame indices, sources ranked by co-visibility."""
    pairs = compute_pairs(cams, depths)
    with open(folder / "pairs.txt", "w") as f:
        for i, src in enumerate(pairs):
            f.write(" ".join(f"{j:06d}" for j in [i] + src) + "\n")
    return pairs


def _write_gt_mesh(folder: Path, scene: _Scene):
    """``gt_mesh.ply`` (metric) and its per-face part labels; returns (mesh, face -> primitive)."""
    mesh, face_primitive = gt_mesh_with_parts(scene.prims)
    (folder / "gt_mesh.ply").write_bytes(mesh.export(file_type="ply", encoding="binary"))
    write_npz(folder / GT_PARTS_FILE, thin=scene.thin_ids[face_primitive], face_primitive=face_primitive,
              primitive_names=np.array([p.name for p in scene.prims]),
              primitive_kinds=np.array([p.kind for p in scene.prims]))
    return mesh, face_primitive


def _generate_into(folder: Path, preset: str, seed: int, width: int, height: int, num_views: int, log,
                   kappa_model: str, kappa_quality: str, prior_error: Optional[Dict[str, float]] = None) -> Dict:
    log(f"preset={preset} seed={seed} {width}x{height} views={num_views} -> {folder.name}"
        + (f" prior error {prior_error}" if prior_error else ""))
    scene = _build_scene(preset, seed, prior_error)
    layout, prims, thin_ids, centre, scale = scene.layout, scene.prims, scene.thin_ids, scene.centre, scene.scale
    log(f"[1/5] scene: {len(prims)} primitives ({int(thin_ids.sum())} thin), "
        f"room {' x '.join(f'{e:.2f}' for e in layout.room_extent)} m, scale {scale:.6f}")

    cams, c2w_norm, fx = _cameras(scene, num_views, width, height)
    log(f"[2/5] cameras: {num_views} views, hfov {HFOV_DEG:.0f} deg, f = {fx:.3f} px")

    depths: List[np.ndarray] = []
    frames: List[Dict] = []
    frame_records: List[Dict] = []
    every = max(1, min(10, num_views // 4))
    intrinsics = [[fx, 0.0, width / 2.0, 0.0], [0.0, fx, height / 2.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    quality_inputs: List[Dict[str, np.ndarray]] = []
    for k, cam in enumerate(cams):
        depth, names, record, view_quality = _write_view(folder, scene, k, cam, kappa_model, kappa_quality)
        quality_inputs.append(view_quality)
        depths.append(depth)
        frames.append({**names, "camtoworld": c2w_norm[k], "intrinsics": intrinsics})
        frame_records.append(record)
        if (k + 1) % every == 0 or k + 1 == num_views:
            log(f"[3/5] rendered {k + 1}/{num_views} views")

    pairs = _write_pairs(folder, cams, depths)
    log(f"[4/5] pairs.txt: {np.mean([len(p) for p in pairs]):.1f} sources per view on average")

    kappa_record = kappa_sim.describe(kappa_model, kappa_quality)
    kappa_record["measured"] = kappa_sim.quality_record(
        *(np.concatenate([q[key].ravel() for q in quality_inputs]) for key in ("kappa", "wrong", "angular_error")))
    auc = kappa_record["measured"]["u_sem_roc_auc_wrong_prior"]
    log(f"[4/5] kappa ({kappa_model}{', ' + kappa_quality if kappa_model == 'visible' else ''}): ROC AUC of U_sem for "
        f"the wrong-prior pixels " + (f"{auc:.3f}" if auc is not None else "undefined (no wrong-prior pixel)"))

    mesh, face_primitive = _write_gt_mesh(folder, scene)
    log(f"[5/5] gt_mesh.ply: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces (metric), "
        f"{int(thin_ids[face_primitive].sum())} on thin parts ({GT_PARTS_FILE})")

    inv_s = round12(1.0 / scale)
    meta = {
        "camera_model": "OPENCV",
        "height": height,
        "width": width,
        "has_mono_prior": True,
        "has_sensor_depth": True,
        "pairs": "pairs.txt",
        "worldtogt": [[inv_s, 0.0, 0.0, centre[0]], [0.0, inv_s, 0.0, centre[1]], [0.0, 0.0, inv_s, centre[2]],
                      [0.0, 0.0, 0.0, 1.0]],
        "scene_box": {"aabb": [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], "near": 0.05, "far": 2.5, "radius": 1.0,
                      "collider_type": "box"},
        "frames": frames,
        "casa_synth": {
            "generator_version": GENERATOR_VERSION,
            "preset": preset,
            "seed": seed,
            "width": width,
            "height": height,
            "num_views": num_views,
            "hfov_deg": HFOV_DEG,
            "supersample": SUPERSAMPLE,
            "image_noise_std": IMAGE_NOISE_STD,
            "normalisation": {"centre": centre, "scale": scale,
                              "formula": "x_normalised = scale * (x_gt - centre); worldtogt maps normalised -> metric"},
            "room": {"min": layout.room_min, "max": layout.room_max},
            "error_model": priors_mod.error_model_record(scene.error_model),
            "kappa": kappa_record,
            "camera_path": dataclasses.asdict(scene.camera_path),
            "primitives": [{"id": i, "name": p.name, "kind": p.kind, "type": p.shape, "group": p.group,
                            "params": p.params()} for i, p in enumerate(prims)],
            "frames": frame_records,
            "files": {
                "sensor_depth": "(H,W) float32 camera z-depth in normalised units (metric z-depth * scale)",
                "mono_depth": "(H,W) float32 simulated affine-invariant monocular depth",
                "mono_normal": "(3,H,W) float32 in [0,1]: (n+1)/2, n the simulated normal in the OpenCV camera frame",
                "kappa": "(H,W) float32 in [1.01,100]: SIMULATED AngMF-like concentration (not AngMF; casa_synth.kappa)",
                "prior_error_mask": "(H,W) uint8, 1 where the simulated prior is wrong",
                "primitive_id": "(H,W) int16 GT primitive id (index into casa_synth.primitives)",
                "gt_normal": "(3,H,W) float32 GT unit normal in the world frame, facing the camera",
                "gt_mesh": "gt_mesh.ply: GT surface in METRIC GT-frame units (apply inverse worldtogt to normalise)",
                "gt_mesh_parts": f"{GT_PARTS_FILE}: per-face labels of gt_mesh.ply: thin (F,) bool, face_primitive "
                                 "(F,) int32 index into primitives, primitive_names, primitive_kinds",
                "pairs": "pairs.txt: 'ref src1 ...' zero-padded frame indices, sources ranked by co-visibility",
            },
        },
    }
    write_json(folder / "meta_data.json", meta)
    return meta
