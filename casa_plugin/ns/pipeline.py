"""The casa methods' pipeline: nerfstudio's ``VanillaPipeline`` whose multi-process wrap also works on CPU.

nerfstudio 1.1.5 wraps the model with ``DDP(model, device_ids=[local_rank], ...)`` and waits on
``dist.barrier(device_ids=[local_rank])`` whenever ``world_size > 1``. ``device_ids`` is right for
a model on one GPU (NCCL), but torch refuses it for a CPU module ("device_ids ... only work with
single-device/multiple-device GPU modules"), so a gloo run on CPU fails before its first step.

Here, for a model that is not on CUDA, the host builds the pipeline as for a single process (the
same datamanager and model; the only use nerfstudio makes of ``world_size`` there is the number
of image-loading threads, 4 per process instead of 4 x world_size, which suits a CPU) and the model
is then wrapped exactly as the host does it but without device ids: ``DDP(model, find_unused_parameters=True)`` (parameters and buffers are
broadcast from rank 0; gradients are all-reduced over gloo in every backward pass). On CUDA the
host's code runs unchanged. ``patches/0006-distributed-cpu-gloo.patch`` is the same fix upstream.

It is a subclass selected by the method configs (``VanillaPipelineConfig._target``): the wrap
happens at the end of the host's ``__init__``, where no callback can reach.

**Every loader sees the trained model.** nerfstudio's own tools (``ns-viewer``, ``ns-render``,
``ns-export``, through ``eval_setup``) build the pipeline without the trainer, so the model never
learns the run's number of steps and tau stays 0 (CALADT's gate closed: another model than the one
trained). The pipeline's state therefore carries the run's total steps (``TOTAL_STEPS_KEY``, written
by :meth:`state_dict`), and :meth:`load_pipeline`, which every loader calls with the checkpoint's
step, sets the total before the host restores the step: tau = step / total, as in training.

**CASA turned on in a trained run.** The state also carries the step tau counts from
(``START_STEP_KEY``, :class:`~casa_plugin.ns.progress.TrainingProgress`); a casa-sdf checkpoint of
before the start step was kept counts from 0, as it was trained. A new training from a checkpoint
without casa's progress (a casa-monosdf run, whose model has no curriculum) starts the curriculum
at its first step: casa's trainer decides that (:meth:`~casa_plugin.ns.trainer.CasaTrainer._load_checkpoint`),
because only it knows whether a load starts a new run or continues one.
"""

from __future__ import annotations

import typing
from typing import Any, Dict, Literal, Optional

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP

from nerfstudio.models.base_model import Model
from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig


def _is_cuda(device) -> bool:
    return torch.device(device).type == "cuda"


#: pipeline-state entry (beside the model's parameters) with the run's max_num_iterations: tau's denominator
TOTAL_STEPS_KEY = "_casa_total_steps"
#: pipeline-state entry with the step tau counts from (the step CASA was turned on)
START_STEP_KEY = "_casa_start_step"


class CasaPipeline(VanillaPipeline):
    """VanillaPipeline with a DDP wrap that also works for a CPU model (gloo), and whose checkpoints carry the run's
    total steps so that every loader restores tau; see the module doc."""

    def __init__(self, config: VanillaPipelineConfig, device: str, test_mode: Literal["test", "val", "inference"] = "val",
                 world_size: int = 1, local_rank: int = 0, grad_scaler: Optional[object] = None) -> None:
        if world_size <= 1 or _is_cuda(device):
            super().__init__(config, device, test_mode=test_mode, world_size=world_size, local_rank=local_rank,
                             grad_scaler=grad_scaler)
        else:
            # the host's construction as one process (it would wrap with device_ids=[local_rank] otherwise)
            super().__init__(config, device, test_mode=test_mode, world_size=1, local_rank=local_rank,
                             grad_scaler=grad_scaler)
            self.world_size = world_size
            self.datamanager.world_size = world_size
            self._model = typing.cast(Model, DDP(self._model, find_unused_parameters=True))
            dist.barrier()
        if hasattr(self.model, "setup_saua"):  # SAUA's one setup step: the model and its data both exist here
            self.model.setup_saua(self.datamanager)

    def state_dict(self, *args, **kwargs):
        state = super().state_dict(*args, **kwargs)
        total = getattr(self.model, "total_steps", None)
        if total is not None and not args and not kwargs.get("destination"):
            state[TOTAL_STEPS_KEY] = torch.tensor(int(total), dtype=torch.int64, device="cpu")
            state[START_STEP_KEY] = torch.tensor(int(self.model.training_progress.start_step), dtype=torch.int64,
                                                 device="cpu")
        return state

    def load_pipeline(self, loaded_state: Dict[str, Any], step: int) -> None:
        """The host's loading, after setting the model's total steps from the checkpoint (then tau = step / total
        for nerfstudio's eval_setup, casa's loader, a resumed run and every DDP rank alike)."""
        loaded_state = dict(loaded_state)
        total, start = (_pop_entry(loaded_state, key) for key in (TOTAL_STEPS_KEY, START_STEP_KEY))
        progress = getattr(self.model, "training_progress", None)
        if progress is not None:
            if total is not None:
                self.model.set_total_steps(int(total))
            progress.set_start_step(int(start) if start is not None else 0)
        super().load_pipeline(loaded_state, step)


def has_casa_progress(pipeline_state: Dict[str, Any]) -> bool:
    """Whether a checkpoint's pipeline state carries casa's training progress (a casa-sdf run's)."""
    return TOTAL_STEPS_KEY in pipeline_state or "module." + TOTAL_STEPS_KEY in pipeline_state


def _pop_entry(state: Dict[str, Any], key: str):
    """Remove ``key`` (or its DDP-prefixed ``module.key``) from a pipeline state; its value, or None."""
    found = None
    for name in (key, "module." + key):
        value = state.pop(name, None)
        found = value if value is not None else found
    return found

