"""The training step's one host read.

On a GPU every value the host reads stalls it until the step's work is done, so a casa training step reads the
device once, at its end: the finite flags of its loss terms and gradients (the trainer's check) together with
what the model asks for (:meth:`step_end_reads`, 0-d tensors: CALADT's xi lattice, the number of queued corners
at its fill steps), in one stacked tensor. The model then gets the numbers (:meth:`after_step_read`) and acts on
them (the lattice computes exactly that many corners, with no read of its own).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor


def read_step_end(model, flags: Sequence[Tensor]) -> bool:
    """Read ``flags`` (0-d bool tensors, True = finite) and the model's step-end values in one host sync; hand the
    values to the model when every flag holds. True when every flag holds."""
    reads = model.step_end_reads() if hasattr(model, "step_end_reads") else {}
    parts = [f.reshape(()).double() for f in flags] + [v.reshape(()).double() for v in reads.values()]
    if not parts:
        return True
    device = parts[0].device
    values = torch.stack([p.to(device) for p in parts]).tolist()  # the one host read
    finite = all(v == 1.0 for v in values[:len(flags)])
    if finite and reads:
        model.after_step_read(dict(zip(reads, values[len(flags):])))
    return finite
