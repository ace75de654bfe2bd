"""Multi-resolution hash grid (Instant-NGP) in plain PyTorch, batched over levels and corners.

The same encoding as nerfstudio's ``HashEncoding`` with ``implementation="torch"`` — one
table of ``num_levels * 2**log2_hashmap_size`` rows, level l at resolution
floor(min_res * b**l), corners hashed by XOR of the integer coordinates times
(1, 2654435761, 805459861) modulo the table size, trilinear interpolation between the
ceil and floor corners — computed with a few large tensor operations and explicit
derivatives instead of eight hash evaluations, eight gathers, 14 interpolation products
and autograd's generic (double) backward of each of them:

* the per-axis products coordinate x prime are formed once per axis (ceil and floor), and
  the eight corner hashes of every level are their XOR by broadcasting (2 x 2 x 2);
* all levels and corners are read with ONE gather from the flattened table (level l's
  rows start at l * table size), and the table's gradient is ONE scatter-add;
* inside, tensors are feature- and corner-major with the cell (point x level) last and
  contiguous, so that every broadcast runs along long rows (a trailing corner or feature
  axis of size 2 makes PyTorch's CPU kernels loop over pairs);
* the forward runs the host's order of operations (lerp along x, then y, then z, each
  ``ceil * o + floor * (1 - o)``), so the features are bit-for-bit the host's;
* the backward is written out (trilinear weights w_c and their derivatives in the cell
  offsets) and is itself differentiable once more, with its own explicit backward: the
  eikonal loss and the normal-dependent losses differentiate d(features)/dx with respect
  to the table, which autograd would otherwise do through ~80 small operations.

The table is the parameter ``hash_table`` of the host's shape and initialisation
(uniform in [-hash_init_scale, hash_init_scale], one ``torch.rand`` call of the same
size), so a checkpoint written with either module loads into the other.
Pure tensor math: no nerfstudio import.
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import numpy as np
import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

#: Instant-NGP's spatial hash primes (x, y, z), as in nerfstudio's ``HashEncoding.hash_fn``.
HASH_PRIMES = (1, 2654435761, 805459861)


def level_scalings(num_levels: int, min_res: int, max_res: int) -> Tensor:
    """Resolution of each level, floor(min_res * b**l) with b = (max_res / min_res)**(1 / (L - 1)).

    Computed with the host's expression (a numpy float64 growth factor raised to a torch
    integer range, then floored), so the float32 values, and hence every point's cell,
    are the host's.
    """
    levels = torch.arange(num_levels, device="cpu")  # host-side constants, moved per device by the grid
    growth = np.exp((np.log(max_res) - np.log(min_res)) / (num_levels - 1)) if num_levels > 1 else 1
    return torch.floor(min_res * growth**levels)


def _contract(x: Tensor, offset: Tensor, diff_axes: Tuple[int, ...] = (), dim: int = 0) -> Tensor:
    """Contract the (x, y, z) corner axes of ``x`` (dims dim, dim+1, dim+2, each (ceil, floor)).

    Along an axis a not in ``diff_axes``: the host's lerp ``ceil * o_a + floor * (1 - o_a)``;
    along an axis in ``diff_axes``: its derivative in o_a, ``ceil - floor``. () is the trilinear
    interpolation sum_c w_c x_c in the host's order of operations (x, then y, then z), (a,)
    is sum_c (dw_c / do_a) x_c and (a, b) is sum_c (d2 w_c / do_a do_b) x_c. ``offset`` is
    (3, M), M the last dim of ``x``.
    """
    for axis in range(3):
        ceil, floor = x.select(dim, 0), x.select(dim, 1)
        if axis in diff_axes:
            x = ceil - floor
        else:
            o = offset[axis]
            x = ceil * o + floor * (1 - o)
    return x


def _factors(offset: Tensor) -> List[Tensor]:
    """Per axis a, (o_a, 1 - o_a) as (2, M): the ceil / floor corner's factor of the trilinear weight."""
    return [torch.stack((offset[a], 1 - offset[a])) for a in range(3)]


def _outer(fx: Tensor, fy: Tensor, fz: Tensor) -> Tensor:
    """(2, M) x (2, M) x (2, M) -> (2, 2, 2, M) product over the corners."""
    return (fx[:, None] * fy[None, :])[:, :, None] * fz[None, None, :]


