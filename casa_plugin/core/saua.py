"""SAUA: Spatially-Adaptive Uncertainty Annealing (paper Sec. "Spatially-Adaptive Uncertainty
Annealing" and "Optimization Objective") as pure functions on tensors.

The pieces, in the paper's order:

* semantic uncertainty   U_sem(r)   = exp(-kappa(r) / kappa_0)           (:func:`u_sem_from_kappa`)
  with kappa_0 the median of kappa over all training pixels               (:func:`kappa_0_median`);
* photometric uncertainty U_photo(r) = 1 - max_v SSIM(P_ref, P_v->ref)    (``casa_plugin.core.photometric``);
* fusion                 U_total(r) = max(U_sem(r), U_photo(r))           (:func:`fuse_uncertainty`, Eq. U_total);
* prior weight           w_prior(r, tau) = lambda_base exp(-eta tau / (1 - U_total(r) + eps))
                                                                           (:func:`prior_weight`, Eq. saua),
  and the static schedules of the SAUA ablation (uniform, static threshold, inverse uncertainty).

The weight multiplies the per-ray prior losses of the paper's objective
``L = L_rgb + lambda_eik L_eik + sum_r w_prior(r, tau) (lambda_n L_normal(r) + lambda_d L_depth(r))``.
**Deviation named:** the models reduce the weighted prior losses of a batch by their MEAN over the rays by
default (as MonoSDF and nerfstudio do); ``--pipeline.model.saua.reduction sum`` is the paper's sum. The
prior mass M below is per pixel, i.e. in per-ray-mean units; under the sum a run's M is R times it for
R rays per batch (the models report it so).

Nothing here imports nerfstudio. Tensors in, tensors out; ``kappa_0_median`` also accepts
numpy arrays (it runs once, before training, over maps read from disk).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Literal, Optional, Union, get_args

import numpy as np
import torch
from torch import Tensor

#: the prior-weight schedules of the paper's SAUA ablation (Table "prior-weighting schedules"); the
#: paper's method first (the configuration's default); "early-release" is ours (:func:`prior_weight`)
Schedule = Literal["annealing", "uniform", "static-threshold", "inverse-uncertainty", "early-release",
                   "mass-preserving", "early-strength"]
SCHEDULES = get_args(Schedule)
#: the uncertainty sources of the paper's ablation (Table "uncertainty sources"); the method's first
Source = Literal["both", "sem", "photo"]
SOURCES = get_args(Source)

#: paper defaults (Implementation Details: lambda_base = 0.1, eta = 4.0, eps = 1e-3)
LAMBDA_BASE, ETA, EPS = 0.1, 4.0, 1e-3
#: threshold of the static-threshold schedule (the paper does not give one; 0.5 is our choice)
THRESHOLD = 0.5
#: p of the early-release schedule (ours): the weight at tau = 0 is lambda_base (1 - U_total)^p
RELEASE_POWER = 2.0
#: the schedules whose weight decays with tau and that lambda_base scales ('matched' resolves it)
ANNEALED = ("annealing", "early-release", "early-strength")
#: the schedules whose weight changes with tau (eta = 0 makes them constant)
TIME_DECAYED = ANNEALED + ("mass-preserving",)


@dataclass(frozen=True)
class ScheduleConstants:
    """The constants of the prior-weight schedules, by keyword in :func:`prior_weight` and :func:`prior_mass`:
    Eq. saua's ``lambda_base``, ``eta``, ``eps`` (paper: 0.1, 4.0, 1e-3) and the static-threshold cut-off."""

    lambda_base: float = LAMBDA_BASE
    eta: float = ETA
    eps: float = EPS
    threshold: float = THRESHOLD
    release_power: float = RELEASE_POWER
    #: U_bar, the mean of U_total over the training pixels: the early-strength schedule's one uncertainty
    mean_u_total: Optional[float] = None


ArrayLike = Union[Tensor, np.ndarray]


def u_sem_from_kappa(kappa: Tensor, kappa_0: float) -> Tensor:
    """Semantic uncertainty from AngMF's concentration (paper Eq. U_sem).

    U_sem(r) = exp(-kappa(r) / kappa_0)

    kappa in [0, inf) maps to U_sem in (0, 1]: confident pixels (large kappa, e.g. walls) give
    U_sem -> 0, ambiguous ones (edges, thin parts, small kappa) give U_sem -> 1.

    Args:
        kappa: (...) concentration, any shape, >= 0.
        kappa_0: normalisation constant > 0 (the dataset's median kappa, :func:`kappa_0_median`).
    Returns:
        (...) float tensor, same shape as ``kappa``, values in (0, 1].

    Example: kappa_0 = 10, kappa = [0, 10, 30] -> U_sem = [1, e^-1, e^-3] = [1, 0.3679, 0.0498].
    """
    if not kappa_0 > 0:
        raise ValueError(f"kappa_0 must be > 0, got {kappa_0}")
    kappa = torch.as_tensor(kappa)
    if not kappa.is_floating_point():
        kappa = kappa.float()
    return torch.exp(-kappa / float(kappa_0))


