"""The AngMF network, written from its published description (the AngMF paper and its released checkpoints' layout), laid out so that
the official checkpoints load strictly.

Checkpoint: ``{'model': state_dict, 'iter': n}``; keys may carry a ``module.`` prefix
(DataParallel). Two decoder variants:

* ``BN`` (``scannet.pt``, recommended for other images): conv - BatchNorm - LeakyReLU blocks;
* ``GN`` (``nyu.pt``): weight-standardised conv - GroupNorm(8) - LeakyReLU blocks.

Layout (parameter names are the checkpoint's):

* ``encoder.original_model.*``: EfficientNet ``tf_efficientnet_b5_ap`` (TF "same" padding,
  BN eps 1e-3) with the global pool and classifier removed; timm 0.6 uses the same parameter
  names as geffnet. Skip taps: ``blocks.0`` (24 ch, 1/2), ``blocks.1`` (40, 1/4),
  ``blocks.2`` (64, 1/8), ``blocks.4`` (176, 1/16) and the ``conv_head`` output (2048, 1/32)
  BEFORE ``bn2`` and its activation (``bn2`` is kept: its parameters are in the checkpoint).
* ``decoder.conv2``: 1x1 conv 2048 -> 2048.
* ``decoder.up{1..4}._net``: bilinear upsampling (align_corners=True) of the previous map to
  the skip's size, concatenation with the skip, then (conv3x3 - norm - LeakyReLU) x 2:
  2224 -> 1024, 1088 -> 512, 552 -> 256, 280 -> 128.
* ``decoder.out_conv_res8``: 3x3 conv 512 -> 4 on the 1/8 map.
* ``decoder.out_conv_res{4,2,1}``: per-pixel MLPs (Conv1d k=1) (516|260|132) -> 128 -> 128 ->
  128 -> 4 with ReLU. Test mode: the previous level's features (1/8, 1/4, 1/2) and its
  4-channel prediction are upsampled x2 (bilinear, align_corners=True), concatenated and fed
  to the MLP at every pixel, so the last output has the input's full resolution.
* Every 4-channel output is activated: normal = xyz / |xyz|, kappa = elu(k) + 1 + 0.01.

Input: RGB / 255 normalised with the ImageNet mean/std, resized to 480 x 640 (H, W multiples
of 32). AngMF's normals point AGAINST Omnidata's (n_AngMF = -outward normal, OpenCV camera
axes); negate before comparing them with Omnidata/MonoSDF priors. CASA-SDF uses only kappa.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path
from typing import List, Mapping, Tuple, Union

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from casa_plugin.core.state_dicts import layout_mismatches, read_state_dict

ENCODER_NAME = "tf_efficientnet_b5_ap"
#: (channels) of the skip taps blocks.0, blocks.1, blocks.2, blocks.4, conv_head
SKIP_CHANNELS = (24, 40, 64, 176, 2048)
INPUT_SIZE = (480, 640)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MIN_KAPPA = 0.01
ARCHITECTURES = ("BN", "GN")


class AngMFCheckpointError(ValueError):
    """A checkpoint that does not match the AngMF layout; the message lists the keys."""


# ------------------------------------------------------------------------ decoder parts
class WSConv2d(nn.Conv2d):
    """Conv2d with weight standardisation (Qiao et al.): per output channel,
    w_hat = (w - mean(w)) / (std(w) + 1e-5), std the unbiased standard deviation over
    (in, kh, kw). Same parameters as nn.Conv2d, so checkpoints load unchanged."""

    def forward(self, x: Tensor) -> Tensor:  # noqa: D102
        w = self.weight
        flat = w.reshape(w.shape[0], -1)
        w_hat = (w - flat.mean(dim=1).view(-1, 1, 1, 1)) / (flat.std(dim=1).view(-1, 1, 1, 1) + 1e-5)
        return F.conv2d(x, w_hat, self.bias, self.stride, self.padding, self.dilation, self.groups)


class UpBlock(nn.Module):
    """Upsample to the skip's size, concatenate, (conv3x3 - norm - LeakyReLU) x 2.

    ``_net`` indices 0/3 are the convs and 1/4 the norms (the checkpoint's names)."""

    def __init__(self, in_channels: int, out_channels: int, architecture: str) -> None:
        super().__init__()
        if architecture == "BN":
            conv, norm = nn.Conv2d, (lambda c: nn.BatchNorm2d(c))
        else:
            conv, norm = WSConv2d, (lambda c: nn.GroupNorm(8, c))
        self._net = nn.Sequential(
            conv(in_channels, out_channels, kernel_size=3, stride=1, padding=1),
            norm(out_channels),
            nn.LeakyReLU(),
            conv(out_channels, out_channels, kernel_size=3, stride=1, padding=1),
            norm(out_channels),
            nn.LeakyReLU(),
        )

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:  # noqa: D102
        up = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=True)
        return self._net(torch.cat([up, skip], dim=1))