class _Gather(torch.autograd.Function):
    """Corner features: table (T, F), flat rows (K,) -> (F, K); backward: one scatter-add."""

    @staticmethod
    def forward(ctx, table: Tensor, rows: Tensor) -> Tensor:
        ctx.save_for_backward(rows)
        ctx.num_rows = table.shape[0]
        if rows.numel() < table.shape[0]:  # few rows (e.g. CALADT's small normal queries): copy only those
            return table.index_select(0, rows).t().contiguous()
        return table.t().contiguous().index_select(1, rows)  # many rows: one transposed copy of the table

    @staticmethod
    def backward(ctx, grad: Tensor):
        (rows,) = ctx.saved_tensors
        return _Scatter.apply(grad, rows, ctx.num_rows), None


class _Scatter(torch.autograd.Function):
    """Transpose of ``_Gather``: values (F, K) summed into a zero (T, F) table at rows (K,)."""

    @staticmethod
    def forward(ctx, values: Tensor, rows: Tensor, num_rows: int) -> Tensor:
        ctx.save_for_backward(rows)
        return values.new_zeros(values.shape[0], num_rows).index_add_(1, rows, values.contiguous()).t()

    @staticmethod
    def backward(ctx, grad: Tensor):
        (rows,) = ctx.saved_tensors
        return _Gather.apply(grad, rows), None, None


class _Interp(torch.autograd.Function):
    """Trilinear interpolation (host order): offsets (3, M), corner features (F, 2, 2, 2, M) -> (F, M)."""

    @staticmethod
    def forward(ctx, offset: Tensor, feats: Tensor) -> Tensor:
        ctx.save_for_backward(offset, feats)
        return _contract(feats, offset, (), dim=1)

    @staticmethod
    def backward(ctx, grad: Tensor):
        offset, feats = ctx.saved_tensors
        return _InterpGrad.apply(offset, feats, grad.contiguous())


class _InterpGrad(torch.autograd.Function):
    """The vector-Jacobian product of ``_Interp`` for G (F, M), with its own explicit backward.

    d/d offset_a = sum_f sum_c (dw_c / do_a) feats_fc G_f, d/d feats_fc = w_c G_f. Its backward
    holds the second derivatives that the eikonal and normal losses need (d(features)/dx is
    differentiated with respect to the table, through the corner features, and the offsets).
    """

    @staticmethod
    def forward(ctx, offset: Tensor, feats: Tensor, grad: Tensor) -> Tuple[Tensor, Tensor]:
        g = grad[:, None, None, None]  # (F, 1, 1, 1, M)
        dots = (feats * g).sum(0)  # feats_c . G, (2, 2, 2, M)
        grad_offset = torch.stack([_contract(dots, offset, (a,)) for a in range(3)])
        u = _factors(offset)
        grad_feats = _outer(*u)[None] * g
        ctx.save_for_backward(offset, feats, grad, dots)
        return grad_offset, grad_feats

    @staticmethod
    @once_differentiable
    def backward(ctx, gg_offset: Optional[Tensor], gg_feats: Optional[Tensor]):
        offset, feats, grad, dots = ctx.saved_tensors
        need_offset, need_feats, need_grad = ctx.needs_input_grad
        g = grad[:, None, None, None]
        out_offset = torch.zeros_like(offset) if need_offset else None
        out_feats = None
        out_grad = torch.zeros_like(grad) if need_grad else None
        if gg_feats is not None:
            if need_grad:
                out_grad = out_grad + _contract(gg_feats, offset, (), dim=1)
            if need_offset:
                q = (gg_feats * g).sum(0)
                out_offset = out_offset + torch.stack([_contract(q, offset, (a,)) for a in range(3)])
        if gg_offset is not None:
            if need_grad:
                out_grad = out_grad + sum(gg_offset[a] * _contract(feats, offset, (a,), dim=1) for a in range(3))
            if need_feats:
                u = _factors(offset)
                sign = torch.tensor([1.0, -1.0], dtype=offset.dtype, device=offset.device)[:, None].expand_as(u[0])
                v = sum(gg_offset[a] * _outer(*[sign if k == a else u[k] for k in range(3)]) for a in range(3))
                out_feats = v[None] * g
            if need_offset:
                cross = {(a, b): _contract(dots, offset, (a, b)) for a in range(3) for b in range(a + 1, 3)}
                out_offset = out_offset + torch.stack([
                    sum(gg_offset[a] * cross[(min(a, b), max(a, b))] for a in range(3) if a != b) for b in range(3)])
        return out_offset, out_feats, out_grad


