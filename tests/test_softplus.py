"""Softplus with the explicit second derivative (casa_plugin.core.softplus) against torch.nn.Softplus."""

from __future__ import annotations

import torch

from casa_plugin.core.softplus import Softplus


def _eikonal_step(act, x, weights):
    """Values, input gradient (create_graph) and the parameters' gradients of a loss on both."""
    x = x.clone().requires_grad_(True)
    w1, w2 = weights
    out = act(x @ w1) @ w2
    (grad_x,) = torch.autograd.grad(out.sum(), x, create_graph=True)
    loss = ((grad_x.norm(dim=-1) - 1) ** 2).mean() + out.square().mean()
    w1.grad = w2.grad = None
    loss.backward()
    return out.detach(), grad_x.detach(), w1.grad.clone(), w2.grad.clone()


def test_values_and_first_derivative_are_torchs_bit_for_bit_and_the_second_agrees():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2000, 8, generator=gen) * 0.1
    weights = (torch.randn(8, 64, generator=gen).requires_grad_(True), torch.randn(64, 1, generator=gen).requires_grad_(True))
    ref = _eikonal_step(torch.nn.Softplus(beta=100), x, weights)
    new = _eikonal_step(Softplus(beta=100), x, weights)
    assert torch.equal(new[0], ref[0]) and torch.equal(new[1], ref[1])
    for a, b in zip(new[2:], ref[2:]):
        assert (a - b).abs().max() <= 1e-5 * b.abs().max()
    # the linear region (beta z > threshold) is exercised
    assert ((x @ weights[0]) * 100 > 20).any()


def test_gradcheck_and_gradgradcheck_on_both_sides_of_the_threshold():
    z = torch.linspace(-0.3, 0.3, 41, dtype=torch.float64).view(-1, 1).repeat(1, 2)
    z = z[(z * 100 - 20).abs().amax(dim=1) > 1e-3].requires_grad_(True)  # not on the kink itself
    act = Softplus(beta=100)
    assert torch.autograd.gradcheck(act, (z,))
    assert torch.autograd.gradgradcheck(act, (z,))
    # the second derivative is that of torch's softplus
    (g_ours,) = torch.autograd.grad(act(z).sum(), z, create_graph=True)
    (h_ours,) = torch.autograd.grad(g_ours.sum(), z)
    ref = torch.nn.Softplus(beta=100)
    (g_ref,) = torch.autograd.grad(ref(z).sum(), z, create_graph=True)
    (h_ref,) = torch.autograd.grad(g_ref.sum(), z)
    assert torch.allclose(h_ours, h_ref, rtol=1e-10, atol=1e-10)
    assert (h_ref.abs() > 1).any() and (h_ref == 0).any()
