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
                              (the amortised evaluation of the per-sample xi(x));
* :func:`xi_points_strategy`  where |H_est| is evaluated (``xi-points``): :class:`PerSampleXi` (the paper's),
                              :class:`PerRayXi` or :class:`LatticeXi`, one value handed to :func:`caladt_modulation`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal, Optional, Tuple, Union, get_args

import torch
from torch import Tensor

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


#: the 8 corners of a lattice cell, (dx, dy, dz) in {0, 1}^3, in the order of the trilinear weights below
_CORNERS = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=torch.long)
_OFFSETS: dict = {}


def _corner_offsets(n: int, device) -> Tensor:
    """(8,) linear-id offsets of a cell's corners from its lowest corner, on a lattice of n corners per axis."""
    key = (n, str(device))
    if key not in _OFFSETS:
        _OFFSETS[key] = ((_CORNERS[:, 0] * n + _CORNERS[:, 1]) * n + _CORNERS[:, 2]).to(device)
    return _OFFSETS[key]


class XiLattice:
    """xi(x) from a lattice of exact values, filled lazily, looked up trilinearly.

    The lattice spans ``[lo, hi]^3`` with ``resolution`` cells per axis (spacing h = (hi - lo) / resolution).
    A lookup at points x finds the 8 corners of each point's cell; corners not yet filled are
    computed EXACTLY (``xi_exact`` at the corner positions: the paper's |H_est| and tanh) and kept;
    xi(x) = sum_c w_c(x) xi_c with the trilinear weights w_c. Only corners that near-surface samples
    touch are ever computed; they are stored in a dense array of (resolution + 1)^3 values with a
    "filled" mask (5 bytes per corner: 1.4 MB at the default 64^3, 85 MB at 256^3), so a lookup is
    plain indexing, with no sort or search over the stored corners. The values are refreshed by
    clearing the mask every ``refresh_every`` steps (:meth:`begin_step`): xi is a stop-gradient
    quantity that changes slowly, so an exact value is reused by every sample near that corner until
    the next refresh.

    Deferred filling (``fill_every`` k > 1, lookups with ``defer=True``: training): the corners a lookup finds
    unfilled are queued and computed together, in one query, at the next step whose number is a multiple of k
    (:meth:`begin_step`), so that a normal query's fixed cost is paid once per k steps instead of every step.
    Until then a queued corner contributes the value it had before the last refresh (a refresh clears the
    mask, not the values), or 0 if no step has computed it yet (Psi_H = 1 there: the host's sharpness), for at
    most k - 1 steps. k = 1, a lookup without ``defer`` (renders, evaluation) and the lattice's first lookup (the
    gate's first open step) compute them at once.

    Checkpoints carry the filled corners and the refresh period (:meth:`state_dict`; the trainer writes
    them beside the pipeline's state, not in it, so that checkpoints still load strictly into
    ``casa-monosdf``): a resumed run continues with the lattice the interrupted run had. Anything
    else that loads a field (evaluation, mesh extraction) starts with an empty lattice and fills it
    from the loaded field, which is what a refresh does anyway.

    Example: resolution 2 on [-1, 1]^3 has corners at -1, 0, 1 per axis; a point at (0.5, 0, 0) is half-way
    between the corners (0, 0, 0) and (1, 0, 0), so xi(x) = (xi_(0,0,0) + xi_(1,0,0)) / 2.
    """

    def __init__(self, lo: float, hi: float, resolution: int, refresh_every: int, fill_every: int = 1) -> None:
        if not hi > lo:
            raise ValueError(f"the lattice needs hi > lo, got [{lo}, {hi}]")
        if resolution < 1 or refresh_every < 1 or fill_every < 1:
            raise ValueError(f"resolution, refresh_every and fill_every must be >= 1, got {resolution}, "
                             f"{refresh_every}, {fill_every}")
        self.lo, self.hi, self.resolution, self.refresh_every = float(lo), float(hi), int(resolution), int(refresh_every)
        self.fill_every = int(fill_every)
        self.due = True  # whether deferred lookups compute their unfilled corners now (see begin_step)
        self.pending_ids: list = []  # queued corner ids (deferred filling), one tensor per lookup
        self.pending_frames: list = []  # the normals of the samples that touched them, aligned with pending_ids
        self.started = False  # whether any corner was ever computed (or restored): the first fill is never deferred
        self.spacing = (self.hi - self.lo) / self.resolution
        self.values: Optional[Tensor] = None  # ((resolution + 1)^3,) allocated on the first lookup's device
        self.filled: Optional[Tensor] = None  # same shape, bool
        self.epoch: Optional[int] = None
        self.exact_evaluations = 0  # corners computed exactly since construction (diagnostics, benchmarks)

    def clear(self) -> None:
        if self.filled is not None:
            self.filled.zero_()

    def __len__(self) -> int:
        """Corners filled now."""
        return 0 if self.filled is None else int(self.filled.sum())

    def begin_step(self, step: int) -> None:
        """Clear the lattice when ``step`` enters a new refresh period (every ``refresh_every`` steps); deferred
        lookups of this step compute the queued corners if ``step`` is a multiple of ``fill_every``."""
        epoch = int(step) // self.refresh_every
        if self.epoch is not None and epoch != self.epoch:
            self.clear()
        self.epoch = epoch
        self.due = int(step) % self.fill_every == 0

    @property
    def pending(self) -> int:
        """Queued corner entries (with repeats) waiting for the next fill step."""
        return sum(int(t.numel()) for t in self.pending_ids)

    def state_dict(self) -> dict:
        """The filled corners (linear ids and values), the refresh period and the lattice's geometry: plain
        tensors and numbers, so that it loads with ``torch.load(weights_only=True)``."""
        empty_ids, empty = torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.float32)
        if self.filled is None:
            ids, values, stale_ids, stale_values = empty_ids, empty, empty_ids, empty
        else:
            ids = self.filled.nonzero().reshape(-1)
            values = self.values[ids]
            stale_ids = ((self.values != 0) & ~self.filled).nonzero().reshape(-1)  # values kept from before a refresh
            stale_values = self.values[stale_ids]
        pending_ids = torch.cat(self.pending_ids).cpu() if self.pending_ids else empty_ids
        pending_frames = torch.cat(self.pending_frames).float().cpu() if self.pending_frames else empty.reshape(0, 3)
        return {"lo": self.lo, "hi": self.hi, "resolution": self.resolution, "refresh_every": self.refresh_every,
                "epoch": -1 if self.epoch is None else self.epoch, "ids": ids.cpu(), "values": values.cpu(),
                "stale_ids": stale_ids.cpu(), "stale_values": stale_values.cpu(), "pending_ids": pending_ids,
                "pending_frames": pending_frames}

    def load_state_dict(self, state: dict, device="cpu") -> bool:
        """Restore :meth:`state_dict`'s corners and refresh period. False, leaving the lattice empty, when
        ``state`` was written for another lattice (bounds, resolution or refresh period differ)."""
        geometry = (float(state["lo"]), float(state["hi"]), int(state["resolution"]), int(state["refresh_every"]))
        if geometry != (self.lo, self.hi, self.resolution, self.refresh_every):
            return False
        n = (self.resolution + 1) ** 3

        def corner_ids(key: str) -> Tensor:
            ids = state.get(key, torch.zeros(0, dtype=torch.long)).to(device=device, dtype=torch.long).reshape(-1)
            if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= n):
                raise ValueError(f"xi lattice state: corner ids outside [0, {n})")
            return ids

        ids, stale_ids, pending_ids = corner_ids("ids"), corner_ids("stale_ids"), corner_ids("pending_ids")
        pending_frames = state.get("pending_frames", torch.zeros(0, 3)).to(device=device, dtype=torch.float32)
        if pending_frames.shape != (pending_ids.numel(), 3):
            raise ValueError("xi lattice state: the pending corners and their frames differ in number")
        self.values = torch.zeros(n, dtype=torch.float32, device=device)
        self.filled = torch.zeros(n, dtype=torch.bool, device=device)
        self.values[stale_ids] = state["stale_values"].to(device=device, dtype=torch.float32)
        self.values[ids] = state["values"].to(device=device, dtype=torch.float32)
        self.filled[ids] = True
        self.pending_ids = [pending_ids] if pending_ids.numel() else []
        self.pending_frames = [pending_frames] if pending_ids.numel() else []
        self.started = bool(ids.numel() or stale_ids.numel() or pending_ids.numel())
        self.epoch = None if int(state["epoch"]) < 0 else int(state["epoch"])
        return True

    def corner_positions(self, ids: Tensor) -> Tensor:
        """(K,) linear corner ids -> (K, 3) positions."""
        n = self.resolution + 1
        idx = torch.stack([ids // (n * n), (ids // n) % n, ids % n], dim=-1)
        return self.lo + idx.to(torch.float32) * self.spacing

    def lookup(self, points: Tensor, xi_exact: Callable[..., Tensor], normals: Optional[Tensor] = None,
               defer: bool = False) -> Tensor:
        """xi at ``points`` (M,3) -> (M,); ``xi_exact`` maps (K,3) corner positions to their exact (K,) xi.

        With ``normals`` (M,3), the points' unit normals, ``xi_exact`` is called as ``xi_exact(corners, frames)``:
        ``frames`` (K,3) is, per corner to compute, the mean normal of the points that touch it (the tangent frame
        of :func:`curvature_proxy_framed`, which then needs one normal query instead of two). With ``defer``
        (training) and ``fill_every`` > 1, unfilled corners are queued for the next fill step (class docstring)."""
        if points.shape[0] == 0:
            return points.new_zeros(0)
        device = points.device
        n = self.resolution + 1
        if self.values is None or self.values.device != device:
            self.values = torch.zeros(n ** 3, dtype=torch.float32, device=device)
            self.filled = torch.zeros(n ** 3, dtype=torch.bool, device=device)
        g = ((points - self.lo) / self.spacing).clamp(0.0, self.resolution * (1.0 - 1e-6))
        base = g.floor()
        frac = g - base
        cell = base.long()
        ids = ((cell[:, 0] * n + cell[:, 1]) * n + cell[:, 2])[:, None] + _corner_offsets(n, device)  # (M, 8)
        unfilled = ~self.filled[ids]
        if bool(unfilled.any()):
            self.pending_ids.append(ids[unfilled])
            if normals is not None:
                self.pending_frames.append(normals[:, None, :].expand(-1, 8, -1)[unfilled])
        if self.pending_ids and (not defer or self.fill_every == 1 or self.due or not self.started):
            self._fill_pending(xi_exact, points.dtype, with_frames=normals is not None)
        v = self.values[ids].to(points.dtype)  # (M, 8)
        wx, wy, wz = (torch.stack([1.0 - frac[:, a], frac[:, a]], dim=-1) for a in range(3))  # (M, 2) each
        w = (wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]).reshape(-1, 8)  # _CORNERS' order
        return (w * v).sum(dim=-1)

    def _fill_pending(self, xi_exact: Callable[..., Tensor], dtype, with_frames: bool) -> None:
        """Compute every queued corner exactly, in one ``xi_exact`` call, and mark it filled."""
        queued = torch.cat(self.pending_ids)
        missing, inverse = torch.unique(queued, return_inverse=True)
        positions = self.corner_positions(missing).to(dtype)
        if with_frames and self.pending_frames and sum(len(f) for f in self.pending_frames) == len(queued):
            touching = torch.cat(self.pending_frames).to(positions.dtype)
            frames = torch.zeros_like(positions).index_add_(0, inverse, touching)
            new = xi_exact(positions, frames)
        else:
            new = xi_exact(positions)
        self.values[missing] = new.reshape(-1).to(self.values.dtype)
        self.filled[missing] = True
        self.exact_evaluations += int(missing.numel())
        self.pending_ids, self.pending_frames = [], []
        self.started = True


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
        if bool(near.any()):
            xi[near] = xi_of(curvature_proxy(points[near], normals[near], normal_fn, delta))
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
        if bool(has_near.any()):
            flat = (torch.arange(self.rays, device=sdf.device) * self.samples + closest)[has_near]
            xi_ray = torch.zeros(self.rays, dtype=sdf.dtype, device=sdf.device)
            xi_ray[has_near] = xi_of(curvature_proxy(points[flat], normals[flat], normal_fn, delta))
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
        xi = torch.zeros_like(sdf)
        if bool(near.any()):
            def exact(p: Tensor, frames: Optional[Tensor] = None) -> Tensor:
                if frames is None:  # (a state restored without its queue's frames) the corners' own normals
                    return xi_of(curvature_proxy(p, normal_fn(p), normal_fn, delta))
                return xi_of(curvature_proxy_framed(p, frames, normal_fn, delta))

            xi[near] = self.lattice.lookup(points[near], exact, normals[near], defer=self.defer)
        return xi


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
    signal: str = "curvature",
    xi_signal: Tensor = None,
    xi_points: XiPoints = PER_SAMPLE,
    xi_constant: float = 0.0,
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
        signal: "curvature" (xi from |H_est|), "angmf" (xi = the given ``xi_signal`` (N,), e.g.
            the ray pixel's U_sem), "fixed" (xi = 0: Psi_H = 1), or "constant" (xi = ``xi_constant``
            at EVERY sample, near the surface or not: a global sharpness gain 1 + g lambda_H c^alpha_H,
            the control that tells spatial adaptation from a globally sharper density).
        xi_points: where |H_est| is evaluated ('curvature'): :data:`PER_SAMPLE` (the paper's), a
            :class:`PerRayXi` or a :class:`LatticeXi` (see :func:`xi_points_strategy`).
        xi_of: |H_est| -> xi (e.g. a :class:`CurvatureScale`); default tanh(|H_est| R), the paper's.
    Returns:
        psi (N,), xi (N,).
    """
    if xi_of is None:
        xi_of = lambda h: xi_from_curvature(h, radius)  # noqa: E731 - the paper's xi
    sdf = sdf.reshape(-1)
    xi = torch.zeros_like(sdf)
    if signal == "fixed" or gate == 0.0 or lambda_h == 0.0:
        return torch.ones_like(sdf), xi
    if signal == "constant":
        if not 0.0 <= xi_constant <= 1.0:
            raise ValueError(f"xi_constant must lie in [0, 1] (xi = tanh(...) does), got {xi_constant}")
        xi = torch.full_like(sdf, float(xi_constant))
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
