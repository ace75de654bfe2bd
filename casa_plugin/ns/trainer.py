"""The casa methods' trainer: nerfstudio's ``Trainer`` with guarantees about what it writes.

* **Non-finite values stop training.** Before the backward pass every loss term must be finite,
  after it (without mixed precision, whose grad scaler skips non-finite steps by design) every
  gradient; otherwise training stops with exit status 3 and one line naming the step, the loss
  term (or the parameter) and the last checkpoint. A checkpoint is checked again before it is
  written: a state with a non-finite tensor is never saved.
* **Atomic checkpoints.** ``step-N.ckpt`` is written to a hidden temporary name in the same
  folder, flushed and renamed: a kill during the write leaves the earlier checkpoint and no
  partial ``step-N.ckpt``.
* **Resume from the newest readable checkpoint.** ``--load-dir`` (without ``--load-step``) takes
  the newest ``step-*.ckpt`` that loads, warns about each unreadable newer one by name, and
  refuses cleanly when none is readable (exit status 2). Every checkpoint this trainer loads
  (``--load-dir``, ``--load-step``, ``--load-checkpoint``) goes through the run folder's
  weights-only reader (:mod:`casa_plugin.ns.checkpoint`), never the host's unrestricted ``torch.load``.
* **The model's own checkpoint entries** (CALADT's xi lattice, a cache: ``Model.checkpoint_extras``)
  are written beside the pipeline's state (not in it, so checkpoints load strictly into
  ``casa-monosdf``) and handed back to the model on load.
* **Ctrl-C is not success.** SIGINT (and SIGTERM) stop training with exit status 130 and one line
  naming the last checkpoint and the ``casa train --resume`` command.
* **A full disk loses nothing.** A checkpoint that cannot be written stops training with one line:
  what was kept, how much space it needs; the hidden temporary files a killed write leaves are
  removed at the next start.
* **Setup errors are one line.** A bad dataset (``DataFormatError``), a missing or stale SAUA
  cache, a bad checkpoint: printed as one line, exit status 2, no traceback. A model that needs
  the SAUA maps (casa-sdf's schedules other than ``uniform``, CALADT's ``angmf`` signal) fails at
  setup, not at step 0, when they are not loaded.

Exit statuses: :mod:`casa_plugin.exit_codes`.

It is a subclass selected by the method configs (``TrainerConfig._target``), not a patch of the
host: nerfstudio's ``save_checkpoint`` builds the path and calls ``torch.save`` in one function
that no callback can wrap, and a training callback runs after the optimiser step, too late to keep
a non-finite gradient out of the parameters.
"""

from __future__ import annotations

import errno
import functools
import shlex
import shutil
import signal
import sys
from pathlib import Path
from typing import Dict, Optional, cast

import torch

from nerfstudio.engine.trainer import TRAIN_INTERATION_OUTPUT, Trainer
from nerfstudio.utils.decorators import check_main_thread
from nerfstudio.utils.rich_utils import CONSOLE

from casa_plugin import exit_codes
from casa_plugin.ns.checkpoint import (checkpoint_files, diverged_message, load_state, newest_readable_checkpoint,
                                       non_finite_tensors, step_checkpoint)
from casa_plugin.fileio import remove_stale_temporaries



#: checkpoint entry (beside "step"): the step after the run's last one, what ``casa train --resume`` trains to
RUN_END_KEY = "casa_run_end_step"


class CheckpointMismatch(RuntimeError):
    """A checkpoint whose parameters do not fit the model (another architecture); the message is one line."""


class NonFiniteTrainingError(RuntimeError):
    """A loss, a gradient or a state to be saved holds NaN/Inf; the message names the step and where."""


def _fail(message: str, code: int) -> None:
    print(f"casa: error: {' '.join(str(message).split())}", file=sys.stderr, flush=True)
    raise SystemExit(code)


def needs_uncertainty_maps(model) -> bool:
    """True when the model's configuration reads SAUA's cached maps during training."""
    cfg = getattr(model, "config", None)
    saua = getattr(cfg, "saua", None)
    caladt = getattr(cfg, "caladt", None)
    return bool((saua is not None and saua.schedule != "uniform")
                or (caladt is not None and caladt.signal == "angmf" and caladt.lambda_h != 0.0))


