"""Turning CASA on in a trained casa-monosdf run (``--load-dir``): the curriculum starts at tau = 0 with the first
step trained, as in a fresh casa-sdf run, and the run's checkpoints carry that start (resume, loaders)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from bad_input_helpers import run_casa, train_argv

MONOSDF_STEPS, CASA_STEPS = 4, 6
LAMBDA_BASE = 0.1
#: casa-sdf with SAUA's annealing at a numeric lambda_base (w = lambda_base at tau = 0) and CALADT's gate
#: opening over the first half
CASA_FLAGS = ["--max-num-iterations", str(CASA_STEPS), "--optimizers.fields.scheduler.max-steps", str(CASA_STEPS),
              "--pipeline.model.saua.schedule", "annealing", "--pipeline.model.saua.lambda-base", str(LAMBDA_BASE),
              "--pipeline.model.caladt.tau-0", "0.0", "--pipeline.model.caladt.tau-1", "0.5",
              "--steps-per-save", "2", "--save-only-latest-checkpoint", "False"]


@pytest.fixture()
def recorded(monkeypatch):
    """(tau, mean, min and max of the SAUA weights) of every training step's batch."""
    from casa_plugin.ns.casa_sdf import CasaSDFModel

    records = []
    original = CasaSDFModel.prior_weights

    def prior_weights(self, outputs, batch):
        weights = original(self, outputs, batch)
        if self.training:
            records.append((self.training_progress.tau, float(weights.mean()), float(weights.min()),
                            float(weights.max())))
        return weights

    monkeypatch.setattr(CasaSDFModel, "prior_weights", prior_weights)
    return records


def _monosdf_run(data: Path, out: Path, capsys) -> Path:
    code, _, err = run_casa(train_argv(data, out, "--max-num-iterations", str(MONOSDF_STEPS),
                                       "--optimizers.fields.scheduler.max-steps", str(MONOSDF_STEPS)), capsys)
    assert code == 0, err[-3000:]
    return out / data.name / "casa-monosdf" / "run"


@pytest.mark.slow
def test_casa_turned_on_in_a_monosdf_run_starts_its_curriculum_at_tau_0(tiny_with_caches, tmp_path, capsys,
                                                                        recorded):
    from casa_plugin.ns.checkpoint import checkpoint_files, load_state
    from casa_plugin.ns.pipeline import START_STEP_KEY, TOTAL_STEPS_KEY
    from casa_plugin.ns.run_reader import load_run
    from casa_plugin.ns.trainer import RUN_END_KEY

    data = tmp_path / "scene"
    shutil.copytree(tiny_with_caches, data)
    monosdf = _monosdf_run(data, tmp_path / "out", capsys)
    # a fresh casa-sdf run, for comparison
    code, _, err = run_casa(train_argv(data, tmp_path / "out", *CASA_FLAGS, method="casa-sdf", timestamp="fresh"),
                            capsys)
    assert code == 0, err[-3000:]
    fresh = list(recorded)
    recorded.clear()
    # CASA turned on in the trained casa-monosdf run
    code, out, err = run_casa(train_argv(data, tmp_path / "out", *CASA_FLAGS, "--load-dir",
                                         str(monosdf / "nerfstudio_models"), method="casa-sdf", timestamp="toggled"),
                              capsys)
    assert code == 0, err[-3000:]
    first = MONOSDF_STEPS  # the monosdf run's last step is MONOSDF_STEPS - 1
    assert (f"casa-sdf: CASA starts at step {first} of a run trained that far without it: tau runs over the next "
            f"{CASA_STEPS} steps (steps {first} to {first + CASA_STEPS - 1})") in out
    toggled = list(recorded)
    assert [round(t, 6) for t, *_ in toggled] == [round(t, 6) for t, *_ in fresh] == [
        round(k / CASA_STEPS, 6) for k in range(CASA_STEPS)]
    # at tau = 0 every prior weight is lambda_base (annealing: lambda_base exp(0)), as in the fresh run
    assert toggled[0][1:] == pytest.approx((LAMBDA_BASE,) * 3) and fresh[0][1:] == pytest.approx((LAMBDA_BASE,) * 3)
    assert toggled[-1][1] < LAMBDA_BASE  # and they anneal over the run
    # the checkpoints carry the start, the run's end and its steps
    run = tmp_path / "out" / data.name / "casa-sdf" / "toggled"
    steps = [s for s, _ in checkpoint_files(run / "nerfstudio_models")]
    assert max(steps) == first + CASA_STEPS - 1
    state = load_state(run / "nerfstudio_models" / f"step-{max(steps):09d}.ckpt")
    assert int(state["pipeline"][START_STEP_KEY]) == first and int(state["pipeline"][TOTAL_STEPS_KEY]) == CASA_STEPS
    assert state[RUN_END_KEY] == first + CASA_STEPS
    # a loader sees the trained tau: (last step - start) / steps, and CALADT's gate open (tau_1 = 0.5)
    loaded = load_run(run / "config.yml", device="cpu")
    assert loaded.pipeline.model.training_progress.tau == pytest.approx((CASA_STEPS - 1) / CASA_STEPS)
    assert loaded.pipeline.model.field.gate == pytest.approx(1.0)
    # an interrupted toggled run resumes to ITS end (start + steps), not to step CASA_STEPS - 1
    for step, path in checkpoint_files(run / "nerfstudio_models"):
        if step > first:  # as if killed after the checkpoint of its first step
            path.unlink()
    recorded.clear()
    code, out, err = run_casa(["train", "--resume", run], capsys)
    assert code == 0, err[-3000:]
    assert f"from step {first} to its end (step {first + CASA_STEPS - 1})" in out
    assert [round(t, 6) for t, *_ in recorded] == [round(k / CASA_STEPS, 6) for k in range(1, CASA_STEPS)]
    assert max(s for s, _ in checkpoint_files(run / "nerfstudio_models")) == first + CASA_STEPS - 1


