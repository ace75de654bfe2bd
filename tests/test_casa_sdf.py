"""casa-sdf vs casa-monosdf: exact baseline recovery (outputs, losses, gradients, bit for bit),
strict checkpoint loading both ways, tau/gate plumbing, and that CALADT really changes things."""

from __future__ import annotations

import pytest
import torch

from casa_plugin.cli.train import build_config, trainer_argv
from casa_plugin.ns.harness import Harness, seed_everything

FLAGS = ["--pipeline.datamanager.train-num-rays-per-batch", "64", "--pipeline.model.num-samples", "16",
         "--pipeline.model.num-samples-importance", "16", "--max-num-iterations", "100"]


NO_SAUA = ["--pipeline.model.saua.schedule", "uniform"]  # static w = 1: needs no uncertainty caches


def harness(method, data, tmp_path, extra=()):
    if method == "casa-sdf" and "--pipeline.model.saua.schedule" not in extra:
        extra = NO_SAUA + list(extra)
    argv = trainer_argv(method, "cpu", data, tmp_path, "x", method, FLAGS + list(extra))
    return Harness(build_config(method, argv), seed=0)


def one_step(h, step, seed):
    """Forward + backward of one training step; returns outputs, loss dict and parameter gradients."""
    from nerfstudio.engine.callbacks import TrainingCallbackLocation

    for cb in h.callbacks:
        cb.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
    seed_everything(seed)
    h.optimizers.zero_grad_all()
    outputs, losses, _ = h.pipeline.get_train_loss_dict(step=step)
    sum(losses.values()).backward()
    grads = {k: p.grad.clone() for k, p in h.pipeline.model.named_parameters() if p.grad is not None}
    return outputs, {k: v.detach() for k, v in losses.items()}, grads


def assert_identical(a, b):
    outs_a, loss_a, grad_a = a
    outs_b, loss_b, grad_b = b
    assert loss_a.keys() == loss_b.keys()
    for k in loss_a:
        assert torch.equal(loss_a[k], loss_b[k]), k
    assert grad_a.keys() == grad_b.keys() and len(grad_a) > 10
    for k in grad_a:
        assert torch.equal(grad_a[k], grad_b[k]), k
    for k in ("rgb", "depth", "normal", "accumulation", "sharpness"):
        assert torch.equal(outs_a[k], outs_b[k]), k


HOST_FORMS = ["--pipeline.model.normal-loss", "l1-cos", "--pipeline.model.depth-loss", "scale-shift"]


@pytest.mark.parametrize("extra, loss_forms", [
    (["--pipeline.model.caladt.lambda-h", "0.0"], []),
    ([], []),
    (["--pipeline.model.caladt.lambda-h", "0.0"], HOST_FORMS),
])
def test_caladt_off_recovers_the_baseline_bit_for_bit(tiny_dataset, tmp_path, extra, loss_forms):
    """lambda_H = 0 (any tau), or the default lambda_H = 1 while the gate is closed (tau < tau_0);
    with the static (uniform) SAUA weight; with the paper's or the host's loss forms."""
    base = harness("casa-monosdf", tiny_dataset, tmp_path, loss_forms)
    full = harness("casa-sdf", tiny_dataset, tmp_path, extra + loss_forms)
    for step in (0, 5, 29):  # tau = step / 100 <= 0.3: gate closed
        assert_identical(one_step(base, step, seed=step), one_step(full, step, seed=step))
        assert full.pipeline.model.field.progress == pytest.approx(step / 100)


def test_caladt_on_changes_alpha_but_not_the_parameter_set(tiny_dataset, tmp_path):
    base = harness("casa-monosdf", tiny_dataset, tmp_path)
    full = harness("casa-sdf", tiny_dataset, tmp_path, ["--pipeline.model.caladt.band-m", "10.0"])
    a, b = one_step(base, 90, seed=1), one_step(full, 90, seed=1)  # tau = 0.9: gate open
    assert full.pipeline.model.field.gate == 1.0
    assert not torch.equal(a[1]["rgb_loss"], b[1]["rgb_loss"])
    psi = b[0]["sharpness"] / full.pipeline.model.field.deviation_network.get_variance()
    assert (psi > 1.0).any() and (psi <= 2.0 + 1e-5).all()