def _pixel_mlp(in_channels: int) -> nn.Sequential:
    """Per-pixel MLP in_channels -> 128 -> 128 -> 128 -> 4 as 1x1 Conv1d (indices 0, 2, 4, 6)."""
    return nn.Sequential(
        nn.Conv1d(in_channels, 128, kernel_size=1), nn.ReLU(),
        nn.Conv1d(128, 128, kernel_size=1), nn.ReLU(),
        nn.Conv1d(128, 128, kernel_size=1), nn.ReLU(),
        nn.Conv1d(128, 4, kernel_size=1),
    )


def activate(raw: Tensor) -> Tensor:
    """(B, 4, ...) raw output -> unit normal (channels 0-2) and kappa = elu(k) + 1 + 0.01."""
    normal = raw[:, :3]
    normal = normal / (normal.norm(dim=1, keepdim=True) + 1e-10)
    kappa = F.elu(raw[:, 3:4]) + 1.0 + MIN_KAPPA
    return torch.cat([normal, kappa], dim=1)


class AngMFDecoder(nn.Module):
    """The AngMF decoder in test mode (every pixel goes through the per-pixel MLPs)."""

    def __init__(self, architecture: str = "BN") -> None:
        super().__init__()
        if architecture not in ARCHITECTURES:
            raise ValueError(f"architecture must be one of {ARCHITECTURES}, got {architecture!r}")
        c0, c1, c2, c3, c4 = SKIP_CHANNELS
        self.conv2 = nn.Conv2d(c4, 2048, kernel_size=1, stride=1, padding=0)
        self.up1 = UpBlock(2048 + c3, 1024, architecture)
        self.up2 = UpBlock(1024 + c2, 512, architecture)
        self.up3 = UpBlock(512 + c1, 256, architecture)
        self.up4 = UpBlock(256 + c0, 128, architecture)
        self.out_conv_res8 = nn.Conv2d(512, 4, kernel_size=3, stride=1, padding=1)
        self.out_conv_res4 = _pixel_mlp(512 + 4)
        self.out_conv_res2 = _pixel_mlp(256 + 4)
        self.out_conv_res1 = _pixel_mlp(128 + 4)

    @staticmethod
    def _refine(mlp: nn.Sequential, features: Tensor, previous: Tensor) -> Tensor:
        feat = F.interpolate(features, scale_factor=2, mode="bilinear", align_corners=True)
        prev = F.interpolate(previous, scale_factor=2, mode="bilinear", align_corners=True)
        x = torch.cat([feat, prev], dim=1)
        b, c, h, w = x.shape
        return activate(mlp(x.reshape(b, c, h * w)).reshape(b, 4, h, w))

    def forward(self, skips: List[Tensor]) -> List[Tensor]:
        """skips = [blocks.0, blocks.1, blocks.2, blocks.4, conv_head] outputs ->
        [out_res8, out_res4, out_res2, out_res1], each (B, 4, h, w) activated."""
        s0, s1, s2, s3, s4 = skips
        d0 = self.conv2(s4)
        d1 = self.up1(d0, s3)
        d2 = self.up2(d1, s2)
        d3 = self.up3(d2, s1)
        d4 = self.up4(d3, s0)
        out8 = activate(self.out_conv_res8(d2))
        out4 = self._refine(self.out_conv_res4, d2, out8)
        out2 = self._refine(self.out_conv_res2, d3, out4)
        out1 = self._refine(self.out_conv_res1, d4, out2)
        return [out8, out4, out2, out1]


class AngMFEncoder(nn.Module):
    """EfficientNet-B5 (AdvProp, TF padding) from timm with ``pretrained=False``; returns the
    five skip taps. The module is stored as ``original_model`` (the checkpoint's prefix)."""

    def __init__(self) -> None:
        super().__init__()
        import timm

        self.original_model = timm.create_model(ENCODER_NAME, pretrained=False, num_classes=0, global_pool="")

    def forward(self, x: Tensor) -> List[Tensor]:  # noqa: D102
        m = self.original_model
        x = m.bn1(m.conv_stem(x))  # timm's bn1 includes the activation (geffnet: bn1 + act1)
        taps = []
        for i, block in enumerate(m.blocks):
            x = block(x)
            if i in (0, 1, 2, 4):
                taps.append(x)
        taps.append(m.conv_head(x))  # before bn2 / act2, as in AngMF
        return taps


class AngMF(nn.Module):
    """AngMF: encoder + decoder. ``forward(x)`` takes ImageNet-normalised (B, 3, H, W) input
    (H, W multiples of 32) and returns the full-resolution (B, 4, H, W) output:
    unit normal (channels 0-2) and kappa (channel 3, > 0.01: elu(k) + 1 > 0)."""

    def __init__(self, architecture: str = "BN") -> None:
        super().__init__()
        self.architecture = architecture
        self.encoder = AngMFEncoder()
        self.decoder = AngMFDecoder(architecture)

    def forward(self, x: Tensor) -> Tensor:  # noqa: D102
        if x.shape[-2] % 32 or x.shape[-1] % 32:
            raise ValueError(f"AngMF input height and width must be multiples of 32, got {tuple(x.shape[-2:])}")
        return self.decoder(self.encoder(x))[-1]