def kappa_0_median(kappa_maps: Iterable[ArrayLike]) -> float:
    """kappa_0 = median of kappa over ALL training pixels (paper, after Eq. U_sem).

    Exact: the maps are flattened and concatenated (float32, 4 bytes per pixel: ~60 MB for
    100 images of 384x384), and the median is found by selection (``numpy.partition``, O(N)).
    For an even pixel count N the median is the mean of the two middle values (numpy's
    convention), so that the result does not depend on the order of the images.

    Args:
        kappa_maps: iterable of (H_i, W_i) maps (torch or numpy), any number of pixels each.
    Returns:
        kappa_0 as a Python float.
    Raises:
        ValueError: no pixels, non-finite values, or a median <= 0 (U_sem would be undefined).

    Example: maps [[1, 2], [3, 4]] and [[100]] -> pixels 1, 2, 3, 4, 100 -> kappa_0 = 3.
    """
    parts = []
    for k in kappa_maps:
        arr = k.detach().cpu().numpy() if isinstance(k, Tensor) else np.asarray(k)
        parts.append(arr.astype(np.float32, copy=False).ravel())
    if not parts or sum(p.size for p in parts) == 0:
        raise ValueError("kappa_0_median: no pixels")
    flat = np.concatenate(parts)
    if not np.all(np.isfinite(flat)):
        raise ValueError(f"kappa_0_median: {int((~np.isfinite(flat)).sum())} non-finite kappa values")
    n = flat.size
    hi = n // 2
    if n % 2 == 1:
        med = float(np.partition(flat, hi)[hi])
    else:
        part = np.partition(flat, [hi - 1, hi])
        med = 0.5 * (float(part[hi - 1]) + float(part[hi]))
    if not med > 0:
        raise ValueError(f"kappa_0_median: the median kappa is {med}, it must be > 0")
    return med


def fuse_uncertainty(u_sem: Optional[Tensor], u_photo: Optional[Tensor], sources: str = "both") -> Tensor:
    """U_total from the chosen uncertainty sources (paper Eq. U_total and its ablation).

    sources = "sem":   U_total = U_sem
    sources = "photo": U_total = U_photo
    sources = "both":  U_total = max(U_sem, U_photo)   (conservative max fusion, the paper's choice)

    Args:
        u_sem: (...) semantic uncertainty in [0, 1] (may be None unless used).
        u_photo: (...) photometric uncertainty in [0, 1], same shape (may be None unless used).
        sources: one of :data:`SOURCES`.
    Returns:
        (...) float tensor U_total.

    Example: U_sem = [0.2, 0.9], U_photo = [0.5, 0.1] -> both: [0.5, 0.9]; sem: [0.2, 0.9].
    """
    if sources not in SOURCES:
        raise ValueError(f"sources must be one of {SOURCES}, got {sources!r}")
    if sources in ("sem", "both") and u_sem is None:
        raise ValueError(f"sources={sources!r} needs u_sem")
    if sources in ("photo", "both") and u_photo is None:
        raise ValueError(f"sources={sources!r} needs u_photo")
    if sources == "sem":
        return _as_float(u_sem)
    if sources == "photo":
        return _as_float(u_photo)
    u_sem, u_photo = _as_float(u_sem), _as_float(u_photo)
    if u_sem.shape != u_photo.shape:
        raise ValueError(f"u_sem {tuple(u_sem.shape)} and u_photo {tuple(u_photo.shape)} differ in shape")
    return torch.maximum(u_sem, u_photo)


