"""The uncertainty datamanager: the casa datamanager plus SAUA's cached U_sem / U_photo maps.

On construction it loads ``casa precompute``'s cache (``DATA/casa_uncertainty`` unless
``uncertainty_dir`` says otherwise), validates it against the dataset (image list, resolution,
input fingerprints, cache version) and keeps the maps as plain tensors on ITS OWN device
(``self.device``: under nerfstudio's multi-GPU launch every process holds its own copy; no
module globals, not registered as buffers so checkpoints stay small).

Batch keys it adds (the model turns them into per-ray prior weights):

* ``next_train`` / ``next_eval``: ``batch["u_sem"]``, ``batch["u_photo"]`` (R,) float32 on the
  device, looked up at ``batch["indices"]`` = [camera_idx, y, x] (absolute camera indices of
  the split), and ``ray_bundle.metadata["u_sem"]`` (R, 1) (nerfstudio copies ray metadata to
  every sample, for per-sample use);
* ``next_eval_image`` and the fixed-indices eval loader: full (H, W) maps ``u_sem``, ``u_photo``.

The maps never enter the dataset's image dict, so the pixel sampler and its caches are the
host's, unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, Literal, Optional, Tuple, Type

import torch
from torch import Tensor

from casa_plugin.ns.datamanager import CasaDataManager, CasaDataManagerConfig
from casa_plugin.ns.keys import CAMERA_MAPS, RGB_WEIGHT, U_SEM, UNCERTAINTY_KEYS


class CasaUncertaintyDataManager(CasaDataManager):
    """CasaDataManager whose batches carry SAUA's cached uncertainty maps (see the module doc)."""

    config: "CasaUncertaintyDataManagerConfig"

    def __init__(self, config: "CasaUncertaintyDataManagerConfig", device="cpu", test_mode="val", world_size=1,
                 local_rank=0, **kwargs) -> None:
        self._maps: Dict[str, Tensor] = {}
        self._frame_of: Dict[str, Tensor] = {}
        super().__init__(config, device=device, test_mode=test_mode, world_size=world_size, local_rank=local_rank,
                         **kwargs)
        # inference (mesh extraction, rendering) samples no training batches and needs no cache; a cache that is
        # there is loaded all the same, so that renders of the training cameras (ns-render dataset --split train,
        # the viewer snapped to a training camera) carry SAUA's prior_weight
        if test_mode != "inference" and self._wants_maps():
            self._load_maps()
        elif test_mode == "inference" and self.config.uncertainty != "off" and self._cache_present():
            self._load_maps_for_renders()
        sampler = getattr(self, "train_pixel_sampler", None)
        if (test_mode != "inference" and getattr(getattr(sampler, "config", None), "guide", "none") == "uncertainty"
                and not self._maps):
            from casa_plugin.saua.cache import UncertaintyCacheError

            raise UncertaintyCacheError("--pipeline.datamanager.pixel-sampler.guide uncertainty draws rays by U_total, "
                                        "and no SAUA cache is loaded: run `casa precompute --data DATA` first")

    def _wants_maps(self) -> bool:
        """'on': always (a missing cache is an error); 'off': never; 'auto': when the cache exists.
        Without maps the batches are the plain casa datamanager's, and a model configuration that
        needs them (SAUA schedules other than uniform, CALADT's angmf signal) raises an error that
        names `casa precompute`."""
        if self.config.uncertainty == "auto":
            return self._cache_present()
        return self.config.uncertainty == "on"

    def _cache_present(self) -> bool:
        from casa_plugin.saua.cache import MANIFEST_NAME, default_cache_dir

        cache = self.config.uncertainty_dir or default_cache_dir(Path(self.config.dataparser.data))
        return (Path(cache) / MANIFEST_NAME).is_file()

    def _load_maps_for_renders(self) -> None:
        """The cache for renders only: one that cannot be used (stale, of other images) is named in a warning and
        left out; the renders then carry no prior_weight, and nothing else changes."""
        from casa_plugin.saua.cache import UncertaintyCacheError

        try:
            self._load_maps()
        except UncertaintyCacheError as err:
            import warnings

            first = (str(err).splitlines() or [""])[0]
            warnings.warn(f"renders carry no prior_weight: the SAUA cache cannot be used ({first})", stacklevel=2)
            self._maps, self._frame_of = {}, {}

    # ------------------------------------------------------------------ loading
    def _load_maps(self) -> None:
        from casa_plugin.saua.cache import UncertaintyCacheError, load_uncertainty_cache

        outputs = self.train_dataparser_outputs
        data_dir = Path(self.config.dataparser.data)
        cameras = outputs.cameras
        height, width = int(cameras.height[0]), int(cameras.width[0])
        train_files = list(outputs.image_filenames)
        eval_files = list(self.eval_dataset._dataparser_outputs.image_filenames) if self.eval_dataset is not None else []
        files = list(dict.fromkeys(train_files + eval_files))  # ordered union
        try:
            cache = load_uncertainty_cache(data_dir, files, height, width, self.config.uncertainty_dir)
        except UncertaintyCacheError as err:
            raise UncertaintyCacheError(f"{err}\n(casa-sdf's SAUA needs the pre-computed uncertainty maps; point "
                                        "--pipeline.datamanager.uncertainty-dir at another cache if it lives "
                                        "elsewhere)") from None
        row = {Path(f): i for i, f in enumerate(files)}
        self._maps = {key: torch.from_numpy(getattr(cache, key)).to(self.device) for key in UNCERTAINTY_KEYS}
        self._frame_of = {
            "train": torch.tensor([row[Path(f)] for f in train_files], dtype=torch.long, device=self.device),
            "eval": torch.tensor([row[Path(f)] for f in eval_files], dtype=torch.long, device=self.device),
        }
        self.kappa_0 = float(cache.manifest["kappa_0"])
        self.uncertainty_manifest = cache.manifest
        sampler = getattr(self, "train_pixel_sampler", None)
        if hasattr(sampler, "set_guide_maps") and sampler.config.guide == "uncertainty":
            train = self.train_maps()
            # U_total, the paper's fusion; on the host, where the pixel sampler draws (no device read per step)
            sampler.set_guide_maps(torch.maximum(train["u_sem"], train["u_photo"]).cpu())
        if hasattr(self, "fixed_indices_eval_dataloader"):
            self.fixed_indices_eval_dataloader = _WithUncertainty(self.fixed_indices_eval_dataloader, self)

    # ------------------------------------------------------------------ lookups
    def train_maps(self) -> Optional[Dict[str, Tensor]]:
        """{key: (N_train, H, W)} maps of the training images, or None when no cache is loaded."""
        if not self._maps:
            return None
        return {key: m[self._frame_of["train"]] for key, m in self._maps.items()}

    def lookup_rays(self, indices: Tensor, split: str = "train") -> Dict[str, Tensor]:
        """Per-ray maps at ``indices`` (R, 3) = [camera_idx, y, x] of ``split`` -> {key: (R,)}."""
        if not self._maps:
            raise RuntimeError("the SAUA uncertainty maps are not loaded (datamanager built in inference mode)")
        idx = indices.to(self.device).long()
        frame = self._frame_of[split][idx[:, 0]]
        return {key: m[frame, idx[:, 1], idx[:, 2]] for key, m in self._maps.items()}

    def image_maps(self, image_idx: int, split: str = "eval") -> Dict[str, Tensor]:
        """Full (H, W) maps of image ``image_idx`` of ``split``."""
        if not self._maps:
            raise RuntimeError("the SAUA uncertainty maps are not loaded (datamanager built in inference mode)")
        frame = int(self._frame_of[split][int(image_idx)])
        return {key: m[frame] for key, m in self._maps.items()}

    def maps_for_camera(self, camera) -> Optional[Dict[str, Tensor]]:
        """The SAUA maps of the training image whose camera this is (the same pose and, scaled to the render's
        size, the same focal length and principal point), resampled (nearest pixel) to the camera's size; None
        for any other camera (a novel view) or without a cache. What the viewer's ``prior_weight`` shows when it
        is snapped to a training view."""
        if not self._maps:
            return None
        cameras = self.train_dataparser_outputs.cameras
        c2w = camera.camera_to_worlds.reshape(-1, 3, 4)[0].to(cameras.camera_to_worlds)
        close = (cameras.camera_to_worlds - c2w).abs().amax(dim=(-1, -2)) <= SAME_CAMERA_POSE_TOLERANCE
        for index in torch.nonzero(close).reshape(-1).tolist():
            scale = float(camera.width.reshape(-1)[0]) / float(cameras.width[index])
            same = all(abs(float(getattr(camera, k).reshape(-1)[0]) - scale * float(getattr(cameras, k)[index]))
                       <= SAME_CAMERA_FOCAL_TOLERANCE * max(1.0, scale * float(cameras.fx[index]))
                       for k in ("fx", "fy", "cx", "cy"))
            if not same:
                continue
            h, w = int(camera.height.reshape(-1)[0]), int(camera.width.reshape(-1)[0])
            frame = int(self._frame_of["train"][index])
            maps = {key: m[frame] for key, m in self._maps.items()}
            if tuple(maps[U_SEM].shape) != (h, w):
                maps = {key: torch.nn.functional.interpolate(m[None, None].float(), size=(h, w), mode="nearest")[0, 0]
                        for key, m in maps.items()}
            return maps
        return None

    def _add_ray_maps(self, ray_bundle, batch: Dict, split: str) -> None:
        if not self._maps:
            return
        maps = self.lookup_rays(batch["indices"], split)
        batch.update(maps)
        if ray_bundle.metadata is None:
            ray_bundle.metadata = {}
        ray_bundle.metadata[U_SEM] = maps[U_SEM][:, None]

    # ------------------------------------------------------------------ batches
    def next_train(self, step: int):
        ray_bundle, batch = super().next_train(step)
        self._add_ray_maps(ray_bundle, batch, "train")
        sampler = self.train_pixel_sampler
        weights = getattr(sampler, "last_weights", None)
        if weights is not None and sampler.config.importance_weights:
            batch[RGB_WEIGHT] = weights.to(self.device)  # the unbiased form of guided rays
        return ray_bundle, batch

    def next_eval(self, step: int):
        ray_bundle, batch = super().next_eval(step)
        self._add_ray_maps(ray_bundle, batch, "eval")
        return ray_bundle, batch

    def next_eval_image(self, step: int):
        camera, batch = super().next_eval_image(step)
        if self._maps:
            batch.update(self.image_maps(batch["image_idx"], "eval"))
            attach_camera_maps(camera, batch)
        return camera, batch


