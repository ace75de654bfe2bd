"""The plugin's datamanager: nerfstudio's VanillaDataManager over ``CasaSDFDataset``.

Differences from the host's defaults, and why:
* rays of a batch come from ONE image (``SingleImagePixelSampler``), which the per-image
  depth alignments of the prior losses need;
* the dataset is ``CasaSDFDataset`` (priors decoded, validated, normals in world frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.data.pixel_samplers import PixelSamplerConfig

from casa_plugin.ns.data import CasaDataParserConfig, CasaSDFDataset, SingleImagePixelSamplerConfig


class CasaDataManager(VanillaDataManager[CasaSDFDataset]):
    """VanillaDataManager whose dataset is ``CasaSDFDataset``."""


@dataclass
class CasaDataManagerConfig(VanillaDataManagerConfig):
    """Datamanager of casa-sdf methods (single-image ray batches by default)."""

    _target: Type = field(default_factory=lambda: CasaDataManager)
    dataparser: CasaDataParserConfig = field(default_factory=CasaDataParserConfig)
    """sdfstudio-layout dataparser with recorded frames."""
    pixel_sampler: PixelSamplerConfig = field(default_factory=SingleImagePixelSamplerConfig)
    """Pixel sampler; the default draws every batch from a single image (needed by per-image depth alignment)."""
