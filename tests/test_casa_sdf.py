"""casa-sdf vs casa-monosdf: exact baseline recovery (outputs, losses, gradients, bit for bit),
strict checkpoint loading both ways, tau/gate plumbing, and that CALADT really changes things."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from casa_plugin.cli.train import build_config, trainer_argv
from casa_plugin.ns.harness import Harness, seed_everything

FLAGS = ["--pipeline.datamanager.train-num-rays-per-batch", "64", "--pipeline.model.num-samples", "16",
         "--pipeline.model.num-samples-importance", "16", "--max-num-iterations", "100"]


NO_SAUA = ["--pipeline.model.saua.schedule", "uniform"]  # static w = 1: needs no uncertainty caches
#: CASA_TEST_DEVICE=cuda runs these tests on a GPU (bench/gpu_check.py)
DEVICE = os.environ.get("CASA_TEST_DEVICE", "cpu")


def harness(method, data, tmp_path, extra=()):
    if method == "casa-sdf" and "--pipeline.model.saua.schedule" not in extra:
        extra = NO_SAUA + list(extra)
    argv = trainer_argv(method, "cpu", data, tmp_path, "x", method,
                        FLAGS + ["--machine.device-type", DEVICE.split(":")[0]] + list(extra))
    return Harness(build_config(method, argv), device=DEVICE, seed=0)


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


# the cpu recipe (what the harness starts from) uses the host's forms; the paper's must be set explicitly
HOST_FORMS = ["--pipeline.model.normal-loss", "l1-cos", "--pipeline.model.depth-loss", "scale-shift"]
PAPER_FORMS = ["--pipeline.model.normal-loss", "cosine", "--pipeline.model.depth-loss", "median-l1"]


@pytest.mark.parametrize("extra, loss_forms", [
    (["--pipeline.model.caladt.lambda-h", "0.0"], PAPER_FORMS),
    ([], PAPER_FORMS),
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


def test_saua_weights_are_eq_saua_of_the_cached_maps(tiny_with_caches, tmp_path):
    from casa_plugin.core.saua import prior_weight

    full = harness("casa-sdf", tiny_with_caches, tmp_path, ["--pipeline.model.saua.schedule", "annealing",
                                                            "--pipeline.model.saua.lambda-base", "0.1",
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


def _same_run_pairs():
    from casa_plugin.experiments.ablation_tables import TABLES, load_table

    pairs = {}
    for name in TABLES:
        for row in load_table(name)["rows"]:
            if row.get("same_run_as"):
                pairs[f"{name}: {row['name']}"] = (row["declared_method"], row["declared_argv"], row["method"],
                                                   row["argv"])
    return pairs


@pytest.mark.parametrize("pair", sorted(_same_run_pairs()))
def test_rows_that_share_a_run_are_one_experiment_bit_for_bit(tiny_with_caches, tmp_path, pair):
    """Every ``same_run_as`` row of the tables trains what its target row trains, with the gate open."""
    declared_method, declared_argv, method, argv = _same_run_pairs()[pair]
    declared = harness(declared_method, tiny_with_caches, tmp_path / "a", list(declared_argv))
    target = harness(method, tiny_with_caches, tmp_path / "b", list(argv))
    for step in (10, 80):  # tau 0.1 (gate closed) and 0.8 (open)
        assert_identical(one_step(target, step, seed=step), one_step(declared, step, seed=step))


def test_uniform_schedule_with_caches_is_still_the_baseline(tiny_with_caches, tmp_path):
    base = harness("casa-monosdf", tiny_with_caches, tmp_path)
    full = harness("casa-sdf", tiny_with_caches, tmp_path, ["--pipeline.model.saua.schedule", "uniform",
                                                            "--pipeline.model.caladt.lambda-h", "0.0"])
    assert_identical(one_step(base, 3, seed=3), one_step(full, 3, seed=3))


def test_angmf_signal_uses_u_sem(tiny_with_caches, tmp_path):
    """signal 'angmf': xi = the ray pixel's U_sem at every near-surface sample (band 10 m: all of them), so with the
    gate open the rendered Psi_H of each ray is 1 + U_sem^alpha of its pixel, read here from the cache's files."""
    import numpy as np

    full = harness("casa-sdf", tiny_with_caches, tmp_path, ["--pipeline.model.caladt.signal", "angmf",
                                                            "--pipeline.model.caladt.band-m", "10.0"])
    model, datamanager = full.pipeline.model, full.pipeline.datamanager
    model.update_to_step(95)  # tau 0.95: the gate is open
    assert model.field.gate == 1.0
    seed_everything(0)
    ray_bundle, batch = datamanager.next_train(95)
    outputs = model(ray_bundle)
    names = datamanager.train_dataparser_outputs.image_filenames
    files = {i: np.load(tiny_with_caches / "casa_uncertainty" / f"{Path(names[i]).stem}_u_sem.npy")
             for i in set(batch["indices"][:, 0].tolist())}
    u_sem = torch.tensor([float(files[int(c)][int(y), int(x)]) for c, y, x in batch["indices"].tolist()])
    weights_total = outputs["accumulation"].reshape(-1)
    seen = weights_total > 1e-3  # rays that hit something (the rendered Psi is a weighted mean along the ray)
    assert int(seen.sum()) > 20 and float(u_sem.std()) > 0.05
    torch.testing.assert_close(outputs["psi"].reshape(-1)[seen], (1.0 + u_sem**2)[seen], rtol=1e-4, atol=1e-4)


