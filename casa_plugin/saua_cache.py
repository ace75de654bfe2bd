"""SAUA pre-computation and its on-disk cache: U_sem and U_photo per training image.

``precompute(data_dir, PrecomputeOptions(...))`` is what ``casa precompute`` runs; the
datamanager (``casa_plugin.ns.uncertainty``) reads the result with :func:`load_uncertainty_cache`.

Cache layout (``DATA/casa_uncertainty/`` unless told otherwise)::

    manifest.json              parameters, kappa_0, versions, per-image inputs (fingerprints),
                               sources, outputs (size + sha1), status and statistics
    <stem>_u_sem.npy           (H, W) float32 in (0, 1]: U_sem = exp(-kappa / kappa_0)
    <stem>_u_photo.npy         (H, W) float32 in [0, 1]: U_photo = 1 - max_v SSIM_v (1: no valid view)
    <stem>_kappa_angmf.npy     (H, W) float32 AngMF kappa (only with --kappa angmf)

``<stem>`` is the RGB file's stem (``000000_rgb.png`` -> ``000000_rgb``).

What each map depends on (its "key", a sha1 recorded in the manifest): U_sem on the image's
kappa and on kappa_0 (the median over ALL images, so changing one kappa map re-derives every
U_sem, which is cheap); U_photo on the parameters, the image's RGB / prior depth (/ normal in
plane mode) / sensor depth, and the same files of its source views. A re-run recomputes
exactly the maps whose key changed or whose file is missing or corrupt, and skips the rest;
``force=True`` recomputes everything. Every file is written to a temporary name and renamed
(atomic on POSIX), and the manifest is rewritten the same way after each image, so an
interrupted run leaves only complete files and resumes where it stopped.

Input fingerprints are (size, mtime_ns, sha1); a file whose size and mtime are unchanged is
not re-hashed, one whose mtime changed but whose sha1 did not is still valid (copies, touch).

Prior depth alignment for the warps: the monocular depth is affine-invariant, so each image's
prior is scaled by s = median(D_sensor) / median(D_prior) (the paper's median scaling) when
the frame has ``sensor_depth_path`` (normalised units); otherwise against the z-depth at
which the pixel rays leave the scene box (``scene_box.aabb``), an indoor scene's room.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shlex
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import BinaryIO, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from casa_plugin.dataset.frames import Frame
from casa_plugin.fileio import (atomic_save_npy, atomic_write, atomic_write_bytes, atomic_write_json,  # noqa: F401
                              remove_stale_temporaries, sha1_file)

CACHE_DIRNAME = "casa_uncertainty"
MANIFEST_NAME = "manifest.json"
CACHE_FORMAT = "casa-sdf SAUA uncertainty cache"
#: bump when the meaning or layout of the cached maps changes
CACHE_VERSION = 1
KAPPA_SOURCES = ("angmf", "dir", "synthetic")
#: below this fraction of valid sensor-depth pixels, the scene box is used for alignment
MIN_SENSOR_FRACTION = 0.01


class PrecomputeError(ValueError):
    """Bad input for the pre-computation (a file, a shape, NaN/Inf, options); names the file."""


class UncertaintyCacheError(RuntimeError):
    """The cache is missing, incomplete, stale or corrupt; the message names the command to run."""


@dataclass
class PrecomputeOptions:
    """Options of :func:`precompute` (the ``casa precompute`` flags)."""

    kappa: str = "synthetic"
    """kappa source: ``angmf`` (run AngMF), ``dir`` (``<stem>_kappa.npy`` files), ``synthetic`` (``kappa_path``)."""
    angmf_checkpoint: Optional[Path] = None
    kappa_dir: Optional[Path] = None
    source_views: int = 8
    warp: str = "depth"
    occlusion_tolerance: Optional[float] = None
    """relative slack of the occlusion test (None: ``photometric.OCCLUSION_TOLERANCE``)."""
    device: str = "cpu"
    force: bool = False
    output_dir: Optional[Path] = None
    """cache folder (default ``DATA/casa_uncertainty``)."""
    angmf_input_size: Tuple[int, int] = (480, 640)
    allow_external_paths: bool = False
    """accept dataset files outside the dataset root (absolute or '..' paths)."""


# ----------------------------------------------------------------------------- files
def default_cache_dir(data_dir: Path) -> Path:
    return Path(data_dir) / CACHE_DIRNAME


def _sha1_json(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True).encode()).hexdigest()


class Fingerprinter:
    """(size, mtime_ns, sha1) of files; re-hashes only files whose size or mtime changed
    relative to a previous manifest's records."""

    def __init__(self, previous: Optional[Dict[str, Dict]] = None) -> None:
        self.previous = previous or {}
        self.memo: Dict[str, Dict] = {}

    def __call__(self, path: Path, name: str) -> Dict:
        key = str(Path(path).resolve())
        if key in self.memo:
            return dict(self.memo[key], path=name)
        st = os.stat(path)
        old = self.previous.get(name)
        if old and old.get("size") == st.st_size and old.get("mtime_ns") == st.st_mtime_ns and old.get("sha1"):
            sha = old["sha1"]
        else:
            sha = sha1_file(Path(path))
        fp = {"path": name, "size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns), "sha1": sha}
        self.memo[key] = fp
        return dict(fp)


def _output_valid(folder: Path, record: Optional[Dict]) -> bool:
    if not record:
        return False
    path = folder / record["file"]
    return path.is_file() and path.stat().st_size == record["size"] and sha1_file(path) == record["sha1"]


def read_manifest(folder: Path) -> Optional[Dict]:
    path = Path(folder) / MANIFEST_NAME
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None


# ------------------------------------------------------------------------- inputs
def _load_array(path: Path, shape: Tuple[int, ...], key: str, where: str = "") -> np.ndarray:
    """A prior array through the dataset validator (header, float dtype, shape, finite values, normal
    range); ``key`` is its meta_data.json key (e.g. ``mono_depth_path``)."""
    from casa_plugin.dataset.validate import DataFormatError, load_prior

    try:
        return load_prior(Path(path), key, shape, where)
    except DataFormatError as err:
        raise PrecomputeError(str(err)) from None


def load_kappa(path: Path, shape: Tuple[int, int]) -> np.ndarray:
    """(H, W) kappa from a .npy, validated: shape, finite, > 0 (errors name the file and count)."""
    k = _load_array(path, shape, "kappa_path")
    bad = int(np.count_nonzero(k <= 0))
    if bad:
        raise PrecomputeError(f"{path}: kappa must be > 0, found {bad} values <= 0")
    return k


def load_rgb(path: Path, shape: Tuple[int, int]) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1]."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise PrecomputeError(f"{path}: cannot read the image")
    if img.shape[:2] != tuple(shape):
        raise PrecomputeError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, meta_data.json says "
                              f"{shape[1]}x{shape[0]}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def dataset_frames(data_dir: Path, meta: Dict) -> List[Frame]:
    """The dataset's frames (:func:`casa_plugin.dataset.frames.dataset_frames`), refused when the
    pre-computation cannot use them: two frames sharing an RGB stem (cache files are named by stem),
    or a frame without the monocular depth that the warps use."""
    from casa_plugin.dataset.frames import dataset_frames as read_frames

    frames = read_frames(data_dir, meta)
    stems: Dict[str, int] = {}
    for f in frames:
        if f.stem in stems:
            raise PrecomputeError(f"{data_dir}/meta_data.json: frames {stems[f.stem]} and {f.index} share the RGB file "
                                  f"stem '{f.stem}'; cache files are named by stem, so stems must be unique")
        stems[f.stem] = f.index
        if f.mono_depth is None:
            raise PrecomputeError(f"{data_dir}/meta_data.json: frames[{f.index}] has no mono_depth_path; U_photo warps "
                                  "with the monocular prior depth")
    return frames


