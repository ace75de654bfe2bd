"""Training progress tau = step / total steps, in [0, 1]: one owner for both methods' schedules.

CALADT's gate g(tau) opens with it and SAUA's annealing w_prior(r, tau) decays with it; both read
the same :class:`TrainingProgress`, which the model advances before every training iteration (and
on checkpoint load). ``total_steps`` is the run's ``max_num_iterations`` (a resumed run keeps its
original one, so tau follows the uninterrupted schedule).
"""

from __future__ import annotations

from typing import Optional


class TrainingProgress:
    """tau of the current step; 0 until the total is known."""

    def __init__(self) -> None:
        self.total_steps: Optional[int] = None
        self.tau = 0.0

    def set_total_steps(self, total_steps: int) -> None:
        """Number of training iterations tau is measured against."""
        self.total_steps = max(int(total_steps), 1)

    def update(self, step: int) -> None:
        """tau = step / total_steps (clipped to [0, 1]); unchanged while the total is unknown."""
        if self.total_steps is not None:
            self.set_tau(step / self.total_steps)

    def set_tau(self, tau: float) -> None:
        """Set tau directly (diagnostics and tests), clipped to [0, 1]."""
        self.tau = min(max(float(tau), 0.0), 1.0)

    def __repr__(self) -> str:
        return f"TrainingProgress(tau={self.tau:.4f}, total_steps={self.total_steps})"


__all__ = ["TrainingProgress"]
