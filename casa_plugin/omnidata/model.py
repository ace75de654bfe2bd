"""Omnidata's DPT-Hybrid (Eftekhar et al., ICCV 2021; DPT: Ranftl et al., ICCV 2021), clean room.

The network of the official ``omnidata_dpt_depth_v2.ckpt`` / ``omnidata_dpt_normal_v2.ckpt``
(MiDaS' ``DPTDepthModel(backbone="vitb_rn50_384")``, readout ``project``, 256 features, no
BatchNorm in the fusion blocks), with the parameter names of the checkpoints so they load
strictly. Facts of that layout (key prefix after stripping Lightning's ``model.``):

* ``pretrained.model.*``: timm's ``vit_base_r50_s16_384`` (built with ``pretrained=False``,
  1000-class head kept because the checkpoints hold it): a ResNetV2 stem + 3 stages (3, 4, 9
  bottlenecks; StdConv + GroupNorm) whose 1024-channel 1/16 output is projected to 768-d tokens,
  a class token, 577 = 24^2 + 1 position embeddings (bilinearly resized to other grids), 12 ViT-B
  blocks;
* taps: ResNet stage 0 (256 ch, 1/4), stage 1 (512 ch, 1/8), ViT blocks 8 and 11 (768-d tokens);
* ``pretrained.act_postprocess3`` / ``4``: readout projection ``Linear(1536, 768) + GELU`` of
  [token, class token] (index 0), then a 1x1 conv 768->768 (index 3); block 11 also a 3x3
  stride-2 conv 768->768 (index 4), to 1/32. The ResNet taps pass unchanged (no parameters);
* ``scratch.layer{1..4}_rn``: 3x3 convs without bias from (256, 512, 768, 768) to 256 channels;
* ``scratch.refinenet{1..4}``: fusion blocks: ``resConfUnit1`` (applied to the skip input),
  sum, ``resConfUnit2``, x2 bilinear upsampling (align_corners), ``out_conv`` 1x1; a residual
  unit is x + conv2(relu(conv1(relu(x)))) with 3x3 convs with bias;
* ``scratch.output_conv``: conv 3x3 256->128 (0), x2 bilinear (1), conv 3x3 128->32 (2), ReLU (3),
  conv 1x1 32->C (4), ReLU (5): C = 1 (depth) or 3 (normal).

Input (B, 3, H, W) with H, W multiples of 32 (384 x 384 for the official use); output
(B, C, H, W) >= 0. Depth model input: RGB in [0, 1] normalised with mean 0.5, std 0.5;
normal model input: RGB in [0, 1]. Outputs are clamped to [0, 1] by the users (sdfstudio's
``extract_monocular_cues.py``): relative depth, and normals stored as (n + 1) / 2 in the OpenCV
camera frame, pointing out of the surfaces.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path
from typing import List, Mapping, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from casa_plugin.core.state_dicts import layout_mismatches, read_state_dict

BACKBONE = "vit_base_r50_s16_384"
FEATURES = 256
#: output channels per task
CHANNELS = {"depth": 1, "normal": 3}
#: blocks whose outputs are the third and fourth taps
VIT_TAPS = (8, 11)
INPUT_SIZE = 384


class OmnidataCheckpointError(ValueError):
    """The checkpoint cannot be read or does not match the DPT-Hybrid layout; says which keys."""


class _Readout(nn.Module):
    """[token, class token] -> Linear(2d, d) + GELU (DPT's ``project`` readout); stored as ``project``."""

    def __init__(self, dim: int = 768) -> None:
        super().__init__()
        self.project = nn.Sequential(nn.Linear(2 * dim, dim), nn.GELU())

    def forward(self, tokens: Tensor) -> Tensor:  # (B, 1 + N, d) -> (B, N, d)
        cls = tokens[:, :1].expand(-1, tokens.shape[1] - 1, -1)
        return self.project(torch.cat([tokens[:, 1:], cls], dim=-1))


class _Reassemble(nn.Module):
    """One ViT tap: readout (index 0), tokens to a (B, d, h, w) map, 1x1 conv (index 3), optional
    3x3 stride-2 conv (index 4). Indices 1, 2 hold no parameters (transpose, unflatten)."""

    def __init__(self, downsample: bool) -> None:
        super().__init__()
        self.add_module("0", _Readout())
        self.add_module("1", nn.Identity())
        self.add_module("2", nn.Identity())
        self.add_module("3", nn.Conv2d(768, 768, kernel_size=1))
        if downsample:
            self.add_module("4", nn.Conv2d(768, 768, kernel_size=3, stride=2, padding=1))

    def forward(self, tokens: Tensor, grid: tuple) -> Tensor:  # noqa: D102
        x = getattr(self, "0")(tokens).transpose(1, 2)
        x = x.reshape(x.shape[0], x.shape[1], grid[0], grid[1])
        x = getattr(self, "3")(x)
        if hasattr(self, "4"):
            x = getattr(self, "4")(x)
        return x


class DPTHybridEncoder(nn.Module):
    """``pretrained``: the timm ViT-Hybrid as ``model`` plus the reassemble heads of taps 3, 4."""

    def __init__(self) -> None:
        super().__init__()
        import timm

        self.model = timm.create_model(BACKBONE, pretrained=False)
        self.act_postprocess3 = _Reassemble(downsample=False)
        self.act_postprocess4 = _Reassemble(downsample=True)

    def position_embedding(self, grid: tuple) -> Tensor:
        """The 24x24 position embeddings bilinearly resized to ``grid`` (class token's kept)."""
        pos = self.model.pos_embed
        cls, patches = pos[:, :1], pos[0, 1:]
        side = int(math.isqrt(patches.shape[0]))
        if (side, side) == tuple(grid):
            return pos
        patches = patches.reshape(1, side, side, -1).permute(0, 3, 1, 2)
        patches = F.interpolate(patches, size=grid, mode="bilinear", align_corners=False)
        return torch.cat([cls, patches.permute(0, 2, 3, 1).reshape(1, grid[0] * grid[1], -1)], dim=1)

    def forward(self, x: Tensor) -> List[Tensor]:
        """(B, 3, H, W) -> [256 ch 1/4, 512 ch 1/8, 768 ch 1/16, 768 ch 1/32]."""
        m = self.model
        backbone = m.patch_embed.backbone
        h = backbone.stem(x)
        layer1 = backbone.stages[0](h)
        layer2 = backbone.stages[1](layer1)
        h = backbone.norm(backbone.stages[2](layer2))
        feat = m.patch_embed.proj(h)
        grid = tuple(feat.shape[-2:])
        tokens = feat.flatten(2).transpose(1, 2)
        tokens = torch.cat([m.cls_token.expand(x.shape[0], -1, -1), tokens], dim=1)
        tokens = m.pos_drop(tokens + self.position_embedding(grid))
        taps = {}
        for i, block in enumerate(m.blocks):
            tokens = block(tokens)
            if i in VIT_TAPS:
                taps[i] = tokens
        layer3 = self.act_postprocess3(taps[VIT_TAPS[0]], grid)
        layer4 = self.act_postprocess4(taps[VIT_TAPS[1]], grid)
        return [layer1, layer2, layer3, layer4]


class _ResidualUnit(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, padding=1)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, padding=1)

    def forward(self, x: Tensor) -> Tensor:  # noqa: D102
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class _Fusion(nn.Module):
    """DPT fusion block: (coarser path, skip) -> 2x finer path."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.resConfUnit1 = _ResidualUnit(features)
        self.resConfUnit2 = _ResidualUnit(features)
        self.out_conv = nn.Conv2d(features, features, kernel_size=1)

    def forward(self, path: Tensor, skip: Tensor = None) -> Tensor:  # noqa: D102
        if skip is not None:
            path = path + self.resConfUnit1(skip)
        path = self.resConfUnit2(path)
        path = F.interpolate(path, scale_factor=2, mode="bilinear", align_corners=True)
        return self.out_conv(path)


class _Upsample2(nn.Module):
    def forward(self, x: Tensor) -> Tensor:  # noqa: D102
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class DPTHybrid(nn.Module):
    """Omnidata DPT-Hybrid for ``task`` ``depth`` (C = 1) or ``normal`` (C = 3).

    ``forward(x)``: (B, 3, H, W), H and W multiples of 32, preprocessed as :func:`preprocess`
    does for the task -> (B, C, H, W), non-negative (clamp to [0, 1] for the stored priors).
    """

    def __init__(self, task: str = "depth") -> None:
        super().__init__()
        if task not in CHANNELS:
            raise ValueError(f"task must be one of {', '.join(CHANNELS)}, got {task!r}")
        self.task = task
        self.pretrained = DPTHybridEncoder()
        scratch = nn.Module()
        for i, cin in enumerate((256, 512, 768, 768), start=1):
            scratch.add_module(f"layer{i}_rn", nn.Conv2d(cin, FEATURES, kernel_size=3, padding=1, bias=False))
        for i in range(1, 5):
            scratch.add_module(f"refinenet{i}", _Fusion(FEATURES))
        scratch.output_conv = nn.Sequential(
            nn.Conv2d(FEATURES, FEATURES // 2, kernel_size=3, padding=1), _Upsample2(),
            nn.Conv2d(FEATURES // 2, 32, kernel_size=3, padding=1), nn.ReLU(),
            nn.Conv2d(32, CHANNELS[task], kernel_size=1), nn.ReLU())
        self.scratch = scratch

    def forward(self, x: Tensor) -> Tensor:  # noqa: D102
        if x.shape[-2] % 32 or x.shape[-1] % 32:
            raise ValueError(f"DPT-Hybrid input height and width must be multiples of 32, got {tuple(x.shape[-2:])}")
        l1, l2, l3, l4 = self.pretrained(x)
        s = self.scratch
        path = s.refinenet4(s.layer4_rn(l4))
        path = s.refinenet3(path, s.layer3_rn(l3))
        path = s.refinenet2(path, s.layer2_rn(l2))
        path = s.refinenet1(path, s.layer1_rn(l1))
        return s.output_conv(path)


# ------------------------------------------------------------------------ checkpoints
def _strip(state: Mapping[str, Tensor]) -> "OrderedDict[str, Tensor]":
    """Drop DataParallel's ``module.`` and Lightning's ``model.`` prefixes (``model.pretrained.*``,
    ``model.scratch.*`` -> ``pretrained.*``, ``scratch.*``)."""
    out: "OrderedDict[str, Tensor]" = OrderedDict()
    for k, v in state.items():
        key = k[len("module."):] if k.startswith("module.") else k
        if key.startswith(("model.pretrained.", "model.scratch.")):
            key = key[len("model."):]
        out[key] = v
    return out


def detect_task(state: Mapping[str, Tensor]) -> str:
    """``depth`` or ``normal`` from the last conv's output channels."""
    w = state.get("scratch.output_conv.4.weight")
    if w is None:
        raise OmnidataCheckpointError("no 'scratch.output_conv.4.weight' in the state dict: not an Omnidata DPT "
                                      "checkpoint")
    for task, c in CHANNELS.items():
        if w.shape[0] == c:
            return task
    raise OmnidataCheckpointError(f"scratch.output_conv.4.weight has {w.shape[0]} output channels; expected 1 "
                                  "(depth) or 3 (normal)")