def _rel(path: Path, root: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(Path(root).resolve()))
    except ValueError:
        return str(Path(path).resolve())


def camera_record(meta: Dict, index: int, sources: Sequence[int]) -> Dict:
    """What U_photo of frame ``index`` depends on in meta_data.json: its camera (intrinsics and
    camtoworld), the image size, its source views and their cameras; sha1 of each part."""
    from casa_plugin.dataset.validate import camera_fingerprint

    return {"camera": _sha1_json([camera_fingerprint(meta, index), [int(meta["height"]), int(meta["width"])]]),
            "sources": [int(j) for j in sources],
            "source_cameras": _sha1_json([camera_fingerprint(meta, j) for j in sources])}


def _check_cameras(manifest: Dict, wanted: Sequence[str], entries: Dict[str, Dict], data_dir: Path,
                   folder: Path, fix: str) -> None:
    """Refuse a cache whose per-image cameras, image size or source views differ from meta_data.json's now."""
    from casa_plugin.dataset.validate import DataFormatError, read_meta, read_pairs

    try:
        meta = read_meta(data_dir, allow_external_paths=True, check_files=False)
        pairs = read_pairs(data_dir, meta, allow_external_paths=True)
    except DataFormatError as err:
        raise UncertaintyCacheError(str(err)) from None
    index = {_rel(data_dir / f["rgb_path"], data_dir): i for i, f in enumerate(meta["frames"])}
    params = manifest.get("parameters", {})
    recorded_rule = params.get("source_rule")
    k = int(params.get("source_views") or 0)
    checks = []  # (image, frame index, recorded, now)
    for path in wanted:
        rec = entries[path].get("cameras")
        if rec is None:
            raise UncertaintyCacheError(f"{folder / MANIFEST_NAME} was written by an older casa precompute that did not "
                                        "record the cameras it used, so it cannot be checked against meta_data.json; "
                                        f"recompute with: {fix} --force")
        i = index.get(path)
        if i is None:
            raise UncertaintyCacheError(f"{folder}: {path} is not a frame of meta_data.json; recompute with: {fix}")
        if pairs is not None:
            if recorded_rule != "pairs":
                raise UncertaintyCacheError(f"{folder}: the cache is stale: meta_data.json now has 'pairs', the cache "
                                            f"chose source views by co-visibility; recompute with: {fix}")
            sources = pairs[i][:k]
        else:
            if recorded_rule == "pairs":
                raise UncertaintyCacheError(f"{folder}: the cache is stale: it used the 'pairs' of meta_data.json, "
                                            f"which has none now; recompute with: {fix}")
            sources = rec["sources"]
        if any(not 0 <= j < len(meta["frames"]) for j in sources):
            raise UncertaintyCacheError(f"{folder}: the cache is stale: source views {sources} of {path} are not "
                                        f"frames of the dataset now; recompute with: {fix}")
        checks.append((path, i, rec, camera_record(meta, i, sources)))
    # an image's own camera first, then its source views, then their cameras: the message names
    # the frame whose entry in meta_data.json changed
    rules = [("camera", "the camera (camtoworld / intrinsics) or image size of frame {i}"),
             ("sources", "the source views of frame {i} (pairs: {old} -> {new})"),
             ("source_cameras", "the camera of a source view {new} of frame {i}")]
    for part, text in rules:
        for path, i, rec, now in checks:
            if now[part] != rec[part]:
                what = text.format(i=i, old=rec["sources"], new=now["sources"])
                raise UncertaintyCacheError(f"{folder}: the cache is stale: {what} ({path}) changed in "
                                            f"meta_data.json after the cache was computed; recompute with: {fix}")


