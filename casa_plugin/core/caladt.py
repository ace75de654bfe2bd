"""CALADT: Curvature-Aware Locally Adaptive Density Transformation (paper Sec. 3.3).

Pure functions on tensors (no nerfstudio):

* :func:`progress_gate`       g(tau), the piecewise-linear ramp between tau_0 and tau_1;
* :func:`tangent_basis`       the orthonormal tangent vectors t_1, t_2 of a normal n;
* :func:`curvature_proxy`     |H_est(x)| = 1/(2 delta) sum_i || n(x) - n(x + delta t_i) ||;
  :func:`curvature_proxy_framed` the same where n(x) is not known yet (one normal query, a given tangent frame);
* :func:`xi_from_curvature`   xi(x) = tanh(|H_est(x)| R) (the paper's), and :class:`CurvatureScale`, the length
                              in the tanh (R, a metric scale, or a running quantile: ours);
* :func:`sharpness_modulation` Psi_H = 1 + g(tau) lambda_H xi^alpha_H   (Eq. adaptive_s: s = s_base Psi_H);
* :class:`XiLattice`          a lazily filled lattice of exact xi values, looked up trilinearly
                              (the amortised evaluation of the per-sample xi(x); in :mod:`casa_plugin.core.xi_lattice`);
* :func:`xi_points_strategy`  where |H_est| is evaluated (``xi-points``): :class:`PerSampleXi` (the paper's),
                              :class:`PerRayXi` or :class:`LatticeXi`, inside the signal strategy
                              (:class:`CurvatureXi`, :class:`PixelXi`, :class:`ConstantXi`, :class:`NoXi`) handed to
                              :func:`caladt_modulation`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal, Optional, Tuple, Union, get_args

import torch
from torch import Tensor

from casa_plugin.core.xi_lattice import XiLattice

#: the paper's CALADT defaults: modulation strength lambda_H and exponent alpha_H; the gate opens
#: between tau_0 and tau_1; xi is evaluated within BAND_M metres of the surface; the finite-difference
#: step of the curvature proxy is DELTA_REL x R (R: the scene's bounding-sphere radius)
LAMBDA_H, ALPHA_H = 1.0, 2.0
TAU_0, TAU_1 = 0.3, 0.6
BAND_M = 0.05
DELTA_REL = 0.01
#: the modulation signals xi (the paper's is 'curvature'; the others are ablation controls)
Signal = Literal["curvature", "angmf", "fixed", "constant"]
SIGNALS = get_args(Signal)


def progress_gate(tau: float, tau_0: float = TAU_0, tau_1: float = TAU_1) -> float:
    """g(tau): 0 for tau <= tau_0, linear up to 1 at tau_1, 1 afterwards (paper: tau_0 = 0.3, tau_1 = 0.6).

    Example: g(0.45) = (0.45 - 0.3) / (0.6 - 0.3) = 0.5.
    """
    if tau_1 <= tau_0:
        raise ValueError(f"the gate needs tau_0 < tau_1, got tau_0={tau_0}, tau_1={tau_1}")
    if tau <= tau_0:
        return 0.0
    if tau >= tau_1:
        return 1.0
    return (tau - tau_0) / (tau_1 - tau_0)


def tangent_basis(normals: Tensor) -> Tuple[Tensor, Tensor]:
    """Orthonormal tangent vectors (t_1, t_2) of unit normals (N,3).

    Choice (deterministic, no randomness): t_1 = normalise(n x a) with the helper axis
    a = e_z, or a = e_x where |n_z| > 0.9 (n nearly parallel to e_z); t_2 = n x t_1.
    For a surface whose normal is horizontal (walls, vertical cylinders, legs) t_1 is
    horizontal and t_2 vertical, i.e. along a vertical cylinder's axis. The proxy depends
    on this choice where the two principal curvatures differ (see :func:`curvature_proxy`).
    """
    ez = torch.zeros_like(normals)
    ez[..., 2] = 1.0
    ex = torch.zeros_like(normals)
    ex[..., 0] = 1.0
    helper = torch.where(normals[..., 2:3].abs() > 0.9, ex, ez)
    t1 = torch.nn.functional.normalize(torch.cross(normals, helper, dim=-1), dim=-1)
    t2 = torch.cross(normals, t1, dim=-1)
    return t1, t2


def curvature_proxy(points: Tensor, normals: Tensor, normal_fn: Callable[[Tensor], Tensor], delta: float) -> Tensor:
    """|H_est(x)| = 1/(2 delta) * sum_{i=1,2} || n(x) - n(x + delta t_i) ||_2   (paper Eq. H_est).

    Args:
        points: (N,3) query points x.
        normals: (N,3) unit normals n(x).
        normal_fn: maps (M,3) points to (M,3) unit normals (the field's normalised SDF
            gradient); called once on the 2N neighbour points (batched).
        delta: finite-difference step (paper: 0.01 R).
    Returns:
        (N,) curvature proxy, >= 0.

    On a sphere of radius r (delta << r) each tangent step changes the normal by
    delta / r, so |H_est| = 1/r = the mean curvature magnitude. On a cylinder of radius r
    with t_2 along its axis, only the step around it changes the normal: |H_est| = 1/(2r)
    (= |H|); for a basis at angle phi to the axis it is (|cos phi| + |sin phi|)/(2r),
    up to 1/(sqrt(2) r). A plane gives 0.
    """
    t1, t2 = tangent_basis(normals)
    neighbours = torch.cat([points + delta * t1, points + delta * t2], dim=0)
    n_nb = normal_fn(neighbours)
    n1, n2 = n_nb[: points.shape[0]], n_nb[points.shape[0]:]
    return ((normals - n1).norm(dim=-1) + (normals - n2).norm(dim=-1)) / (2.0 * delta)


def curvature_proxy_framed(points: Tensor, frame_normals: Tensor, normal_fn: Callable[[Tensor], Tensor],
                           delta: float) -> Tensor:
    """|H_est| at ``points`` whose own normals are not known yet, in ONE batched ``normal_fn`` query.

    The same formula as :func:`curvature_proxy`, 1/(2 delta) sum_i || n(x) - n(x + delta t_i) ||, with n(x) and the
    two neighbours' normals queried together; the tangent vectors t_i are those of ``frame_normals`` (N,3), an
    estimate of n(x) known beforehand (the xi lattice hands the mean normal of the samples that touched a corner),
    instead of n(x) itself. Only the tangential part of a step changes the normal of a distance field, so a frame
    tilted by an angle theta from n(x) scales each step's term by between cos(theta) and 1 (0.985 at 10 degrees;
    on a sphere (1 + cos theta) / 2 in all); a plane still gives 0. One query of 3N points instead of one of N and one of 2N: the query's fixed dispatch is paid once.
    """
    t1, t2 = tangent_basis(torch.nn.functional.normalize(frame_normals, dim=-1))
    n = points.shape[0]
    queried = normal_fn(torch.cat([points, points + delta * t1, points + delta * t2], dim=0))
    own, n1, n2 = queried[:n], queried[n:2 * n], queried[2 * n:]
    return ((own - n1).norm(dim=-1) + (own - n2).norm(dim=-1)) / (2.0 * delta)


def xi_from_curvature(h_est: Tensor, radius: float) -> Tensor:
    """xi(x) = tanh(|H_est(x)| L) in [0, 1): the paper's L = R, the radius of the scene's bounding sphere.

    The length L says which curvature counts as high: xi = tanh(1) = 0.76 at |H_est| = 1 / L. With L = R, every
    normal that turns by more than ~1 degree over delta = 0.01 R already gives xi > 0.9 (|H_est| R > 1.5), so on a
    field whose normals are not that smooth xi saturates everywhere. :class:`CurvatureScale` offers other L.

    Example: |H_est| = 0.5, L = 1 -> tanh(0.5) = 0.4621.
    """
    return torch.tanh(h_est * radius)


#: how |H_est| becomes xi (CaladtConfig.xi_scale): the paper's, and ours
XiScale = Literal["radius", "metric", "quantile"]
XI_SCALES = get_args(XiScale)


class CurvatureScale:
    """The length L of xi = tanh(|H_est| L) (:func:`xi_from_curvature`), by ``kind``:

    * ``radius`` (the paper's): L = R;
    * ``metric`` (ours): L = ``length`` (field units), a curvature scale in metres converted by the caller: xi =
      0.76 where |H_est| = 1 / L; e.g. L = 4 cm with delta = 2.2 cm gives a 1 cm-radius rod (the normal turns by
      ~65 degrees over delta: |H_est| ~ 25 / m) xi ~ 0.75 and a wall whose normal wobbles by 1 degree xi ~ 0.06;
    * ``quantile`` (ours): L = 1 / q, q a running p-quantile of |H_est| over the near-surface samples the field
      evaluated (an exponential average over steps, weight ``momentum`` for the old value): the top (1 - p) of the
      field's own curvatures get xi > 0.76, whatever its noise level. Until the first samples, L = R.

    Example (metric, L = 0.1): |H_est| = [0, 5, 20] -> xi = tanh([0, 0.5, 2]) = [0, 0.4621, 0.9640].
    """

    def __init__(self, kind: str, radius: float, length: Optional[float] = None, quantile: float = 0.9,
                 momentum: float = 0.9) -> None:
        if kind not in XI_SCALES:
            raise ValueError(f"xi scale must be one of {XI_SCALES}, got {kind!r}")
        if kind == "metric" and not (length is not None and length > 0):
            raise ValueError(f"the metric xi scale needs a length > 0, got {length}")
        if not 0.0 < quantile < 1.0:
            raise ValueError(f"the xi quantile must lie in (0, 1), got {quantile}")
        self.kind, self.radius, self.length, self.quantile, self.momentum = kind, radius, length, quantile, momentum
        self.running: Optional[float] = None  # the quantile kind's running q

    @property
    def value(self) -> float:
        """L, the current length."""
        if self.kind == "metric":
            return float(self.length)
        if self.kind == "quantile" and self.running is not None and self.running > 0:
            return 1.0 / self.running
        return float(self.radius)

    def observe(self, h_est: Tensor) -> None:
        """Update the quantile kind's running q with newly evaluated |H_est| values (no-op for the others)."""
        if self.kind != "quantile" or h_est.numel() == 0:
            return
        q = float(torch.quantile(h_est.detach().float().reshape(-1)[:1_000_000], self.quantile))
        self.running = q if self.running is None else self.momentum * self.running + (1.0 - self.momentum) * q

    def __call__(self, h_est: Tensor) -> Tensor:
        """xi of |H_est| values (the quantile is updated from them first: training)."""
        self.observe(h_est)
        return xi_from_curvature(h_est, self.value)

    def frozen(self, h_est: Tensor) -> Tensor:
        """xi of |H_est| values without updating the running quantile (renders, evaluation)."""
        return xi_from_curvature(h_est, self.value)

    def state_dict(self) -> dict:
        return {"kind": self.kind, "running": self.running}

    def load_state_dict(self, state: dict) -> None:
        if state.get("kind") == self.kind:
            self.running = state.get("running")


#: where |H_est| is evaluated (``--pipeline.model.caladt.xi-points``)
XiPointsName = Literal["per-sample", "lattice", "per-ray"]
XI_POINTS = get_args(XiPointsName)
#: |H_est| -> xi
XiOf = Callable[[Tensor], Tensor]


class PerSampleXi:
    """|H_est| at every near-surface sample: the paper's per-sample xi(x)."""

    def __call__(self, points: Tensor, normals: Tensor, sdf: Tensor, near: Tensor,
                 normal_fn: Callable[[Tensor], Tensor], delta: float, xi_of: XiOf) -> Tensor:
        """(N,) xi: xi_of(|H_est|) at the near samples (``near``, (N,) bool), 0 elsewhere."""
        xi = torch.zeros_like(sdf)
        index = near.nonzero().reshape(-1)  # the training step's one compaction: |H_est| costs 2 normal queries each
        if index.numel():
            xi[index] = xi_of(curvature_proxy(points[index], normals[index], normal_fn, delta))
        return xi


@dataclass(frozen=True)
class PerRayXi:
    """The samples are ``rays`` x ``samples`` (row-major): |H_est| is evaluated once per ray, at its near-surface
    sample of smallest |f|, and shared by that ray's near-surface samples (2 normal queries per ray instead of 2
    per near sample; an approximation where a ray passes within the band of two different surfaces)."""

    rays: int
    samples: int

    def __call__(self, points: Tensor, normals: Tensor, sdf: Tensor, near: Tensor,
                 normal_fn: Callable[[Tensor], Tensor], delta: float, xi_of: XiOf) -> Tensor:
        xi = torch.zeros_like(sdf)
        abs_sdf = torch.where(near, sdf.abs(), torch.full_like(sdf, float("inf"))).reshape(self.rays, self.samples)
        closest = abs_sdf.argmin(dim=1)
        has_near = torch.isfinite(abs_sdf.gather(1, closest[:, None])[:, 0])
        rays = has_near.nonzero().reshape(-1)  # one compaction, as the per-sample xi's
        if rays.numel():
            flat = rays * self.samples + closest[rays]
            xi_ray = torch.zeros(self.rays, dtype=sdf.dtype, device=sdf.device)
            xi_ray[rays] = xi_of(curvature_proxy(points[flat], normals[flat], normal_fn, delta))
            xi = torch.where(near, xi_ray[:, None].expand(self.rays, self.samples).reshape(-1), xi)
        return xi


@dataclass(frozen=True)
class LatticeXi:
    """xi at the near samples interpolated from :class:`XiLattice`, whose corners hold the exact xi: the paper's
    |H_est| at the corner, its tangent frame that of the mean normal of the samples touching the corner
    (:func:`curvature_proxy_framed`: one normal query per step for the corners it computes)."""

    lattice: XiLattice
    defer: bool = False  # training: the lattice's deferred filling (XiLattice.fill_every)

    def __call__(self, points: Tensor, normals: Tensor, sdf: Tensor, near: Tensor,
                 normal_fn: Callable[[Tensor], Tensor], delta: float, xi_of: XiOf) -> Tensor:
        def exact(p: Tensor, frames: Optional[Tensor] = None) -> Tensor:
            if frames is None:  # (a state restored without its queue's frames) the corners' own normals
                return xi_of(curvature_proxy(p, normal_fn(p), normal_fn, delta))
            return xi_of(curvature_proxy_framed(p, frames, normal_fn, delta))

        # every sample is looked up (trilinear weights are cheap) and only the near ones kept, so that no host read
        # selects them; only the near samples' corners are computed
        looked_up = self.lattice.lookup(points, exact, normals, defer=self.defer, near=near)
        return torch.where(near, looked_up.to(sdf.dtype), torch.zeros_like(sdf))


XiPoints = Union[PerSampleXi, PerRayXi, LatticeXi]
PER_SAMPLE = PerSampleXi()


def xi_points_strategy(name: str, sample_shape: Tuple[int, ...] = (), lattice: Optional[XiLattice] = None,
                       defer: bool = False) -> XiPoints:
    """The strategy for ``xi-points`` ``name``: 'per-sample'; 'per-ray' for samples shaped (rays, samples, 1)
    (any other shape, e.g. mesh vertices, is evaluated per sample); 'lattice' with the field's lattice (``defer``:
    its deferred filling, in training)."""
    if name not in XI_POINTS:
        raise ValueError(f"unknown xi-points '{name}' (expected one of {', '.join(XI_POINTS)})")
    if name == "lattice":
        if lattice is None:
            raise ValueError("xi-points 'lattice' needs the field's XiLattice")
        return LatticeXi(lattice, defer)
    if name == "per-ray" and len(sample_shape) == 3:
        return PerRayXi(int(sample_shape[0]), int(sample_shape[1]))
    return PER_SAMPLE


def sharpness_modulation(xi: Tensor, gate: float, lambda_h: float = LAMBDA_H, alpha_h: float = ALPHA_H) -> Tensor:
    """Psi_H(x, tau) = 1 + g(tau) lambda_H xi(x)^alpha_H   (so s(x, tau) = s_base Psi_H).

    Example: xi = 0.5, g = 1, lambda_H = 1, alpha_H = 2 -> Psi_H = 1.25.
    """
    return 1.0 + gate * lambda_h * xi.clamp_min(0.0) ** alpha_h


@dataclass(frozen=True)
class CurvatureXi:
    """The paper's signal: xi = xi_of(|H_est|) at the near-surface samples, |H_est| evaluated by ``xi_points``."""

    xi_points: XiPoints = PER_SAMPLE


@dataclass(frozen=True)
class PixelXi:
    """Signal 'angmf': xi = a given per-sample value at the near-surface samples (the ray pixel's U_sem)."""

    values: Tensor


@dataclass(frozen=True)
class ConstantXi:
    """Signal 'constant': xi = c at EVERY sample, near the surface or not: a global sharpness gain
    1 + g lambda_H c^alpha_H, the control that tells spatial adaptation from a globally sharper density."""

    value: float

    def __post_init__(self) -> None:
        if not 0.0 <= self.value <= 1.0:
            raise ValueError(f"xi_constant must lie in [0, 1] (xi = tanh(...) does), got {self.value}")


@dataclass(frozen=True)
class NoXi:
    """Signal 'fixed': xi = 0, Psi_H = 1 (the host's sharpness)."""


#: the signal strategies (one argument of :func:`caladt_modulation`, chosen by ``--pipeline.model.caladt.signal``)
XiSignal = Union[CurvatureXi, PixelXi, ConstantXi, NoXi]
CURVATURE = CurvatureXi()


def caladt_modulation(
    points: Tensor,
    sdf: Tensor,
    normals: Tensor,
    normal_fn: Callable[[Tensor], Tensor],
    *,
    band: float,
    delta: float,
    radius: float,
    gate: float,
    lambda_h: float = LAMBDA_H,
    alpha_h: float = ALPHA_H,
    signal: XiSignal = CURVATURE,
    xi_of: Optional[XiOf] = None,
) -> Tuple[Tensor, Tensor]:
    """Psi_H and xi for a batch of samples, evaluated only near the surface.

    xi(x) is computed only where |f(x)| < band (the paper: 5 cm, converted to field units by
    the caller) and is 0 elsewhere, so Psi_H = 1 far from the surface. Everything here is a
    constant for autograd (the caller runs it under ``torch.no_grad`` and ``normal_fn``
    returns detached normals): CALADT's stop-gradient on the modulation.

    Args:
        points: (N,3) sample positions; sdf: (N,) or (N,1) SDF values; normals: (N,3) unit normals.
        normal_fn: (M,3) -> (M,3) unit normals, used for the 2 neighbours of each near sample.
        band, delta, radius: near-surface band, finite-difference step (0.01 R), R.
        gate, lambda_h, alpha_h: g(tau), lambda_H, alpha_H.
        signal: where xi comes from: :class:`CurvatureXi` (the paper's |H_est|, with its ``xi_points``:
            :data:`PER_SAMPLE`, a :class:`PerRayXi` or a :class:`LatticeXi`, see :func:`xi_points_strategy`),
            :class:`PixelXi`, :class:`ConstantXi` or :class:`NoXi`.
        xi_of: |H_est| -> xi (e.g. a :class:`CurvatureScale`); default tanh(|H_est| R), the paper's.
    Returns:
        psi (N,), xi (N,).
    """
    if xi_of is None:
        xi_of = lambda h: xi_from_curvature(h, radius)  # noqa: E731 - the paper's xi
    sdf = sdf.reshape(-1)
    xi = torch.zeros_like(sdf)
    if isinstance(signal, NoXi) or gate == 0.0 or lambda_h == 0.0:
        return torch.ones_like(sdf), xi
    if isinstance(signal, ConstantXi):
        xi = torch.full_like(sdf, float(signal.value))
        return sharpness_modulation(xi, gate, lambda_h, alpha_h), xi
    near = sdf.abs() < band
    if isinstance(signal, CurvatureXi):
        xi = signal.xi_points(points, normals, sdf, near, normal_fn, delta, xi_of)
    elif isinstance(signal, PixelXi):
        xi = torch.where(near, signal.values.reshape(-1).to(sdf.dtype), xi)
    else:
        raise TypeError(f"unknown CALADT signal {signal!r} (expected CurvatureXi, PixelXi, ConstantXi or NoXi)")
    return sharpness_modulation(xi, gate, lambda_h, alpha_h), xi
    near = sdf.abs() < band
    if signal == "curvature":
        xi = xi_points(points, normals, sdf, near, normal_fn, delta, xi_of)
    elif signal == "angmf":
        if xi_signal is None:
            raise ValueError("signal 'angmf' needs xi_signal (the per-ray U_sem from the SAUA caches)")
        xi = torch.where(near, xi_signal.reshape(-1).to(sdf.dtype), xi)
    else:
        raise ValueError(f"unknown CALADT signal '{signal}' (expected fixed, angmf, curvature or constant)")
    return sharpness_modulation(xi, gate, lambda_h, alpha_h), xi
