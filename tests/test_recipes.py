"""The recipes: `paper` = the paper's Implementation Details; `cpu` parses and stays CPU-sized."""

from __future__ import annotations

import math

import pytest

from casa_plugin.cli.train import build_config, trainer_argv
from casa_plugin.experiments.recipes import available_recipes, load_recipe, recipe_flags


def config_for(recipe, extra=()):
    return build_config("casa-monosdf", trainer_argv("casa-monosdf", recipe, None, "outputs", None, "t", list(extra)))


def test_recipes_listed():
    assert {"paper", "cpu"} <= set(available_recipes())
    assert recipe_flags("paper") == []  # the paper's numbers are the dataclass defaults
    with pytest.raises(KeyError, match="available"):
        load_recipe("nope")


def test_paper_recipe_is_the_paper():
    c = config_for("paper")
    model, field, dm = c.pipeline.model, c.pipeline.model.sdf_field, c.pipeline.datamanager
    assert c.max_num_iterations == 240_000
    assert dm.train_num_rays_per_batch == 1024
    assert type(dm.pixel_sampler).__name__ == "SingleImagePixelSamplerConfig"
    opt, sched = c.optimizers["fields"]["optimizer"], c.optimizers["fields"]["scheduler"]
    assert opt.lr == 5e-4 and sched.warm_up_end == 5000 and sched.max_steps == 240_000
    assert math.isclose(opt.lr * sched.learning_rate_alpha, 2.5e-5)
    assert (model.eikonal_loss_mult, model.mono_depth_loss_mult, model.mono_normal_loss_mult) == (0.05, 0.005, 0.003)
    assert (model.normal_loss, model.depth_loss) == ("cosine", "median-l1")
    assert model.background_model == "none"
    assert (field.num_layers, field.hidden_dim, field.geo_feat_dim) == (8, 256, 256)
    assert (field.num_layers_color, field.hidden_dim_color) == (4, 256)
    assert field.use_grid_feature is False and field.weight_norm and field.geometric_init and field.inside_outside
    assert set(c.optimizers) == {"fields"}


def test_lr_schedule_values():
    """Warm-up to 5e-4 over 5k steps, cosine to 2.5e-5 at 240k (host CosineDecayScheduler)."""
    import torch

    c = config_for("paper")
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.Adam([param], lr=c.optimizers["fields"]["optimizer"].lr)
    sched = c.optimizers["fields"]["scheduler"].setup().get_scheduler(optimizer, 5e-4)
    factor = sched.lr_lambdas[0]
    assert factor(2500) * 5e-4 == pytest.approx(2.5e-4)
    assert factor(5000) * 5e-4 == pytest.approx(5e-4)
    assert factor(240_000) * 5e-4 == pytest.approx(2.5e-5)
    assert factor(122_500) * 5e-4 == pytest.approx((5e-4 + 2.5e-5) / 2)
    # the same schedule as nerfstudio's CosineDecayScheduler, but plain floats (checkpoint-safe)
    from nerfstudio.engine.schedulers import CosineDecaySchedulerConfig

    host = CosineDecaySchedulerConfig(warm_up_end=5000, learning_rate_alpha=0.05, max_steps=240_000).setup()
    host_factor = host.get_scheduler(torch.optim.Adam([param], lr=5e-4), 5e-4).lr_lambdas[0]
    for step in (0, 1, 4999, 5000, 77_777, 240_000):
        assert factor(step) == pytest.approx(float(host_factor(step)), rel=1e-12)
        assert type(factor(step)) is float


def test_cpu_recipe_overrides():
    c = config_for("cpu")
    assert c.max_num_iterations <= 5000
    assert c.pipeline.datamanager.train_num_rays_per_batch <= 256
    assert c.pipeline.model.sdf_field.num_layers == 2
    assert c.pipeline.model.sdf_field.use_grid_feature is True
    assert c.pipeline.model.sdf_field.grid_implementation == "torch"
    # extra flags after the recipe win
    assert config_for("cpu", ["--max-num-iterations", "7"]).max_num_iterations == 7


def test_thin_recipe_lifts_the_cpu_recipes_ceilings():
    """The `thin` recipe: the cpu recipe's MLPs, rays and losses, a finer and larger hash grid (top level >= 1024
    cells, 2^18 entries per level), more steps, and meshes at 512^3, which casa ablate takes from it."""
    from casa_plugin.experiments.recipes import DEFAULT_MESH_RESOLUTION, mesh_resolution

    cpu, thin = config_for("cpu"), config_for("thin")
    f_cpu, f_thin = cpu.pipeline.model.sdf_field, thin.pipeline.model.sdf_field
    assert f_thin.max_res >= 1024 > f_cpu.max_res and f_thin.log2_hashmap_size == 18 > f_cpu.log2_hashmap_size
    assert (f_thin.num_layers, f_thin.hidden_dim, f_thin.hidden_dim_color) == (
        f_cpu.num_layers, f_cpu.hidden_dim, f_cpu.hidden_dim_color)
    assert thin.max_num_iterations == 2 * cpu.max_num_iterations
    assert thin.pipeline.datamanager.train_num_rays_per_batch == cpu.pipeline.datamanager.train_num_rays_per_batch
    assert thin.pipeline.model.normal_loss == cpu.pipeline.model.normal_loss
    # its finest level has the top resolution (the host's level scalings, floored): 1024 cells, ~4 mm on `room`
    from casa_plugin.core.hashgrid import level_scalings

    assert float(level_scalings(f_thin.num_levels, f_thin.base_res, f_thin.max_res)[-1]) == pytest.approx(1024, abs=1)
    assert mesh_resolution("thin") == 512 and mesh_resolution("cpu") == DEFAULT_MESH_RESOLUTION == 256