def prior_weight(u_total: Tensor, tau: Union[float, Tensor], schedule: str = "annealing", **constants: float) -> Tensor:
    """Per-ray prior weight w_prior(r, tau) of a schedule (paper Eq. saua and the SAUA ablation).

    With U = U_total(r) in [0, 1] and training progress tau in [0, 1]:

    * ``uniform``:             w = 1                                   (constant, NeuRIS style)
    * ``static-threshold``:    w = 1[U < threshold]  in {0, 1}         (hard mask, MonoSDF style)
    * ``inverse-uncertainty``: w = 1 - U                               (static soft weight, no time decay)
    * ``annealing``:           w = lambda_base * exp(-eta * tau / (1 - U + eps))   (Eq. saua, the paper's)
    * ``early-release`` (ours): w = lambda_base * (1 - U)^p * exp(-eta * tau / (1 - U + eps)): the paper's
      annealing, already low at tau = 0 where U_total is high (p = ``release_power``), so that a wrong prior is
      not at full strength while the geometry forms
    * ``mass-preserving`` (ours): w = a(r) / mean_batch(a), a(r) = exp(-eta * tau / (1 - U + eps)): the paper's
      annealing rescaled at every step so that the mean weight over the batch's prior pixels (the rays of
      ``u_total``) is MonoSDF's 1. It keeps SAUA's redistribution from uncertain to certain pixels and removes
      its time decay of the total (lambda_base cancels). Computed as N softmax(log a), finite for any U.
    * ``early-strength`` (ours): w = lambda_base * exp(-eta * tau / (1 - U_bar + eps)), U_bar = the dataset's
      mean U_total (``mean_u_total``): the annealing's time decay with no per-pixel uncertainty, the same
      weight for every pixel (strong early priors, nothing redistributed); without ``mean_u_total``, U_bar is the
      mean of ``u_total`` (training passes the dataset's)

    Regimes of the annealing (paper): U -> 0 gives w ~ lambda_base exp(-eta tau), a slow decay
    that keeps reliable regions regularised; U -> 1 gives w ~ lambda_base exp(-eta tau / eps),
    which vanishes early in training (releases unreliable priors). At tau = 0 every pixel has
    w = lambda_base.

    Args:
        u_total: (...) fused uncertainty in [0, 1].
        tau: training progress in [0, 1] (float, or a tensor broadcastable to ``u_total``).
        schedule: one of :data:`SCHEDULES`.
        constants: ``lambda_base``, ``eta``, ``eps`` (Eq. saua's constants, paper: 0.1, 4.0, 1e-3) and
            ``threshold`` (the static-threshold cut-off), by keyword: the fields of :class:`ScheduleConstants`.
    Returns:
        (...) float tensor shaped like ``u_total``.

    Example (annealing, defaults, tau = 0.5): U = 0 -> 0.1 e^(-2/1.001) = 0.01356;
    U = 0.5 -> 0.1 e^(-2/0.501) = 0.001846; U = 1 -> 0.1 e^(-2000) = 0.
    Example (the others): U = [0.2, 0.7] -> uniform [1, 1], static-threshold [1, 0],
    inverse-uncertainty [0.8, 0.3]; mass-preserving at tau = 1, eta = 1, eps = 0: a = [e^-1.25, e^-3.333],
    w = 2 a / sum(a) = [1.7785, 0.2215]; early-strength with U_bar = 0.5, lambda_base 1, tau = 1, eta = 1,
    eps = 0: w = [e^-2, e^-2] = [0.1353, 0.1353].
    """
    c = ScheduleConstants(**constants)
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    u = _as_float(u_total)
    if isinstance(tau, Tensor):
        tau_t = tau.to(device=u.device, dtype=u.dtype)
        bad_tau = bool(((tau_t < 0) | (tau_t > 1)).any())
    else:
        tau_t = float(tau)
        bad_tau = not 0.0 <= tau_t <= 1.0
    if bad_tau:
        raise ValueError(f"tau (training progress) must lie in [0, 1], got {tau}")
    if schedule == "uniform":
        return torch.ones_like(u)
    if schedule == "static-threshold":
        return (u < c.threshold).to(u.dtype)
    if schedule == "inverse-uncertainty":
        return 1.0 - u
    if schedule == "mass-preserving":
        if u.numel() == 0:
            return u.clone()
        log_a = (-c.eta * tau_t / (1.0 - u + c.eps)).reshape(-1)
        return (u.numel() * torch.softmax(log_a, dim=0)).reshape(u.shape)
    if schedule == "early-strength":
        u = torch.full_like(u, c.mean_u_total if c.mean_u_total is not None else float(u.double().mean()))
    annealed = c.lambda_base * torch.exp(-c.eta * tau_t / (1.0 - u + c.eps))
    if schedule == "early-release":
        return annealed * (1.0 - u).clamp_min(0.0) ** c.release_power
    return annealed