def precompute_command(data_dir: Path, parameters: Optional[Dict] = None, force: bool = False) -> str:
    """The ``casa precompute`` command line that (re)creates a cache with these parameters
    (paths shell-quoted, so that the command can be pasted as it is)."""
    q = lambda value: shlex.quote(str(value))  # noqa: E731
    cmd = f"casa precompute --data {q(data_dir)}"
    p = parameters or {}
    if p.get("kappa"):
        cmd += f" --kappa {p['kappa']}"
        if p["kappa"] == "angmf" and p.get("angmf_checkpoint"):
            cmd += f" --angmf-checkpoint {q(p['angmf_checkpoint'])}"
        if p["kappa"] == "dir" and p.get("kappa_dir"):
            cmd += f" --kappa-dir {q(p['kappa_dir'])}"
    if p.get("warp"):
        cmd += f" --warp {p['warp']}"
    if p.get("source_views"):
        cmd += f" --source-views {p['source_views']}"
    if p.get("output_dir"):
        cmd += f" --output-dir {q(p['output_dir'])}"
    if p.get("allow_external_paths"):
        cmd += " --allow-external-paths"
    return cmd + (" --force" if force else "")


def _versions() -> Dict[str, str]:
    import torch

    import casa_plugin

    return {"casa_sdf": casa_plugin.__version__, "torch": torch.__version__, "numpy": np.__version__,
            "python": platform.python_version()}


# --------------------------------------------------------------------- precompute
Log = Callable[[str], None]