def attach_camera_maps(camera, maps: Dict[str, Tensor]) -> None:
    """Let a one-camera render carry its image's (H, W) SAUA maps (U_sem for CALADT's 'angmf' signal, both for the
    ``prior_weight`` output), in the camera's metadata under CAMERA_MAPS."""
    camera.metadata = {**(camera.metadata or {}), CAMERA_MAPS: {k: maps[k] for k in UNCERTAINTY_KEYS if k in maps}}


def detach_camera_maps(camera) -> Optional[Dict[str, Tensor]]:
    """Take the maps :func:`attach_camera_maps` put on a camera back off it (generate_rays must not index an image
    map per ray); None when it has none."""
    metadata = dict(camera.metadata or {})
    maps = metadata.pop(CAMERA_MAPS, None)
    if maps is not None:
        camera.metadata = metadata or None
    return maps


#: how close a camera must be to a training camera to be it (pose entries, relative focal length)
SAME_CAMERA_POSE_TOLERANCE, SAME_CAMERA_FOCAL_TOLERANCE = 1e-4, 1e-3


class _WithUncertainty:
    """Wraps an eval image loader (yielding (camera, batch)) to add the full maps to each batch."""

    def __init__(self, loader, datamanager: CasaUncertaintyDataManager) -> None:
        self.loader = loader
        self.datamanager = datamanager

    def __len__(self) -> int:
        return len(self.loader)

    def __iter__(self) -> Iterator[Tuple[object, Dict]]:
        for camera, batch in self.loader:
            if self.datamanager._maps:
                batch.update(self.datamanager.image_maps(batch["image_idx"], "eval"))
                attach_camera_maps(camera, batch)
            yield camera, batch

    def __getattr__(self, name):
        if name in ("loader", "datamanager"):
            raise AttributeError(name)
        return getattr(self.loader, name)


@dataclass
class CasaUncertaintyDataManagerConfig(CasaDataManagerConfig):
    """Casa datamanager whose batches carry SAUA's pre-computed U_sem / U_photo (``casa precompute``)."""

    _target: Type = field(default_factory=lambda: CasaUncertaintyDataManager)
    uncertainty_dir: Optional[Path] = None
    """Folder of the SAUA cache written by `casa precompute --data DATA` (default: DATA/casa_uncertainty)."""
    uncertainty: Literal["auto", "on", "off"] = "auto"
    """Load the cached maps: 'auto' when the cache exists, 'on' always (missing = error), 'off' never."""