@pytest.mark.slow
def test_a_checkpoint_of_another_architecture_is_one_line(tiny_dataset, tmp_path, capsys):
    """--load-dir of a run trained with other field sizes: one line naming the first mismatch and the run's command."""
    from bad_input_helpers import assert_one_clear_line

    small = _monosdf_run(tiny_dataset, tmp_path / "out", capsys)
    code, _, err = run_casa(train_argv(tiny_dataset, tmp_path / "out", "--max-num-iterations", "2",
                                       "--pipeline.model.sdf-field.hidden-dim", "32", "--load-dir",
                                       str(small / "nerfstudio_models"), timestamp="other"), capsys)
    assert_one_clear_line(code, err, 2, ["does not fit this model", "in the checkpoint", "in this model",
                                         "more mismatch", "architecture flags", "casa train --method casa-monosdf"])
    assert "size mismatch for" not in err
    other = tmp_path / "out" / tiny_dataset.name / "casa-monosdf" / "other"
    assert not any(other.glob("*.yml")) and not (other / "casa_command.json").exists()  # nothing of it is left
    # the same through nerfstudio's own ns-train (which writes config.yml before the trainer exists): exit 2, and
    # the refused run's config.yml is gone too
    from nerfstudio.scripts.train import main as ns_train_main

    from casa_plugin.cli.train import build_config, trainer_argv

    argv = trainer_argv("casa-monosdf", "cpu", tiny_dataset, tmp_path / "ns", "x", "ns-train",
                        ["--max-num-iterations", "2", "--pipeline.model.sdf-field.hidden-dim", "32", "--load-dir",
                         str(small / "nerfstudio_models")])
    config = build_config("casa-monosdf", argv)
    with pytest.raises(SystemExit) as stop:
        ns_train_main(config)
    assert stop.value.code == 2
    assert "does not fit this model" in capsys.readouterr().err
    assert not (config.get_base_dir() / "config.yml").exists()


