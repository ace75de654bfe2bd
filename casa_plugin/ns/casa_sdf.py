"""``casa-sdf``: the full method = ``casa-monosdf`` + CALADT (field) + SAUA (prior weights).

One training step: sample -> CALADT field (sdf, normals, s(x, tau)) -> NeuS weights -> render ->
losses with per-ray SAUA weights w_prior(r, tau) from the cached maps (``prior_weights``) -> logs.

The model only composes: its field is ``CaladtSDFField`` and it feeds the field the scene
radius R, the near-surface band in field units and the training progress tau. With
lambda_H = 0 (or g(tau) = 0) and a static prior weight it runs exactly the code of
``casa-monosdf`` (tested bit for bit), and it adds no parameters, so checkpoints load
strictly in both directions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple, Type, Union

import numpy as np
import torch
from torch import Tensor

from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation

from casa_plugin.core.saua import (ANNEALED, EPS, ETA, LAMBDA_BASE, RELEASE_POWER, SCHEDULES, SOURCES, THRESHOLD,
                                   TIME_DECAYED, Schedule, Source)
from casa_plugin.ns.caladt import CaladtConfig, CaladtSDFField, CaladtSDFFieldConfig
from casa_plugin.ns.keys import PRIOR_WEIGHT, PSI, SHARPNESS, U_PHOTO, U_SEM, U_TOTAL, XI
from casa_plugin.ns.model import CasaMonoSDFModel, CasaMonoSDFModelConfig
from casa_plugin.ns.progress import TrainingProgress
from casa_plugin.run_folder import CALADT_XI_FILE, SAUA_MASS_FILE
from casa_plugin.ns.settings import first_problem, flag, integer_problem, number_problem, refuse_problem


@dataclass
class SauaConfig:
    """SAUA: per-ray prior weights w_prior(r, tau) from the cached U_sem / U_photo maps (casa precompute).

    The objective is L_rgb + lambda_eik L_eik + R_r w_prior(r, tau) (lambda_n L_normal(r) + lambda_d L_depth(r)),
    R_r the ``reduction`` over the batch's rays: the mean (default, as MonoSDF and nerfstudio) or the paper's sum.
    """

    schedule: Schedule = SCHEDULES[0]
    """Prior-weight schedule (the paper's schedule table): 'annealing' w = lambda_base exp(-eta tau / (1 - U_total + eps))
    (Eq. saua); 'uniform' w = 1 (the baseline; needs no caches); 'static-threshold' w = 1[U_total < threshold];
    'inverse-uncertainty' w = 1 - U_total (static, no time decay); 'early-release' (ours) w = lambda_base
    (1 - U_total)^release-power exp(-eta tau / (1 - U_total + eps)): low from tau = 0 where U_total is high;
    'mass-preserving' (ours) the annealing's weights rescaled at every step to mean 1 over the batch's rays (SAUA's
    redistribution at MonoSDF's prior mass, no early strength; lambda-base unused); 'early-strength' (ours)
    w = lambda_base exp(-eta tau / (1 - U_bar + eps)), U_bar the dataset's mean U_total (the early strength, no
    redistribution)."""
    sources: Source = SOURCES[0]
    """Uncertainty sources (the paper's sources table): U_total = max(U_sem, U_photo) ('both'), U_sem or U_photo."""
    lambda_base: Union[float, Literal["matched"]] = "matched"
    """lambda_base, initial prior strength of the annealing schedule (paper: 0.1; with the mean reduction that is a
    prior mass of a few per cent of MonoSDF's, so it is not the default). 'matched' (ours, the default): set once at
    setup from the cached maps so that the run's time-averaged prior mass M (mean of w_prior over training pixels
    and tau, in per-ray-mean units) equals the M of the schedule named by ``matched-to`` on this dataset. M and
    lambda_base go to saua_mass.json."""
    matched_to: Literal["static-threshold", "uniform"] = "uniform"
    """The reference of lambda-base 'matched': the uniform schedule's M = 1 (MonoSDF as published and as users run
    it; the default) or the static-threshold baseline's M (the paper's description of its MonoSDF baseline)."""
    reduction: Literal["mean", "sum"] = "mean"
    """How the weighted per-ray prior losses of a batch are reduced: 'mean' over the rays (MonoSDF, nerfstudio;
    our default, a deviation from the paper's text) or 'sum' (the paper's objective, sum over r in R: the weight of
    the priors then grows with the number of rays per batch). L_rgb and L_eik stay means in both."""
    eta: float = ETA
    """eta, global annealing speed (paper: 4.0)."""
    eps: float = EPS
    """epsilon of Eq. saua (paper: 1e-3)."""
    threshold: float = THRESHOLD
    """U_total threshold of the static-threshold schedule."""
    release_power: float = RELEASE_POWER
    """p of the early-release schedule (ours): its weight at tau = 0 is lambda_base (1 - U_total)^p."""
    histogram_every: int = 0
    """Log a TensorBoard histogram of w_prior every N steps; 0 (default): every max-num-iterations / 20 steps, so
    every run has 20 of them; -1: never."""

    def __post_init__(self) -> None:
        refuse_problem(self)

    def problem(self) -> Optional[str]:
        """What is wrong with these settings, in one line naming the flag and its allowed range, or None
        (:mod:`casa_plugin.ns.settings`). schedule 'uniform' is the documented way to turn SAUA off."""
        def name(field_name: str) -> str:
            return flag("SauaConfig", field_name)

        annealed = self.schedule in TIME_DECAYED
        return first_problem(
            None if self.schedule in SCHEDULES else f"{name('schedule')} must be one of {', '.join(SCHEDULES)} "
                                                    f"(got {self.schedule!r})",
            None if self.sources in SOURCES else f"{name('sources')} must be one of {', '.join(SOURCES)} "
                                                 f"(got {self.sources!r})",
            None if self.lambda_base == "matched" else number_problem(
                self.lambda_base, name("lambda_base"), low=0.0, low_open=True,
                why="the prior strength; 'matched' sets it from a reference row's prior mass"),
            number_problem(self.eta, name("eta"), low=0.0, low_open=annealed,
                           why=f"eta = 0 makes the {self.schedule} schedule a constant weight; to turn SAUA off use "
                               f"{name('schedule')} uniform" if annealed else ""),
            number_problem(self.eps, name("eps"), low=0.0, low_open=True,
                           why="epsilon keeps 1 - U_total + eps above 0"),
            number_problem(self.threshold, name("threshold"), low=0.0, high=1.0, low_open=True,
                           why="U_total lies in [0, 1]; a threshold <= 0 keeps no prior pixel"),
            number_problem(self.release_power, name("release_power"), low=0.0),
            integer_problem(self.histogram_every, name("histogram_every"), -1,
                            why="0 = 20 histograms per run, -1 = never"),
        )


@dataclass
class CasaSDFModelConfig(CasaMonoSDFModelConfig):
    """CASA-SDF: the baseline plus CALADT (curvature-aware NeuS sharpness) and SAUA (prior annealing)."""

    _target: Type = field(default_factory=lambda: CasaSDFModel)
    sdf_field: CaladtSDFFieldConfig = field(default_factory=CaladtSDFFieldConfig)
    """SDF field with the CALADT sharpness head (same parameters as the baseline's field)."""
    caladt: CaladtConfig = field(default_factory=CaladtConfig)
    """CALADT knobs (lambda_H = 0 or signal 'fixed' recovers the baseline)."""
    saua: SauaConfig = field(default_factory=SauaConfig)
    """SAUA knobs (schedule 'uniform' recovers the baseline)."""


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


#: the study's recommendation (README, "What to use depends on your room"), named where training starts
RECOMMENDATION = ("the study's recommendation where MonoSDF's mesh is already complete: CALADT on uniform priors "
                  "(--pipeline.model.saua.schedule uniform --pipeline.model.caladt.lambda-h 1.0)")


def prior_weighting(config: "CasaSDFModelConfig") -> str:
    """One line for the training's log: the SAUA weighting these settings train, and the study's recommendation."""
    saua = config.saua
    if saua.schedule == "uniform":
        return f"SAUA: uniform prior weights (MonoSDF's); {RECOMMENDATION}"
    if saua.lambda_base == "matched":
        strength = (f"lambda-base matched to the {saua.matched_to} schedule's prior mass"
                    + (" (MonoSDF's: the default)" if saua.matched_to == "uniform" else ""))
    else:
        strength = f"lambda-base {saua.lambda_base:g} ({saua.reduction} over the rays)"
    return f"SAUA: {saua.schedule} prior weights, {strength}; {RECOMMENDATION}"


def mechanisms_off(config: "CasaSDFModelConfig") -> List[str]:
    """The mechanisms these settings turn off, each in the documented way, as lines for the training's log."""
    lines = []
    if config.caladt.lambda_h == 0.0:
        lines.append("CALADT is off (--pipeline.model.caladt.lambda-h 0): one global NeuS sharpness")
    elif config.caladt.signal == "fixed":
        lines.append("CALADT is off (--pipeline.model.caladt.signal fixed: xi = 0): one global NeuS sharpness")
    if config.saua.schedule == "uniform":
        lines.append("SAUA is off (--pipeline.model.saua.schedule uniform): every prior weight is 1")
    return lines


#: TensorBoard histograms of w_prior per run (histogram-every 0)
HISTOGRAMS_PER_RUN = 20
#: the U_total bins of the per-ray prior-weight means logged every step (saua_w_prior_mean_u<lo>-<hi>)
WEIGHT_BINS = (0.0, 0.25, 0.5, 0.75, 1.0)

#: files every casa-sdf training writes into its run folder (beside config.yml)


class CasaSDFModel(CasaMonoSDFModel):
    """casa-monosdf with a CALADT field; tau = (step - the step CASA was turned on) / max_num_iterations drives g(tau)
    and SAUA's annealing (:class:`~casa_plugin.ns.progress.TrainingProgress`)."""

    config: CasaSDFModelConfig
    field: CaladtSDFField

    def populate_modules(self) -> None:
        super().populate_modules()
        metadata = dict(self.kwargs.get("metadata", {}) or {})
        aabb = self.scene_box.aabb.detach().cpu().numpy()
        radius = self.config.caladt.radius or scene_radius(metadata, aabb)
        band = self.config.caladt.band_m * field_units_per_metre(metadata)
        bounds = (float(aabb.min()), float(aabb.max()))  # the xi lattice covers the scene box (a cube around it)
        self.field.configure_caladt(self.config.caladt, radius=radius, band=band, bounds=bounds,
                                    metre=field_units_per_metre(metadata))
        #: tau: the one owner of training progress; CALADT's gate (the field) and SAUA's annealing read it
        self.training_progress = TrainingProgress()
        self.field.training_progress = self.training_progress
        lam = self.config.saua.lambda_base
        #: lambda_base in use: the configured number, or (for 'matched') resolved by setup_saua
        self.lambda_base: Optional[float] = None if lam == "matched" else float(lam)
        #: U_bar, the mean U_total over the training pixels (setup_saua; the early-strength schedule's uncertainty)
        self.mean_u_total: Optional[float] = None
        self.prior_mass_record: Optional[Dict] = None
        #: the datamanager's lookup of a camera's SAUA maps (set by setup_saua): None, or camera -> maps or None
        self.camera_maps = None

    @property
    def total_steps(self) -> Optional[int]:
        return self.training_progress.total_steps

    def set_total_steps(self, total_steps: int) -> None:
        """Number of training iterations tau is measured against (the trainer's max_num_iterations)."""
        self.training_progress.set_total_steps(total_steps)

    def update_to_step(self, step: int) -> None:
        """Called by nerfstudio on checkpoint load and here before every training iteration."""
        self.training_progress.update(step)
        self.field.set_step(step)

    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        callbacks = super().get_training_callbacks(training_callback_attributes)
        trainer = training_callback_attributes.trainer
        if trainer is not None and getattr(trainer, "config", None) is not None:
            self.set_total_steps(trainer.config.max_num_iterations)
        if trainer is not None:
            print(f"casa-sdf: {prior_weighting(self.config)}", flush=True)
            for line in mechanisms_off(self.config):
                print(f"casa-sdf: {line}", flush=True)
            progress = self.training_progress
            if progress.start_step > 0 and progress.total_steps is not None:
                print(f"casa-sdf: CASA starts at step {progress.start_step} of a run trained that far without it: "
                      f"tau runs over the next {progress.total_steps} steps (steps {progress.start_step} to "
                      f"{progress.end_step - 1})", flush=True)
        pipeline = training_callback_attributes.pipeline
        if self.prior_mass_record is None:  # the pipeline's setup had no maps: now they are required
            self.setup_saua(getattr(pipeline, "datamanager", None), required=True)
        callbacks.append(TrainingCallback(where_to_run=[TrainingCallbackLocation.BEFORE_TRAIN_ITERATION],
                                          update_every_num_iters=1, func=self.update_to_step))
        every = self.config.saua.histogram_every
        if every == 0:
            every = max(1, (self.total_steps or 1) // HISTOGRAMS_PER_RUN)
        if every > 0:
            callbacks.append(TrainingCallback(where_to_run=[TrainingCallbackLocation.AFTER_TRAIN_ITERATION],
                                              update_every_num_iters=every, func=self._log_weight_histogram))
        return callbacks

    @torch.no_grad()
    def get_outputs_for_camera(self, camera, obb_box=None):
        """The host's camera render, plus what CASA knows of a training camera's pixels.

        The camera's SAUA maps come with it (eval images: the datamanager attaches them) or are looked up when
        the camera IS a training camera (same pose and intrinsics, e.g. the viewer snapped to a training view;
        resampled to the render's size). With them, the ray bundle carries U_sem (CALADT's 'angmf' signal) and
        the outputs gain ``prior_weight`` = w_prior(r, tau) of the rendered pixels; without them (a novel pose)
        ``prior_weight`` is absent, never zero."""
        from casa_plugin.ns.keys import CAMERA_MAPS
        from casa_plugin.ns.uncertainty_datamanager import detach_camera_maps

        maps = detach_camera_maps(camera)
        if maps is None and self.camera_maps is not None:
            maps = self.camera_maps(camera)
        bundle = camera.generate_rays(camera_indices=0, keep_shape=True, obb_box=obb_box)
        height, width = bundle.shape[:2]
        if maps is not None:
            for key, value in maps.items():
                if tuple(value.shape[-2:]) != (height, width):
                    raise ValueError(f"{key} map {tuple(value.shape)} does not match the camera's {height}x{width} "
                                     "pixels")
            bundle.metadata = {**(bundle.metadata or {}),
                               U_SEM: maps[U_SEM].reshape(height, width, 1).to(bundle.origins)}
        outputs = self.get_outputs_for_camera_ray_bundle(bundle)
        weight = self.prior_weight_map(maps) if maps is not None else None
        if weight is not None:
            outputs[PRIOR_WEIGHT] = weight.reshape(height, width, 1).to(outputs["rgb"])
        outputs.update(self.fixed_range_outputs(outputs))
        return outputs

    def scalar_ranges(self) -> Dict[str, Tuple[float, float]]:
        """The fixed range of each CASA scalar output, the same for every view of a checkpoint: xi in [0, 1],
        Psi_H in [1, 1 + lambda_H], the sharpness in [s_base, s_base (1 + lambda_H)], w_prior in [0, max(1,
        lambda_base)] (the mass-preserving schedule's weights average 1: [0, 2])."""
        gain = max(float(self.config.caladt.lambda_h), 1e-6)
        s_base = float(self.field.deviation_network.get_variance())
        schedule = self.config.saua.schedule
        top = max(1.0, self.lambda_base or 1.0) if schedule in ANNEALED else 2.0 if schedule == "mass-preserving" \
            else 1.0
        return {XI: (0.0, 1.0), PSI: (1.0, 1.0 + gain), SHARPNESS: (s_base, s_base * (1.0 + gain)),
                PRIOR_WEIGHT: (0.0, top)}

    def fixed_range_outputs(self, outputs: Dict[str, Tensor]) -> Dict[str, Tensor]:
        """``<name>_fixed``: each scalar output coloured (turbo) over its fixed range (:meth:`scalar_ranges`), so that
        views compare in the viewer whatever its Normalize switch says (a 3-channel output is shown as it is)."""
        from nerfstudio.utils.colormaps import ColormapOptions, apply_colormap

        colored = {}
        for key, (low, high) in self.scalar_ranges().items():
            if key in outputs and outputs[key].shape[-1] == 1:
                unit = ((outputs[key].float() - low) / (high - low)).clamp(0.0, 1.0)
                colored[f"{key}_fixed"] = apply_colormap(unit, ColormapOptions(colormap="turbo", normalize=False))
        return colored

    def prior_weight_map(self, maps: Dict[str, Tensor]) -> Optional[Tensor]:
        """w_prior(r, tau) of every pixel of one image's SAUA maps (H, W) at the current tau; None when it cannot
        be known (lambda-base 'matched' unresolved, or a source missing)."""
        from casa_plugin.core.saua import fuse_uncertainty, prior_weight

        cfg = self.config.saua
        if cfg.schedule == "uniform":
            return torch.ones_like(maps[U_SEM], dtype=torch.float32)
        if (cfg.schedule in ANNEALED and self.lambda_base is None) or any(k not in maps for k in (U_SEM, U_PHOTO)):
            return None
        u_total = fuse_uncertainty(maps[U_SEM], maps[U_PHOTO], cfg.sources)
        return prior_weight(u_total, self.training_progress.tau, cfg.schedule, **self._schedule_constants())

    # ------------------------------------------------------------------ SAUA

    def step_end_reads(self) -> Dict[str, Tensor]:
        """The model's part of the training step's one host read (casa_plugin.ns.step_end): the field's."""
        return self.field.step_end_reads()

    def after_step_read(self, values: Dict[str, float]) -> None:
        self.field.after_step_read(values)

    def prior_reduction(self) -> str:
        return self.config.saua.reduction

    def setup_saua(self, datamanager, required: bool = False) -> Optional[Dict]:
        """SAUA's one setup step, run by the pipeline when it is built (training, casa's loader, nerfstudio's
        eval_setup alike): the run's time-averaged prior mass M in closed form from the cached maps
        (``casa_plugin.core.saua.prior_mass``), the static-threshold baseline's M on the same pixels, and for
        ``lambda-base matched`` the lambda_base that gives M the reference's value (``matched-to``). M is in
        per-ray-mean units: with ``reduction sum`` the schedule's mass times the rays per batch, so that runs of
        both reductions compare. Printed and kept as metrics; training writes it to RUN_DIR/saua_mass.json.
        Without caches only the uniform schedule can train (M = 1, or the rays per batch with ``sum``): a
        schedule that needs them raises here when ``required`` (training), and is left unresolved otherwise
        (a render or a mesh needs no prior weights). Also connects the model to the datamanager's per-camera
        map lookup (the viewer's ``prior_weight`` output)."""
        from casa_plugin.core.saua import fuse_uncertainty, matched_lambda_base, prior_mass

        self.camera_maps = getattr(datamanager, "maps_for_camera", None)
        cfg = self.config.saua
        # per-ray-mean units: the sum over R rays weighs the priors R times the mean
        rays = int(getattr(getattr(datamanager, "config", None), "train_num_rays_per_batch", 1) or 1)
        factor = float(rays) if cfg.reduction == "sum" else 1.0
        maps = datamanager.train_maps() if hasattr(datamanager, "train_maps") else None
        if maps is None:
            if cfg.schedule != "uniform" and not required:
                return None
            if cfg.schedule != "uniform":
                raise RuntimeError(
                    f"SAUA schedule '{cfg.schedule}' needs the cached uncertainty maps, and none were loaded: run "
                    "`casa precompute --data DATA` and train with the uncertainty datamanager (casa-sdf's default), "
                    "or use --pipeline.model.saua.schedule uniform")
            record = {"schedule": cfg.schedule, "prior_mass": factor, "baseline_prior_mass": None,
                      "relative_to_baseline": None, "lambda_base": self.lambda_base, "lambda_base_mode": "unused"}
        else:
            u_total = fuse_uncertainty(maps.get(U_SEM), maps.get(U_PHOTO), cfg.sources)
            # the reference: the components table's Baseline (static threshold on max(U_sem, U_photo))
            u_both = fuse_uncertainty(maps[U_SEM], maps[U_PHOTO], "both")
            baseline = prior_mass(u_both, "static-threshold", threshold=cfg.threshold)
            mode = "matched" if cfg.lambda_base == "matched" else "set"
            annealed = cfg.schedule in ANNEALED
            self.mean_u_total = float(u_total.double().mean())
            if mode == "matched" and annealed:
                target = baseline if cfg.matched_to == "static-threshold" else 1.0
                self.lambda_base = matched_lambda_base(u_total, target / factor, eta=cfg.eta, eps=cfg.eps,
                                                       schedule=cfg.schedule, release_power=cfg.release_power,
                                                       mean_u_total=self.mean_u_total)
            mass = factor * prior_mass(u_total, cfg.schedule, **self._schedule_constants())
            record = {"schedule": cfg.schedule, "sources": cfg.sources, "prior_mass": mass,
                      "baseline_prior_mass": baseline, "relative_to_baseline": mass / baseline if baseline else None,
                      "lambda_base": self.lambda_base,
                      "lambda_base_mode": mode if annealed else "unused",
                      "matched_to": cfg.matched_to if mode == "matched" and annealed else None,
                      "training_pixels": int(u_total.numel()), "mean_u_total": self.mean_u_total}
        record.update(reduction=cfg.reduction, rays_per_batch=rays, prior_mass_unit="per-ray mean")
        self.prior_mass_record = record
        rel = record["relative_to_baseline"]
        print(f"SAUA: schedule {cfg.schedule}, prior mass M = {record['prior_mass']:.5f} (per-ray-mean units, "
              f"reduction {cfg.reduction})"
              + (f" ({rel:.3f} x the static-threshold baseline's {record['baseline_prior_mass']:.5f})" if rel else "")
              + (f", lambda_base = {self.lambda_base:.5f} ({record['lambda_base_mode']})"
                 if cfg.schedule in ANNEALED and self.lambda_base is not None else ""), flush=True)
        return record

    def _schedule_constants(self) -> Dict[str, float]:
        """The keyword constants of core.saua's prior_weight / prior_mass for this run."""
        cfg = self.config.saua
        return {"lambda_base": self.lambda_base if self.lambda_base is not None else LAMBDA_BASE, "eta": cfg.eta,
                "eps": cfg.eps, "threshold": cfg.threshold, "release_power": cfg.release_power,
                "mean_u_total": self.mean_u_total}

    def run_records(self, step: Optional[int] = None) -> Dict[str, Dict]:
        """casa's records of this run, {file name: JSON object}, for the trainer to write into the run folder it owns
        (casa_plugin.ns.trainer): at setup (``step`` None) SAUA's prior mass (SAUA_MASS_FILE), which does not change;
        after step ``step``, the mean near-surface xi so far (CALADT_XI_FILE)."""
        if step is not None:
            return {CALADT_XI_FILE: dict(self.field.xi_statistics(), step=int(step), signal=self.config.caladt.signal)}
        return {SAUA_MASS_FILE: self.prior_mass_record} if self.prior_mass_record is not None else {}

    def prior_weights(self, outputs: Dict[str, Tensor], batch: Dict[str, Tensor]) -> Optional[Tensor]:
        """w_prior(r, tau) per ray (R,), or None for the uniform schedule (w = 1, the baseline's code path)."""
        from casa_plugin.core.saua import fuse_uncertainty, prior_weight

        cfg = self.config.saua
        if cfg.schedule == "uniform":
            return None
        needed = {"both": (U_SEM, U_PHOTO), "sem": (U_SEM,), "photo": (U_PHOTO,)}[cfg.sources]
        missing = [k for k in needed if k not in batch]
        if missing:
            raise RuntimeError(
                f"SAUA schedule '{cfg.schedule}' needs the cached uncertainty maps ({', '.join(missing)} missing from "
                "the batch): run `casa precompute --data DATA` and train with the uncertainty datamanager "
                "(casa-sdf's default), or use --pipeline.model.saua.schedule uniform"
            )
        u_total = fuse_uncertainty(batch.get(U_SEM), batch.get(U_PHOTO), cfg.sources).to(self.device)
        if cfg.schedule in ANNEALED and self.lambda_base is None:
            raise RuntimeError("lambda-base 'matched' is resolved from the caches when training starts "
                               "(setup_saua); it was not, so there is no prior weight to use")
        weights = prior_weight(u_total.reshape(-1), self.training_progress.tau, cfg.schedule,
                               **self._schedule_constants())
        self.last_prior_weights = weights.detach()
        self.last_u_total = u_total.reshape(-1).detach()
        return weights

    def _log_weight_histogram(self, step: int) -> None:
        from nerfstudio.utils import writer

        weights = getattr(self, "last_prior_weights", None)
        if weights is None:
            return
        for event_writer in writer.EVENT_WRITERS:
            if isinstance(event_writer, writer.TensorboardWriter):
                event_writer.tb_writer.add_histogram("saua/w_prior", weights.float().cpu(), step)

    def get_metrics_dict(self, outputs, batch):
        metrics = super().get_metrics_dict(outputs, batch)
        if self.training:
            metrics["caladt_gate"] = self.field.gate
            metrics["tau"] = self.training_progress.tau
            # 0-d tensors, not numbers: nerfstudio reads the metrics only at its logging steps, so no host sync here
            if U_SEM in batch and U_PHOTO in batch:  # how many rays of the step see pixels whose prior is unreliable
                metrics["saua_rays_high_u"] = (torch.maximum(batch[U_SEM], batch[U_PHOTO]) >= 0.5).sum()
            weights = getattr(self, "last_prior_weights", None)
            if weights is not None:
                metrics["saua_w_prior_mean"] = weights.mean()
                u_total = self.last_u_total
                for lo, hi in zip(WEIGHT_BINS[:-1], WEIGHT_BINS[1:]):  # where the prior's weight goes, by U_total
                    inside = (u_total >= lo) & ((u_total < hi) if hi < 1.0 else (u_total <= hi))
                    # the mean over the bin's rays; NaN (a gap in TensorBoard) for a bin no ray of the step fell in
                    metrics[f"saua_w_prior_mean_u{lo:.2f}-{hi:.2f}"] = (
                        torch.where(inside, weights, 0.0).sum() / inside.sum())
            if self.prior_mass_record is not None:
                metrics["saua_prior_mass"] = self.prior_mass_record["prior_mass"]
                if self.lambda_base is not None:
                    metrics["saua_lambda_base"] = self.lambda_base
            xi = self.field.xi_mean_tensor()
            if xi is not None:
                metrics["caladt_xi_mean"] = xi
        return metrics

    def get_image_metrics_and_images(self, outputs, batch):
        from casa_plugin.core.saua import fuse_uncertainty
        from nerfstudio.utils import colormaps

        metrics, images = super().get_image_metrics_and_images(outputs, batch)
        if U_SEM in batch and U_PHOTO in batch:
            maps = {U_SEM: batch[U_SEM], U_PHOTO: batch[U_PHOTO]}
            maps[U_TOTAL] = fuse_uncertainty(maps[U_SEM], maps[U_PHOTO], self.config.saua.sources)
            for name, value in maps.items():
                images[name] = colormaps.apply_colormap(value.to(self.device)[..., None].float())
        return metrics, images