class HashGrid(nn.Module):
    """Hash-grid features of points in [0, 1]^3: (..., 3) -> (..., num_levels * features_per_level).

    Args:
        num_levels: number of grid levels.
        min_res: resolution of the coarsest level.
        max_res: resolution of the finest level.
        log2_hashmap_size: log2 of the rows per level (a power of two, so the modulo is a mask).
        features_per_level: features stored per row.
        hash_init_scale: the table is initialised uniformly in [-scale, scale].
    """

    def __init__(self, num_levels: int = 16, min_res: int = 16, max_res: int = 1024, log2_hashmap_size: int = 19,
                 features_per_level: int = 2, hash_init_scale: float = 0.001) -> None:
        super().__init__()
        self.num_levels = num_levels
        self.min_res = min_res
        self.max_res = max_res
        self.features_per_level = features_per_level
        self.log2_hashmap_size = log2_hashmap_size
        self.hash_table_size = 2**log2_hashmap_size
        # plain attributes, not buffers: as in the host, the state dict is the table alone
        self._scalings = level_scalings(num_levels, min_res, max_res)
        self._level_offsets = torch.arange(num_levels, device="cpu") * self.hash_table_size
        self._primes = torch.tensor(HASH_PRIMES, dtype=torch.int64, device="cpu")
        self._constants: dict = {}
        # built on the host like every nn.Module's parameters (the host's initialisation stream), moved by .to()
        table = torch.rand(size=(self.hash_table_size * num_levels, features_per_level), device="cpu") * 2 - 1
        table *= hash_init_scale
        self.hash_table = nn.Parameter(table)

    def get_out_dim(self) -> int:
        return self.num_levels * self.features_per_level

    def _on(self, device: torch.device) -> Tuple[Tensor, Tensor, Tensor]:
        """(scalings (L, 1), primes (3,), first row of each level (L,)) on ``device``, cached per device."""
        key = str(device)
        if key not in self._constants:
            self._constants[key] = (self._scalings.view(-1, 1).to(device), self._primes.to(device),
                                    self._level_offsets.to(device))
        return self._constants[key]

    def corner_rows(self, scaled: Tensor) -> Tensor:
        """Table rows of the 8 corners of each cell: scaled points (M, 3) -> (2, 2, 2, M).

        Corner axes (x, y, z); index 0 = the ceil corner, 1 = the floor corner; cell m = point x level.
        """
        _, primes, level_offsets = self._on(scaled.device)
        coords = scaled.t()  # (3, M)
        ceil = torch.ceil(coords).to(torch.int64) * primes[:, None]  # coordinate x prime, per axis
        floor = torch.floor(coords).to(torch.int64) * primes[:, None]
        hx, hy, hz = torch.stack((ceil, floor), dim=1).unbind(dim=0)  # each (2, M)
        hashed = torch.bitwise_xor(hx[:, None, None], hy[None, :, None])
        hashed = torch.bitwise_xor(hashed, hz[None, None, :])  # (2, 2, 2, M)
        # x mod 2^k == x & (2^k - 1) for every int64 x (two's complement), as the host's floor-mod
        hashed = torch.bitwise_and(hashed, self.hash_table_size - 1)
        return (hashed.view(2, 2, 2, -1, self.num_levels) + level_offsets).view(2, 2, 2, -1)

    def forward(self, positions: Tensor) -> Tensor:
        assert positions.shape[-1] == 3
        batch = positions.shape[:-1]
        scalings, _, _ = self._on(positions.device)
        scaled = positions.reshape(-1, 1, 3) * scalings  # (N, L, 3), the host's product
        offset = scaled - torch.floor(scaled).to(torch.int32)  # the host's float - int32 promotion
        cells = scaled.reshape(-1, 3)  # cell m = n * L + l
        with torch.no_grad():
            rows = self.corner_rows(cells)
        # internal layout (axis or feature, cell): every broadcast runs along the cells
        feats = _Gather.apply(self.hash_table, rows.reshape(-1)).view(self.features_per_level, *rows.shape)
        encoded = _Interp.apply(offset.reshape(-1, 3).t().contiguous(), feats)  # (F, N L)
        return encoded.t().reshape(*batch, self.num_levels * self.features_per_level)
