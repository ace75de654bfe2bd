"""CALADT as a drop-in field head: the host NeuS density with a per-sample sharpness s(x, tau).

``CaladtSDFField`` subclasses the plugin's ``CasaSDFField`` (itself nerfstudio's ``SDFField``)
and overrides only ``get_alpha``:

    s(x, tau) = s_base * Psi_H(x, tau),  Psi_H = 1 + g(tau) lambda_H xi(x)^alpha_H      (Eq. adaptive_s)

with s_base the host's learned ``inv_s`` (its gradient unchanged) and Psi_H a constant for
autograd (no gradient through xi, the neighbour normals or the positions), substituted into
the host's NeuS alpha formula (``casa_plugin.core.neus.neus_alpha``, bit-identical to
``SDFField.get_alpha``). While Psi_H = 1 everywhere (lambda_H = 0, g(tau) = 0, or the
``fixed`` signal) the host's own ``get_alpha`` runs, so the baseline is recovered exactly.
No parameter or buffer is added: checkpoints load strictly between casa-monosdf and casa-sdf.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple, Type

import torch
from torch import Tensor

from nerfstudio.cameras.rays import RaySamples
from nerfstudio.field_components.field_heads import FieldHeadNames

from casa_plugin.core.caladt import (ALPHA_H, BAND_M, DELTA_REL, LAMBDA_H, PER_SAMPLE, SIGNALS, TAU_0, TAU_1,
                                     XI_SCALES, ConstantXi, CurvatureScale, CurvatureXi, NoXi, PixelXi, Signal,
                                     XiLattice, XiPointsName, XiScale, caladt_modulation, progress_gate,
                                     xi_points_strategy)
from casa_plugin.core.neus import neus_alpha
from casa_plugin.ns.field import CasaSDFField, CasaSDFFieldConfig
from casa_plugin.ns.keys import SHARPNESS, U_SEM, XI
from casa_plugin.ns.progress import TrainingProgress
from casa_plugin.ns.settings import first_problem, flag, integer_problem, number_problem, refuse_problem


#: field units: how far from a point with an undefined autograd normal (the contraction's origin) it is queried
NORMAL_NUDGE = 1e-5


@dataclass
class CaladtConfig:
    """CALADT: curvature-aware locally adaptive NeuS sharpness (paper defaults)."""

    lambda_h: float = LAMBDA_H
    """lambda_H, strength of the modulation (0 recovers the baseline exactly)."""
    alpha_h: float = ALPHA_H
    """alpha_H, exponent on xi."""
    tau_0: float = TAU_0
    """Progress (step / max steps) where the gate g(tau) starts to open."""
    tau_1: float = TAU_1
    """Progress where the gate is fully open."""
    signal: Signal = SIGNALS[0]
    """Modulation signal xi: 'curvature' = tanh(|H_est| R) (paper); 'angmf' = the ray pixel's U_sem
    (needs the SAUA caches: casa precompute + the uncertainty datamanager; camera renders without a
    cached map, e.g. novel viewer poses, use xi = 0 with a warning); 'fixed' = 0 (global s);
    'constant' = xi-constant at every sample (a control: a globally sharper density, not an adaptive one)."""
    xi_constant: float = 0.0
    """c for signal 'constant' (xi = c everywhere, in [0, 1]); e.g. the mean near-surface xi that a
    'curvature' run logs (caladt_xi.json in its run folder)."""
    band_m: float = BAND_M
    """xi is evaluated only where |f(x)| < band_m metres (converted with the dataset's recorded scale); 0 elsewhere."""
    delta_rel: float = DELTA_REL
    """Finite-difference step delta = delta_rel * R (paper: 0.01 R)."""
    xi_scale: XiScale = XI_SCALES[0]
    """How |H_est| becomes xi = tanh(|H_est| L): 'radius' L = R (paper; saturates on fields whose normals wobble by a
    degree over delta); 'metric' (ours) L = curvature-scale-m metres, converted to field units with the dataset's
    recorded scale; 'quantile' (ours) L = 1 / the running xi-quantile of the near-surface |H_est|."""
    curvature_scale_m: float = 0.04
    """'metric': L in metres (xi = 0.76 where |H_est| = 1 / L). With 4 cm and the paper's delta (0.01 R, 2.2 cm on a
    4 m room): a 1 cm-radius rod ~0.75 (the normal turns by ~65 degrees over delta), a wall whose normal wobbles by
    1 degree ~0.06."""
    xi_quantile: float = 0.9
    """'quantile': p of the running p-quantile of |H_est| (the top 1 - p of the field's curvatures get xi > 0.76)."""
    xi_points: XiPointsName = "lattice"
    """Where |H_est| is evaluated: 'lattice' (default) = exactly at the corners of a lattice over the scene box that
    near-surface samples touch (only those are computed), reused for lattice-refresh steps and interpolated
    trilinearly (spatially resolved and amortised; its cost against per-sample: docs/performance.md);
    'per-sample' = at every near-surface sample (the paper's exact xi(x); the ablation tables pin it); 'per-ray' =
    once per ray at its sample closest to the surface, shared by the ray's near-surface samples.
    See bench/caladt_overhead.py and bench/caladt_agreement.py."""
    lattice_resolution: int = 64
    """'lattice': cells per axis of the xi lattice over the scene box (64: 3.1 cm cells in the normalised
    frame; bench/caladt_overhead.py compares resolutions)."""
    lattice_refresh: int = 500
    """'lattice': the lattice is cleared (its corners recomputed on demand) every this many training steps
    (bench/caladt_overhead.py measures what a refresh interval amortises)."""
    lattice_fill_every: int = 4
    """'lattice', in training: the corners that steps find not yet computed are queued and computed together,
    in one normal query, at the end of every this-many-th step (their number read with the step's one host read);
    meanwhile a queued corner keeps its value from before the last refresh, or 0 if it never had one (1 = at the
    end of every step; renders and evaluation always compute at once)."""
    radius: Optional[float] = None
    """R, radius of the scene's bounding sphere in the field frame; None = the dataset's scene_box radius
    (meta_data.json scene_box.radius), else the half-diagonal of the scene box."""

    def __post_init__(self) -> None:
        refuse_problem(self)

    def problem(self) -> Optional[str]:
        """What is wrong with these settings, in one line naming the flag and its allowed range, or None
        (:mod:`casa_plugin.ns.settings`). lambda-h 0 is the documented way to turn CALADT off."""
        def name(field_name: str) -> str:
            return flag("CaladtConfig", field_name)

        return first_problem(
            number_problem(self.lambda_h, name("lambda_h"), low=0.0,
                           why="a negative lambda_H makes the sharpness factor 1 + g lambda_H xi^alpha_H negative; "
                               "0 turns CALADT off"),
            number_problem(self.alpha_h, name("alpha_h"), low=0.0, low_open=True),
            number_problem(self.tau_0, name("tau_0"), low=0.0, high=1.0, why="tau = step / max-num-iterations"),
            number_problem(self.tau_1, name("tau_1"), low=0.0, high=1.0, why="tau = step / max-num-iterations"),
            None if self.tau_0 < self.tau_1 else
            f"{name('tau_0')} must be below {name('tau_1')} (got {self.tau_0} and {self.tau_1}): the gate opens "
            "between them",
            number_problem(self.xi_constant, name("xi_constant"), low=0.0, high=1.0, why="xi = tanh(...) lies in [0, 1]"),
            number_problem(self.band_m, name("band_m"), low=0.0, low_open=True, why="metres around the surface"),
            number_problem(self.delta_rel, name("delta_rel"), low=0.0, high=1.0, low_open=True,
                           why="the finite-difference step delta = delta-rel x R"),
            number_problem(self.curvature_scale_m, name("curvature_scale_m"), low=0.0, low_open=True),
            number_problem(self.xi_quantile, name("xi_quantile"), low=0.0, high=1.0, low_open=True, high_open=True),
            *(integer_problem(getattr(self, f), name(f), 1) for f in
              ("lattice_resolution", "lattice_refresh", "lattice_fill_every")),
            None if self.radius is None else number_problem(self.radius, name("radius"), low=0.0, low_open=True),
        )



@dataclass
class CaladtSDFFieldConfig(CasaSDFFieldConfig):
    """The plugin's SDF field with a CALADT sharpness head (same parameters as CasaSDFField)."""

    _target: Type = field(default_factory=lambda: CaladtSDFField)


#: the field's checkpoint entry (beside "pipeline"): XiLattice.state_dict()
XI_LATTICE_KEY = "caladt_xi_lattice"
#: the step-end read's key for the xi lattice's queued corners (step_end_reads)
XI_LATTICE_QUEUED = "caladt_xi_lattice_queued"
#: the field's checkpoint entry of the 'quantile' xi scale's running quantile
XI_SCALE_KEY = "caladt_xi_scale"


def _float32(like: Tensor):
    """Autocast off on ``like``'s device: what runs inside computes in the dtype of its inputs (float32 here)."""
    return torch.autocast(device_type=like.device.type, enabled=False)


class CaladtSDFField(CasaSDFField):
    """CasaSDFField whose NeuS alpha uses s(x, tau) = inv_s * Psi_H(x, tau) (see module docstring)."""

    config: CaladtSDFFieldConfig

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        # plain attributes, not buffers: no persistent state beyond the host field's
        self.caladt = CaladtConfig()
        self.caladt_radius = 1.0
        self.caladt_band = 0.05
        #: tau, shared with the model that owns it (CasaSDFModel.training_progress); its own until then
        self.training_progress = TrainingProgress()
        self._per_sample_sharpness: Optional[Tensor] = None
        self._per_sample_xi: Optional[Tensor] = None
        self._warned_no_u_sem = False
        self.xi_lattice: Optional[XiLattice] = None
        self.xi_scale = CurvatureScale("radius", radius=1.0)
        self.reset_xi_statistics()

    def configure_caladt(self, config: CaladtConfig, radius: float, band: float,
                         bounds: Tuple[float, float] = (-1.0, 1.0), metre: float = 1.0) -> None:
        """Set the CALADT knobs; ``radius`` R, ``band`` and the lattice ``bounds`` (lo, hi) are in field units,
        ``metre`` is one metre in field units (the metric xi scale)."""
        self.caladt = config
        self.caladt_radius = float(radius)
        self.caladt_band = float(band)
        self.xi_scale = CurvatureScale(config.xi_scale, radius=float(radius), length=config.curvature_scale_m * metre,
                                       quantile=config.xi_quantile)
        self.xi_lattice = XiLattice(bounds[0], bounds[1], config.lattice_resolution, config.lattice_refresh,
                                    config.lattice_fill_every) if config.xi_points == "lattice" else None

    def checkpoint_extras(self) -> Dict[str, object]:
        """The field's own checkpoint entries, beside the pipeline's state (so that checkpoints still load strictly
        into casa-monosdf): the xi lattice (``xi-points lattice``), a cache a resumed run continues with."""
        extras: Dict[str, object] = {}
        if self.xi_lattice is not None:
            extras[XI_LATTICE_KEY] = self.xi_lattice.state_dict()
        if self.xi_scale.kind == "quantile":
            extras[XI_SCALE_KEY] = self.xi_scale.state_dict()
        return extras

    def restore_checkpoint_extras(self, checkpoint: Dict[str, object]) -> None:
        """A resumed run continues with the lattice of the interrupted one; a checkpoint without one (older, or
        written with another ``xi-points``) or for another lattice leaves it empty: it is then filled from the
        loaded field, as after a refresh. A damaged entry is a warning and a refill (the lattice is a cache)."""
        if isinstance(checkpoint.get(XI_SCALE_KEY), dict):
            self.xi_scale.load_state_dict(checkpoint[XI_SCALE_KEY])
        saved = checkpoint.get(XI_LATTICE_KEY)
        if self.xi_lattice is None or saved is None:
            return
        device = next(self.parameters()).device
        try:
            restored = self.xi_lattice.load_state_dict(saved, device=device)
        except (KeyError, ValueError, TypeError, RuntimeError) as err:
            self.xi_lattice.clear()
            warnings.warn(f"casa: the checkpoint's xi lattice is unreadable ({err}); it starts empty and is refilled "
                          "from the loaded field")
            return
        if not restored:
            warnings.warn("casa: the checkpoint's xi lattice has another resolution, scene box or refresh period "
                          "than this run's; it starts empty and is refilled from the loaded field")

    def step_end_reads(self) -> Dict[str, Tensor]:
        """What the training step's one host read should carry for this field (casa_plugin.ns.step_end): at the xi
        lattice's fill steps, the number of corners queued since the last fill."""
        lattice = self.xi_lattice
        if lattice is not None and lattice.due and lattice.has_queue:
            return {XI_LATTICE_QUEUED: lattice.queued_count()}
        return {}

    def after_step_read(self, values: Dict[str, float]) -> None:
        """The numbers of :meth:`step_end_reads`, read: the lattice computes its queued corners (exactly that many,
        from the field as the step left it)."""
        if XI_LATTICE_QUEUED in values and self.xi_lattice is not None:
            with torch.no_grad():
                self.xi_lattice.fill_queued(count=int(values[XI_LATTICE_QUEUED]))

    def set_step(self, step: int) -> None:
        """The training step (the xi lattice's refresh period follows it)."""
        if self.xi_lattice is not None:
            self.xi_lattice.begin_step(step)

    @property
    def progress(self) -> float:
        """Training progress tau = step / max steps, in [0, 1]."""
        return self.training_progress.tau

    def set_progress(self, tau: float) -> None:
        """Set tau (clipped to [0, 1]); during training the model advances it every step."""
        self.training_progress.set_tau(tau)

    @property
    def gate(self) -> float:
        return progress_gate(self.progress, self.caladt.tau_0, self.caladt.tau_1)

    @property
    def modulation_active(self) -> bool:
        """False while Psi_H = 1 everywhere: then the host's get_alpha runs unchanged."""
        return self.caladt.signal != "fixed" and self.caladt.lambda_h != 0.0 and self.gate > 0.0

    def reset_xi_statistics(self) -> None:
        """Restart the running mean of xi over the near-surface training samples (see :meth:`xi_statistics`)."""
        self._xi_sum: Optional[Tensor] = None  # on the samples' device: no host sync in the training step
        self._xi_count: Optional[Tensor] = None

    def xi_statistics(self) -> dict:
        """Mean xi over the near-surface samples (|f| < band) of the training steps with the gate open.

        Kept as plain attributes (not buffers): it restarts on resume. The 'constant' control uses it as c."""
        count = int(self._xi_count) if self._xi_count is not None else 0
        return {"xi_mean": float(self._xi_sum) / count if count else None, "near_surface_samples": count}

    def xi_mean_tensor(self) -> Optional[Tensor]:
        """The running mean of :meth:`xi_statistics` as a 0-d tensor (no host sync), or None before any sample."""
        if self._xi_count is None:
            return None
        return self._xi_sum / self._xi_count.clamp_min(1)

    def _accumulate_xi(self, sdf: Tensor, xi: Tensor) -> None:
        near = sdf.reshape(-1).abs() < self.caladt_band
        total, count = torch.where(near, xi.reshape(-1), 0.0).double().sum(), near.sum()  # no host sync
        self._xi_sum = total if self._xi_sum is None else self._xi_sum + total
        self._xi_count = count if self._xi_count is None else self._xi_count + count

    def _u_sem_signal(self, ray_samples: RaySamples, num_samples: int, like: Tensor) -> Tensor:
        """The ray pixel's U_sem for the 'angmf' signal. Training needs it (a missing map is a
        configuration error); renders of a camera without a cached map (a novel viewer pose,
        a mesh query) use xi = 0 and warn once."""
        metadata = ray_samples.metadata or {}
        if U_SEM in metadata:
            return metadata[U_SEM].reshape(-1)
        if self.training:
            raise RuntimeError(
                "CALADT signal 'angmf' needs the per-ray U_sem of the SAUA caches: run "
                "`casa precompute --data DATA` and train with the uncertainty datamanager (casa-sdf)"
            )
        if not self._warned_no_u_sem:
            import warnings

            warnings.warn("CALADT signal 'angmf': no cached U_sem for these rays (a camera without a SAUA map); "
                          "rendering them with xi = 0 (the global sharpness)", stacklevel=2)
            self._warned_no_u_sem = True
        return torch.zeros(num_samples, dtype=like.dtype, device=like.device)

    def normals_no_graph(self, points: Tensor) -> Tensor:
        """Unit SDF normals at ``points`` (M,3): first-order autograd, no graph kept, detached.

        The host's scene contraction takes a norm of x, whose autograd gradient is 0/0 = NaN at exactly
        x = 0 (the contraction is the identity there). Random samples never sit on it, but the xi
        lattice has a corner at the origin of a symmetric scene box: points exactly at x = 0 are queried
        NORMAL_NUDGE away (the normal is continuous there)."""
        def gradient(x: Tensor) -> Tensor:
            with torch.enable_grad():
                x = x.detach().requires_grad_(True)
                sdf = self.forward_geonetwork(x)[:, :1]
                (grad,) = torch.autograd.grad(sdf.sum(), x, create_graph=False)
            return grad.detach()

        # the contraction's 0/0 is at x = 0 exactly: such points are queried NORMAL_NUDGE away from the start, with
        # no read of the gradient on the host (a check-and-retry would be one host sync per step)
        at_origin = (points == 0).all(dim=-1, keepdim=True)
        grad = gradient(torch.where(at_origin, points + NORMAL_NUDGE, points))
        return torch.nn.functional.normalize(grad, dim=-1)

    def caladt_terms(self, points: Tensor, sdf: Tensor, normals: Tensor, *, pixel_u_sem: Optional[Tensor] = None,
                     exact: bool = False, gate: Optional[float] = None,
                     lambda_h: Optional[float] = None) -> Tuple[Tensor, Tensor]:
        """Psi_H and xi (both shaped like ``sdf``) at ``points`` (N,3) with SDF values ``sdf`` (N values, any shape:
        (rays, samples, 1) for per-ray xi) and unit ``normals`` (N,3): the field's one CALADT computation, used by
        training's modulation, the renders' xi and the sharpness report.

        The signal is the configured one (``pixel_u_sem``: the ray pixels' U_sem for 'angmf'). ``exact``: |H_est|
        at every near sample and the xi scale frozen (renders of xi, the report); else the configured xi-points
        (the lattice deferred while training) and, while training, the scale's running update. ``gate`` and
        ``lambda_h`` default to the field's g(tau) and lambda_H. Computed in float32 under no_grad whatever
        autocast says (mixed precision): |H_est| is a finite difference of unit normals over delta = 0.01 R, a
        difference of about 1 % that bfloat16's 8-bit mantissa (0.4 % steps) would mostly lose."""
        cfg = self.caladt
        with torch.no_grad(), _float32(sdf):
            shape = tuple(sdf.shape)
            sdf = sdf.detach().float()
            if cfg.signal == "curvature":
                xi_points = PER_SAMPLE if exact else xi_points_strategy(cfg.xi_points, shape, self.xi_lattice,
                                                                        defer=self.training)
                signal = CurvatureXi(xi_points)
            elif cfg.signal == "angmf":
                if pixel_u_sem is None:
                    raise ValueError("CALADT signal 'angmf' needs the ray pixels' U_sem")
                signal = PixelXi(pixel_u_sem)
            elif cfg.signal == "constant":
                signal = ConstantXi(cfg.xi_constant)
            else:
                signal = NoXi()
            psi, xi = caladt_modulation(
                points.float(), sdf, normals.float(), self.normals_no_graph, band=self.caladt_band,
                delta=cfg.delta_rel * self.caladt_radius, radius=self.caladt_radius,
                gate=self.gate if gate is None else gate, lambda_h=cfg.lambda_h if lambda_h is None else lambda_h,
                alpha_h=cfg.alpha_h, signal=signal,
                xi_of=self.xi_scale if (self.training and not exact) else self.xi_scale.frozen)
        return psi.reshape(shape), xi.reshape(shape)

    def _ray_inputs(self, ray_samples: RaySamples, sdf: Tensor, gradients: Tensor):
        points = ray_samples.frustums.get_start_positions().reshape(-1, 3)
        normals = torch.nn.functional.normalize(gradients.detach().reshape(-1, 3).float(), dim=-1)
        u_sem = self._u_sem_signal(ray_samples, sdf.numel(), sdf) if self.caladt.signal == "angmf" else None
        return points, normals, u_sem

    def modulation(self, ray_samples: RaySamples, sdf: Tensor, gradients: Tensor) -> Tensor:
        """Psi_H per sample, shape like ``sdf`` (..., 1); a constant for autograd (:meth:`caladt_terms`)."""
        points, normals, u_sem = self._ray_inputs(ray_samples, sdf, gradients)
        psi, xi = self.caladt_terms(points, sdf, normals, pixel_u_sem=u_sem)
        if self.training:
            self._accumulate_xi(sdf.detach(), xi.reshape(-1))
        self._per_sample_xi = xi
        return psi

    @torch.no_grad()
    def display_xi(self, ray_samples: RaySamples, sdf: Tensor, gradients: Tensor) -> Tensor:
        """xi per sample for a render while the modulation is off (gate closed): the same formula with the gate
        open, evaluated exactly (never through the lattice, whose cache training reads)."""
        points, normals, u_sem = self._ray_inputs(ray_samples, sdf, gradients)
        return self.caladt_terms(points, sdf, normals, pixel_u_sem=u_sem, exact=True, gate=1.0, lambda_h=1.0)[1]

    def get_alpha(self, ray_samples: RaySamples, sdf: Optional[Tensor] = None, gradients: Optional[Tensor] = None):
        if not self.modulation_active or sdf is None or gradients is None:
            return super().get_alpha(ray_samples, sdf, gradients)
        inv_s = self.deviation_network.get_variance()  # s_base, learned, gradient as in the host
        sharpness = inv_s * self.modulation(ray_samples, sdf, gradients)
        self._per_sample_sharpness = sharpness
        true_cos = (ray_samples.frustums.directions * gradients).sum(-1, keepdim=True)
        return neus_alpha(sdf, true_cos, ray_samples.deltas, sharpness, self._cos_anneal_ratio)

    def get_outputs(self, ray_samples: RaySamples, density_embedding=None, return_alphas: bool = False):
        self._per_sample_sharpness = self._per_sample_xi = None
        outputs = super().get_outputs(ray_samples, density_embedding=density_embedding, return_alphas=return_alphas)
        if self._per_sample_sharpness is not None:
            outputs[SHARPNESS] = self._per_sample_sharpness.detach()
        xi = self._per_sample_xi
        if xi is None and not self.training and self.caladt.signal != "fixed" and self.caladt.lambda_h != 0.0:
            xi = self.display_xi(ray_samples, outputs[FieldHeadNames.SDF], outputs[FieldHeadNames.GRADIENT])
        if xi is not None:
            outputs[XI] = xi.detach()
        self._per_sample_sharpness = self._per_sample_xi = None
        return outputs
