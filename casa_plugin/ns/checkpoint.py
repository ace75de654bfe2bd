"""Load a trained casa pipeline from nerfstudio's ``config.yml`` and its latest checkpoint.

Like nerfstudio's ``eval_setup`` but: the device is chosen here (CPU when CUDA is absent,
whatever the training machine was), the checkpoint is the newest readable one, read with
``torch.load(weights_only=True)``, a checkpoint with NaN/Inf parameters is refused, and
failures say which file and what to do.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch


class CheckpointError(RuntimeError):
    """A config/checkpoint problem the user can act on."""


@dataclass
class LoadedRun:
    config: object  # nerfstudio TrainerConfig
    pipeline: object  # nerfstudio Pipeline
    step: int
    checkpoint: Path
    max_num_iterations: int

    @property
    def finished(self) -> bool:
        """True when the checkpoint is from the last training step (not a half-trained state)."""
        return self.step >= self.max_num_iterations - 1

    @property
    def field_to_gt(self) -> np.ndarray:
        """4x4 transform from the field frame to the metric GT frame (see casa_plugin.geometry.frames)."""
        from casa_plugin.geometry.frames import field_to_gt

        outputs = self.pipeline.datamanager.train_dataparser_outputs
        worldtogt = outputs.metadata.get("worldtogt", np.eye(4).tolist())
        return field_to_gt(worldtogt, outputs.dataparser_transform.numpy(), float(outputs.dataparser_scale))


def _load_checkpoint(path: Path, device: str) -> dict:
    """``torch.load(weights_only=True)`` of one checkpoint (numpy scalars of nerfstudio's own
    scheduler allow-listed; see ``casa_plugin.ns.trainer.load_state``)."""
    from casa_plugin.ns.trainer import load_state

    return load_state(path, device)


def _step_checkpoint(folder: Path, step: int, device: str):
    """The checkpoint of ``step`` in ``folder`` and its state (the steps there are named when it is missing)."""
    from casa_plugin.ns.trainer import checkpoint_files, load_state

    files = dict(checkpoint_files(folder))
    if step not in files:
        raise FileNotFoundError(f"no checkpoint of step {step} in {folder} (steps there: "
                                f"{', '.join(str(s) for s in sorted(files)) or 'none'}); keep intermediate checkpoints "
                                "with --steps-per-save N --save-only-latest-checkpoint False")
    try:
        return files[step], load_state(files[step], device)
    except Exception as err:  # noqa: BLE001 - any failure to read means the file is unusable
        raise ValueError(f"{files[step]} cannot be read ({type(err).__name__}: {err})") from None


def load_run(config_path: Path, device: Optional[str] = None, step: Optional[int] = None) -> LoadedRun:
    """The run's pipeline with its newest READABLE checkpoint (unreadable newer ones are named in a
    warning on stderr), or with the checkpoint of ``step``. Refused with a CheckpointError: no config,
    no checkpoint, none readable, no checkpoint of that step, or a checkpoint with NaN/Inf parameters
    (a diverged run)."""
    import yaml

    from nerfstudio.engine.trainer import TrainerConfig

    from casa_plugin.dataset.validate import DataFormatError
    from casa_plugin.ns.trainer import newest_readable_checkpoint, non_finite_tensors

    config_path = Path(config_path)
    if not config_path.is_file():
        raise CheckpointError(f"{config_path} not found: pass the config.yml that ns-train / casa train wrote")
    # nerfstudio's own format: YAML with python-object tags (only load configs you wrote)
    config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    if not isinstance(config, TrainerConfig):
        raise CheckpointError(f"{config_path} is not a nerfstudio TrainerConfig")
    # checkpoints sit next to the config (also when the run folder was moved or cwd differs)
    ckpt_dir = config_path.parent / config.relative_model_dir
    if not ckpt_dir.is_dir():
        ckpt_dir = config.get_checkpoint_dir()
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        if step is None:
            ckpt, state = newest_readable_checkpoint(ckpt_dir, device)
        else:
            ckpt, state = _step_checkpoint(ckpt_dir, step, device)
    except (FileNotFoundError, ValueError) as err:
        raise CheckpointError(str(err)) from None
    bad = non_finite_tensors(state["pipeline"])
    if bad:
        total = sum(n for _, n in bad)
        raise CheckpointError(f"{ckpt} has {total} NaN/Inf values in {len(bad)} parameter tensor(s) (first: "
                              f"{bad[0][0]}): the run diverged, there is no surface to extract; retrain (casa's trainer "
                              "stops at the first non-finite loss and names it)")
    config.machine.device_type = "cuda" if device.startswith("cuda") else "cpu"
    try:
        pipeline = config.pipeline.setup(device=device, test_mode="inference")
    except DataFormatError as err:
        raise CheckpointError(f"the run's dataset: {err}") from None
    pipeline.eval()
    if hasattr(pipeline.model, "set_total_steps"):  # tau = step / max_num_iterations (CALADT's gate)
        pipeline.model.set_total_steps(config.max_num_iterations)
    pipeline.load_pipeline(state["pipeline"], state["step"])
    return LoadedRun(config=config, pipeline=pipeline, step=int(state["step"]), checkpoint=ckpt,
                     max_num_iterations=int(config.max_num_iterations))