def prior_mass(u_total: ArrayLike, schedule: str = "annealing", **constants: float) -> float:
    """Time-averaged prior mass M = mean over pixels r and tau in [0, 1] of w_prior(r, tau), in closed form.

    M is what a schedule gives the prior losses over a whole run (tau uniform in [0, 1]), so rows of
    an ablation can be compared at equal prior strength. Per pixel, with U = U_total(r):

    * ``uniform``: 1;  ``static-threshold``: 1[U < threshold];  ``inverse-uncertainty``: 1 - U
      (no time dependence);
    * ``annealing``: int_0^1 lambda_base e^(-eta tau / a) dtau = lambda_base (a / eta) (1 - e^(-eta / a)),
      a = 1 - U + eps (lambda_base when eta = 0);
    * ``early-release``: the annealing's, times (1 - U)^p;
    * ``mass-preserving``: 1 (its weights average 1 over every batch);
    * ``early-strength``: the annealing's at U = U_bar for every pixel (U_bar: ``mean_u_total``, else the mean of
      ``u_total``).

    Args:
        u_total: (...) fused uncertainty of every training pixel (torch or numpy), values in [0, 1].
        schedule, constants: as in :func:`prior_weight` (``lambda_base``, ``eta``, ``eps``, ``threshold``).
    Returns:
        M as a Python float.

    Example (annealing, defaults): U = 0 -> 0.1 (1.001 / 4)(1 - e^(-4 / 1.001)) = 0.024565;
    U = 1 -> 0.1 (0.001 / 4)(1 - e^(-4000)) = 0.000025.
    """
    c = ScheduleConstants(**constants)
    u = _as_float(u_total).double().reshape(-1)
    if u.numel() == 0:
        raise ValueError("prior_mass: no pixels")
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    if schedule in ("uniform", "mass-preserving"):
        return 1.0
    if schedule == "static-threshold":
        return float((u < c.threshold).double().mean())
    if schedule == "inverse-uncertainty":
        return float((1.0 - u).mean())
    return float(c.lambda_base) * float(_time_integral(u, schedule, c).mean())


def matched_lambda_base(u_total: ArrayLike, target_mass: float, eta: float = ETA, eps: float = EPS,
                        schedule: str = "annealing", release_power: float = RELEASE_POWER,
                        mean_u_total: Optional[float] = None) -> float:
    """lambda_base whose annealed schedule (``annealing`` or ``early-release``) has the prior mass ``target_mass``.

    M is linear in lambda_base (:func:`prior_mass`), so
    lambda_base = target_mass / mean_r[(a / eta)(1 - e^(-eta / a))], a = 1 - U_total(r) + eps (annealing; times
    (1 - U)^p inside the mean for early-release; U = U_bar for early-strength).
    ``--pipeline.model.saua.lambda-base matched`` uses the
    static-threshold baseline's M, or MonoSDF's M = 1, as the target.

    Example: every U = 0, defaults, target 0.5 -> 0.5 / 0.24565 = 2.0354.
    """
    if schedule not in ANNEALED:
        raise ValueError(f"matched_lambda_base: {schedule!r} has no lambda_base (annealed schedules: {ANNEALED})")
    u = _as_float(u_total).double().reshape(-1)
    if u.numel() == 0:
        raise ValueError("matched_lambda_base: no pixels")
    if not target_mass >= 0:
        raise ValueError(f"target prior mass must be >= 0, got {target_mass}")
    c = ScheduleConstants(eta=eta, eps=eps, release_power=release_power, mean_u_total=mean_u_total)
    unit = float(_time_integral(u, schedule, c).mean())
    if not unit > 0:
        raise ValueError(f"matched_lambda_base: the {schedule} schedule has zero mass on these pixels")
    return float(target_mass) / unit


def _time_integral(u: Tensor, schedule: str, c: ScheduleConstants) -> Tensor:
    """Per pixel, int_0^1 w(r, tau) dtau / lambda_base of an annealed schedule."""
    if schedule == "early-strength":
        u = torch.full_like(u, c.mean_u_total if c.mean_u_total is not None else float(u.mean()))
    integral = _annealing_integral(u, c.eta, c.eps)
    if schedule == "early-release":
        integral = integral * (1.0 - u).clamp_min(0.0) ** c.release_power
    return integral


def _annealing_integral(u: Tensor, eta: float, eps: float) -> Tensor:
    """int_0^1 e^(-eta tau / a) dtau = (a / eta)(1 - e^(-eta / a)) per pixel, a = 1 - u + eps."""
    a = 1.0 - u + eps
    if eta == 0:
        return torch.ones_like(a)
    return -(a / eta) * torch.expm1(-eta / a)


def _as_float(x) -> Tensor:
    x = torch.as_tensor(x)
    return x if x.is_floating_point() else x.float()
