"""``casa-sdf``: the full method = ``casa-monosdf`` + CALADT (field) + SAUA (prior weights).

The model only composes: its field is ``CaladtSDFField`` and it feeds the field the scene
radius R, the near-surface band in field units and the training progress tau. With
lambda_H = 0 (or g(tau) = 0) and a static prior weight it runs exactly the code of
``casa-monosdf`` (tested bit for bit), and it adds no parameters, so checkpoints load
strictly in both directions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Type

import numpy as np

from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation

from casa_plugin.ns.caladt import CaladtConfig, CaladtSDFField, CaladtSDFFieldConfig
from casa_plugin.ns.model import CasaMonoSDFModel, CasaMonoSDFModelConfig


@dataclass
class CasaSDFModelConfig(CasaMonoSDFModelConfig):
    """CASA-SDF: the baseline plus CALADT (curvature-aware NeuS sharpness) and SAUA (prior annealing)."""

    _target: Type = field(default_factory=lambda: CasaSDFModel)
    sdf_field: CaladtSDFFieldConfig = field(default_factory=CaladtSDFFieldConfig)
    """SDF field with the CALADT sharpness head (same parameters as the baseline's field)."""
    caladt: CaladtConfig = field(default_factory=CaladtConfig)
    """CALADT knobs (lambda_H = 0 or signal 'fixed' recovers the baseline)."""


def scene_radius(metadata: dict, aabb: np.ndarray) -> float:
    """R: the scene_box radius recorded by the dataparser, else the half-diagonal of the box."""
    radius = metadata.get("scene_radius")
    if radius is not None:
        return float(radius)
    return float(np.linalg.norm(aabb[1] - aabb[0]) / 2.0)


def field_units_per_metre(metadata: dict) -> float:
    """Scale from metres to field units: dataparser_scale / (metres per data unit of worldtogt)."""
    worldtogt = np.asarray(metadata.get("worldtogt", np.eye(4)), dtype=np.float64)
    metres_per_data_unit = abs(np.linalg.det(worldtogt[:3, :3])) ** (1.0 / 3.0)
    return float(metadata.get("depth_scale_to_field", 1.0)) / metres_per_data_unit


class CasaSDFModel(CasaMonoSDFModel):
    """casa-monosdf with a CALADT field; tau = step / max_num_iterations drives g(tau)."""

    config: CasaSDFModelConfig
    field: CaladtSDFField

    def populate_modules(self) -> None:
        super().populate_modules()
        metadata = dict(self.kwargs.get("metadata", {}) or {})
        aabb = self.scene_box.aabb.detach().cpu().numpy()
        radius = self.config.caladt.radius or scene_radius(metadata, aabb)
        band = self.config.caladt.band_m * field_units_per_metre(metadata)
        self.field.configure_caladt(self.config.caladt, radius=radius, band=band)
        self.total_steps: Optional[int] = None

    def set_total_steps(self, total_steps: int) -> None:
        """Number of training iterations tau is measured against (the trainer's max_num_iterations)."""
        self.total_steps = max(int(total_steps), 1)

    def update_to_step(self, step: int) -> None:
        """Called by nerfstudio on checkpoint load and here before every training iteration."""
        if self.total_steps is not None:
            self.field.set_progress(step / self.total_steps)

    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        callbacks = super().get_training_callbacks(training_callback_attributes)
        trainer = training_callback_attributes.trainer
        if trainer is not None and getattr(trainer, "config", None) is not None:
            self.set_total_steps(trainer.config.max_num_iterations)
        callbacks.append(TrainingCallback(where_to_run=[TrainingCallbackLocation.BEFORE_TRAIN_ITERATION],
                                          update_every_num_iters=1, func=self.update_to_step))
        return callbacks

    def get_metrics_dict(self, outputs, batch):
        metrics = super().get_metrics_dict(outputs, batch)
        if self.training:
            metrics["caladt_gate"] = self.field.gate
        return metrics
