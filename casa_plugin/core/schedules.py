"""Learning-rate schedule of the paper (linear warm-up, then cosine decay), as plain floats."""

from __future__ import annotations

import math


def warmup_cosine_factor(step: int, warm_up_end: int, alpha: float, max_steps: int) -> float:
    """Multiplier of the base learning rate at ``step``.

        f(step) = step / warm_up_end                                       if step < warm_up_end
        f(step) = alpha + (1 - alpha) (1 + cos(pi p)) / 2,  p = (step - warm_up_end) / (max_steps - warm_up_end)

    The paper: base 5e-4, warm_up_end 5000, alpha 0.05 (-> 2.5e-5 at max_steps = 240k).
    Returns a Python float (nerfstudio's own version returns numpy scalars, which end up in
    the scheduler's state and make ``torch.load(weights_only=True)`` refuse the checkpoint).

    Example: warm_up_end = 10, alpha = 0.05, max_steps = 110: f(5) = 0.5, f(60) = 0.525, f(110) = 0.05.
    """
    if step < warm_up_end:
        return step / warm_up_end
    if max_steps <= warm_up_end:  # no cosine phase left (a schedule as short as its warm-up): its end value
        return alpha
    progress = (step - warm_up_end) / (max_steps - warm_up_end)
    return alpha + (1.0 - alpha) * (math.cos(math.pi * progress) + 1.0) * 0.5