class CasaTrainer(Trainer):
    """nerfstudio's Trainer with non-finite checks, atomic checkpoints and a robust resume (module doc)."""

    # ------------------------------------------------------------------ setup
    def setup(self, test_mode="val") -> None:
        from casa_plugin.dataset.validate import DataFormatError
        from casa_plugin.saua.cache import UncertaintyCacheError

        try:
            super().setup(test_mode=test_mode)
        except (DataFormatError, UncertaintyCacheError, CheckpointMismatch) as err:
            self._forget_a_run_that_holds_nothing()
            _fail(err, exit_codes.REFUSED)
        # the run ends after its first step (0, or the one after a loaded checkpoint's) + its steps;
        # ``casa train --resume`` sets the end from the checkpoint (``RUN_END_KEY``) instead
        self.show_progress_to(self._start_step + int(self.config.max_num_iterations))
        self._write_records()
        from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation

        self.callbacks.append(TrainingCallback(where_to_run=[TrainingCallbackLocation.AFTER_TRAIN_ITERATION],
                                               update_every_num_iters=1, func=self._record_step))
        show_loss_in_progress()
        removed = remove_stale_temporaries(self.checkpoint_dir)
        if removed:
            CONSOLE.print(f"casa: removed {len(removed)} partial checkpoint file(s) an interrupted write left "
                          f"({', '.join(p.name for p in removed)})")

    #: casa's records of a run's steps (caladt_xi.json) are rewritten every this many steps and at the last one
    RECORD_EVERY = 100

    def _record_step(self, step: int) -> None:
        if (step + 1) % self.RECORD_EVERY == 0 or step + 1 >= self.run_end_step:
            self._write_records(step)

    def _write_records(self, step: Optional[int] = None) -> None:
        """Write the model's records of this run into the run folder, which this trainer owns (``run_records``:
        saua_mass.json at setup, caladt_xi.json after step ``step``); from rank 0 only (as nerfstudio's
        checkpoints)."""
        from nerfstudio.utils import comms

        from casa_plugin.fileio import atomic_write_json

        model = getattr(self.pipeline, "model", None)
        if not hasattr(model, "run_records") or not comms.is_main_process():
            return
        for name, record in model.run_records(step).items():
            Path(self.base_dir).mkdir(parents=True, exist_ok=True)
            atomic_write_json(Path(self.base_dir) / name, record)

    def _forget_a_run_that_holds_nothing(self) -> None:
        """A training refused at its setup writes nothing: ``ns-train`` saved the run's config.yml before the trainer
        was built; it is removed, with the folder when that is then empty, when the folder holds no checkpoint (so
        the file describes nothing trained) and the file names this run's method and timestamp (``casa train``
        removes its records itself)."""
        from casa_plugin.run_folder import CONFIG_FILE, holds_run

        base = Path(self.base_dir)
        path = base / CONFIG_FILE
        own = (f"\nmethod_name: {self.config.method_name}\n", f"\ntimestamp: {self.config.timestamp}\n")
        try:
            if holds_run(base) or not path.is_file() or not all(line in path.read_text() for line in own):
                return
            path.unlink()
            base.rmdir()  # only when empty
        except OSError:
            pass

    def show_progress_to(self, end_step: int) -> None:
        """The run ends before ``end_step``: recorded in its checkpoints, and what nerfstudio's progress line (% done,
        ETA) measures the step against (against the number of steps, a run started from a checkpoint at step 300
        would show 300 % at once)."""
        from nerfstudio.utils import writer

        #: the step after the run's last one (written into every checkpoint as ``RUN_END_KEY``)
        self.run_end_step = int(end_step)
        writer.GLOBAL_BUFFER["max_iter"] = self.run_end_step

    def setup_optimizers(self):
        # the host's setup calls this right after building the pipeline, before the checkpoint and the
        # model's training callbacks: the first point where the datamanager and the model both exist
        self._check_uncertainty_maps()
        return super().setup_optimizers()

    def _check_uncertainty_maps(self) -> None:
        """A model that reads the SAUA maps fails here when they are not loaded (e.g. the cache's
        manifest was deleted), with the datamanager's own message and command."""
        datamanager = self.pipeline.datamanager
        if not needs_uncertainty_maps(self.pipeline.model) or not hasattr(datamanager, "_load_maps"):
            return
        if not getattr(datamanager, "_maps", None):
            datamanager._load_maps()  # raises UncertaintyCacheError with the `casa precompute` command

    # ------------------------------------------------------------------ training
    def train(self) -> None:
        previous = signal.signal(signal.SIGTERM, _sigterm_as_interrupt) if _is_main_thread() else None
        try:
            super().train()
        except NonFiniteTrainingError as err:
            _fail(f"training stopped: {err}", exit_codes.NON_FINITE)
        except CheckpointWriteError as err:
            _fail(str(err), exit_codes.REFUSED)
        except KeyboardInterrupt:
            _fail(f"training interrupted at step {getattr(self, 'step', '?')}: {self._last_checkpoint_text()}; "
                  f"continue it with `casa train --resume {shlex.quote(str(self.base_dir))}`", exit_codes.INTERRUPTED)
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)

    def _last_checkpoint_text(self) -> str:
        files = checkpoint_files(self.checkpoint_dir)
        return f"the last checkpoint is {files[0][1]}" if files else "no checkpoint was written"

    def train_iteration(self, step: int) -> TRAIN_INTERATION_OUTPUT:
        """nerfstudio 1.1.5's ``Trainer.train_iteration``, unchanged but for one check after the backward pass:
        every loss term and (without mixed precision) every gradient is finite, or the optimiser step is not taken.
        It reads one flag on the host: the training step's one host sync. The host's version is pinned by
        tests/test_host_pins.py."""
        needs_zero = [
            group for group in self.optimizers.parameters.keys() if step % self.gradient_accumulation_steps[group] == 0
        ]
        self.optimizers.zero_grad_some(needs_zero)
        cpu_or_cuda_str: str = self.device.split(":")[0]
        cpu_or_cuda_str = "cpu" if cpu_or_cuda_str == "mps" else cpu_or_cuda_str

        with torch.autocast(device_type=cpu_or_cuda_str, enabled=self.mixed_precision):
            _, loss_dict, metrics_dict = self.pipeline.get_train_loss_dict(step=step)
            loss = functools.reduce(torch.add, loss_dict.values())
        self.grad_scaler.scale(loss).backward()  # type: ignore
        self._check_finite(step, loss_dict)
        needs_step = [
            group
            for group in self.optimizers.parameters.keys()
            if step % self.gradient_accumulation_steps[group] == self.gradient_accumulation_steps[group] - 1
        ]
        self.optimizers.optimizer_scaler_step_some(self.grad_scaler, needs_step)

        if self.config.log_gradients:
            total_grad = 0
            for tag, value in self.pipeline.model.named_parameters():
                assert tag != "Total"
                if value.grad is not None:
                    grad = value.grad.norm()
                    metrics_dict[f"Gradients/{tag}"] = grad  # type: ignore
                    total_grad += grad
            metrics_dict["Gradients/Total"] = cast(torch.Tensor, total_grad)  # type: ignore

        scale = self.grad_scaler.get_scale()
        self.grad_scaler.update()
        # If the gradient scaler is decreased, no optimization step is performed so we should not step the scheduler.
        if scale <= self.grad_scaler.get_scale():
            self.optimizers.scheduler_step_all(step)
        return loss, loss_dict, metrics_dict  # type: ignore

    def _check_finite(self, step: int, loss_dict: Dict[str, torch.Tensor]) -> None:
        """Every loss term, and without mixed precision (whose scaler skips non-finite steps itself) every
        gradient, is finite: one host read for all of them. Otherwise raise, naming the non-finite losses, or the
        parameters whose gradient is not finite while every loss was."""
        named = [] if self.mixed_precision else [(n, p.grad) for n, p in self.pipeline.named_parameters()
                                                 if p.grad is not None]
        from casa_plugin.ns.step_end import read_step_end

        flags = [torch.isfinite(v.detach()).all() for v in loss_dict.values()] + [torch.isfinite(g).all()
                                                                               for _, g in named]
        if read_step_end(getattr(self.pipeline, "model", None), flags):  # the step's one host read (with the model's own values)
            return
        bad_losses = [f"{name} = {float(v.detach().float().mean())}" for name, v in loss_dict.items()
                      if not bool(torch.isfinite(v.detach()).all())]
        if bad_losses:
            raise NonFiniteTrainingError(f"non-finite loss at step {step}: {', '.join(bad_losses)}; nothing of this "
                                         f"step was saved ({self._last_checkpoint_text()}). Check the inputs and the "
                                         "loss multipliers, or lower the learning rate")
        bad = [n for n, g in named if not bool(torch.isfinite(g).all())]
        losses = ", ".join(f"{k} = {float(v.detach().float().mean()):.4g}" for k, v in loss_dict.items())
        raise NonFiniteTrainingError(f"non-finite gradient at step {step} in {len(bad)} parameter(s) (first: "
                                     f"{bad[0]}) while every loss term was finite ({losses}); the optimiser step was "
                                     f"not taken ({self._last_checkpoint_text()}). Lower the learning rate")

    def eval_iteration(self, step: int) -> None:
        """nerfstudio's evaluation (a batch of eval rays, one eval image, all eval images), drawing from its own
        random streams: torch's CPU generator (and CUDA's, where it is in use), numpy's global and Python's
        ``random`` are saved before it, seeded from (the run's seed, the rank, the step) so that an evaluation
        is reproducible, and restored after it, also when it raises. The training therefore draws the same
        numbers (pixels, images, samples) with evaluation on or off, and ends with the same parameters."""
        from nerfstudio.utils.misc import step_check

        config = self.config
        if not any(step_check(step, size) for size in (config.steps_per_eval_batch, config.steps_per_eval_image,
                                                        config.steps_per_eval_all_images)):
            super().eval_iteration(step)  # no evaluation at this step (nerfstudio's step_check): nothing to draw
            return
        with self._evaluation_rng(step):
            super().eval_iteration(step)

    def _evaluation_rng(self, step: int):
        """Context: the random streams of the evaluation at ``step`` (see :meth:`eval_iteration`)."""
        import contextlib
        import hashlib
        import random

        import numpy as np

        seed_text = f"casa-eval:{self.config.machine.seed}:{getattr(self, 'local_rank', 0)}:{step}"
        seed = int.from_bytes(hashlib.sha256(seed_text.encode()).digest()[:4], "little")  # numpy takes < 2**32
        cuda = (list(range(torch.cuda.device_count()))
                if torch.cuda.is_available() and torch.cuda.is_initialized() else [])

        @contextlib.contextmanager
        def streams():
            python_state, numpy_state = random.getstate(), np.random.get_state()
            try:
                with torch.random.fork_rng(devices=cuda):  # restores torch's CPU (and these CUDA) generators
                    torch.default_generator.manual_seed(seed)
                    for device in cuda:
                        with torch.cuda.device(device):
                            torch.cuda.manual_seed(seed)
                    random.seed(seed)
                    np.random.seed(seed)
                    yield
            finally:
                random.setstate(python_state)
                np.random.set_state(numpy_state)

        return streams()

    # ------------------------------------------------------------------ checkpoints
    @check_main_thread
    def save_checkpoint(self, step: int) -> None:
        """The host's checkpoint, checked for non-finite tensors and written atomically."""
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        ckpt_path: Path = self.checkpoint_dir / f"step-{step:09d}.ckpt"
        pipeline_state = (self.pipeline.module.state_dict() if hasattr(self.pipeline, "module")  # type: ignore
                          else self.pipeline.state_dict())
        bad = non_finite_tensors(pipeline_state)
        if bad:
            raise NonFiniteTrainingError(f"the model state at step {step} has NaN/Inf values in {len(bad)} tensor(s) "
                                         f"(first: {bad[0][0]}, {bad[0][1]} values); {ckpt_path.name} was not written "
                                         f"({self._last_checkpoint_text()})")
        state = {
            "step": step,
            "pipeline": pipeline_state,
            "optimizers": {k: v.state_dict() for (k, v) in self.optimizers.optimizers.items()},
            "schedulers": {k: v.state_dict() for (k, v) in self.optimizers.schedulers.items()},
            "scalers": self.grad_scaler.state_dict(),
        }
        state.update(self._model_extras())  # beside the pipeline's state: checkpoints load strictly into casa-monosdf
        if getattr(self, "run_end_step", None) is not None:
            state[RUN_END_KEY] = int(self.run_end_step)
        from casa_plugin.fileio import atomic_write

        try:
            atomic_write(ckpt_path, lambda f: torch.save(state, f))
        except (OSError, RuntimeError) as err:
            if not _is_no_space(err):
                raise
            free = shutil.disk_usage(self.checkpoint_dir).free
            files = checkpoint_files(self.checkpoint_dir)
            need = files[0][1].stat().st_size if files else None
            what = (f"no space left on the device for the checkpoint of step {step} in {self.checkpoint_dir} "
                    f"({free / 2**20:.0f} MB free" + (f", a checkpoint needs about {need / 2**20:.0f} MB" if need
                                                      else "") + "); nothing partial was left, ")
            if not files:  # no checkpoint was kept: a resume would have nothing to start from
                raise CheckpointWriteError(
                    what + "and no checkpoint was written before, so there is nothing to resume: free space and "
                    "start the training again (the same casa train / ns-train command)") from None
            raise CheckpointWriteError(
                what + self._last_checkpoint_text() + "; free space and continue with `casa train --resume "
                + f"{shlex.quote(str(getattr(self, 'base_dir', self.checkpoint_dir.parent)))}`") from None
        if self.config.save_only_latest_checkpoint:
            for f in self.checkpoint_dir.glob("*.ckpt"):
                if f != ckpt_path:
                    f.unlink()

    def _load_checkpoint(self) -> None:
        """Every checkpoint load through the run folder's weights-only reader: ``--load-dir`` without
        ``--load-step`` takes the newest readable checkpoint (unreadable newer ones are named in a warning),
        with ``--load-step`` that step's, and ``--load-checkpoint`` that file."""
        load_dir, load_step, load_file = self.config.load_dir, self.config.load_step, self.config.load_checkpoint
        if load_dir is None and load_file is None:
            CONSOLE.print("No Nerfstudio checkpoint to load, so training from scratch.")
            return
        try:
            if load_dir is not None and load_step is None:
                path, state = newest_readable_checkpoint(
                    Path(load_dir), "cpu", warn=lambda msg: CONSOLE.print(f"[yellow]casa: warning: {msg}"))
            elif load_dir is not None:
                path, state = step_checkpoint(Path(load_dir), int(load_step), "cpu")
            else:
                path = Path(load_file)
                if not path.is_file():
                    raise FileNotFoundError(f"{path} not found")
                state = load_state(path, "cpu")
        except (FileNotFoundError, ValueError) as err:
            _fail(f"--load-dir/--load-checkpoint: {err}", exit_codes.REFUSED)
            return
        except Exception as err:  # noqa: BLE001 - e.g. a pickle that the weights-only reader refuses
            first = (str(err).strip().splitlines() or [""])[0][:200]
            _fail(f"--load-checkpoint: {path} cannot be read as a weights-only checkpoint ({type(err).__name__}: "
                  f"{first})", exit_codes.REFUSED)
            return
        bad = non_finite_tensors(state["pipeline"])
        if bad:
            _fail(f"--load-dir: {diverged_message(path, bad)}", exit_codes.REFUSED)
        self._start_step = state["step"] + 1
        try:
            self.pipeline.load_pipeline(state["pipeline"], state["step"])
        except RuntimeError as err:
            found = mismatch_text(str(err))
            if found is None:
                raise
            raise CheckpointMismatch(f"--load-dir/--load-checkpoint: {path} does not fit this model ({found}): it was "
                                     f"trained with other architecture flags; {_flags_of_run(path)}") from None
        self._start_curriculum_after(state)
        self.optimizers.load_optimizers(state["optimizers"])
        if "schedulers" in state and self.config.load_scheduler:
            self.optimizers.load_schedulers(state["schedulers"])
        self.grad_scaler.load_state_dict(state["scalers"])
        model = self._model()
        if hasattr(model, "restore_checkpoint_extras"):
            model.restore_checkpoint_extras(state)
        CONSOLE.print(f"Done loading Nerfstudio checkpoint from {path}")

    #: set by ``casa train --resume`` before setup: the checkpoint continues this run (its tau as it was trained)
    continues_run = False

    def _start_curriculum_after(self, state: Dict) -> None:
        """A new casa-sdf run from a checkpoint without casa's progress (a casa-monosdf run): CASA starts now, so
        tau counts from the first step trained (:class:`~casa_plugin.ns.progress.TrainingProgress`)."""
        from casa_plugin.ns.pipeline import has_casa_progress

        progress = getattr(self._model(), "training_progress", None)
        if progress is not None and not self.continues_run and not has_casa_progress(state["pipeline"]):
            progress.set_start_step(int(state["step"]) + 1)

    def _model(self):
        """The model (the pipeline's ``model`` is the one unwrapped from DDP), or None for a bare module."""
        return getattr(self.pipeline, "model", None)

    def _model_extras(self) -> Dict[str, object]:
        """The model's own checkpoint entries (``checkpoint_extras``: CALADT's xi lattice), if it has any."""
        model = self._model()
        return model.checkpoint_extras() if hasattr(model, "checkpoint_extras") else {}