def test_the_default_trains_the_annealing_at_monosdfs_prior_mass(tiny_with_caches, tmp_path):
    """Plain casa-sdf: the paper's annealing with lambda_base matched to the uniform schedule (MonoSDF, M = 1), not
    the paper's 0.1 under the mean reduction (a few per cent of MonoSDF's mass)."""
    from casa_plugin.core.saua import prior_mass
    from casa_plugin.ns.casa_sdf import prior_weighting

    full = harness("casa-sdf", tiny_with_caches, tmp_path, ["--pipeline.model.saua.schedule", "annealing"])  # default
    model = full.pipeline.model
    assert (model.config.saua.schedule, model.config.saua.lambda_base, model.config.saua.matched_to) == (
        "annealing", "matched", "uniform")
    assert model.prior_mass_record["prior_mass"] == pytest.approx(1.0, rel=1e-9)
    maps = full.pipeline.datamanager.train_maps()
    u_total = torch.maximum(maps["u_sem"], maps["u_photo"])
    assert prior_mass(u_total, "annealing", lambda_base=0.1) < 0.1  # what the paper's 0.1 would have been
    assert prior_weighting(model.config) == (
        "SAUA: annealing prior weights, lambda-base matched to the uniform schedule's prior mass (MonoSDF's: the "
        "default); the study's recommendation where MonoSDF's mesh is already complete: CALADT on uniform priors "
        "(--pipeline.model.saua.schedule uniform --pipeline.model.caladt.lambda-h 1.0)")


