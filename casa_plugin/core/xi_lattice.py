"""CALADT's xi lattice: exact xi values at the corners of a lattice over the scene box, filled lazily (and, in
training, in deferred batches), looked up trilinearly: the amortised evaluation of the per-sample xi(x) (see
:class:`XiLattice`; the curvature itself is :mod:`casa_plugin.core.caladt`'s)."""

from __future__ import annotations

from typing import Callable, Optional

import torch
from torch import Tensor


#: the 8 corners of a lattice cell, (dx, dy, dz) in {0, 1}^3, in the order of the trilinear weights below
_CORNERS = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=torch.long, device="cpu")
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

    Deferred filling (lookups with ``defer=True``: training): the corners a lookup finds unfilled are queued (a
    count and the sum of the touching samples' normals per corner, on the lattice's device) and computed together,
    in one query, at the END of the next step whose number is a multiple of ``fill_every`` k (:meth:`begin_step`,
    :meth:`fill_queued`), so that a normal query's fixed cost is paid once per k steps instead of every step, and
    the training step needs no host read of its own: the trainer reads the queue's size (:meth:`queued_count`)
    together with its finite check, in the step's one host sync. Until then a queued corner contributes the value
    it had before the last refresh (a refresh clears the mask, not the values), or 0 if no step has computed it
    yet (Psi_H = 1 there: the host's sharpness), for at most k steps. A lookup without ``defer`` (renders,
    evaluation) and the lattice's first lookup (the gate's first open step) compute them at once (a host read).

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
        self.due = True  # whether this step's end computes the queued corners (see begin_step)
        self.started = False  # whether any corner was ever computed (or restored): the first fill is never deferred
        self.spacing = (self.hi - self.lo) / self.resolution
        self.values: Optional[Tensor] = None  # ((resolution + 1)^3,) allocated on the first lookup's device
        self.filled: Optional[Tensor] = None  # same shape, bool
        self.queued: Optional[Tensor] = None  # same shape, int32: queued entries per corner (deferred filling)
        self.frame_sums: Optional[Tensor] = None  # ((resolution + 1)^3, 3): the queued entries' normals, summed
        self.frames_complete = True  # every queued entry came with its normal (else the corners' own normals)
        self.has_queue = False  # whether a deferred lookup queued anything since the last fill (a host-side flag)
        self.exact_for_queue: Optional[Callable[..., Tensor]] = None  # the last deferred lookup's xi_exact
        self.epoch: Optional[int] = None
        self._exact_evaluations: Optional[Tensor] = None  # corners computed exactly (diagnostics, benchmarks)

    @property
    def exact_evaluations(self) -> int:
        """Corners computed exactly since construction (a host read)."""
        return 0 if self._exact_evaluations is None else int(self._exact_evaluations)

    def _allocate(self, device) -> None:
        n = (self.resolution + 1) ** 3
        if self.values is None or self.values.device != torch.device(device):
            self.values = torch.zeros(n, dtype=torch.float32, device=device)
            self.filled = torch.zeros(n, dtype=torch.bool, device=device)
            self.queued = torch.zeros(n, dtype=torch.int32, device=device)
            self.frame_sums = torch.zeros(n, 3, dtype=torch.float32, device=device)

    def clear(self) -> None:
        if self.filled is not None:
            self.filled.zero_()

    def __len__(self) -> int:
        """Corners filled now."""
        return 0 if self.filled is None else int(self.filled.sum())

    def begin_step(self, step: int) -> None:
        """Clear the lattice when ``step`` enters a new refresh period (every ``refresh_every`` steps); the end of
        ``step`` computes the queued corners if ``step`` is a multiple of ``fill_every`` (``due``)."""
        epoch = int(step) // self.refresh_every
        if self.epoch is not None and epoch != self.epoch:
            self.clear()
        self.epoch = epoch
        self.due = int(step) % self.fill_every == 0

    def _queued_mask(self) -> Tensor:
        return (self.queued > 0) & ~self.filled

    @property
    def pending(self) -> int:
        """Queued corner entries (with repeats) waiting for the next fill (a host read)."""
        if self.queued is None:
            return 0
        return int(torch.where(self.filled, 0, self.queued).sum())

    def queued_count(self) -> Tensor:
        """0-d tensor on the lattice's device: the corners a fill would compute now (no host read)."""
        return self._queued_mask().sum()

    def fill_queued(self, count: Optional[int] = None, xi_exact: Optional[Callable[..., Tensor]] = None) -> None:
        """Compute every queued corner exactly, in one ``xi_exact`` call (default: the last deferred lookup's), and
        mark it filled. ``count``: :meth:`queued_count` as read on the host (the trainer's step-end read); without
        it the count is read here."""
        self.has_queue = False
        if self.queued is None:
            return
        exact = xi_exact or self.exact_for_queue
        if count is None:
            count = int(self.queued_count())
        if count > 0 and exact is not None:
            missing = torch.nonzero_static(self._queued_mask(), size=int(count)).reshape(-1)  # known size: no sync
            positions = self.corner_positions(missing)
            if self.frames_complete:
                new = exact(positions, self.frame_sums[missing])
            else:
                new = exact(positions)
            self.values[missing] = new.reshape(-1).to(self.values.dtype)
            self.filled[missing] = True
            done = missing.new_tensor(int(count))
            self._exact_evaluations = done if self._exact_evaluations is None else self._exact_evaluations + done
            self.started = True
        self.queued.zero_()
        self.frame_sums.zero_()
        self.frames_complete = True

    def state_dict(self) -> dict:
        """The filled corners (linear ids and values), the queue, the refresh period and the lattice's geometry:
        plain tensors and numbers, so that it loads with ``torch.load(weights_only=True)``."""
        empty_ids = torch.zeros(0, dtype=torch.long, device="cpu")  # a checkpoint's entries live on the host
        empty = torch.zeros(0, dtype=torch.float32, device="cpu")
        if self.filled is None:
            ids, values, stale_ids, stale_values = empty_ids, empty, empty_ids, empty
            pending_ids, pending_frames = empty_ids, empty.reshape(0, 3)
        else:
            ids = self.filled.nonzero().reshape(-1)
            values = self.values[ids]
            stale_ids = ((self.values != 0) & ~self.filled).nonzero().reshape(-1)  # values kept from before a refresh
            stale_values = self.values[stale_ids]
            # the queue, one entry per queued corner, carrying the sum of its entries' normals
            pending_ids = self._queued_mask().nonzero().reshape(-1)
            pending_frames = self.frame_sums[pending_ids] if self.frames_complete else empty.reshape(0, 3)
        return {"lo": self.lo, "hi": self.hi, "resolution": self.resolution, "refresh_every": self.refresh_every,
                "epoch": -1 if self.epoch is None else self.epoch, "ids": ids.cpu(), "values": values.cpu(),
                "stale_ids": stale_ids.cpu(), "stale_values": stale_values.cpu(), "pending_ids": pending_ids.cpu(),
                "pending_frames": pending_frames.float().cpu()}

    def load_state_dict(self, state: dict, device="cpu") -> bool:
        """Restore :meth:`state_dict`'s corners, queue and refresh period. False, leaving the lattice empty, when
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
        if pending_frames.numel() and pending_frames.shape != (pending_ids.numel(), 3):
            raise ValueError("xi lattice state: the pending corners and their frames differ in number")
        self.values = None
        self._allocate(device)
        stale_values = state.get("stale_values", torch.zeros(0)).to(device=device, dtype=torch.float32).reshape(-1)
        if stale_values.numel() != stale_ids.numel():
            raise ValueError("xi lattice state: the kept corners and their values differ in number")
        self.values[stale_ids] = stale_values
        self.values[ids] = state["values"].to(device=device, dtype=torch.float32)
        self.filled[ids] = True
        # an entry per queued corner (this format) or per queued sample-corner pair (the earlier one): summed
        self.queued.index_put_((pending_ids,), torch.ones_like(pending_ids, dtype=torch.int32), accumulate=True)
        self.frames_complete = bool(pending_frames.numel()) or not pending_ids.numel()
        if pending_frames.numel():
            self.frame_sums.index_add_(0, pending_ids, pending_frames)
        self.has_queue = bool(pending_ids.numel())
        self.started = bool(ids.numel() or stale_ids.numel() or pending_ids.numel())
        self.epoch = None if int(state["epoch"]) < 0 else int(state["epoch"])
        return True

    def corner_positions(self, ids: Tensor) -> Tensor:
        """(K,) linear corner ids -> (K, 3) positions."""
        n = self.resolution + 1
        idx = torch.stack([ids // (n * n), (ids // n) % n, ids % n], dim=-1)
        return self.lo + idx.to(torch.float32) * self.spacing

    def lookup(self, points: Tensor, xi_exact: Callable[..., Tensor], normals: Optional[Tensor] = None,
               defer: bool = False, near: Optional[Tensor] = None) -> Tensor:
        """xi at ``points`` (M,3) -> (M,); ``xi_exact`` maps (K,3) corner positions to their exact (K,) xi.

        With ``normals`` (M,3), the points' unit normals, ``xi_exact`` is called as ``xi_exact(corners, frames)``:
        ``frames`` (K,3) is, per corner to compute, the sum of the normals of the points that touch it (the tangent
        frame of :func:`curvature_proxy_framed`, which then needs one normal query instead of two). ``near`` (M,)
        bool: only these points' corners are computed (the others are looked up, with no host read to select
        them). With ``defer`` (training) the unfilled corners are queued for the next fill (class docstring)."""
        if points.shape[0] == 0:
            return points.new_zeros(0)
        device = points.device
        n = self.resolution + 1
        self._allocate(device)
        g = ((points - self.lo) / self.spacing).clamp(0.0, self.resolution * (1.0 - 1e-6))
        base = g.floor()
        frac = g - base
        cell = base.long()
        ids = ((cell[:, 0] * n + cell[:, 1]) * n + cell[:, 2])[:, None] + _corner_offsets(n, device)  # (M, 8)
        flat = ids.reshape(-1)
        wanted = ~self.filled[ids]  # (M, 8)
        if near is not None:
            wanted = wanted & near.reshape(-1, 1)
        wanted = wanted.reshape(-1)
        self.queued.index_put_((flat,), wanted.to(torch.int32), accumulate=True)
        if normals is not None:
            touching = normals.detach().float()[:, None, :].expand(-1, 8, -1).reshape(-1, 3)
            self.frame_sums.index_add_(0, flat, touching * wanted[:, None].to(touching.dtype))
        else:
            self.frames_complete = False
        self.has_queue = True
        self.exact_for_queue = xi_exact
        if not defer or not self.started:  # a render, an evaluation, or the lattice's first lookup: at once
            self.fill_queued(xi_exact=xi_exact)
        v = self.values[ids].to(points.dtype)  # (M, 8)
        wx, wy, wz = (torch.stack([1.0 - frac[:, a], frac[:, a]], dim=-1) for a in range(3))  # (M, 2) each
        w = (wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]).reshape(-1, 8)  # _CORNERS' order
        return (w * v).sum(dim=-1)