def test_checkpoints_load_strictly_both_ways(tiny_dataset, tmp_path):
    base = harness("casa-monosdf", tiny_dataset, tmp_path)
    full = harness("casa-sdf", tiny_dataset, tmp_path)
    base.step(0)
    full.pipeline.model.load_state_dict(base.pipeline.model.state_dict(), strict=True)
    base.pipeline.model.load_state_dict(full.pipeline.model.state_dict(), strict=True)
    assert set(base.pipeline.model.state_dict()) == set(full.pipeline.model.state_dict())


def test_saua_without_caches_is_a_clear_error_at_setup(tiny_dataset, tmp_path):
    with pytest.raises(RuntimeError, match="casa precompute"):
        harness("casa-sdf", tiny_dataset, tmp_path, ["--pipeline.model.saua.schedule", "annealing"])


def test_angmf_signal_without_caches_is_a_clear_error(tiny_dataset, tmp_path):
    full = harness("casa-sdf", tiny_dataset, tmp_path, ["--pipeline.model.caladt.signal", "angmf"])
    with pytest.raises(RuntimeError, match="casa precompute"):
        one_step(full, 95, seed=0)


@pytest.fixture(scope="module")
def tiny_with_caches(tiny_dataset, tmp_path_factory):
    """A copy of `tiny` with SAUA caches from the synthetic kappa (casa precompute)."""
    import shutil

    from casa_plugin.cli import main as casa_main

    root = tmp_path_factory.mktemp("saua") / "scene"
    shutil.copytree(tiny_dataset, root)
    assert casa_main(["precompute", "--data", str(root), "--kappa", "synthetic", "--source-views", "4"]) == 0
    return root


def test_saua_weights_are_eq_saua_of_the_cached_maps(tiny_with_caches, tmp_path):
    from casa_plugin.core.saua import prior_weight

    full = harness("casa-sdf", tiny_with_caches, tmp_path, ["--pipeline.model.saua.schedule", "annealing",
                                                            "--pipeline.model.caladt.lambda-h", "0.0"])
    model = full.pipeline.model
    seed_everything(3)
    _, batch = full.pipeline.datamanager.next_train(50)
    assert batch["u_sem"].shape == (64,) and batch["u_photo"].shape == (64,)
    u_total = torch.maximum(batch["u_sem"], batch["u_photo"])
    model.field.set_progress(0.5)
    weights = model.prior_weights({}, batch)
    expected = 0.1 * torch.exp(-4.0 * 0.5 / (1.0 - u_total + 1e-3))
    assert torch.allclose(weights, expected)
    assert torch.equal(weights, prior_weight(u_total, 0.5, "annealing"))
    # the weighted loss is mean_r w(r) L(r) x lambda
    outputs, losses, _ = one_step(full, 50, seed=3)
    assert losses["normal_loss"] > 0 and torch.isfinite(torch.stack(list(losses.values()))).all()


def test_uniform_schedule_with_caches_is_still_the_baseline(tiny_with_caches, tmp_path):
    base = harness("casa-monosdf", tiny_with_caches, tmp_path)
    full = harness("casa-sdf", tiny_with_caches, tmp_path, ["--pipeline.model.saua.schedule", "uniform",
                                                            "--pipeline.model.caladt.lambda-h", "0.0"])
    assert_identical(one_step(base, 3, seed=3), one_step(full, 3, seed=3))


def test_angmf_signal_uses_u_sem(tiny_with_caches, tmp_path):
    full = harness("casa-sdf", tiny_with_caches, tmp_path, ["--pipeline.model.caladt.signal", "angmf",
                                                            "--pipeline.model.caladt.band-m", "10.0"])
    outputs, losses, _ = one_step(full, 95, seed=0)
    psi = outputs["sharpness"] / full.pipeline.model.field.deviation_network.get_variance()
    assert (psi > 1.0).any() and torch.isfinite(losses["rgb_loss"])