def test_lambda_base_matched_equates_the_baselines_prior_mass(tiny_with_caches, tmp_path):
    import json

    from casa_plugin.core.saua import matched_lambda_base, prior_mass

    full = harness("casa-sdf", tiny_with_caches, tmp_path, ["--pipeline.model.saua.schedule", "annealing",
                                                            "--pipeline.model.saua.lambda-base", "matched",
                                                            "--pipeline.model.saua.matched-to", "static-threshold",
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
    assert torch.allclose(model.prior_weights({}, batch).cpu(), torch.full((64,), model.lambda_base))
    # the model's records, which the trainer writes beside the run's config (casa_plugin.ns.trainer)
    model.setup_saua(full.pipeline.datamanager)
    records = model.run_records()
    assert list(records) == ["saua_mass.json"] and records["saua_mass.json"] is model.prior_mass_record
    assert json.loads(json.dumps(records["saua_mass.json"]))["lambda_base"] == pytest.approx(model.lambda_base)
    assert list(model.run_records(step=7)) == ["caladt_xi.json"]  # after a step: what changes, not the mass again
    # the paper's lambda_base: about 2 % of the baseline's mass on these maps (much less than 1)
    paper = harness("casa-sdf", tiny_with_caches, tmp_path, ["--pipeline.model.saua.schedule", "annealing",
                                                             "--pipeline.model.saua.lambda-base", "0.1",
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


@pytest.mark.slow
def test_angmf_signal_renders_eval_images_after_the_gate_opens(tiny_with_caches, tmp_path):
    """The gate opens at tau = 0; nerfstudio renders an eval image at step 10 (the camera carries its
    U_sem map), and `casa report sharpness` (mesh vertices: no pixel, xi = 0 with a warning) works."""
    import json

    from nerfstudio.scripts.train import main as ns_train_main

    from casa_plugin.cli import main as casa_main

    argv = trainer_argv("casa-sdf", "cpu", tiny_with_caches, tmp_path / "out", "tiny", "angmf",
                        FLAGS[:6] + ["--max-num-iterations", "12", "--steps-per-save", "12",
                                     "--steps-per-eval-image", "10", "--steps-per-eval-batch", "100",
                                     "--steps-per-eval-all-images", "1000",
                                     "--pipeline.model.eval-num-rays-per-chunk", "4096",
                                     "--pipeline.model.saua.schedule", "static-threshold",
                                     "--pipeline.model.caladt.signal", "angmf", "--pipeline.model.caladt.band-m", "10.0",
                                     "--pipeline.model.caladt.tau-0", "0.0", "--pipeline.model.caladt.tau-1", "0.01"])
    config = build_config("casa-sdf", argv)
    ns_train_main(config)
    config_path = config.get_base_dir() / "config.yml"
    assert sorted(p.name for p in (config.get_base_dir() / "nerfstudio_models").glob("*.ckpt"))

    # the camera render of an eval image uses the image's U_sem (not the xi = 0 fallback)
    from casa_plugin.ns.run_reader import load_run

    run = load_run(config_path, device="cpu")
    model = run.pipeline.model
    model.field.set_progress(1.0)
    camera = run.pipeline.datamanager.eval_dataset.cameras[0:1]
    h, w = int(camera.height), int(camera.width)
    from casa_plugin.ns.uncertainty_datamanager import attach_camera_maps

    attach_camera_maps(camera, {"u_sem": torch.full((h, w), 0.8), "u_photo": torch.full((h, w), 0.2)})
    with_map = model.get_outputs_for_camera(camera)
    import copy

    novel = copy.deepcopy(run.pipeline.datamanager.eval_dataset.cameras[0:1])
    novel.camera_to_worlds[..., 0, 3] += 0.05  # not a training camera: no map (the cache is loaded for renders)
    without = model.get_outputs_for_camera(novel)
    inv_s = float(model.field.deviation_network.get_variance())
    assert float(with_map["sharpness"].max()) > inv_s * 1.5  # Psi = 1 + 0.8^2 near the surface
    assert float(without["sharpness"].max()) <= inv_s * (1 + 1e-4)  # no map: xi = 0, the global sharpness
    # the scalar outputs come coloured over fixed ranges too, the same for every view (the viewer shows them as is)
    from nerfstudio.utils.colormaps import ColormapOptions, apply_colormap

    ranges = model.scalar_ranges()
    assert ranges["xi"] == (0.0, 1.0) and ranges["psi"] == (1.0, 2.0)
    assert ranges["sharpness"] == pytest.approx((inv_s, 2 * inv_s))
    for outputs in (with_map, without):
        assert outputs["xi_fixed"].shape == (h, w, 3) and outputs["psi_fixed"].shape == (h, w, 3)
        turbo = apply_colormap(((outputs["sharpness"] - inv_s) / inv_s).clamp(0, 1),
                               ColormapOptions(colormap="turbo", normalize=False))
        torch.testing.assert_close(outputs["sharpness_fixed"], turbo)
    assert "prior_weight_fixed" not in without  # no map, no prior weight
    # a novel view's global sharpness is the bottom of the range, not stretched to the colormap's top
    torch.testing.assert_close(without["psi_fixed"][0, 0], apply_colormap(torch.zeros(1),
                                                                           ColormapOptions(colormap="turbo")))

    out = tmp_path / "sharpness.png"
    assert casa_main(["report", "sharpness", "--load-config", str(config_path), "--resolution", "32",
                      "--output", str(out)]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["num_vertices"] > 0


@pytest.fixture()
def deterministic():
    """torch's deterministic algorithms for the test: with more than one thread, the CPU scatter-add in the
    backward of the pure-torch hash grid's gather (index_put_ with accumulate) adds in a thread-dependent
    order, so two identical models drift apart in the last bits whatever their code; this makes it ordered."""
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    yield
    torch.use_deterministic_algorithms(before)


@pytest.mark.parametrize("loss_forms", [PAPER_FORMS, HOST_FORMS], ids=["paper-forms", "host-forms"])
def test_lambda_h_zero_trains_the_baseline_bit_for_bit(tiny_dataset, tmp_path, loss_forms, deterministic):
    """24 optimiser steps of casa-monosdf and of casa-sdf (lambda_H = 0, static w = 1) from the same seed,
    through the whole gate ramp (tau = step / 24 passes tau_1 = 0.6): every parameter is bit-identical
    (with deterministic algorithms: see the fixture)."""
    steps = ["--max-num-iterations", "24", "--optimizers.fields.scheduler.max-steps", "24"]
    base = harness("casa-monosdf", tiny_dataset, tmp_path, loss_forms + steps)
    full = harness("casa-sdf", tiny_dataset, tmp_path, loss_forms + steps + ["--pipeline.model.caladt.lambda-h", "0.0"])
    assert base.config.pipeline.model.normal_loss == loss_forms[1]  # the forms under test are really in use
    assert full.config.pipeline.model.depth_loss == loss_forms[3]
    for step in range(24):
        seed_everything(step)
        loss_base = base.step(step)
        seed_everything(step)
        loss_full = full.step(step)
        assert loss_base.loss_dict == loss_full.loss_dict, step
    assert full.pipeline.model.field.gate == 1.0  # tau = 23/24 > tau_1: the gate is fully open
    params_base = dict(base.pipeline.model.named_parameters())
    params_full = dict(full.pipeline.model.named_parameters())
    assert params_base.keys() == params_full.keys() and len(params_base) > 10
    for name, value in params_base.items():
        assert torch.equal(value, params_full[name]), name
    # and the run really moved the parameters (the comparison is not between two initial states)
    fresh = harness("casa-monosdf", tiny_dataset, tmp_path, loss_forms + steps)
    assert any(not torch.equal(p, params_base[n]) for n, p in fresh.pipeline.model.named_parameters())


@pytest.mark.parametrize("schedule, reduction", [("static-threshold", "mean"), ("inverse-uncertainty", "mean"),
                                                 ("annealing", "sum"), ("inverse-uncertainty", "sum")])
def test_schedules_against_a_hand_written_loss(tiny_with_caches, tmp_path, schedule, reduction):
    """loss = lambda_n R_r(w L_n) + lambda_d R_r(w L_d) on a fixed batch, R_r the mean over the batch's rays or
    the paper's sum, with w, L_n = |1 - n.N| and L_d = |s D_hat - D| (s = median(D) / median(D_hat) over the
    batch's one image) written out here."""
    full = harness("casa-sdf", tiny_with_caches, tmp_path, PAPER_FORMS + [
        "--pipeline.model.saua.schedule", schedule, "--pipeline.model.caladt.lambda-h", "0.0",
        "--pipeline.model.saua.reduction", reduction, "--pipeline.model.saua.lambda-base", "0.1",
        "--pipeline.model.mono-normal-loss-mult", "0.7", "--pipeline.model.mono-depth-loss-mult", "0.3"])
    model = full.pipeline.model
    model.update_to_step(40)
    seed_everything(5)
    ray_bundle, batch = full.pipeline.datamanager.next_train(40)
    outputs = model(ray_bundle)
    losses = model.get_loss_dict(outputs, batch)

    u = torch.maximum(batch["u_sem"], batch["u_photo"])
    tau = 40 / 100  # step 40 of the harness's 100
    w = {"static-threshold": (u < 0.5).float(), "inverse-uncertainty": 1.0 - u,
         "annealing": 0.1 * torch.exp(-4.0 * tau / (1.0 - u + 1e-3))}[schedule]
    reduce = torch.sum if reduction == "sum" else torch.mean
    n = torch.nn.functional.normalize(outputs["normal"], dim=-1)
    n_hat = torch.nn.functional.normalize(batch["normal"], dim=-1)
    l_n = (1.0 - (n * n_hat).sum(-1)).abs()
    assert batch["indices"][:, 0].unique().numel() == 1  # one image per batch (the paper's median scaling)
    d, d_hat = outputs["depth"].reshape(-1), batch["depth"].reshape(-1)
    s = d.detach().median() / d_hat.median()
    l_d = (s * d_hat - d).abs()
    assert torch.allclose(losses["normal_loss"], 0.7 * reduce(w * l_n), rtol=1e-6, atol=0)
    assert torch.allclose(losses["depth_loss"], 0.3 * reduce(w * l_d), rtol=1e-6, atol=0)
    assert 0 < float(w.mean()) < 1  # the weights are not trivially 0 or 1 here
    if reduction == "sum":  # 64 rays: the sum is 64 x the mean, and M is reported in per-ray-mean units
        assert torch.allclose(losses["normal_loss"], 64 * 0.7 * (w * l_n).mean(), rtol=1e-5, atol=0)
        record = model.prior_mass_record
        from casa_plugin.core.saua import prior_mass

        u_all = torch.maximum(*(full.pipeline.datamanager.train_maps()[k] for k in ("u_sem", "u_photo")))
        assert record["prior_mass"] == pytest.approx(64 * prior_mass(u_all, schedule), rel=1e-9)
        assert (record["reduction"], record["rays_per_batch"]) == ("sum", 64)


def test_lambda_base_matched_to_monosdf_gives_the_uniform_mass(tiny_with_caches, tmp_path):
    """matched-to uniform: the annealing's time-averaged mass equals MonoSDF's (w = 1: M = 1), under the mean and,
    in per-ray-mean units, under the sum (lambda_base then 1/64 of the mean's)."""
    lambdas = {}
    for reduction in ("mean", "sum"):
        full = harness("casa-sdf", tiny_with_caches, tmp_path, [
            "--pipeline.model.saua.schedule", "annealing", "--pipeline.model.saua.lambda-base", "matched",
            "--pipeline.model.saua.matched-to", "uniform", "--pipeline.model.saua.reduction", reduction,
            "--pipeline.model.caladt.lambda-h", "0.0"])
        record = full.pipeline.model.prior_mass_record
        assert record["prior_mass"] == pytest.approx(1.0, rel=1e-9) and record["matched_to"] == "uniform"
        lambdas[reduction] = record["lambda_base"]
    assert lambdas["mean"] > 1.0  # more than MonoSDF's weight at tau = 0, since it decays
    assert lambdas["sum"] == pytest.approx(lambdas["mean"] / 64, rel=1e-9)


def test_foreground_mask_drops_the_prior_losses_where_it_is_off(tiny_dataset, tmp_path):
    """MonoSDF's *_mask.npy (converted to foreground_mask): no depth/normal prior loss where mask <= 0.5."""
    import json
    import shutil

    import numpy as np

    data = tmp_path / "masked"
    shutil.copytree(tiny_dataset, data)
    meta = json.loads((data / "meta_data.json").read_text())
    h, w = meta["height"], meta["width"]
    mask = np.zeros((h, w), dtype=bool)
    mask[:, w // 2:] = True  # priors only on the right half
    for i, frame in enumerate(meta["frames"]):
        np.save(data / f"{i:06d}_mask.npy", mask)
        frame["foreground_mask"] = f"{i:06d}_mask.npy"
    (data / "meta_data.json").write_text(json.dumps(meta))

    model_h = harness("casa-monosdf", data, tmp_path, PAPER_FORMS)
    model = model_h.pipeline.model
    seed_everything(2)
    ray_bundle, batch = model_h.pipeline.datamanager.next_train(3)
    x = batch["indices"][:, 2]
    assert torch.equal(batch["prior_mask"].reshape(-1).cpu(), (x >= w // 2).float().cpu())
    assert 0 < float(batch["prior_mask"].mean()) < 1
    outputs = model(ray_bundle)
    losses = model.get_loss_dict(outputs, batch)
    per_ray = model.prior_losses_per_ray(outputs, batch)
    m = batch["prior_mask"].reshape(-1).to(per_ray["normal_loss"].device)
    lam_n = model.config.mono_normal_loss_mult
    assert torch.allclose(losses["normal_loss"], lam_n * (m * per_ray["normal_loss"]).mean())
    assert not torch.allclose(losses["normal_loss"], lam_n * per_ray["normal_loss"].mean())


def test_curvature_normals_are_finite_at_the_contraction_origin(tiny_dataset, tmp_path):
    """The host's scene contraction has a 0/0 autograd gradient at exactly x = 0, where a symmetric xi
    lattice has a corner: the field's CALADT normals stay finite there (and continuous)."""
    full = harness("casa-sdf", tiny_dataset, tmp_path)
    field = full.pipeline.model.field
    assert field.caladt.xi_points == "lattice" and field.xi_lattice.lo == -field.xi_lattice.hi  # a corner at 0
    with torch.enable_grad():  # the host's own gradient is NaN there
        x = torch.zeros(1, 3, requires_grad=True)
        (host_grad,) = torch.autograd.grad(field.forward_geonetwork(x)[:, 0].sum(), x)
    assert torch.isnan(host_grad).all()
    points = torch.tensor([[0.0, 0.0, 0.0], [1e-4, -1e-4, 1e-4], [0.3, 0.1, -0.2]])
    normals = field.normals_no_graph(points)
    assert torch.isfinite(normals).all() and torch.allclose(normals[0], normals[1], atol=1e-2)
    xi_mean = field.xi_statistics()["xi_mean"]
    one_step(full, 95, seed=0)  # nothing non-finite reaches the statistics
    assert xi_mean is None and torch.isfinite(torch.tensor(field.xi_statistics()["xi_mean"] or 0.0))