# ------------------------------------------------------------------------ checkpoints
def _strip_module_prefix(state: Mapping[str, Tensor]) -> "OrderedDict[str, Tensor]":
    out: "OrderedDict[str, Tensor]" = OrderedDict()
    for k, v in state.items():
        out[k[len("module."):] if k.startswith("module.") else k] = v
    return out


def detect_architecture(state: Mapping[str, Tensor]) -> str:
    """``BN`` when the decoder's norm layers have running statistics, else ``GN``."""
    if "decoder.up1._net.1.running_mean" in state:
        return "BN"
    if "decoder.up1._net.1.weight" in state:
        return "GN"
    raise AngMFCheckpointError("cannot tell the decoder type: the state dict has no "
                               "'decoder.up1._net.1.*' keys (is this an AngMF checkpoint?)")


def load_angmf(checkpoint: Union[str, Path, Mapping], architecture: str = "auto",
               device: Union[str, torch.device] = "cpu") -> AngMF:
    """Build AngMF and load a checkpoint strictly; returns the model in eval mode on ``device``.

    Args:
        checkpoint: a path to ``scannet.pt`` / ``nyu.pt`` (``{'model': state_dict, 'iter': n}``),
            or such a dict, or a bare state dict. ``module.`` prefixes are stripped.
        architecture: ``"BN"``, ``"GN"`` or ``"auto"`` (from the keys: BN has running stats).
    Raises:
        AngMFCheckpointError: unreadable file, missing/unexpected keys (listed), or a shape
            mismatch (listed). Only the ``num_batches_tracked`` counters (unused at test time)
            may be absent.
    """
    source, state = read_state_dict(
        checkpoint, "model", AngMFCheckpointError,
        missing=lambda path: (f"AngMF checkpoint {path} does not exist; download scannet.pt from the AngMF "
                              "authors (baegwangbin/surface_normal_uncertainty) and pass its path"),
        unreadable=lambda path, err: f"{path}: not a readable PyTorch checkpoint ({err})",
        expected="expected {'model': state_dict, 'iter': n} or a state dict")
    state = _strip_module_prefix(state)
    arch = detect_architecture(state) if architecture == "auto" else architecture
    model = AngMF(arch)
    expected = model.state_dict()
    parts = layout_mismatches(expected, state, optional=lambda key: key.endswith("num_batches_tracked"))
    if parts:
        head = f"{source} does not match the AngMF layout ({arch} decoder, encoder {ENCODER_NAME}): "
        raise AngMFCheckpointError(head + "; ".join(parts))
    full = OrderedDict((k, state.get(k, v)) for k, v in expected.items())
    model.load_state_dict(full, strict=True)
    return model.eval().to(device)


# ------------------------------------------------------------------------ inference
def preprocess(rgb: Tensor, input_size: Tuple[int, int] = INPUT_SIZE) -> Tensor:
    """(H, W, 3) RGB (uint8, or float in [0, 1]) -> (1, 3, h, w) ImageNet-normalised, resized
    (bilinear, antialiased when shrinking) to ``input_size``."""
    x = rgb.float() / 255.0 if rgb.dtype == torch.uint8 else rgb.float()
    x = x[..., :3].permute(2, 0, 1)[None]
    if tuple(x.shape[-2:]) != tuple(input_size):
        shrink = x.shape[-2] > input_size[0] or x.shape[-1] > input_size[1]
        x = F.interpolate(x, size=input_size, mode="bilinear", align_corners=False, antialias=shrink)
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


@torch.no_grad()
def predict_normal_kappa(model: AngMF, rgb: Tensor, input_size: Tuple[int, int] = INPUT_SIZE
                         ) -> Tuple[Tensor, Tensor]:
    """Run AngMF on one image and resize the outputs back to the image's resolution.

    Args:
        model: an :class:`AngMF` (e.g. from :func:`load_angmf`), on the device to run on.
        rgb: (H, W, 3) uint8 or float [0, 1] image (any device; moved to the model's).
        input_size: network input (480, 640 for both official checkpoints).
    Returns:
        normal (3, H, W) unit vectors (AngMF's sign convention) and kappa (H, W), both float32
        on the model's device; bilinear resizing (normals renormalised).
    """
    device = next(model.parameters()).device
    h, w = rgb.shape[:2]
    out = model(preprocess(rgb.to(device), input_size))
    if tuple(out.shape[-2:]) != (h, w):
        out = F.interpolate(out, size=(h, w), mode="bilinear", align_corners=False)
    normal = out[0, :3]
    normal = normal / (normal.norm(dim=0, keepdim=True) + 1e-10)
    return normal.float(), out[0, 3].float()


def expected_angular_error(kappa: Tensor) -> Tensor:
    """AngMF's expected angular error (radians) of a normal with concentration kappa:
    alpha = 2 kappa / (kappa^2 + 1) + pi e^(-kappa pi) / (1 + e^(-kappa pi)).
    Example: kappa = 1 -> 1.131 rad (64.8 deg); 10 -> 0.198 rad (11.4 deg)."""
    kappa = torch.as_tensor(kappa, dtype=torch.float64)
    e = torch.exp(-kappa * math.pi)
    return 2.0 * kappa / (kappa**2 + 1.0) + math.pi * e / (1.0 + e)