def test_casa_ablate_extracts_at_the_recipes_mesh_resolution(tmp_path, monkeypatch, capsys):
    from casa_plugin.cli import main
    from casa_plugin.experiments import ablation

    seen = {}

    def run_tables(names, study, seeds, rows=None, runner=None):
        seen["resolution"] = study.resolution
        return []

    monkeypatch.setattr(ablation, "run_tables", run_tables)
    data = tmp_path / "scene"
    data.mkdir()
    (data / "meta_data.json").write_text("{}")
    (data / "gt_mesh.ply").write_text("")
    for recipe, flags, expected in (("thin", [], 512), ("cpu", [], 256), ("thin", ["--resolution", "128"], 128)):
        assert main(["ablate", "--table", "components", "--data", str(data), "--recipe", recipe,
                     "--output", str(tmp_path / "out"), *flags]) == 0
        assert seen["resolution"] == expected, recipe
    # a recipe whose mesh_resolution is no grid size: one line naming the file and the way out
    from casa_plugin.experiments import recipes

    real = recipes.load_recipe
    monkeypatch.setattr(recipes, "load_recipe", lambda name: dict(real(name), mesh_resolution="fine"))
    seen.clear()
    assert main(["ablate", "--table", "components", "--data", str(data), "--recipe", "thin",
                 "--output", str(tmp_path / "out")]) == 2
    assert "mesh_resolution must be an integer" in capsys.readouterr().err and not seen


@pytest.mark.parametrize("recipe, budget, expected", [
    ("cpu", 300, dict(max_steps=300, warm_up_end=12, cos_anneal_end=120, save=120, eval_image=120, eval_batch=120)),
    ("cpu", 10_000, dict(max_steps=10_000, warm_up_end=400, cos_anneal_end=4000, save=4000, eval_image=4000,
                         eval_batch=4000)),
    ("cpu", 2500, dict(max_steps=2500, warm_up_end=100, cos_anneal_end=1000, save=1000, eval_image=1000,
                       eval_batch=1000)),
    ("paper", 24_000, dict(max_steps=24_000, warm_up_end=500, cos_anneal_end=5000, save=1000, eval_image=500,
                           eval_batch=500)),
])
def test_a_recipe_follows_the_step_budget(recipe, budget, expected):
    """Everything a recipe derives from its step budget scales with --max-num-iterations."""
    c = config_for(recipe, ["--max-num-iterations", str(budget)])
    sched = c.optimizers["fields"]["scheduler"]
    found = dict(max_steps=sched.max_steps, warm_up_end=sched.warm_up_end,
                 cos_anneal_end=c.pipeline.model.cos_anneal_end, save=c.steps_per_save,
                 eval_image=c.steps_per_eval_image, eval_batch=c.steps_per_eval_batch)
    assert c.max_num_iterations == budget and found == expected


def test_a_setting_given_explicitly_does_not_follow_the_budget():
    from casa_plugin.experiments.recipes import follow_budget

    c = config_for("cpu", ["--max-num-iterations", "300", "--steps-per-save", "50",
                           "--pipeline.model.cos-anneal-end=7"])
    assert (c.steps_per_save, c.pipeline.model.cos_anneal_end, c.optimizers["fields"]["scheduler"].max_steps) == (
        50, 7, 300)
    assert follow_budget("cpu", []) == [] and follow_budget("cpu", ["--max-num-iterations", "2500"]) == []
    assert follow_budget("cpu", ["--max-num-iterations", "1"])[:2] == ["--optimizers.fields.scheduler.max-steps", "1"]
    assert "--steps-per-save" in follow_budget("cpu", ["--max-num-iterations", "1"])


def test_a_budget_of_one_step_has_no_warm_up_and_a_schedule_that_still_works():
    from casa_plugin.core.schedules import warmup_cosine_factor
    from casa_plugin.experiments.recipes import follow_budget

    flags = follow_budget("cpu", ["--max-num-iterations", "1"])
    pairs = dict(zip(flags[::2], flags[1::2]))
    assert pairs["--optimizers.fields.scheduler.max-steps"] == "1"
    assert pairs["--optimizers.fields.scheduler.warm-up-end"] == "0"
    assert warmup_cosine_factor(0, 0, 0.05, 1) == 1.0 and warmup_cosine_factor(4, 1, 0.05, 1) == 0.05
