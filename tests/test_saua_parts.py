"""SAUA taken apart: the mass-preserving schedule (the annealing's redistribution over pixels at MonoSDF's prior
mass at every step) and the early-strength schedule (the annealing's strong start and time decay, with every pixel
at the dataset's mean U_total), by hand and in a casa-sdf training step."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from casa_plugin.core.saua import matched_lambda_base, prior_mass, prior_weight
from casa_plugin.ns.harness import seed_everything
from test_casa_sdf import harness


def test_mass_preserving_by_hand():
    u = torch.tensor([0.2, 0.7])
    a = [math.exp(-1.0 / 0.8), math.exp(-1.0 / 0.3)]  # tau 1, eta 1, eps 0
    expected = torch.tensor([2 * a[0] / sum(a), 2 * a[1] / sum(a)])
    w = prior_weight(u, 1.0, "mass-preserving", eta=1.0, eps=0.0)
    torch.testing.assert_close(w, expected)
    assert float(w[0]) == pytest.approx(1.778545, abs=1e-5)
    # tau = 0: every pixel 1, whatever lambda_base says (it cancels)
    torch.testing.assert_close(prior_weight(u, 0.0, "mass-preserving", lambda_base=7.0), torch.ones(2))


def test_mass_preserving_keeps_mean_one_and_stays_finite():
    torch.manual_seed(0)
    u = torch.rand(500)
    u[:50] = 1.0  # fully uncertain pixels: exp(-eta tau / eps) underflows to 0 in the annealing
    for tau in (0.0, 0.3, 1.0):
        w = prior_weight(u, tau, "mass-preserving")
        assert torch.isfinite(w).all()
        assert float(w.mean()) == pytest.approx(1.0, rel=1e-5)
        annealing = prior_weight(u, tau, "annealing", lambda_base=1.0)
        # the redistribution is the annealing's: the same ratios between pixels
        keep = annealing > 1e-30
        torch.testing.assert_close(w[keep] / w[keep][0], annealing[keep] / annealing[keep][0], rtol=1e-4, atol=0)
    all_uncertain = prior_weight(torch.ones(4), 1.0, "mass-preserving")
    torch.testing.assert_close(all_uncertain, torch.ones(4))
    assert prior_mass(u, "mass-preserving") == 1.0


def test_early_strength_by_hand():
    u = torch.tensor([0.0, 0.9])
    w = prior_weight(u, 1.0, "early-strength", lambda_base=1.0, eta=1.0, eps=0.0, mean_u_total=0.5)
    torch.testing.assert_close(w, torch.full((2,), math.exp(-2.0)))
    w0 = prior_weight(u, 0.0, "early-strength", lambda_base=3.0, mean_u_total=0.5)
    torch.testing.assert_close(w0, torch.full((2,), 3.0))
    # without the dataset's U_bar, the mean of the pixels given (here 0.45)
    torch.testing.assert_close(prior_weight(u, 1.0, "early-strength", eta=1.0, eps=0.0),
                               torch.full((2,), 0.1 * math.exp(-1.0 / 0.55)))


def test_early_strength_mass_and_matching():
    u = torch.linspace(0.0, 0.95, 20)
    mean_u = float(u.mean())
    taus = np.linspace(0.0, 1.0, 20001)
    numeric = np.trapz([float(prior_weight(u, float(t), "early-strength", lambda_base=1.5,
                                           mean_u_total=mean_u).mean()) for t in taus], taus)
    assert prior_mass(u, "early-strength", lambda_base=1.5) == pytest.approx(numeric, rel=1e-6)
    a = 1.0 - mean_u + 1e-3
    assert prior_mass(u, "early-strength", lambda_base=1.0) == pytest.approx((a / 4.0) * (1 - math.exp(-4.0 / a)))
    lam = matched_lambda_base(u, 1.0, schedule="early-strength")
    assert prior_mass(u, "early-strength", lambda_base=lam) == pytest.approx(1.0, rel=1e-9)


def test_eta_zero_is_refused_for_the_mass_preserving_schedule():
    from casa_plugin.ns.casa_sdf import SauaConfig
    from casa_plugin.ns.settings import SettingsError

    with pytest.raises(SettingsError, match="eta"):
        SauaConfig(schedule="mass-preserving", eta=0.0)


@pytest.mark.parametrize("schedule", ["mass-preserving", "early-strength"])
def test_a_training_step_weights_the_batch_as_the_schedule_says(tiny_with_caches, tmp_path, schedule):
    extra = ["--pipeline.model.saua.schedule", schedule, "--pipeline.model.caladt.lambda-h", "0.0"]
    full = harness("casa-sdf", tiny_with_caches, tmp_path, extra)
    model = full.pipeline.model
    maps = full.pipeline.datamanager.train_maps()
    u_all = torch.maximum(maps["u_sem"], maps["u_photo"])
    record = model.prior_mass_record
    assert record["prior_mass"] == pytest.approx(1.0, rel=1e-9)  # MonoSDF's mass
    assert record["mean_u_total"] == pytest.approx(float(u_all.double().mean()), rel=1e-9)
    seed_everything(3)
    _, batch = full.pipeline.datamanager.next_train(60)
    u_batch = torch.maximum(batch["u_sem"], batch["u_photo"])
    assert float(u_batch.std()) > 0.05
    model.field.set_progress(0.6)
    weights = model.prior_weights({}, batch)
    if schedule == "mass-preserving":
        assert float(weights.mean()) == pytest.approx(1.0, rel=1e-5)
        assert float(weights[u_batch.argmin()]) > float(weights[u_batch.argmax()])  # redistributed to certain pixels
    else:
        a = 1.0 - record["mean_u_total"] + 1e-3
        torch.testing.assert_close(weights, torch.full_like(weights, model.lambda_base * math.exp(-4.0 * 0.6 / a)))
        assert model.lambda_base == pytest.approx(matched_lambda_base(u_all, 1.0, schedule="early-strength"))
