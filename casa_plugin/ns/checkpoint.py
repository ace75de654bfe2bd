"""Load a trained casa pipeline from nerfstudio's ``config.yml`` and its latest checkpoint.

Like nerfstudio's ``eval_setup`` but: the device is chosen here (CPU when CUDA is absent,
whatever the training machine was), the checkpoint is read with
``torch.load(weights_only=True)``, and failures say which file and what to do.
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
        """4x4 transform from the field frame to the metric GT frame (see casa_plugin.core.frames)."""
        from casa_plugin.core.frames import field_to_gt

        outputs = self.pipeline.datamanager.train_dataparser_outputs
        worldtogt = outputs.metadata.get("worldtogt", np.eye(4).tolist())
        return field_to_gt(worldtogt, outputs.dataparser_transform.numpy(), float(outputs.dataparser_scale))


def _load_checkpoint(path: Path, device: str) -> dict:
    """``torch.load(weights_only=True)``; checkpoints written with nerfstudio's own cosine
    scheduler hold numpy float scalars in the scheduler state, so those two data-only numpy
    types (and nothing else) are allow-listed for them."""
    import pickle

    try:
        return torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError:
        numpy_scalar_types = [np.core.multiarray.scalar, np.dtype, type(np.dtype(np.float64))]
        with torch.serialization.safe_globals(numpy_scalar_types):
            return torch.load(path, map_location=device, weights_only=True)


def load_run(config_path: Path, device: Optional[str] = None) -> LoadedRun:
    import yaml

    from nerfstudio.engine.trainer import TrainerConfig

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
    ckpts = sorted(ckpt_dir.glob("step-*.ckpt")) if ckpt_dir.is_dir() else []
    if not ckpts:
        raise CheckpointError(f"no checkpoint (step-*.ckpt) in {ckpt_dir}: training has not saved one yet")
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    config.machine.device_type = "cuda" if device.startswith("cuda") else "cpu"
    pipeline = config.pipeline.setup(device=device, test_mode="inference")
    pipeline.eval()
    state = _load_checkpoint(ckpts[-1], device)
    if hasattr(pipeline.model, "set_total_steps"):  # tau = step / max_num_iterations (CALADT's gate)
        pipeline.model.set_total_steps(config.max_num_iterations)
    pipeline.load_pipeline(state["pipeline"], state["step"])
    return LoadedRun(config=config, pipeline=pipeline, step=int(state["step"]), checkpoint=ckpts[-1],
                     max_num_iterations=int(config.max_num_iterations))
