"""SAUA math (casa_plugin.core.saua) against hand-computed values and the paper's regimes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from casa_plugin.core.saua import (
    SCHEDULES,
    fuse_uncertainty,
    kappa_0_median,
    matched_lambda_base,
    prior_mass,
    prior_weight,
    u_sem_from_kappa,
)


def test_u_sem_hand_values():
    u = u_sem_from_kappa(torch.tensor([0.0, 10.0, 30.0]), 10.0)
    assert torch.allclose(u, torch.tensor([1.0, math.exp(-1), math.exp(-3)]))
    # int input becomes float; shape kept
    assert u_sem_from_kappa(torch.tensor([[5]]), 5.0).dtype == torch.float32
    assert u_sem_from_kappa(torch.zeros(2, 3), 1.0).shape == (2, 3)
    # larger kappa (more confident) -> lower uncertainty
    k = torch.linspace(0.0, 100.0, 50)
    assert torch.all(torch.diff(u_sem_from_kappa(k, 7.0)) < 0)
    with pytest.raises(ValueError):
        u_sem_from_kappa(k, 0.0)


def test_kappa_0_is_exact_median_over_all_pixels():
    assert kappa_0_median([np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([[100.0]])]) == 3.0
    # even count: mean of the two middle values, independent of the image order
    maps = [torch.tensor([[4.0, 1.0]]), torch.tensor([[3.0, 2.0, 10.0, 0.5]])]
    assert kappa_0_median(maps) == 2.5 == kappa_0_median(maps[::-1])
    rng = np.random.default_rng(0)
    big = [rng.lognormal(2.0, 1.0, (37, 41)).astype(np.float32) for _ in range(5)]
    assert kappa_0_median(big) == pytest.approx(float(np.median(np.concatenate([b.ravel() for b in big]))), rel=1e-6)
    with pytest.raises(ValueError):
        kappa_0_median([np.array([1.0, np.nan])])
    with pytest.raises(ValueError):
        kappa_0_median([])


def test_fusion_sources():
    s, p = torch.tensor([0.2, 0.9]), torch.tensor([0.5, 0.1])
    assert torch.equal(fuse_uncertainty(s, p, "both"), torch.tensor([0.5, 0.9]))
    assert torch.equal(fuse_uncertainty(s, p, "sem"), s)
    assert torch.equal(fuse_uncertainty(s, None, "sem"), s)
    assert torch.equal(fuse_uncertainty(None, p, "photo"), p)
    with pytest.raises(ValueError):
        fuse_uncertainty(s, None, "both")
    with pytest.raises(ValueError):
        fuse_uncertainty(s, p, "mean")


def test_schedules_hand_values():
    u = torch.tensor([0.2, 0.7])
    assert torch.equal(prior_weight(u, 0.3, "uniform"), torch.ones(2))
    assert torch.equal(prior_weight(u, 0.3, "static-threshold"), torch.tensor([1.0, 0.0]))
    assert torch.equal(prior_weight(u, 0.3, "static-threshold", threshold=0.8), torch.ones(2))
    assert torch.allclose(prior_weight(u, 0.3, "inverse-uncertainty"), torch.tensor([0.8, 0.3]))
    # Eq. saua, defaults lambda_base 0.1, eta 4, eps 1e-3, tau 0.5
    w = prior_weight(torch.tensor([0.0, 0.5, 1.0]), 0.5, "annealing")
    expected = [0.1 * math.exp(-2.0 / 1.001), 0.1 * math.exp(-2.0 / 0.501), 0.0]
    assert torch.allclose(w, torch.tensor(expected), atol=1e-9)
    assert w[0].item() == pytest.approx(0.013560, abs=1e-6)
    # custom constants
    w = prior_weight(torch.tensor([0.25]), 1.0, "annealing", lambda_base=2.0, eta=1.5, eps=0.0)
    assert w.item() == pytest.approx(2.0 * math.exp(-1.5 / 0.75))


def test_static_schedules_ignore_time():
    u = torch.rand(100)
    for schedule in ("uniform", "static-threshold", "inverse-uncertainty"):
        assert torch.equal(prior_weight(u, 0.0, schedule), prior_weight(u, 1.0, schedule))
    assert set(prior_weight(u, 0.5, "static-threshold").unique().tolist()) <= {0.0, 1.0}


def test_annealing_regimes_of_the_paper():
    taus = torch.linspace(0.0, 1.0, 101)
    confident = prior_weight(torch.full_like(taus, 0.0), taus, "annealing")
    uncertain = prior_weight(torch.full_like(taus, 0.99), taus, "annealing")
    # same start: lambda_base for every pixel at tau = 0
    assert confident[0].item() == pytest.approx(0.1) and uncertain[0].item() == pytest.approx(0.1)
    # both decay monotonically
    assert torch.all(torch.diff(confident) < 0) and torch.all(torch.diff(uncertain) <= 0)
    # Regime I (U -> 0): gentle decay, still ~e^-4 of the start at the end
    assert confident[-1].item() == pytest.approx(0.1 * math.exp(-4.0 / 1.001), rel=1e-5)
    assert confident[50].item() > 0.1 * 0.1
    # Regime II (U -> 1): vanishes early (below 1% of the start after 2% of training)
    assert uncertain[2].item() < 1e-3
    # at every tau > 0 the uncertain pixel has the smaller weight; ordering by U is monotone
    assert torch.all(uncertain[1:] < confident[1:])
    us = torch.linspace(0, 1, 11)
    assert torch.all(torch.diff(prior_weight(us, 0.3, "annealing")) < 0)


def test_shapes_dtypes_and_bad_arguments():
    u = torch.rand(4, 5, dtype=torch.float64)
    for schedule in SCHEDULES:
        w = prior_weight(u, 0.5, schedule)
        assert w.shape == u.shape and w.dtype == torch.float64
    assert prior_weight(torch.tensor([0, 1]), 0.5, "inverse-uncertainty").dtype == torch.float32
    # tau as a tensor broadcasts (per-ray progress)
    assert prior_weight(torch.zeros(3, 1), torch.tensor([0.0, 1.0]), "annealing").shape == (3, 2)
    with pytest.raises(ValueError):
        prior_weight(u, 1.5, "annealing")
    with pytest.raises(ValueError):
        prior_weight(u, 0.5, "cosine")


def test_prior_mass_hand_values():
    u = torch.tensor([0.0, 1.0])
    # annealing: lambda_base (a / eta)(1 - e^(-eta / a)), a = 1 - U + eps
    per_pixel = [0.1 * 1.001 / 4 * (1 - math.exp(-4 / 1.001)), 0.1 * 0.001 / 4 * (1 - math.exp(-4000))]
    assert prior_mass(u, "annealing") == pytest.approx(sum(per_pixel) / 2, rel=1e-12)
    assert prior_mass(torch.zeros(3), "annealing") == pytest.approx(0.024564816, rel=1e-8)
    assert prior_mass(torch.zeros(3), "annealing", eta=0.0) == pytest.approx(0.1)
    uu = np.array([0.2, 0.7, 0.4, 0.9])
    assert prior_mass(uu, "uniform") == 1.0
    assert prior_mass(uu, "static-threshold") == 0.5
    assert prior_mass(uu, "static-threshold", threshold=0.8) == 0.75
    assert prior_mass(uu, "inverse-uncertainty") == pytest.approx(0.45)
    with pytest.raises(ValueError):
        prior_mass(torch.zeros(0))


@pytest.mark.parametrize("schedule", SCHEDULES)
def test_prior_mass_equals_the_time_average_of_prior_weight(schedule):
    """The closed form equals a fine numerical average of w_prior over tau (midpoint rule)."""
    u = torch.linspace(0.0, 1.0, 21, dtype=torch.float64)
    taus = (torch.arange(20000, dtype=torch.float64) + 0.5) / 20000
    numeric = torch.stack([prior_weight(u, float(t), schedule, lambda_base=0.3) for t in taus]).mean()
    assert prior_mass(u, schedule, lambda_base=0.3) == pytest.approx(float(numeric), rel=1e-6, abs=1e-12)


def test_matched_lambda_base_reaches_the_target_mass():
    assert matched_lambda_base(torch.zeros(4), 0.5) == pytest.approx(0.5 / (1.001 / 4 * (1 - math.exp(-4 / 1.001))))
    rng = np.random.default_rng(1)
    u = torch.from_numpy(rng.uniform(0, 1, 1000))
    target = prior_mass(u, "static-threshold")
    lam = matched_lambda_base(u, target)
    assert prior_mass(u, "annealing", lambda_base=lam) == pytest.approx(target, rel=1e-12)
    assert lam > 0.1  # the paper's lambda_base gives far less mass than the static baseline
    with pytest.raises(ValueError):
        matched_lambda_base(u, -1.0)