def load_omnidata(checkpoint: Union[str, Path, Mapping], task: str = "auto",
                  device: Union[str, torch.device] = "cpu") -> DPTHybrid:
    """Build the DPT-Hybrid and load a checkpoint strictly; returns the model in eval mode.

    Args:
        checkpoint: path to ``omnidata_dpt_{depth,normal}_v2.ckpt`` (a Lightning checkpoint with
            ``state_dict``, keys prefixed ``model.``) or such a dict, or a bare state dict.
            Read with ``torch.load(weights_only=True)``: nothing but tensors and plain containers.
        task: ``depth``, ``normal`` or ``auto`` (from the last layer's channels); a checkpoint of
            the other task is refused.
    Raises:
        OmnidataCheckpointError: unreadable file, missing / unexpected keys or shape mismatches (listed).
    """
    source, state = read_state_dict(
        checkpoint, "state_dict", OmnidataCheckpointError,
        missing=lambda path: (f"Omnidata checkpoint {path} does not exist; download omnidata_dpt_depth_v2.ckpt / "
                              "omnidata_dpt_normal_v2.ckpt from the Omnidata authors (EPFL-VILAB/omnidata) and pass "
                              "the local path"),
        unreadable=lambda path, err: (
            f"{path}: not readable with torch.load(weights_only=True) ({str(err).splitlines()[0]}); if it is the "
            "official file and holds other Python objects, save its 'state_dict' alone with torch.save and "
            "pass that file"),
        expected="expected a Lightning checkpoint with 'state_dict' or a state dict")
    state = _strip(state)
    found = detect_task(state)
    if task != "auto" and found != task:
        raise OmnidataCheckpointError(f"{source} is the Omnidata {found} model, expected the {task} model")
    model = DPTHybrid(found)
    expected = model.state_dict()
    parts = layout_mismatches(expected, state, limit=12)
    if parts:
        raise OmnidataCheckpointError(f"{source} does not match the Omnidata DPT-Hybrid {found} layout "
                                      f"({BACKBONE}): " + "; ".join(parts))
    model.load_state_dict(state, strict=True)
    return model.eval().to(device)


