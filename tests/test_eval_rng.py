"""Evaluation during training draws from its own random streams: a run with evaluation every other step ends
with the parameters of the same run without evaluation, bit for bit."""

from __future__ import annotations

import pytest
import torch

from bad_input_helpers import train_argv

#: a few steps of a small field (the `cpu` recipe's MLPs and grid, smaller), evaluation rays and images cheap
STEPS = 6
SMALL = ["--max-num-iterations", str(STEPS), "--optimizers.fields.scheduler.max-steps", str(STEPS),
         "--optimizers.fields.scheduler.warm-up-end", "2", "--steps-per-save", str(STEPS),
         "--pipeline.model.sdf-field.hidden-dim", "32", "--pipeline.model.sdf-field.hidden-dim-color", "32",
         "--pipeline.model.sdf-field.num-levels", "4", "--pipeline.model.sdf-field.log2-hashmap-size", "12",
         "--pipeline.datamanager.eval-num-rays-per-batch", "64", "--pipeline.model.eval-num-rays-per-chunk", "4096",
         "--machine.seed", "0"]
EVAL_EVERY_OTHER_STEP = ["--steps-per-eval-batch", "2", "--steps-per-eval-image", "2",
                         "--steps-per-eval-all-images", "4"]
NO_EVAL = ["--steps-per-eval-batch", "1000000", "--steps-per-eval-image", "1000000",
           "--steps-per-eval-all-images", "1000000"]


def _train(data, out, flags) -> dict:
    from casa_plugin.cli import main

    # FAST_TRAIN (in train_argv) turns evaluation off; the flags after it decide
    assert main([str(a) for a in train_argv(data, out, *SMALL, *flags)]) == 0
    ckpts = sorted((out / data.name / "casa-monosdf" / "run" / "nerfstudio_models").glob("step-*.ckpt"))
    assert ckpts and ckpts[-1].name == f"step-{STEPS - 1:09d}.ckpt", ckpts
    return torch.load(ckpts[-1], map_location="cpu", weights_only=True)["pipeline"]


@pytest.fixture()
def evaluations(monkeypatch):
    """How often each of nerfstudio's evaluations ran (the pipeline's methods, wrapped, not replaced)."""
    from casa_plugin.ns.pipeline import CasaPipeline

    counts = {}
    for name in ("get_eval_loss_dict", "get_eval_image_metrics_and_images", "get_average_eval_image_metrics"):
        original = getattr(CasaPipeline, name)

        def counted(self, *args, _original=original, _name=name, **kwargs):
            counts[_name] = counts.get(_name, 0) + 1
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(CasaPipeline, name, counted)
    return counts


@pytest.mark.slow
def test_evaluation_leaves_the_training_bit_for_bit_unchanged(tiny_dataset, tmp_path, evaluations):
    with_eval = _train(tiny_dataset, tmp_path / "eval", EVAL_EVERY_OTHER_STEP)
    assert evaluations == {"get_eval_loss_dict": 2, "get_eval_image_metrics_and_images": 2,
                           "get_average_eval_image_metrics": 1}  # steps 2 and 4 (and 4): evaluation did run
    evaluations.clear()
    without = _train(tiny_dataset, tmp_path / "no-eval", NO_EVAL)
    assert evaluations == {}
    assert with_eval.keys() == without.keys()
    differ = [k for k in with_eval if not torch.equal(with_eval[k], without[k])]
    assert not differ, f"{len(differ)} of {len(with_eval)} tensors differ with evaluation on, e.g. {differ[:5]}"


def test_evaluation_itself_is_reproducible():
    """Two evaluations at the same step of the same run draw the same eval rays (seeded by seed and step), and
    the training's streams are back where they were afterwards, also when the evaluation fails."""
    import random

    import numpy as np

    from casa_plugin.ns.trainer import CasaTrainer

    trainer = CasaTrainer.__new__(CasaTrainer)
    trainer.config = type("Config", (), {"machine": type("Machine", (), {"seed": 7})()})()
    trainer.local_rank = 0
    torch.manual_seed(1), np.random.seed(1), random.seed(1)
    before = (torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate())

    def draw():
        return torch.rand(3), np.random.rand(3), random.random()

    with trainer._evaluation_rng(4):
        first = draw()
    with trainer._evaluation_rng(4):
        second = draw()
    with trainer._evaluation_rng(6):
        other = draw()
    with pytest.raises(RuntimeError), trainer._evaluation_rng(4):
        draw()
        raise RuntimeError("evaluation failed")
    assert torch.equal(first[0], second[0]) and np.array_equal(first[1], second[1]) and first[2] == second[2]
    assert not torch.equal(first[0], other[0])
    after = (torch.get_rng_state(), np.random.get_state()[1], random.getstate())
    assert torch.equal(before[0], after[0]) and np.array_equal(before[1], after[1]) and before[2] == after[2]
