"""What every row x seed of one ``casa ablate`` shares, as one frozen value handed from the command line to the
runner, the row runs and the SLURM jobs (:class:`StudySettings`), and how the runner runs them
(:class:`RunnerSettings`). A new option is a field here and the place that reads it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from casa_plugin.experiments.recipes import follow_budget
from casa_plugin.experiments.stages import budget_flags


@dataclass(frozen=True)
class StudySettings:
    """The settings every row x seed of a study trains, meshes and evaluates with.

    ``data``: the dataset (with gt_mesh.ply); ``out``: the study's folder; ``recipe``: a recipe of configs/;
    ``iterations``: the step budget (None: the recipe's); ``resolution``: the marching-cubes grid; ``extra``:
    ns-train flags for every row; ``curve_every``: also mesh and evaluate every N-th step's checkpoint;
    ``threads``: OpenMP threads of each row's children (None: this process's environment)."""

    data: Path
    out: Path
    recipe: str = "cpu"
    iterations: Optional[int] = None
    resolution: int = 256
    extra: Tuple[str, ...] = ()
    curve_every: Optional[int] = None
    threads: Optional[int] = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "data", Path(self.data))
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "extra", tuple(self.extra))

    @property
    def thresholds(self) -> Path:
        """The study's region thresholds (``casa regions fit`` on the dataset's GT, once per study)."""
        return self.out / "region_thresholds.json"

    def with_threads(self, threads: Optional[int]) -> "StudySettings":
        return dataclasses.replace(self, threads=threads)

    def row_flags(self, row: Dict[str, Any], seed: int, xi_constant: Optional[List[str]] = None) -> List[str]:
        """The ns-train flags of one row x seed, in the order the training gets them: the row's, the seed, the
        budget (and a checkpoint at its end), ``xi_constant`` (a xi_constant_from row's flag pair), the flags for
        every row, then what the recipe derives from the budget (explicit: a row's flags say all it trains
        with)."""
        flags: List[str] = [*row["argv"], "--machine.seed", str(seed)]
        if self.iterations is not None:
            flags += [*budget_flags(self.iterations), "--steps-per-save", str(self.iterations)]
        flags += list(xi_constant or [])
        flags += list(self.extra)
        return flags + follow_budget(self.recipe, flags)


@dataclass(frozen=True)
class RunnerSettings:
    """How ``casa ablate`` runs a study: ``jobs`` row x seed runs at once on this machine, or ``slurm``
    (:class:`~.ablation_jobs.SlurmSettings`) jobs; ``wait`` for another runner's lock instead of refusing;
    ``report_only``: train nothing, write the tables from the results already there."""

    jobs: int = 1
    slurm: Any = None
    wait: bool = False
    report_only: bool = False


__all__ = ["RunnerSettings", "StudySettings"]
