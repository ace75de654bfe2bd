"""Softplus with an explicit second derivative, for networks whose input gradient is trained.

NeuS-style SDF networks (Softplus(beta=100) geometry MLP) train the SDF's gradient in the
sample positions (eikonal loss, normals fed to the colour network, normal priors), so every
step differentiates Softplus's backward once more. PyTorch's generic formula for that
re-derives the sigmoid from ``exp`` with a threshold mask in about ten full-size operations;
here the backward is a Function whose own backward is the closed form

    d/dg [g s(z)] = s(z),    d/dz [g s(z)] = g beta s(z) (1 - s(z)),    s(z) = sigmoid(beta z)

(and, as in PyTorch, derivative 1 and curvature 0 where beta z > threshold). The values of the
forward and of the first derivative are PyTorch's own kernels, bit for bit; only the
second derivative is computed in another (mathematically equal) way.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable


class _Softplus(torch.autograd.Function):
    @staticmethod
    def forward(ctx, z: Tensor, beta: float, threshold: float) -> Tensor:
        ctx.save_for_backward(z)
        ctx.beta, ctx.threshold = beta, threshold
        return F.softplus(z, beta, threshold)

    @staticmethod
    def backward(ctx, grad: Tensor):
        (z,) = ctx.saved_tensors
        return _SoftplusBackward.apply(grad, z, ctx.beta, ctx.threshold), None, None


class _SoftplusBackward(torch.autograd.Function):
    """g -> g s(z) (PyTorch's softplus_backward kernel), with the closed-form backward above."""

    @staticmethod
    def forward(ctx, grad: Tensor, z: Tensor, beta: float, threshold: float) -> Tensor:
        ctx.save_for_backward(grad, z)
        ctx.beta, ctx.threshold = beta, threshold
        return torch.ops.aten.softplus_backward(grad, z, beta, threshold)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_grad: Tensor):
        grad, z = ctx.saved_tensors
        beta, threshold = ctx.beta, ctx.threshold
        scaled = z * beta
        # PyTorch's softplus is the identity where beta z > threshold: s = 1 there, and s (1 - s) = 0
        s = torch.sigmoid(scaled).masked_fill_(scaled > threshold, 1.0)
        out_grad = grad_grad * s if ctx.needs_input_grad[0] else None
        out_z = None
        if ctx.needs_input_grad[1]:
            # sigmoid_backward(a, s) = a (1 - s) s, one fused kernel
            out_z = torch.ops.aten.sigmoid_backward(grad_grad * grad * beta, s)
        return out_grad, out_z, None, None


def softplus_vjp(grad: Tensor, z: Tensor, beta: float = 1.0, threshold: float = 20.0) -> Tensor:
    """grad * softplus'(z): PyTorch's softplus_backward kernel, differentiable once more in closed form."""
    return _SoftplusBackward.apply(grad, z, beta, threshold)


class Softplus(nn.Module):
    """Drop-in ``nn.Softplus`` (same values and first derivative) with the explicit second derivative."""

    def __init__(self, beta: float = 1.0, threshold: float = 20.0) -> None:
        super().__init__()
        self.beta = beta
        self.threshold = threshold

    def forward(self, z: Tensor) -> Tensor:
        return _Softplus.apply(z, self.beta, self.threshold)

    def extra_repr(self) -> str:
        return f"beta={self.beta}, threshold={self.threshold}"