#: the scalar nerfstudio's trainer logs every steps-per-log steps (``writer.put_scalar(name="Train Loss")``)
TRAIN_LOSS = "Train Loss"


def show_loss_in_progress() -> None:
    """nerfstudio's progress table (its local writer) lists time per step, rays per second and the ETA, not the
    loss: add the loss it logs to the columns shown."""
    from nerfstudio.utils import writer

    for event_writer in writer.EVENT_WRITERS:
        tracked = getattr(event_writer, "stats_to_track", None)
        if isinstance(event_writer, writer.LocalWriter) and isinstance(tracked, list) and TRAIN_LOSS not in tracked:
            tracked.append(TRAIN_LOSS)


def mismatch_text(error: str) -> Optional[str]:
    """The first problem of torch's ``load_state_dict`` error (one of many lines) as one phrase, and how many more
    there are; None when ``error`` is not a state-dict mismatch."""
    import re

    if "Error(s) in loading state_dict" not in error:
        return None
    problems = []
    for found in re.finditer(r"size mismatch for ([\w.]+): copying a param with shape torch\.Size\((\[[^\]]*\])\) from "
                             r"checkpoint, the shape in current model is torch\.Size\((\[[^\]]*\])\)", error):
        problems.append(f"{found.group(1)} is {found.group(2)} in the checkpoint, {found.group(3)} in this model")
    for kind, what in (("Missing", "is not in the checkpoint"), ("Unexpected", "is not a parameter of this model")):
        keys = re.search(kind + r' key\(s\) in state_dict: ((?:"[^"]+"(?:, )?)+)', error)
        if keys:
            problems += [f"{key} {what}" for key in re.findall(r'"([^"]+)"', keys.group(1))]
    if not problems:
        return None
    more = len(problems) - 1
    return problems[0] + (f"; {more} more mismatch{'es' if more > 1 else ''}" if more else "")


