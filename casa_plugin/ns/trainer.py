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
  refuses cleanly when none is readable (exit status 2).
* **CALADT's xi lattice is checkpointed** beside the pipeline's state (``caladt_xi_lattice``; not
  in it, so checkpoints load strictly into ``casa-monosdf``): a resumed run continues with the
  lattice and refresh period of the interrupted one (``--load-step`` is the host's loading: the
  lattice then starts empty and is refilled from the loaded field).
* **Setup errors are one line.** A bad dataset (``DataFormatError``), a missing or stale SAUA
  cache, a bad checkpoint: printed as one line, exit status 2, no traceback. A model that needs
  the SAUA maps (casa-sdf's schedules other than ``uniform``, CALADT's ``angmf`` signal) fails at
  setup, not at step 0, when they are not loaded.

It is a subclass selected by the method configs (``TrainerConfig._target``), not a patch of the
host: nerfstudio's ``save_checkpoint`` builds the path and calls ``torch.save`` in one function
that no callback can wrap, and a training callback runs after the optimiser step, too late to keep
a non-finite gradient out of the parameters.
"""

from __future__ import annotations

import functools
import os
import re
import sys
from pathlib import Path
from typing import Dict, List, Optional, Tuple, cast

import torch

from nerfstudio.engine.trainer import TRAIN_INTERATION_OUTPUT, Trainer
from nerfstudio.utils.decorators import check_main_thread
from nerfstudio.utils.rich_utils import CONSOLE

CHECKPOINT_PATTERN = re.compile(r"^step-(\d+)\.ckpt$")
#: checkpoint entry (beside "pipeline") with CALADT's xi lattice: XiLattice.state_dict()
XI_LATTICE_KEY = "caladt_xi_lattice"
#: exit status of a refused input (dataset, cache, checkpoint) and of a stopped (diverged) run
EXIT_BAD_INPUT = 2
EXIT_NON_FINITE = 3


class NonFiniteTrainingError(RuntimeError):
    """A loss, a gradient or a state to be saved holds NaN/Inf; the message names the step and where."""


def _fail(message: str, code: int) -> None:
    print(f"casa: error: {' '.join(str(message).split())}", file=sys.stderr, flush=True)
    raise SystemExit(code)


def checkpoint_files(folder: Path) -> List[Tuple[int, Path]]:
    """``step-N.ckpt`` files of a folder as (N, path), newest first (temporary files excluded)."""
    if not Path(folder).is_dir():
        return []
    found = [(int(m.group(1)), Path(folder) / name) for name in os.listdir(folder)
             if (m := CHECKPOINT_PATTERN.match(name))]
    return sorted(found, reverse=True)


def load_state(path: Path, device: str = "cpu") -> dict:
    """A checkpoint as written by nerfstudio's trainer, with ``torch.load(weights_only=True)``.

    Checkpoints written with nerfstudio's own cosine scheduler hold numpy float scalars in the
    scheduler state, so those two data-only numpy types (and nothing else) are allow-listed.
    """
    import pickle

    import numpy as np

    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError:
        numpy_scalar_types = [np.core.multiarray.scalar, np.dtype, type(np.dtype(np.float64))]
        with torch.serialization.safe_globals(numpy_scalar_types):
            state = torch.load(path, map_location=device, weights_only=True)
    if not isinstance(state, dict) or "pipeline" not in state or "step" not in state:
        raise ValueError("not a nerfstudio checkpoint (no 'pipeline'/'step')")
    return state


def newest_readable_checkpoint(folder: Path, device: str = "cpu", warn=None) -> Tuple[Path, dict]:
    """The newest ``step-*.ckpt`` of ``folder`` that loads, and its state.

    Unreadable newer files (empty, truncated, not a checkpoint) are reported through ``warn``
    by name. Raises FileNotFoundError when the folder has no checkpoint and ValueError when
    none is readable; both messages name the folder and the files.
    """
    warn = warn or (lambda msg: print(f"casa: warning: {msg}", file=sys.stderr, flush=True))
    files = checkpoint_files(folder)
    if not files:
        raise FileNotFoundError(f"no checkpoint (step-*.ckpt) in {folder}: training has not saved one yet")
    bad = []
    for _, path in files:
        try:
            state = load_state(path, device)
        except Exception as err:  # noqa: BLE001 - any failure to read means: skip this file
            reason = f"{type(err).__name__}: {err}".strip().splitlines()[0][:160]
            warn(f"skipping unreadable checkpoint {path} ({reason})")
            bad.append(path.name)
            continue
        return path, state
    raise ValueError(f"no readable checkpoint in {folder}: {', '.join(bad)} cannot be read (an interrupted write?); "
                     "retrain, or restore a copy of the checkpoint")


def non_finite_tensors(state: Dict[str, object]) -> List[Tuple[str, int]]:
    """(name, count of NaN/Inf values) of the floating tensors of a (nested) state dict that have any."""
    found: List[Tuple[str, int]] = []

    def visit(prefix: str, value) -> None:
        if isinstance(value, torch.Tensor):
            if value.is_floating_point() or value.is_complex():
                bad = int((~torch.isfinite(value)).sum())
                if bad:
                    found.append((prefix, bad))
        elif isinstance(value, dict):
            for k, v in value.items():
                visit(f"{prefix}.{k}" if prefix else str(k), v)
        elif isinstance(value, (list, tuple)):
            for k, v in enumerate(value):
                visit(f"{prefix}[{k}]", v)

    visit("", state)
    return found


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
        except (DataFormatError, UncertaintyCacheError) as err:
            _fail(err, EXIT_BAD_INPUT)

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
        try:
            super().train()
        except NonFiniteTrainingError as err:
            _fail(f"training stopped: {err}", EXIT_NON_FINITE)

    def _last_checkpoint_text(self) -> str:
        files = checkpoint_files(self.checkpoint_dir)
        return f"the last checkpoint is {files[0][1]}" if files else "no checkpoint was written"

    def train_iteration(self, step: int) -> TRAIN_INTERATION_OUTPUT:
        """nerfstudio 1.1.5's ``Trainer.train_iteration``, unchanged but for two checks: every loss
        term is finite before the backward pass, every gradient after it (without mixed precision)."""
        needs_zero = [
            group for group in self.optimizers.parameters.keys() if step % self.gradient_accumulation_steps[group] == 0
        ]
        self.optimizers.zero_grad_some(needs_zero)
        cpu_or_cuda_str: str = self.device.split(":")[0]
        cpu_or_cuda_str = "cpu" if cpu_or_cuda_str == "mps" else cpu_or_cuda_str

        with torch.autocast(device_type=cpu_or_cuda_str, enabled=self.mixed_precision):
            _, loss_dict, metrics_dict = self.pipeline.get_train_loss_dict(step=step)
            loss = functools.reduce(torch.add, loss_dict.values())
        self._check_losses(step, loss_dict)
        self.grad_scaler.scale(loss).backward()  # type: ignore
        if not self.mixed_precision:
            self._check_gradients(step, loss_dict)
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

    def _check_losses(self, step: int, loss_dict: Dict[str, torch.Tensor]) -> None:
        finite = torch.stack([torch.isfinite(v.detach()).all() for v in loss_dict.values()])
        if bool(finite.all()):
            return
        bad = [f"{name} = {float(v.detach().float().mean())}" for name, v in loss_dict.items()
               if not bool(torch.isfinite(v.detach()).all())]
        raise NonFiniteTrainingError(f"non-finite loss at step {step}: {', '.join(bad)}; nothing of this step was "
                                     f"saved ({self._last_checkpoint_text()}). Check the inputs and the loss "
                                     "multipliers, or lower the learning rate")

    def _check_gradients(self, step: int, loss_dict: Dict[str, torch.Tensor]) -> None:
        named = [(n, p.grad) for n, p in self.pipeline.named_parameters() if p.grad is not None]
        if not named or bool(torch.stack([torch.isfinite(g).all() for _, g in named]).all()):
            return
        bad = [n for n, g in named if not bool(torch.isfinite(g).all())]
        losses = ", ".join(f"{k} = {float(v.detach().float().mean()):.4g}" for k, v in loss_dict.items())
        raise NonFiniteTrainingError(f"non-finite gradient at step {step} in {len(bad)} parameter(s) (first: "
                                     f"{bad[0]}) while every loss term was finite ({losses}); the optimiser step was "
                                     f"not taken ({self._last_checkpoint_text()}). Lower the learning rate")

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
        lattice = self._xi_lattice()
        if lattice is not None:  # beside the pipeline's state: checkpoints still load strictly into casa-monosdf
            state[XI_LATTICE_KEY] = lattice.state_dict()
        from casa_plugin.fileio import atomic_write

        atomic_write(ckpt_path, lambda f: torch.save(state, f))
        if self.config.save_only_latest_checkpoint:
            for f in self.checkpoint_dir.glob("*.ckpt"):
                if f != ckpt_path:
                    f.unlink()

    def _load_checkpoint(self) -> None:
        """``--load-dir`` without ``--load-step``: the newest readable checkpoint (unreadable newer
        ones are named in a warning); otherwise the host's loading."""
        load_dir = self.config.load_dir
        if load_dir is None or self.config.load_step is not None:
            super()._load_checkpoint()
            return
        try:
            path, state = newest_readable_checkpoint(Path(load_dir), "cpu",
                                                     warn=lambda msg: CONSOLE.print(f"[yellow]casa: warning: {msg}"))
        except (FileNotFoundError, ValueError) as err:
            _fail(f"--load-dir: {err}", EXIT_BAD_INPUT)
            return
        bad = non_finite_tensors(state["pipeline"])
        if bad:
            _fail(f"--load-dir: {path} has NaN/Inf values in {len(bad)} tensor(s) (first: {bad[0][0]}): the run had "
                  "diverged; resume from an earlier copy or retrain", EXIT_BAD_INPUT)
        self._start_step = state["step"] + 1
        self.pipeline.load_pipeline(state["pipeline"], state["step"])
        self.optimizers.load_optimizers(state["optimizers"])
        if "schedulers" in state and self.config.load_scheduler:
            self.optimizers.load_schedulers(state["schedulers"])
        self.grad_scaler.load_state_dict(state["scalers"])
        self._restore_xi_lattice(state.get(XI_LATTICE_KEY))
        CONSOLE.print(f"Done loading Nerfstudio checkpoint from {path}")

    def _xi_lattice(self):
        """The CALADT field's xi lattice (``xi-points lattice``), else None."""
        field = getattr(getattr(self.pipeline, "model", None), "field", None)
        return getattr(field, "xi_lattice", None)

    def _restore_xi_lattice(self, saved) -> None:
        """A resumed run continues with the lattice of the interrupted one; a checkpoint without one
        (older, or written with another ``xi-points``) or for another lattice leaves it empty: it is then
        filled from the loaded field, as after a refresh."""
        lattice = self._xi_lattice()
        if lattice is None or saved is None:
            return
        device = next(self.pipeline.model.parameters()).device
        try:
            restored = lattice.load_state_dict(saved, device=device)
        except (KeyError, ValueError, TypeError, RuntimeError) as err:  # a damaged entry: the lattice is a cache, refill it
            lattice.clear()
            CONSOLE.print(f"[yellow]casa: warning: the checkpoint's xi lattice is unreadable ({err}); it starts empty "
                          "and is refilled from the loaded field")
            return
        if not restored:
            CONSOLE.print("[yellow]casa: warning: the checkpoint's xi lattice has another resolution, scene box or "
                          "refresh period than this run's; it starts empty and is refilled from the loaded field")


def trainer_target(config) -> None:
    """Make a TrainerConfig build a :class:`CasaTrainer`."""
    config._target = CasaTrainer
