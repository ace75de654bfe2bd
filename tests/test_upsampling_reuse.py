"""The NeuS field pass that reuses the up-sampler's SDF evaluations equals the host's sampler-then-field path."""

from __future__ import annotations

import pytest
import torch

from casa_plugin.experiments.stages import build_config, trainer_argv


@pytest.fixture(scope="module")
def harness(tiny_dataset, tmp_path_factory):
    from casa_plugin.ns.harness import Harness

    argv = trainer_argv("casa-monosdf", "cpu", tiny_dataset, tmp_path_factory.mktemp("reuse"), "t", "run",
                        ["--pipeline.datamanager.train-num-rays-per-batch", "64"])
    return Harness(build_config("casa-monosdf", argv), seed=0)


def _pass(model, ray_bundle, reuse: bool, seed: int):
    model.config.reuse_upsampling_sdf = reuse
    model.zero_grad(set_to_none=True)
    torch.manual_seed(seed)
    out = model.sample_and_forward_field(ray_bundle)
    f = out["field_outputs"]
    rgb = (out["weights"] * f[next(k for k in f if k.value == "rgb")]).sum(-2)
    normal = (out["weights"] * f[next(k for k in f if k.value == "normals")]).sum(-2)
    grad = f[next(k for k in f if k.value == "gradient")]
    loss = rgb.square().mean() + ((grad.norm(dim=-1) - 1) ** 2).mean() + normal.abs().mean()
    loss.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    values = {k.value: v.detach().clone() for k, v in f.items()}
    values["weights"] = out["weights"].detach().clone()
    values["starts"] = out["ray_samples"].frustums.starts.detach().clone()
    return values, grads


def test_reuse_is_the_hosts_pass(harness):
    model = harness.pipeline.model
    assert model._reuses_upsampling_sdf()
    ray_bundle, _ = harness.pipeline.datamanager.next_train(0)
    ray_bundle = model.collider(ray_bundle)  # nears and fars, as in get_outputs
    try:
        host, host_grads = _pass(model, ray_bundle, reuse=False, seed=3)
        ours, our_grads = _pass(model, ray_bundle, reuse=True, seed=3)
    finally:
        model.config.reuse_upsampling_sdf = True
    assert set(host) == set(ours)
    assert torch.equal(ours["starts"], host["starts"])  # the same samples (the same random draws)
    for key in host:
        a, b = ours[key], host[key]
        assert (a - b).abs().max() <= 1e-5 * max(b.abs().max(), 1e-6), key
    assert set(our_grads) == set(host_grads)
    for name in host_grads:
        a, b = our_grads[name], host_grads[name]
        assert (a - b).abs().max() <= 1e-4 * max(b.abs().max(), 1e-8), name
    # another seed gives other samples: the comparison can fail
    other, _ = _pass(model, ray_bundle, reuse=True, seed=4)
    assert not torch.equal(other["starts"], host["starts"])


@pytest.mark.parametrize("kw", [
    dict(use_grid_feature=True, grid_implementation="torch", num_layers=2, hidden_dim=32, geo_feat_dim=15,
         num_levels=4, log2_hashmap_size=10),  # the cpu recipe's shape
    dict(num_layers=8, hidden_dim=64, geo_feat_dim=15),  # the paper's: the skip connection at layer 4
])
def test_explicit_sdf_gradient_is_the_autograd_one(kw):
    from nerfstudio.field_components.spatial_distortions import SceneContraction

    from casa_plugin.ns.field import CasaSDFFieldConfig

    torch.manual_seed(0)
    field = CasaSDFFieldConfig(**kw).setup(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]), num_images=2,
                                           spatial_distortion=SceneContraction(order=float("inf")))
    with torch.no_grad():
        for p in field.parameters():
            p.add_(0.05 * torch.randn_like(p))
    x = torch.rand(500, 3, generator=torch.Generator().manual_seed(1)) * 1.8 - 0.9

    def loss_and_grads(hidden, grad):
        loss = ((grad.norm(dim=-1) - 1) ** 2).mean() + hidden.square().mean()
        field.zero_grad(set_to_none=True)
        loss.backward()
        return {n: p.grad.clone() for n, p in field.named_parameters() if p.grad is not None}

    leaf = x.clone().requires_grad_(True)
    host_hidden = field.forward_geonetwork(leaf)
    (host_grad,) = torch.autograd.grad(host_hidden[:, :1], leaf, torch.ones_like(host_hidden[:, :1]), create_graph=True)
    host = loss_and_grads(host_hidden, host_grad)
    hidden, grad = field.geometry_and_gradient(x)
    ours = loss_and_grads(hidden, grad)
    assert torch.equal(hidden, host_hidden.detach())
    assert (grad - host_grad).abs().max() <= 1e-5 * host_grad.abs().max()
    assert set(ours) == set(host)
    for name in host:
        assert (ours[name] - host[name]).abs().max() <= 1e-4 * max(host[name].abs().max(), 1e-8), name
