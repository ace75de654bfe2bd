"""A run's checkpoints: finding, reading and checking ``nerfstudio_models/step-N.ckpt``.

* **Checkpoints are read weights-only** (:func:`load_state`: ``torch.load(weights_only=True)``, with
  only the numpy scalar types of nerfstudio's own scheduler state allow-listed), whatever
  ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD`` says.
* **The newest readable checkpoint** is the one used (:func:`newest_readable_checkpoint`: unreadable
  newer ones and ones that carry code are named in a warning), and one holding NaN/Inf is refused
  ("the run diverged").
* Importing it loads neither torch nor nerfstudio (the ablation runner reads checkpoint names with it).

A run's ``config.yml`` and its trained pipeline are read by :mod:`casa_plugin.ns.run_reader`.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np

#: ``step-N.ckpt``, the names nerfstudio's trainer gives checkpoints
CHECKPOINT_PATTERN = re.compile(r"^step-(\d+)\.ckpt$")


class CheckpointError(RuntimeError):
    """A config/checkpoint problem the user can act on (one line: what, which file, what to do)."""


# ----------------------------------------------------------------------------- checkpoints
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
    ``weights_only=True`` is explicit, so ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD`` does not apply (torch
    honours it only where the caller left ``weights_only`` unset).
    """
    import pickle

    import torch

    from casa_plugin.core.state_dicts import CarriesCode, UnsafeOrBroken

    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError:
        numpy_scalar_types = [np.core.multiarray.scalar, np.dtype, type(np.dtype(np.float64))]
        with torch.serialization.safe_globals(numpy_scalar_types):
            try:
                state = torch.load(path, map_location=device, weights_only=True)
            except pickle.UnpicklingError as err:  # torch's text is many lines and advises weights_only=False
                why = UnsafeOrBroken(err)
                raise (CarriesCode if why.carries_code else ValueError)(str(why)) from None
    if not isinstance(state, dict) or "pipeline" not in state or "step" not in state:
        raise ValueError("not a nerfstudio checkpoint (no 'pipeline'/'step')")
    return state


def newest_readable_checkpoint(folder: Path, device: str = "cpu", warn=None) -> Tuple[Path, dict]:
    """The newest ``step-*.ckpt`` of ``folder`` that loads, and its state.

    Unreadable newer files (empty, truncated, not a checkpoint) and files that carry code (a pickle
    with objects the weights-only reader refuses) are reported through ``warn`` by name, each as
    what it is. Raises FileNotFoundError when the folder has no checkpoint and ValueError when
    none is readable; both messages name the folder and the files.
    """
    from casa_plugin.core.state_dicts import CarriesCode

    warn = warn or (lambda msg: print(f"casa: warning: {msg}", file=sys.stderr, flush=True))
    files = checkpoint_files(folder)
    if not files:
        raise FileNotFoundError(f"no checkpoint (step-*.ckpt) in {folder}: training has not saved one yet")
    bad, unsafe = [], []
    for _, path in files:
        try:
            state = load_state(path, device)
        except CarriesCode:
            warn(f"skipping checkpoint {path}: it carries code (a pickle with objects the weights-only reader "
                 "refuses): do not load it; delete it or retrain")
            unsafe.append(path.name)
            continue
        except Exception as err:  # noqa: BLE001 - any failure to read means: skip this file
            reason = f"{type(err).__name__}: {err}".strip().splitlines()[0][:160]
            warn(f"skipping unreadable checkpoint {path} ({reason})")
            bad.append(path.name)
            continue
        return path, state
    why = []
    if unsafe:
        them = "it" if len(unsafe) == 1 else "them"
        why.append(f"{', '.join(unsafe)} {'carries' if len(unsafe) == 1 else 'carry'} code (a pickle with objects the "
                   f"weights-only reader refuses): do not load {them}; delete {them} or retrain")
    if bad:
        why.append(f"{', '.join(bad)} cannot be read (an interrupted write?); retrain, or restore a copy of the "
                   "checkpoint")
    raise ValueError(f"no readable checkpoint in {folder}: {'; '.join(why)}")


def step_checkpoint(folder: Path, step: int, device: str = "cpu") -> Tuple[Path, dict]:
    """The checkpoint of ``step`` in ``folder`` and its state (the steps there are named when it is missing)."""
    files = dict(checkpoint_files(folder))
    if step not in files:
        raise FileNotFoundError(f"no checkpoint of step {step} in {folder} (steps there: "
                                f"{', '.join(str(s) for s in sorted(files)) or 'none'}); keep intermediate checkpoints "
                                "with --steps-per-save N --save-only-latest-checkpoint False")
    from casa_plugin.core.state_dicts import CarriesCode

    try:
        return files[step], load_state(files[step], device)
    except CarriesCode as err:  # refused: it would run code
        raise ValueError(f"{files[step]}: {err}") from None
    except Exception as err:  # noqa: BLE001 - any failure to read means the file is unusable
        reason = f"{type(err).__name__}: {err}".strip().splitlines()[0][:200]
        raise ValueError(f"{files[step]} cannot be read ({reason}; an interrupted write?): restore a copy of the "
                         "checkpoint, or retrain") from None


def non_finite_tensors(state: Dict[str, object]) -> List[Tuple[str, int]]:
    """(name, count of NaN/Inf values) of the floating tensors of a (nested) state dict that have any."""
    import torch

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


def diverged_message(path: Path, bad: List[Tuple[str, int]]) -> str:
    total = sum(n for _, n in bad)
    return (f"{path} has {total} NaN/Inf values in {len(bad)} parameter tensor(s) (first: {bad[0][0]}): the run "
            "diverged; retrain, or use an earlier checkpoint (casa's trainer stops at the first non-finite loss and "
            "names it)")