def precompute(data_dir: Path, options: PrecomputeOptions, log: Optional[Log] = None) -> Dict:
    """Compute (or resume) the SAUA cache of a dataset; returns the final manifest.

    Raises:
        PrecomputeError: bad options or input files (the message names the file).
    """
    import torch

    from casa_plugin.core import photometric as P
    from casa_plugin.core.saua import kappa_0_median, u_sem_from_kappa
    from casa_plugin.dataset.validate import DataFormatError, read_meta, read_pairs

    log = log or (lambda msg: print(f"casa precompute: {msg}", flush=True))
    t_start = time.perf_counter()
    data_dir = Path(data_dir).expanduser().absolute()
    opts = options
    if opts.occlusion_tolerance is None:
        opts = replace(opts, occlusion_tolerance=P.OCCLUSION_TOLERANCE)
    if not 0 <= opts.occlusion_tolerance:
        raise PrecomputeError(f"--occlusion-tolerance must be >= 0, got {opts.occlusion_tolerance}")
    if opts.kappa not in KAPPA_SOURCES:
        raise PrecomputeError(f"--kappa must be one of {', '.join(KAPPA_SOURCES)}, got {opts.kappa!r}")
    if opts.warp not in P.WARP_MODES:
        raise PrecomputeError(f"--warp must be one of {', '.join(P.WARP_MODES)}, got {opts.warp!r}")
    if opts.kappa == "angmf" and any(int(v) % 32 or int(v) <= 0 for v in opts.angmf_input_size):
        raise PrecomputeError(f"--angmf-input-size must be positive multiples of 32, got {tuple(opts.angmf_input_size)}")
    if opts.source_views < 1:
        raise PrecomputeError(f"--source-views must be >= 1, got {opts.source_views}")
    try:
        meta = read_meta(data_dir, allow_external_paths=opts.allow_external_paths)
        pairs = read_pairs(data_dir, meta, allow_external_paths=opts.allow_external_paths)
    except DataFormatError as err:
        raise PrecomputeError(str(err)) from None
    device = torch.device(_resolve_device(opts.device))
    h, w = int(meta["height"]), int(meta["width"])
    frames = dataset_frames(data_dir, meta)
    n = len(frames)
    cache = Path(opts.output_dir) if opts.output_dir else default_cache_dir(data_dir)
    cache.mkdir(parents=True, exist_ok=True)
    removed = remove_stale_temporaries(cache)
    if removed:
        log(f"removed {removed} temporary file(s) of an interrupted run")
    old = None if opts.force else read_manifest(cache)
    if old is not None and old.get("version") != CACHE_VERSION:
        log(f"existing manifest has cache version {old.get('version')}, this is {CACHE_VERSION}: recomputing all")
        old = None
    old_inputs: Dict[str, Dict] = {}
    old_images: Dict[str, Dict] = {}
    if old is not None:
        for entry in old.get("images", []):
            old_images[entry["rgb_path"]] = entry
            for fp in entry.get("inputs", {}).values():
                old_inputs[fp["path"]] = fp
        for fp in old.get("kappa_source", {}).get("files", []):
            old_inputs[fp["path"]] = fp
    fingerprint = Fingerprinter(old_inputs)

    # ---- 1. kappa for every image, then kappa_0
    if opts.kappa == "synthetic":
        missing = [f.index for f in frames if f.kappa is None]
        if missing:
            raise PrecomputeError(f"{data_dir}/meta_data.json: frames {missing[:5]} have no kappa_path (written by "
                                  "`casa synth`); use --kappa angmf --angmf-checkpoint scannet.pt or --kappa dir")
        kappa_files = [f.kappa for f in frames]
    elif opts.kappa == "dir":
        if opts.kappa_dir is None:
            raise PrecomputeError("--kappa dir needs --kappa-dir D (one <rgb-stem>_kappa.npy per image)")
        kdir = Path(opts.kappa_dir).expanduser().absolute()
        kappa_files = [kdir / f"{f.stem}_kappa.npy" for f in frames]
        for f, kp in zip(frames, kappa_files):
            if not kp.is_file():
                raise PrecomputeError(f"{kp} does not exist: --kappa-dir needs <rgb-stem>_kappa.npy for every image "
                                      f"(image {f.index}: {f.rgb.name})")
    else:
        if opts.angmf_checkpoint is None:
            raise PrecomputeError("--kappa angmf needs --angmf-checkpoint PATH (AngMF's scannet.pt or nyu.pt)")
        kappa_files = _run_angmf(frames, cache, opts, device, (h, w), fingerprint, old_images, log)
    kappas = [load_kappa(p, (h, w)) for p in kappa_files]
    kappa_0 = kappa_0_median(kappas)
    log(f"kappa_0 = {kappa_0:.6g} (median of {n * h * w} kappa values, source: {opts.kappa})")

    # ---- 2. views (luma, aligned prior depth, normals) for U_photo, loaded when first needed
    views: Dict[int, object] = {}
    alignment: Dict[int, Dict] = {}

    def view(i: int):
        if i not in views:
            views[i], alignment[i] = load_view(frames[i], (h, w), meta, opts.warp == "plane", device)
        return views[i]

    # ---- 3. source views
    if pairs is not None:
        sources = [row[: opts.source_views] for row in pairs]
        source_rule = "pairs"
    else:
        sources = P.rank_source_views([view(i) for i in range(n)], opts.source_views,
                                      occlusion_tolerance=opts.occlusion_tolerance)
        source_rule = "co-visibility of the aligned prior depth (no pairs in meta_data.json)"
    no_sources = [i for i, s in enumerate(sources) if not s]
    for i in no_sources:
        log(f"warning: image {i} ({frames[i].rgb.name}) has no source views; U_photo = 1 (maximal) there")

    parameters = {
        "kappa": opts.kappa,
        "angmf_checkpoint": str(Path(opts.angmf_checkpoint).absolute()) if opts.kappa == "angmf" else None,
        "angmf_input_size": list(opts.angmf_input_size) if opts.kappa == "angmf" else None,
        "kappa_dir": str(Path(opts.kappa_dir).absolute()) if opts.kappa == "dir" else None,
        "source_views": opts.source_views,
        "source_rule": source_rule,
        "output_dir": str(Path(opts.output_dir).absolute()) if opts.output_dir else None,
        "allow_external_paths": bool(opts.allow_external_paths),
        "warp": opts.warp,
        "occlusion_tolerance": opts.occlusion_tolerance,
        "patch_size": P.PATCH_SIZE, "ssim_sigma": P.SSIM_SIGMA, "ssim_c1": P.SSIM_C1, "ssim_c2": P.SSIM_C2,
        "gray": "Rec.601 luma",
        "depth_alignment": "per-image median scaling against sensor depth, else the scene-box exit depth",
        "u_sem": "exp(-kappa / kappa_0), kappa_0 = median kappa over all pixels of all images",
        "u_photo": "clamp(1 - max over valid source views of patch SSIM, 0, 1); 1 without a valid view",
    }
    photo_params = {k: parameters[k] for k in ("source_views", "warp", "occlusion_tolerance", "patch_size",
                                               "ssim_sigma", "ssim_c1", "ssim_c2", "gray", "depth_alignment")}

    # ---- 4. per-image fingerprints and keys
    def inputs_of(f: Frame, kappa_path: Path) -> Dict[str, Dict]:
        rec = {"rgb": fingerprint(f.rgb, _rel(f.rgb, data_dir)),
               "mono_depth": fingerprint(f.mono_depth, _rel(f.mono_depth, data_dir))}
        if f.mono_normal is not None:
            rec["mono_normal"] = fingerprint(f.mono_normal, _rel(f.mono_normal, data_dir))
        if f.sensor_depth is not None:
            rec["sensor_depth"] = fingerprint(f.sensor_depth, _rel(f.sensor_depth, data_dir))
        rec["kappa"] = fingerprint(kappa_path, _rel(kappa_path, data_dir))
        return rec

    inputs = [inputs_of(f, kp) for f, kp in zip(frames, kappa_files)]

    def photo_deps(i: int) -> Dict:
        own = {r: inputs[i][r]["sha1"] for r in ("rgb", "mono_depth", "sensor_depth") if r in inputs[i]}
        if opts.warp == "plane":
            own["mono_normal"] = inputs[i]["mono_normal"]["sha1"]
        src = [{r: inputs[j][r]["sha1"] for r in ("rgb", "mono_depth", "sensor_depth") if r in inputs[j]}
               for j in sources[i]]
        return {"params": photo_params, "own": own, "sources": sources[i], "source_files": src,
                "camera": [frames[i].K.tolist(), frames[i].c2w.tolist()],
                "source_cameras": [[frames[j].K.tolist(), frames[j].c2w.tolist()] for j in sources[i]]}

    manifest = {
        "format": CACHE_FORMAT,
        "version": CACHE_VERSION,
        "versions": _versions(),
        "data_dir": str(data_dir),
        "height": h,
        "width": w,
        "num_images": n,
        "parameters": parameters,
        "kappa_0": kappa_0,
        "external_paths": meta.get("external_paths", []),
        "kappa_source": {"kind": opts.kappa,
                         "files": [fingerprint(Path(opts.angmf_checkpoint), str(Path(opts.angmf_checkpoint).absolute()))]
                         if opts.kappa == "angmf" else []},
        "complete": False,
        "created": (old or {}).get("created", time.strftime("%Y-%m-%dT%H:%M:%S")),
        "images": [],
    }
    entries = []
    for i, f in enumerate(frames):
        key_sem = _sha1_json({"kappa": inputs[i]["kappa"]["sha1"], "kappa_0": repr(kappa_0), "v": CACHE_VERSION})
        key_photo = _sha1_json({"deps": photo_deps(i), "v": CACHE_VERSION})
        prev = old_images.get(_rel(f.rgb, data_dir), {})
        entries.append({
            "index": i, "stem": f.stem, "rgb_path": _rel(f.rgb, data_dir), "inputs": inputs[i],
            "sources": sources[i], "depth_alignment": prev.get("depth_alignment"), "key_sem": key_sem,
            "key_photo": key_photo, "cameras": camera_record(meta, i, sources[i]),
            "status": "pending", "outputs": {}, "stats": {}, "warnings": [],
            "_prev": prev,
        })

    def write_manifest() -> None:
        manifest["images"] = [{k: v for k, v in e.items() if k != "_prev"} for e in entries]
        manifest["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        atomic_write_json(cache / MANIFEST_NAME, manifest)

    # ---- 5. per image: U_sem and U_photo, atomically, manifest after each image
    done_before = computed = 0
    t_loop = time.perf_counter()
    for i, (f, e) in enumerate(zip(frames, entries)):
        prev = e["_prev"]
        t0 = time.perf_counter()
        outputs, stats = {}, dict(prev.get("stats", {})) if prev else {}
        what = []
        if prev.get("key_sem") == e["key_sem"] and _output_valid(cache, prev.get("outputs", {}).get("u_sem")):
            outputs["u_sem"] = prev["outputs"]["u_sem"]
        else:
            u_sem = u_sem_from_kappa(torch.from_numpy(kappas[i]), kappa_0).numpy().astype(np.float32)
            outputs["u_sem"] = atomic_save_npy(cache / f"{f.stem}_u_sem.npy", u_sem)
            stats["u_sem_mean"] = float(u_sem.mean())
            what.append("U_sem")
        if prev.get("key_photo") == e["key_photo"] and _output_valid(cache, prev.get("outputs", {}).get("u_photo")):
            outputs["u_photo"] = prev["outputs"]["u_photo"]
        else:
            u_photo, valid_frac = compute_u_photo(view(i), [view(j) for j in sources[i]], opts.warp,
                                                  opts.occlusion_tolerance)
            e["depth_alignment"] = alignment[i]
            outputs["u_photo"] = atomic_save_npy(cache / f"{f.stem}_u_photo.npy", u_photo)
            stats["u_photo_mean"] = float(u_photo.mean())
            stats["valid_view_fraction"] = valid_frac
            what.append("U_photo")
        if not sources[i]:
            e["warnings"].append("no source views: U_photo = 1")
        e.update(status="done", outputs=outputs, stats=stats)
        write_manifest()
        if what:
            computed += 1
            rate = (time.perf_counter() - t_loop) / max(computed, 1)
            eta = rate * (n - i - 1)
            log(f"[{i + 1}/{n}] {f.rgb.name}: {' + '.join(what)} in {time.perf_counter() - t0:.2f} s "
                f"(U_photo mean {stats.get('u_photo_mean', float('nan')):.3f}, "
                f"valid-view pixels {stats.get('valid_view_fraction', float('nan')):.0%}; ETA {eta:.0f} s)")
        else:
            done_before += 1
            if done_before <= 3 or i + 1 == n:
                log(f"[{i + 1}/{n}] {f.rgb.name}: cached (inputs and parameters unchanged)")
    manifest["complete"] = True
    manifest["elapsed_s"] = round(time.perf_counter() - t_start, 3)
    write_manifest()
    # drop files of images that left the dataset
    keep = {r["file"] for e in entries for r in e["outputs"].values()} | {MANIFEST_NAME}
    keep |= {p.name for p in kappa_files if Path(p).parent == cache}
    for p in cache.glob("*_u_*.npy"):
        if p.name not in keep:
            p.unlink()
    log(f"done: {n} images ({computed} computed, {done_before} cached) in {time.perf_counter() - t_start:.1f} s "
        f"-> {cache}")
    return manifest


def compute_u_photo(ref, sources: Sequence, warp: str, occlusion_tolerance: float) -> Tuple[np.ndarray, float]:
    """U_photo (H, W) float32 of a reference ``View`` against its source ``View``s, and the
    fraction of its pixels with at least one valid source view."""
    from casa_plugin.core.photometric import photometric_uncertainty

    u, _, valid = photometric_uncertainty(ref, list(sources), mode=warp, occlusion_tolerance=occlusion_tolerance,
                                          return_per_view=True)
    frac = float(valid.any(0).float().mean()) if valid.shape[0] else 0.0
    return u.detach().cpu().numpy().astype(np.float32), frac


def _resolve_device(device: str) -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise PrecomputeError(f"--device {device}: CUDA is not available on this machine; use --device cpu")
    return device


def load_view(f: Frame, shape: Tuple[int, int], meta: Dict, need_normal: bool, device):
    """A photometric View of a frame (prior depth aligned), and how the depth was aligned."""
    import torch

    from casa_plugin.core import photometric as P

    h, w = shape
    rgb = torch.from_numpy(load_rgb(f.rgb, shape))
    depth = torch.from_numpy(_load_array(f.mono_depth, shape, "mono_depth_path", f"frames[{f.index}].mono_depth_path"))
    K = torch.from_numpy(f.K).float()
    c2w = torch.from_numpy(f.c2w).float()
    how = None
    if f.sensor_depth is not None:
        sensor = torch.from_numpy(_load_array(f.sensor_depth, shape, "sensor_depth_path", f"frames[{f.index}].sensor_depth_path"))
        ok = (sensor > 0) & (depth > 0)
        if float(ok.float().mean()) >= MIN_SENSOR_FRACTION:
            scale = P.median_scale(depth, sensor)
            how = {"reference": "sensor_depth", "scale": scale}
    if how is None:
        aabb = torch.tensor(meta["scene_box"].get("aabb", [[-1, -1, -1], [1, 1, 1]]), dtype=torch.float32)
        exit_depth = P.box_exit_depth(K, c2w, h, w, aabb)
        if not bool(((exit_depth > 0) & (depth > 0)).any()):
            raise PrecomputeError(f"{f.mono_depth}: cannot align the prior depth (no sensor depth and the camera "
                                  "rays miss the scene box)")
        scale = P.median_scale(depth, exit_depth)
        how = {"reference": "scene_box_exit_depth", "scale": scale}
    normal = None
    if need_normal:
        if f.mono_normal is None:
            raise PrecomputeError(f"frame {f.index} ({f.rgb.name}) has no mono_normal_path; --warp plane needs "
                                  "prior normals (or use --warp depth)")
        n = torch.from_numpy(_load_array(f.mono_normal, (3, h, w), "mono_normal_path",
                                            f"frames[{f.index}].mono_normal_path")) * 2.0 - 1.0
        normal = n / n.norm(dim=0, keepdim=True).clamp_min(1e-8)
    view = P.View(P.rgb_to_gray(rgb).to(device), (depth * how["scale"]).to(device), K.to(device), c2w.to(device),
                  None if normal is None else normal.to(device))
    return view, how


def _run_angmf(frames: List[Frame], cache: Path, opts: PrecomputeOptions, device, shape, fingerprint,
               old_images: Dict[str, Dict], log: Log) -> List[Path]:
    """AngMF kappa per image, cached as <stem>_kappa_angmf.npy; returns the kappa files."""
    import torch

    from casa_plugin.angmf import AngMFCheckpointError, load_angmf, predict_normal_kappa

    ckpt = Path(opts.angmf_checkpoint).expanduser().absolute()
    ckpt_fp = fingerprint(ckpt, str(ckpt)) if ckpt.is_file() else None
    paths, todo = [], []
    for f in frames:
        out = cache / f"{f.stem}_kappa_angmf.npy"
        key = _sha1_json({"ckpt": ckpt_fp and ckpt_fp["sha1"], "rgb": sha1_file(f.rgb),
                          "input_size": list(opts.angmf_input_size)})
        paths.append(out)
        sidecar = cache / f".{f.stem}_kappa_angmf.key"
        if not opts.force and out.is_file() and sidecar.is_file() and sidecar.read_text() == key:
            continue
        todo.append((f, out, sidecar, key))
    if not todo:
        log(f"AngMF kappa: all {len(frames)} maps cached")
        return paths
    try:
        model = load_angmf(ckpt, device=device)
    except AngMFCheckpointError as err:
        raise PrecomputeError(str(err)) from None
    log(f"AngMF ({model.architecture} decoder) on {device}: {len(todo)} image(s)")
    for k, (f, out, sidecar, key) in enumerate(todo):
        t0 = time.perf_counter()
        rgb = torch.from_numpy(load_rgb(f.rgb, shape))
        _, kappa = predict_normal_kappa(model, rgb, tuple(opts.angmf_input_size))
        atomic_save_npy(out, kappa.cpu().numpy().astype(np.float32))
        atomic_write_bytes(sidecar, key.encode())
        log(f"AngMF [{k + 1}/{len(todo)}] {f.rgb.name}: {time.perf_counter() - t0:.1f} s")
    return paths


# ------------------------------------------------------------------------ loading
@dataclass
class UncertaintyCache:
    """Validated cached maps: ``u_sem`` and ``u_photo`` (N, H, W) float32 in the manifest's image
    order, ``index`` rgb_path (relative to the data folder) -> row, and the manifest."""

    u_sem: np.ndarray
    u_photo: np.ndarray
    index: Dict[str, int]
    manifest: Dict = field(repr=False)
    folder: Path = Path(".")


def load_uncertainty_cache(data_dir: Path, image_filenames: Sequence[Path], height: int, width: int,
                           uncertainty_dir: Optional[Path] = None, check_inputs: bool = True) -> UncertaintyCache:
    """Load and validate the cache against a dataset.

    Args:
        data_dir: dataset root (folder of meta_data.json).
        image_filenames: the RGB files the caller will look maps up for (e.g. a dataparser's
            ``image_filenames``); each must have a finished entry.
        height, width: the dataset's image size.
        uncertainty_dir: cache folder (default ``data_dir/casa_uncertainty``).
        check_inputs: verify the input fingerprints of every image (stale-cache detection).
    Raises:
        UncertaintyCacheError: missing/incomplete/stale/corrupt cache, with the command to run.
    """
    data_dir = Path(data_dir).expanduser().absolute()
    folder = Path(uncertainty_dir) if uncertainty_dir else default_cache_dir(data_dir)
    manifest = read_manifest(folder)
    fix = precompute_command(data_dir, (manifest or {}).get("parameters"))
    if manifest is None:
        raise UncertaintyCacheError(f"no SAUA uncertainty cache at {folder} ({MANIFEST_NAME} missing or unreadable); "
                                    f"create it with: "
                                    f"{precompute_command(data_dir, {'output_dir': uncertainty_dir} if uncertainty_dir else None)}")
    if manifest.get("format") != CACHE_FORMAT or manifest.get("version") != CACHE_VERSION:
        raise UncertaintyCacheError(f"{folder / MANIFEST_NAME}: cache version {manifest.get('version')}, this casa-sdf "
                                    f"reads version {CACHE_VERSION}; recompute with: {fix} --force")
    if (manifest.get("height"), manifest.get("width")) != (height, width):
        raise UncertaintyCacheError(f"{folder}: cached maps are {manifest.get('width')}x{manifest.get('height')}, the "
                                    f"dataset's images are {width}x{height}; recompute with: {fix} --force")
    entries = {e["rgb_path"]: e for e in manifest.get("images", [])}
    wanted = [_rel(Path(p), data_dir) for p in image_filenames]
    missing = [p for p in wanted if p not in entries]
    if missing:
        raise UncertaintyCacheError(f"{folder}: {len(missing)} of the dataset's {len(wanted)} images are not in the "
                                    f"cache (first: {missing[0]}; cache has {len(entries)}); run: {fix}")
    unfinished = [p for p in wanted if entries[p].get("status") != "done"]
    if unfinished or not manifest.get("complete"):
        first = unfinished[0] if unfinished else "(run did not finish)"
        raise UncertaintyCacheError(f"{folder}: the cache is incomplete ({len(unfinished)} image(s) unfinished, first: "
                                    f"{first}); finish it with: {fix} (resumes where it stopped)")
    if check_inputs:
        _check_cameras(manifest, wanted, entries, data_dir, folder, fix)
        checker = Fingerprinter()
        for e in manifest["images"]:
            for role, fp in e.get("inputs", {}).items():
                path = Path(fp["path"]) if Path(fp["path"]).is_absolute() else data_dir / fp["path"]
                if not path.is_file():
                    raise UncertaintyCacheError(f"{folder}: input {path} ({role} of {e['rgb_path']}) no longer exists; "
                                                f"recompute with: {fix}")
                st = path.stat()
                if st.st_size == fp["size"] and st.st_mtime_ns == fp["mtime_ns"]:
                    continue
                if checker(path, fp["path"])["sha1"] != fp["sha1"]:
                    raise UncertaintyCacheError(f"{folder}: the cache is stale: {path} ({role} of {e['rgb_path']}) "
                                                f"changed after the cache was computed; recompute with: {fix}")
    rows = {p: i for i, p in enumerate(wanted)}
    u_sem = np.empty((len(wanted), height, width), dtype=np.float32)
    u_photo = np.empty_like(u_sem)
    for p, i in rows.items():
        for name, target in (("u_sem", u_sem), ("u_photo", u_photo)):
            rec = entries[p]["outputs"].get(name)
            target[i] = _read_output(folder, rec, name, (height, width), fix)
    return UncertaintyCache(u_sem=u_sem, u_photo=u_photo, index=rows, manifest=manifest, folder=folder)


def _read_output(folder: Path, rec: Optional[Dict], name: str, shape: Tuple[int, int], fix: str) -> np.ndarray:
    if not rec:
        raise UncertaintyCacheError(f"{folder}: manifest lists no {name} file for an image; run: {fix}")
    path = folder / rec["file"]
    if not path.is_file():
        raise UncertaintyCacheError(f"{path} is missing; recreate it with: {fix}")
    data = path.read_bytes()
    if len(data) != rec["size"] or hashlib.sha1(data).hexdigest() != rec["sha1"]:
        raise UncertaintyCacheError(f"{path} is corrupt (size or sha1 differ from {MANIFEST_NAME}); recreate it "
                                    f"with: {fix}")
    import io

    arr = np.load(io.BytesIO(data), allow_pickle=False)
    if arr.shape != shape or arr.dtype != np.float32:
        raise UncertaintyCacheError(f"{path}: {arr.dtype} {arr.shape}, expected float32 {shape}; recreate with: {fix}")
    bad = int(np.count_nonzero(~np.isfinite(arr)) + np.count_nonzero((arr < 0) | (arr > 1)))
    if bad:
        raise UncertaintyCacheError(f"{path}: {bad} values outside [0, 1] or NaN/Inf; recreate with: {fix} --force")
    return arr


def dataset_cache(data_dir: Path, uncertainty_dir: Optional[Path] = None, check_inputs: bool = True
                  ) -> Tuple[UncertaintyCache, List[Path]]:
    """The cache of ALL images of a dataset (reports, diagnostics); returns it and the RGB paths."""
    from casa_plugin.dataset.validate import DataFormatError, read_meta

    data_dir = Path(data_dir).expanduser().absolute()
    try:
        meta = read_meta(data_dir, allow_external_paths=True, check_files=False)
    except DataFormatError as err:
        raise UncertaintyCacheError(str(err)) from None
    rgbs = [data_dir / f["rgb_path"] for f in meta["frames"]]
    cache = load_uncertainty_cache(data_dir, rgbs, int(meta["height"]), int(meta["width"]), uncertainty_dir,
                                   check_inputs)
    return cache, rgbs


__all__ = [
    "CACHE_DIRNAME", "CACHE_VERSION", "KAPPA_SOURCES", "PrecomputeError", "PrecomputeOptions", "UncertaintyCache",
    "UncertaintyCacheError", "dataset_cache", "default_cache_dir", "load_uncertainty_cache", "precompute",
    "precompute_command",
]
