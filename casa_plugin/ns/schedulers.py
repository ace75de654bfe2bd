"""nerfstudio scheduler config for the paper's warm-up + cosine schedule, checkpoint-safe.

Same schedule and options as nerfstudio's ``CosineDecaySchedulerConfig`` (subclassed), but
the multiplier is a Python float (``casa_plugin.core.schedules``): nerfstudio 1.1.5's returns
numpy scalars, which are stored in the scheduler state of every checkpoint, and torch >= 2.6
then refuses to ``torch.load`` the checkpoint with ``weights_only=True`` (so ``--load-dir``
resume fails; see patches/0005).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

from torch.optim import Optimizer, lr_scheduler

from nerfstudio.engine.schedulers import CosineDecayScheduler, CosineDecaySchedulerConfig

from casa_plugin.core.schedules import warmup_cosine_factor


@dataclass
class WarmupCosineSchedulerConfig(CosineDecaySchedulerConfig):
    """Linear warm-up to the base lr over warm_up_end steps, then cosine decay to learning_rate_alpha x lr."""

    _target: Type = field(default_factory=lambda: WarmupCosineScheduler)


class WarmupCosineScheduler(CosineDecayScheduler):
    config: WarmupCosineSchedulerConfig

    def get_scheduler(self, optimizer: Optimizer, lr_init: float) -> lr_scheduler.LRScheduler:
        cfg = self.config
        return lr_scheduler.LambdaLR(
            optimizer,
            lr_lambda=lambda step: warmup_cosine_factor(step, cfg.warm_up_end, cfg.learning_rate_alpha, cfg.max_steps),
        )