def test_tau_counts_from_the_start_step():
    from casa_plugin.ns.progress import TrainingProgress

    progress = TrainingProgress()
    progress.update(5)
    assert progress.tau == 0.0 and progress.end_step is None  # the total is not known yet
    progress.set_total_steps(100)
    progress.set_start_step(300)
    assert progress.end_step == 400
    for step, tau in ((299, 0.0), (300, 0.0), (350, 0.5), (399, 0.99), (450, 1.0)):
        progress.update(step)
        assert progress.tau == pytest.approx(tau)


def test_where_the_curriculum_starts_after_a_load():
    """A loader restores a casa-sdf checkpoint's start (0 for one of before starts were kept); a new training from a
    checkpoint without casa progress starts the curriculum at its step + 1; a resume never moves the start."""
    from types import SimpleNamespace

    from casa_plugin.ns.pipeline import START_STEP_KEY, TOTAL_STEPS_KEY, CasaPipeline
    from casa_plugin.ns.progress import TrainingProgress
    from casa_plugin.ns.trainer import CasaTrainer

    class Model(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.training_progress = TrainingProgress()

        def set_total_steps(self, total):
            self.training_progress.set_total_steps(total)

    pipeline = CasaPipeline.__new__(CasaPipeline)
    torch.nn.Module.__init__(pipeline)
    pipeline._model = Model()
    progress = pipeline._model.training_progress
    seen = []
    import nerfstudio.pipelines.base_pipeline as base

    original = base.VanillaPipeline.load_pipeline
    base.VanillaPipeline.load_pipeline = lambda self, state, step: seen.append(dict(state))
    try:
        pipeline.load_pipeline({"w": 1, TOTAL_STEPS_KEY: torch.tensor(10), START_STEP_KEY: torch.tensor(7)}, 12)
        assert (progress.start_step, progress.total_steps) == (7, 10) and seen[-1] == {"w": 1}
        pipeline.load_pipeline({"w": 1, "module." + TOTAL_STEPS_KEY: torch.tensor(20)}, 12)
        assert (progress.start_step, progress.total_steps) == (0, 20)  # a casa-sdf checkpoint of before starts
    finally:
        base.VanillaPipeline.load_pipeline = original
    trainer = CasaTrainer.__new__(CasaTrainer)
    trainer.pipeline = SimpleNamespace(model=pipeline._model)
    trainer._start_curriculum_after({"step": 299, "pipeline": {"w": 1}})  # a casa-monosdf checkpoint
    assert progress.start_step == 300
    progress.set_start_step(0)
    trainer._start_curriculum_after({"step": 299, "pipeline": {"w": 1, TOTAL_STEPS_KEY: torch.tensor(5)}})
    assert progress.start_step == 0  # casa-sdf's own progress
    trainer.continues_run = True
    trainer._start_curriculum_after({"step": 299, "pipeline": {"w": 1}})
    assert progress.start_step == 0  # a resume of a run of before the progress was kept: as it was trained


def test_the_progress_table_shows_the_loss(monkeypatch):
    from nerfstudio.configs.base_config import LocalWriterConfig
    from nerfstudio.utils import writer

    from casa_plugin.ns.trainer import TRAIN_LOSS, show_loss_in_progress

    local = LocalWriterConfig(enable=True).setup()
    assert TRAIN_LOSS not in local.stats_to_track  # nerfstudio's own columns
    monkeypatch.setattr(writer, "EVENT_WRITERS", [local])
    show_loss_in_progress()
    show_loss_in_progress()
    assert local.stats_to_track.count(TRAIN_LOSS) == 1
    monkeypatch.setitem(writer.GLOBAL_BUFFER, "max_iter", 10)
    monkeypatch.setitem(writer.GLOBAL_BUFFER, "step", 0)
    monkeypatch.setitem(writer.GLOBAL_BUFFER, "steps_per_log", 1)
    monkeypatch.setattr(writer, "EVENT_STORAGE", [{"name": TRAIN_LOSS, "write_type": None, "event": 0.25, "step": 0}])
    latest, _ = local._consolidate_events()
    local._update_header(latest, True)
    assert TRAIN_LOSS in local.past_mssgs[0]