def _flags_of_run(checkpoint: Path) -> str:
    """How to train a model the checkpoint fits: its run's recorded command, when the run folder holds one."""
    import json

    from casa_plugin.run_folder import COMMAND_FILE

    run_dir = Path(checkpoint).resolve().parent.parent
    try:
        command = json.loads((run_dir / COMMAND_FILE).read_text()).get("command")
    except (OSError, ValueError, AttributeError):
        command = None
    if command:
        return (f"train with the architecture flags of the run it comes from (the recipe and the --pipeline.model."
                f"sdf-field flags of its command: {command})")
    return (f"train with the recipe and --pipeline.model.sdf-field flags it was trained with (its run's config.yml "
            f"in {run_dir} records them)")


class CheckpointWriteError(RuntimeError):
    """A checkpoint could not be written (no space left); the message says what was kept, and whether
    ``casa train --resume`` can continue (only when an earlier checkpoint was kept) or the training must start
    again."""


def _is_no_space(err: BaseException) -> bool:
    """torch.save reports ENOSPC as OSError 28, or as a RuntimeError from its zip writer."""
    if isinstance(err, OSError) and err.errno == errno.ENOSPC:
        return True
    text = str(err)
    return isinstance(err, RuntimeError) and ("unexpected pos" in text or "No space left" in text
                                              or "file write failed" in text)


def _is_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _sigterm_as_interrupt(signum, frame) -> None:
    """SIGTERM (a scheduler's kill, a parent that died) ends training as Ctrl-C does."""
    raise KeyboardInterrupt