# ------------------------------------------------------------------------ inference
def network_input(x: Tensor, task: str) -> Tensor:
    """RGB (B, 3, H, W) in [0, 1] -> the network's input: depth (x - 0.5) / 0.5, normal x (sdfstudio's
    ``extract_monocular_cues.py``)."""
    return (x - 0.5) / 0.5 if task == "depth" else x


def tile_offsets(length: int, size: int, min_overlap: int) -> List[int]:
    """Start offsets of ``size``-long tiles covering ``[0, length)`` with overlaps >= ``min_overlap``,
    evenly spread, first at 0 and last at ``length - size``. Example: (53, 32, 16) -> [0, 10, 21]."""
    if length <= size:
        return [0]
    n = int(math.ceil((length - size) / float(size - min_overlap))) + 1
    return [int(round(v)) for v in torch.linspace(0, length - size, n).tolist()]


def _tile_weights(offsets: List[int], k: int, size: int) -> Tensor:
    """(size,) blending weights of tile k: linear ramps over its overlaps with the neighbours, 1 elsewhere."""
    w = torch.ones(size, dtype=torch.float64)
    pos = torch.arange(size, dtype=torch.float64) + 0.5
    if k > 0:
        ov = offsets[k - 1] + size - offsets[k]
        w = torch.minimum(w, pos / ov)
    if k + 1 < len(offsets):
        ov = offsets[k] + size - offsets[k + 1]
        w = torch.minimum(w, (size - pos) / ov)
    return w.clamp_min(1e-3)


