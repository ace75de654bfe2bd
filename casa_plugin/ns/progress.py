"""Training progress tau = (step - start step) / total steps, in [0, 1]: one owner for both methods' schedules.

CALADT's gate g(tau) opens with it and SAUA's annealing w_prior(r, tau) decays with it; both read
the same :class:`TrainingProgress`, which the model advances before every training iteration (and
on checkpoint load). ``total_steps`` is the run's ``max_num_iterations`` (a resumed run keeps its
original one, so tau follows the uninterrupted schedule). ``start_step`` is the step CASA was turned
on: 0 for a run trained from scratch; the first step trained when a casa-sdf run starts from a
checkpoint that holds no CASA state (a casa-monosdf run, say), so that its curriculum starts at
tau = 0 there instead of at loaded step / total (clipped to 1). Checkpoints carry both
(:mod:`casa_plugin.ns.pipeline`), so a resume and every loader see the same tau.
"""

from __future__ import annotations

from typing import Optional


class TrainingProgress:
    """tau of the current step; 0 until the total is known."""

    def __init__(self) -> None:
        self.total_steps: Optional[int] = None
        #: the step tau counts from (the step CASA was turned on)
        self.start_step = 0
        self.tau = 0.0

    def set_total_steps(self, total_steps: int) -> None:
        """Number of training iterations tau is measured against."""
        self.total_steps = max(int(total_steps), 1)

    def set_start_step(self, start_step: int) -> None:
        """The step tau counts from (0: the run's own first step)."""
        self.start_step = max(int(start_step), 0)

    @property
    def end_step(self) -> Optional[int]:
        """The step after the last one of the schedule (start + total), or None while the total is unknown."""
        return None if self.total_steps is None else self.start_step + self.total_steps

    def update(self, step: int) -> None:
        """tau = (step - start_step) / total_steps (clipped to [0, 1]); unchanged while the total is unknown."""
        if self.total_steps is not None:
            self.set_tau((step - self.start_step) / self.total_steps)

    def set_tau(self, tau: float) -> None:
        """Set tau directly (diagnostics and tests), clipped to [0, 1]."""
        self.tau = min(max(float(tau), 0.0), 1.0)

    def __repr__(self) -> str:
        return f"TrainingProgress(tau={self.tau:.4f}, start_step={self.start_step}, total_steps={self.total_steps})"


__all__ = ["TrainingProgress"]
