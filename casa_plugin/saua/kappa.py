"""Where SAUA's kappa (AngMF's normal concentration, per pixel) comes from: one of :data:`KAPPA_SOURCES`.

* ``synthetic``: the frames' ``kappa_path`` maps (``casa synth`` simulates AngMF's kappa);
* ``dir``: ``<rgb-stem>_kappa.npy`` files in a folder;
* ``angmf``: AngMF run on the RGB images (a checkpoint), its maps cached as
  ``<stem>_kappa_angmf.npy`` beside a key file, rerun only when the checkpoint, the image or the
  input size changed.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, List

import numpy as np

from casa_plugin.dataset.frames import Frame
from casa_plugin.fileio import atomic_save_npy, atomic_write_bytes, sha1_file
from casa_plugin.saua.cache import Fingerprinter, map_file, sha1_json
from casa_plugin.saua.inputs import PrecomputeError, load_rgb

KAPPA_SOURCES = ("angmf", "dir", "synthetic")
Log = Callable[[str], None]


def kappa_files(frames: List[Frame], opts, data_dir: Path, cache: Path, device, shape, fingerprint: Fingerprinter,
                log: Log) -> List[Path]:
    """The kappa file of every frame from the source ``opts.kappa`` (AngMF is run here when asked)."""
    if opts.kappa == "synthetic":
        missing = [f.index for f in frames if f.kappa is None]
        if missing:
            raise PrecomputeError(f"{data_dir}/meta_data.json: frames {missing[:5]} have no kappa_path (written by "
                                  "`casa synth`); use --kappa angmf --angmf-checkpoint scannet.pt or --kappa dir")
        return [f.kappa for f in frames]
    if opts.kappa == "dir":
        if opts.kappa_dir is None:
            raise PrecomputeError("--kappa dir needs --kappa-dir D (one <rgb-stem>_kappa.npy per image)")
        kdir = Path(opts.kappa_dir).expanduser().absolute()
        files = [kdir / f"{f.stem}_kappa.npy" for f in frames]
        for f, kp in zip(frames, files):
            if not kp.is_file():
                raise PrecomputeError(f"{kp} does not exist: --kappa-dir needs <rgb-stem>_kappa.npy for every image "
                                      f"(image {f.index}: {f.rgb.name})")
        return files
    if opts.angmf_checkpoint is None:
        raise PrecomputeError("--kappa angmf needs --angmf-checkpoint PATH (AngMF's scannet.pt or nyu.pt)")
    return run_angmf(frames, cache, opts, device, shape, fingerprint, log)


def run_angmf(frames: List[Frame], cache: Path, opts, device, shape, fingerprint: Fingerprinter, log: Log
              ) -> List[Path]:
    """AngMF kappa per image, cached as <stem>_kappa_angmf.npy; returns the kappa files."""
    import torch

    from casa_plugin.angmf import AngMFCheckpointError, load_angmf, predict_normal_kappa

    ckpt = Path(opts.angmf_checkpoint).expanduser().absolute()
    ckpt_fp = fingerprint(ckpt, str(ckpt)) if ckpt.is_file() else None
    paths, todo = [], []
    for f in frames:
        out = map_file(cache, f.stem, "kappa_angmf")
        key = sha1_json({"ckpt": ckpt_fp and ckpt_fp["sha1"], "rgb": sha1_file(f.rgb),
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


__all__ = ["KAPPA_SOURCES", "kappa_files", "run_angmf"]
