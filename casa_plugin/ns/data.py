"""Data side of the plugin: the ``casa-data`` dataparser, its dataset, and a single-image pixel sampler.

Input is the sdfstudio / MonoSDF layout (``meta_data.json``: per frame an OpenCV camtoworld in the
normalised frame, intrinsics and the prior paths; see ``README.md``). Unlike nerfstudio's ``sdfstudio-data`` parser, this
one never re-orients the poses: the field frame equals the data frame up to a recorded
transform (identity and scale 1 unless ``--scale-factor`` says otherwise), and the
data->metric transform ``worldtogt`` is carried in the dataparser outputs' metadata and in
``dataparser_transforms.json``-compatible form, so that meshes can be written in the metric
ground-truth frame (``casa_plugin.geometry.coordinate_frames``).
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Type, Union

import numpy as np
import torch
from torch import Tensor

from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.dataparsers.base_dataparser import DataParser, DataParserConfig, DataparserOutputs
from nerfstudio.data.datasets.base_dataset import InputDataset
from nerfstudio.data.pixel_samplers import PixelSampler, PixelSamplerConfig
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.plugins.registry_dataparser import DataParserSpecification

from casa_plugin.geometry.coordinate_frames import homogeneous, opencv_to_opengl_c2w
# the one validator of the layout, shared with `casa precompute` and `casa eval` (no nerfstudio there)
from casa_plugin.dataset.pairs import read_pairs
from casa_plugin.dataset.validate import DataFormatError, dataset_path, load_prior, read_meta, require
from casa_plugin.ns.keys import PRIOR_MASK
from casa_plugin.ns.settings import flag, number_problem, refuse_problem

#: the dataparser's outputs and the pixel sampler's draws live on the host by nerfstudio's design (the datamanager
#: moves cameras and batches to the model's device); named so, not left to torch's default device
HOST = "cpu"


@dataclass
class CasaDataParserConfig(DataParserConfig):
    """sdfstudio-layout dataparser with recorded frames (no auto-orientation)."""

    _target: Type = field(default_factory=lambda: CasaDataParser)
    data: Path = Path("data/casa-room")
    """Dataset root (the folder holding meta_data.json)."""
    include_mono_prior: bool = True
    """Load the monocular depth and normal priors (mono_depth_path / mono_normal_path)."""
    include_sensor_depth: bool = True
    """Load sensor depth when the dataset has it (a loss only with --pipeline.model.sensor-depth-loss-mult > 0)."""
    include_prior_mask: bool = True
    """Use the frames' foreground_mask (MonoSDF's *_mask.npy) when every frame has one: no depth/normal prior
    loss on pixels where mask <= 0.5, as MonoSDF does."""
    scale_factor: float = 1.0
    """Extra scale applied to the data frame (recorded as dataparser_scale)."""
    eval_every: int = 8
    """Every k-th training image is also used for evaluation renders (reconstruction trains on all views)."""
    allow_external_paths: bool = False
    """Accept rgb/prior paths that are absolute or leave the dataset root with '..' (they are listed on stderr)."""


@dataclass
class CasaDataParser(DataParser):
    """Reads meta_data.json; the field frame = scale_factor * data frame; worldtogt recorded."""

    config: CasaDataParserConfig

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> DataparserOutputs:
        data_dir = Path(self.config.data)
        meta = read_meta(data_dir, allow_external_paths=self.config.allow_external_paths)
        num = len(meta["frames"])
        indices = list(range(num)) if split == "train" else list(range(0, num, max(1, self.config.eval_every)))

        if self.config.include_mono_prior:
            require(bool(meta.get("has_mono_prior", False)) or all(
                "mono_depth_path" in f and "mono_normal_path" in f for f in meta["frames"]),
                f"{data_dir}/meta_data.json: include_mono_prior is on but the dataset has no mono priors; "
                "pass --pipeline.datamanager.dataparser.include-mono-prior False or add the priors")
            for i in indices:
                frame = meta["frames"][i]
                require("mono_depth_path" in frame and "mono_normal_path" in frame,
                         f"{data_dir}/meta_data.json: frames[{i}] lacks mono_depth_path/mono_normal_path")

        scale = float(self.config.scale_factor)
        frames = [meta["frames"][i] for i in indices]
        c2w_opencv = np.stack([homogeneous(f["camtoworld"]) for f in frames])
        c2w_gl = np.stack([opencv_to_opengl_c2w(c) for c in c2w_opencv])
        c2w_gl[:, :3, 3] *= scale
        intr = np.stack([homogeneous_intrinsics(f["intrinsics"]) for f in frames])

        cameras = Cameras(
            fx=torch.tensor(intr[:, 0, 0], dtype=torch.float32, device=HOST)[:, None],
            fy=torch.tensor(intr[:, 1, 1], dtype=torch.float32, device=HOST)[:, None],
            cx=torch.tensor(intr[:, 0, 2], dtype=torch.float32, device=HOST)[:, None],
            cy=torch.tensor(intr[:, 1, 2], dtype=torch.float32, device=HOST)[:, None],
            height=int(meta["height"]),
            width=int(meta["width"]),
            camera_to_worlds=torch.tensor(c2w_gl[:, :3, :4], dtype=torch.float32, device=HOST),
            camera_type=CameraType.PERSPECTIVE,
        )
        aabb = torch.tensor(meta["scene_box"].get("aabb", [[-1, -1, -1], [1, 1, 1]]), dtype=torch.float32,
                            device=HOST) * scale
        has_sensor = self.config.include_sensor_depth and all("sensor_depth_path" in f for f in frames)

        def paths(key: str) -> Optional[List[Path]]:
            if not all(key in f for f in frames):
                return None
            return [dataset_path(data_dir, f[key], key, True) for f in frames]

        worldtogt = homogeneous(meta.get("worldtogt", np.eye(4)))
        return DataparserOutputs(
            image_filenames=[dataset_path(data_dir, f["rgb_path"], "rgb_path", True) for f in frames],
            cameras=cameras,
            scene_box=SceneBox(aabb=aabb),
            dataparser_transform=torch.eye(4, device=HOST)[:3, :],
            dataparser_scale=scale,
            metadata={
                "depth_filenames": paths("mono_depth_path") if self.config.include_mono_prior else None,
                "normal_filenames": paths("mono_normal_path") if self.config.include_mono_prior else None,
                "sensor_depth_filenames": paths("sensor_depth_path") if has_sensor else None,
                "prior_mask_filenames": paths("foreground_mask") if self.config.include_prior_mask else None,
                "kappa_filenames": paths("kappa_path"),
                # rotations of the OpenCV camera frames, for rotating camera-frame normal priors
                "camera_rotations_opencv": torch.tensor(c2w_opencv[:, :3, :3], dtype=torch.float32, device=HOST),
                "worldtogt": worldtogt.tolist(),
                "image_indices": indices,
                "pairs": read_pairs(data_dir, meta, allow_external_paths=self.config.allow_external_paths),
                "external_paths": meta["external_paths"],
                "depth_scale_to_field": scale,
                # R of CALADT: the scene's bounding-sphere radius in the field frame
                "scene_radius": float(meta["scene_box"]["radius"]) * scale if "radius" in meta["scene_box"] else None,
            },
        )


def homogeneous_intrinsics(k) -> np.ndarray:
    """3x3 pinhole K from a 3x3 or 4x4 intrinsics matrix."""
    k = np.asarray(k, dtype=np.float64)
    return k[:3, :3]


class CasaSDFDataset(InputDataset):
    """Images plus per-pixel priors: ``depth`` (H,W) mono depth, ``normal`` (H,W,3) world-frame
    mono normal (decoded from Omnidata's [0,1] storage and rotated by the camera rotation),
    ``sensor_depth`` (H,W) in field units when the dataset has it, and ``prior_mask`` (H,W) in
    {0, 1} when every frame has a ``foreground_mask``.

    Every array is checked on load (shape, finiteness) with an error naming the file.
    """

    def __init__(self, dataparser_outputs: DataparserOutputs, scale_factor: float = 1.0):
        super().__init__(dataparser_outputs, scale_factor)
        require(scale_factor == 1.0, "camera_res_scale_factor != 1 is not supported for prior maps; "
                 "resize the dataset instead")
        self.depth_filenames = self.metadata.get("depth_filenames")
        self.normal_filenames = self.metadata.get("normal_filenames")
        self.sensor_depth_filenames = self.metadata.get("sensor_depth_filenames")
        self.prior_mask_filenames = self.metadata.get("prior_mask_filenames")
        self.rotations = self.metadata["camera_rotations_opencv"]
        self.depth_scale_to_field = float(self.metadata.get("depth_scale_to_field", 1.0))

    def get_image_float32(self, image_idx: int) -> Tensor:
        """(H, W, 3) float32 RGB in [0, 1] by the one image reader (casa_plugin.dataset.images: channels declared,
        16 bits scaled, EXIF orientation refused) that ``casa precompute`` uses too; errors name the frame."""
        from casa_plugin.dataset.images import ImageError, read_image

        frame = self.metadata.get("image_indices", None)
        frame = frame[image_idx] if frame is not None else image_idx
        try:
            return torch.from_numpy(read_image(self._dataparser_outputs.image_filenames[image_idx],
                                               f"frames[{frame}].rgb_path"))
        except ImageError as err:
            raise DataFormatError(str(err)) from None

    def get_numpy_image(self, image_idx: int) -> np.ndarray:
        """(H, W, 3) uint8: :meth:`get_image_float32` rounded, for the host's uint8 consumers."""
        return np.round(self.get_image_float32(image_idx).numpy() * 255.0).astype(np.uint8)

    def _load_map(self, path: Path, key: str, expected_shape: tuple, idx: int) -> np.ndarray:
        """A prior array, validated (header, dtype, shape, finite, normal range); errors name the frame."""
        frame = self.metadata.get("image_indices", None)
        frame = frame[idx] if frame is not None else idx
        return load_prior(path, key, expected_shape, f"frames[{frame}].{key}")

    def get_metadata(self, data: Dict) -> Dict:
        idx = data["image_idx"]
        h, w = int(self.cameras.height[idx]), int(self.cameras.width[idx])
        out: Dict[str, Tensor] = {}
        if self.depth_filenames is not None:
            out["depth"] = torch.from_numpy(self._load_map(self.depth_filenames[idx], "mono_depth_path", (h, w), idx))
        if self.normal_filenames is not None:
            normal = self._load_map(self.normal_filenames[idx], "mono_normal_path", (3, h, w), idx) * 2.0 - 1.0  # Omnidata storage
            n = torch.nn.functional.normalize(torch.from_numpy(normal).reshape(3, -1), p=2, dim=0)
            out["normal"] = (self.rotations[idx] @ n).permute(1, 0).reshape(h, w, 3)
        if self.sensor_depth_filenames is not None:
            depth = self._load_map(self.sensor_depth_filenames[idx], "sensor_depth_path", (h, w), idx)
            out["sensor_depth"] = torch.from_numpy(depth * self.depth_scale_to_field)
        if self.prior_mask_filenames is not None:
            mask = self._load_map(self.prior_mask_filenames[idx], "foreground_mask", (h, w), idx)
            out[PRIOR_MASK] = torch.from_numpy((mask > 0.5).astype(np.float32))  # MonoSDF's rule
        return out


@dataclass
class SingleImagePixelSamplerConfig(PixelSamplerConfig):
    """Pixel sampler drawing all rays of a batch from ONE image (as MonoSDF does), optionally guided (ours)."""

    _target: Type = field(default_factory=lambda: SingleImagePixelSampler)
    guide: Literal["none", "uncertainty"] = "none"
    """'none': uniform pixels of the batch's image (MonoSDF); 'uncertainty' (ours): a share guided-share of the rays
    is drawn with probability proportional to U_total = max(U_sem, U_photo) of that image (SAUA's cached maps;
    casa-sdf's uncertainty datamanager supplies them), the rest uniformly: more photometric rays where the priors
    are wrong (thin parts)."""
    guided_share: float = 0.25
    """rho, the share of each batch's rays drawn by U_total (guide 'uncertainty'); 0 is the uniform sampler, bit
    for bit."""
    importance_weights: bool = False
    """Weight each ray's colour loss by p_uniform / q (q = the mixture (1 - rho) / N + rho U / sum U the ray was drawn
    from): the unbiased form, whose expected colour loss is the uniform sampler's. False: the biased form, which
    gives the guided pixels more weight in the colour loss."""

    def __post_init__(self) -> None:
        refuse_problem(self)

    def problem(self) -> Optional[str]:
        """What is wrong with these settings, in one line naming the flag, or None (:mod:`casa_plugin.ns.settings`)."""
        return number_problem(self.guided_share, flag("SingleImagePixelSamplerConfig", "guided_share"), low=0.0,
                              high=1.0, why="the share of each batch's rays drawn by U_total")


class SingleImagePixelSampler(PixelSampler):
    """All rays of a batch come from one uniformly chosen image; with guide 'uncertainty', a share of them by U_total.

    Needed by per-image depth alignments (scale-shift least squares, median scaling): they
    are only meaningful over rays of a single image. A new image is drawn every batch.

    Guided draws (config ``guide``): of the R rays, k = round(rho R) are drawn from the image's pixels with
    probability g(p) = U(p) / sum U (with replacement), the other R - k uniformly. ``last_weights`` then holds each
    ray's importance weight (1 / N) / q(p), q(p) = (1 - rho) / N + rho g(p) (N pixels), and ``last_guided`` how many
    rays fell on pixels with U_total >= 0.5.
    """

    config: SingleImagePixelSamplerConfig

    def __init__(self, config: SingleImagePixelSamplerConfig, **kwargs) -> None:
        super().__init__(config, **kwargs)
        if not 0.0 <= config.guided_share <= 1.0:
            raise ValueError(f"pixel-sampler.guided-share must lie in [0, 1], got {config.guided_share}")
        self.guide_maps: Optional[Tensor] = None  # (N_images, H, W) U_total, indexed by dataset image index
        self._image_idx: Optional[Tensor] = None
        self.last_weights: Optional[Tensor] = None
        self.last_high_u: Optional[int] = None

    def set_guide_maps(self, maps: Optional[Tensor]) -> None:
        """The (N_images, H, W) maps the guided rays follow (U_total of the training images), or None."""
        self.guide_maps = maps

    def collate_image_dataset_batch(self, batch: Dict, num_rays_per_batch: int, keep_full_image: bool = False):
        self._image_idx = batch.get("image_idx")  # batch position -> dataset index, for the guide maps
        return super().collate_image_dataset_batch(batch, num_rays_per_batch, keep_full_image=keep_full_image)

    def sample_method(
        self,
        batch_size: int,
        num_images: int,
        image_height: int,
        image_width: int,
        mask: Optional[Tensor] = None,
        device: Union[torch.device, str] = "cpu",
    ) -> Tensor:
        image = int(torch.randint(0, num_images, (1,), device=HOST).item())  # the host's stream, as nerfstudio's
        guided = self._guided_count(batch_size)
        self.last_weights, self.last_high_u = None, None
        if isinstance(mask, torch.Tensor) and not self.config.ignore_mask:
            nonzero = torch.nonzero(mask[image, ..., 0], as_tuple=False)
            chosen = torch.tensor(random.choices(range(len(nonzero)), k=batch_size), device=nonzero.device)
            yx = nonzero[chosen].to(device)
        elif guided == 0:
            yx = (torch.rand((batch_size, 2), device=device)
                  * torch.tensor([image_height, image_width], device=device)).long()
        else:
            yx = self._guided_pixels(image, batch_size, guided, image_height, image_width, device)
        c = torch.full((batch_size, 1), image, dtype=torch.long, device=device)
        return torch.cat([c, yx], dim=-1)

    def _guided_count(self, batch_size: int) -> int:
        if self.config.guide != "uncertainty" or self.guide_maps is None:
            return 0
        return int(round(self.config.guided_share * batch_size))

    def _guided_pixels(self, image: int, batch_size: int, guided: int, height: int, width: int, device) -> Tensor:
        index = int(self._image_idx[image]) if self._image_idx is not None else image
        u = self.guide_maps[index].to(device).reshape(-1).float()
        if tuple(self.guide_maps.shape[-2:]) != (height, width):
            raise ValueError(f"guide map {tuple(self.guide_maps.shape[-2:])} does not match the {height}x{width} image")
        g = u / u.sum() if float(u.sum()) > 0 else torch.full_like(u, 1.0 / u.numel())
        uniform = (torch.rand((batch_size - guided, 2), device=device)
                   * torch.tensor([height, width], device=device)).long()
        flat = torch.multinomial(g, guided, replacement=True)
        drawn = torch.stack([flat // width, flat % width], dim=-1)
        yx = torch.cat([uniform, drawn], dim=0)
        rho, n = guided / batch_size, float(u.numel())
        q = (1.0 - rho) / n + rho * g[yx[:, 0] * width + yx[:, 1]]
        self.last_weights = (1.0 / n) / q
        self.last_high_u = int((u[yx[:, 0] * width + yx[:, 1]] >= 0.5).sum())
        return yx


#: registered as ``casa-data`` under ``nerfstudio.dataparser_configs``. It lives here, not in
#: method_configs, because nerfstudio resolves dataparser entry points while its own
#: dataparser registry is still being imported (method_configs would import it circularly).
casa_dataparser = DataParserSpecification(config=CasaDataParserConfig())
