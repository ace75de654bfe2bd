"""A minimal in-process training loop over a casa TrainerConfig, for tests and benchmarks.

It runs the same per-step code as nerfstudio's ``Trainer.train_iteration`` (callbacks before
the iteration, ``pipeline.get_train_loss_dict``, the sum of the loss dict, backward,
optimizer and scheduler steps) without writers, viewer or checkpoints, so that two
methods can be stepped side by side in one process on identical batches.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Dict, Optional

import torch

from nerfstudio.engine.callbacks import TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.engine.optimizers import Optimizers

from casa_plugin.ns.step_end import read_step_end


@dataclass
class StepResult:
    loss: float
    loss_dict: Dict[str, float]


def seed_everything(seed: int) -> None:
    """Seed every RNG a training step draws from: torch (pixel and NeuS samplers), python's
    ``random`` (nerfstudio's image cache order) and numpy."""
    import random

    import numpy as np

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class Harness:
    """``Harness(config, device).step(step)`` = one nerfstudio training iteration."""

    def __init__(self, config, device: str = "cpu", seed: Optional[int] = None) -> None:
        if seed is not None:
            seed_everything(seed)
        self.config = config
        self.device = device
        self.pipeline = config.pipeline.setup(device=device, test_mode="val")
        self.pipeline.train()
        self.optimizers = Optimizers(config.optimizers.copy(), self.pipeline.get_param_groups())
        # the callbacks read only trainer.config (e.g. max_num_iterations for CALADT's tau)
        attrs = TrainingCallbackAttributes(optimizers=self.optimizers, grad_scaler=None, pipeline=self.pipeline,
                                           trainer=SimpleNamespace(config=config))
        self.callbacks = self.pipeline.get_training_callbacks(attrs)

    def step(self, step: int) -> StepResult:
        for callback in self.callbacks:
            callback.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
        self.optimizers.zero_grad_all()
        _, loss_dict, _ = self.pipeline.get_train_loss_dict(step=step)
        loss = functools.reduce(torch.add, loss_dict.values())
        loss.backward()
        read_step_end(self.pipeline.model, [torch.isfinite(loss)])  # as the trainer's step: the lattice's fills
        self.optimizers.optimizer_step_all()
        self.optimizers.scheduler_step_all(step)
        for callback in self.callbacks:
            callback.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
        return StepResult(loss=float(loss.item()), loss_dict={k: float(v.item()) for k, v in loss_dict.items()})