def test_lambda_base_matched_equates_the_baselines_prior_mass(tiny_with_caches, tmp_path):
    import json

    from casa_plugin.core.saua import matched_lambda_base, prior_mass

    full = harness("casa-sdf", tiny_with_caches, tmp_path, ["--pipeline.model.saua.schedule", "annealing",
                                                            "--pipeline.model.saua.lambda-base", "matched",
                                                            "--pipeline.model.caladt.lambda-h", "0.0"])
    model = full.pipeline.model
    maps = full.pipeline.datamanager.train_maps()
    n_train = len(full.pipeline.datamanager.train_dataparser_outputs.image_filenames)
    assert maps["u_sem"].shape[0] == n_train
    u_total = torch.maximum(maps["u_sem"], maps["u_photo"])
    baseline = prior_mass(u_total, "static-threshold")
    assert 0 < baseline <= 1
    assert model.lambda_base == pytest.approx(matched_lambda_base(u_total, baseline), rel=1e-12)
    assert model.lambda_base > 0.1
    record = model.prior_mass_record
    assert record["prior_mass"] == pytest.approx(baseline, rel=1e-9)
    assert record["relative_to_baseline"] == pytest.approx(1.0, rel=1e-9)
    assert record["lambda_base_mode"] == "matched"
    # the weights use the resolved lambda_base
    seed_everything(3)
    _, batch = full.pipeline.datamanager.next_train(50)
    model.field.set_progress(0.0)
    assert torch.allclose(model.prior_weights({}, batch), torch.full((64,), model.lambda_base))
    # written beside the run's config when there is a run folder
    model.run_dir = tmp_path / "run"
    model.setup_prior_mass(full.pipeline.datamanager)
    on_disk = json.loads((tmp_path / "run" / "saua_mass.json").read_text())
    assert on_disk["lambda_base"] == pytest.approx(model.lambda_base)
    # the paper's lambda_base: about 2 % of the baseline's mass on these maps (much less than 1)
    paper = harness("casa-sdf", tiny_with_caches, tmp_path, ["--pipeline.model.saua.schedule", "annealing",
                                                             "--pipeline.model.caladt.lambda-h", "0.0"])
    assert paper.pipeline.model.prior_mass_record["relative_to_baseline"] < 0.1


def test_constant_signal_is_a_global_sharpness_gain(tiny_dataset, tmp_path):
    full = harness("casa-sdf", tiny_dataset, tmp_path, ["--pipeline.model.caladt.signal", "constant",
                                                        "--pipeline.model.caladt.xi-constant", "0.5"])
    outputs, _, _ = one_step(full, 95, seed=0)  # gate open
    field = full.pipeline.model.field
    psi = outputs["sharpness"] / field.deviation_network.get_variance()
    # every sample (near the surface or not): 1 + g lambda_H c^alpha_H = 1 + 1 * 1 * 0.5^2
    assert torch.allclose(psi, torch.full_like(psi, 1.25), rtol=1e-5)


def test_curvature_run_logs_its_mean_near_surface_xi(tiny_dataset, tmp_path):
    full = harness("casa-sdf", tiny_dataset, tmp_path, ["--pipeline.model.caladt.band-m", "10.0"])
    field = full.pipeline.model.field
    one_step(full, 10, seed=0)  # gate closed: nothing accumulated
    assert field.xi_statistics() == {"xi_mean": None, "near_surface_samples": 0}
    outputs, _, _ = one_step(full, 95, seed=0)
    stats = field.xi_statistics()
    assert stats["near_surface_samples"] > 0 and 0.0 < stats["xi_mean"] < 1.0
    # consistent with the rendered modulation: Psi = 1 + xi^2 per sample, so mean xi^2 <= mean xi
    psi = outputs["sharpness"] / field.deviation_network.get_variance()
    assert float((psi - 1).mean()) <= stats["xi_mean"] + 1e-6