def stitch_tiles(run, x: Tensor, size: int, min_overlap: int, align_affine: bool) -> Tensor:
    """Run ``run`` ((1, 3, size, size) -> (1, C, size, size)) on overlapping square tiles along the
    long side of ``x`` (1, 3, H, W) (short side = ``size``) and blend them into (1, C, H, W).

    Tiles are blended with linear ramps over their overlaps. With ``align_affine`` (affine-invariant
    depth), each tile is first mapped by the least-squares (s, t) that fits ``s d + t`` to the
    mosaic of the previous tiles on their overlap (falling back to the median ratio when s <= 0).
    """
    h, w = x.shape[-2:]
    along_w = w >= h
    length = w if along_w else h
    offsets = tile_offsets(length, size, min_overlap)
    acc = wsum = None
    for k, o in enumerate(offsets):
        tile = x[..., :, o:o + size] if along_w else x[..., o:o + size, :]
        out = run(tile).double()
        if acc is None:
            acc = torch.zeros(*out.shape[:2], h, w, dtype=torch.float64, device=out.device)
            wsum = torch.zeros(h, w, dtype=torch.float64, device=out.device)
        sl = (slice(None), slice(o, o + size)) if along_w else (slice(o, o + size), slice(None))
        if align_affine and k > 0:
            seen = wsum[sl] > 0
            ref = (acc[0, 0][sl] / wsum[sl].clamp_min(1e-12))[seen]
            d = out[0, 0][seen]
            a = torch.stack([d, torch.ones_like(d)], dim=1)
            s_t = torch.linalg.lstsq(a, ref[:, None]).solution[:, 0]
            if not float(s_t[0]) > 0:
                s_t = torch.stack([ref.median() / d.median().clamp_min(1e-12), torch.zeros((), dtype=d.dtype)])
            out = out * s_t[0] + s_t[1]
        wt = _tile_weights(offsets, k, size).to(out.device)
        wt2 = wt[None, :].expand(h, size) if along_w else wt[:, None].expand(size, w)
        acc[(slice(None), slice(None)) + sl] += out * wt2
        wsum[sl] += wt2
    return (acc / wsum.clamp_min(1e-12)).float()


@torch.no_grad()
def predict(model: DPTHybrid, rgb: Tensor, size: int = INPUT_SIZE, min_overlap: int = 128) -> Tensor:
    """Omnidata prior of one image at its own resolution: depth (H, W) or stored normal (3, H, W).

    The image is resized so that its short side is ``size`` (sdfstudio's preprocessing); a square
    image is one network pass, a non-square one is covered by overlapping ``size`` x ``size`` tiles
    along its long side (:func:`stitch_tiles`: depth tiles aligned by scale and shift, normals
    blended). Network outputs are clamped to [0, 1] (normals stay in Omnidata's (n + 1) / 2
    storage); the result is resized back bilinearly. Stitched depth is affine-aligned relative
    depth (>= 0, possibly above 1).
    """
    device = next(model.parameters()).device
    h, w = rgb.shape[:2]
    x = rgb.to(device)
    x = (x.float() / 255.0 if x.dtype == torch.uint8 else x.float())[..., :3].permute(2, 0, 1)[None]
    short = min(h, w)
    sh, sw = max(size, int(round(h * size / short))), max(size, int(round(w * size / short)))
    if (sh, sw) != (h, w):
        x = F.interpolate(x, size=(sh, sw), mode="bilinear", align_corners=False, antialias=short > size)

    def run(t: Tensor) -> Tensor:
        return model(network_input(t, model.task)).clamp(0.0, 1.0)

    out = run(x) if sh == sw else stitch_tiles(run, x, size, min(min_overlap, size // 2), model.task == "depth")
    if tuple(out.shape[-2:]) != (h, w):
        out = F.interpolate(out, size=(h, w), mode="bilinear", align_corners=False)
    if model.task == "depth":
        return out[0, 0].float().clamp_min(0.0)
    return out[0].float().clamp(0.0, 1.0)
