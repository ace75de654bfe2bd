"""A training's run folder (``OUT/<experiment>/<method>/<timestamp>/``): its names, whether it holds a run,
and replacing one on request.

What a casa training leaves there: nerfstudio's ``config.yml``, the checkpoints in ``nerfstudio_models/``,
TensorBoard's event files, and casa's own records (the reproducing command, SAUA's prior mass, CALADT's xi
statistics); beside it, a study row keeps its status, mesh and scores. This module is the one place that
names them. A folder *holds a run* when it has a checkpoint: a new training into it is refused unless it
resumes that run or the user asked to replace it (``--overwrite``). The files of a training that saved no
checkpoint (it failed or was refused before its first one) hold nothing to resume and are replaced, with a
line. Replacing removes exactly those entries and nothing else the folder holds. Standard library only: every
layer may import it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import List

#: nerfstudio's config of the run
CONFIG_FILE = "config.yml"
#: nerfstudio's checkpoint folder (``TrainerConfig.relative_model_dir``'s default)
MODEL_DIR = "nerfstudio_models"
#: the prefix of TensorBoard's event files (``logging.relative_log_dir`` defaults to the run folder)
EVENTS_PREFIX = "events.out.tfevents."
#: casa's records of a run: the reproducing command, SAUA's prior mass, CALADT's xi statistics
COMMAND_FILE, SAUA_MASS_FILE, CALADT_XI_FILE = "casa_command.json", "saua_mass.json", "caladt_xi.json"
CASA_RECORDS = (COMMAND_FILE, SAUA_MASS_FILE, CALADT_XI_FILE)

#: what casa ablate and casa demo keep beside a run (a study row's folder): the row's status, its mesh and the
#: mesh's scores
STATUS_FILE, MESH_FILE, METRICS_FILE = "status.json", "mesh.ply", "metrics.json"


def holds_run(folder: Path) -> bool:
    """True when ``folder`` holds a training's checkpoint (``MODEL_DIR/step-N.ckpt``)."""
    models = Path(folder) / MODEL_DIR
    return models.is_dir() and any(name.startswith("step-") and name.endswith(".ckpt") for name in os.listdir(models))


def run_entries(folder: Path) -> List[Path]:
    """The entries of ``folder`` that belong to a training (what :func:`remove_run` removes)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    names = {CONFIG_FILE, MODEL_DIR, *CASA_RECORDS}
    return sorted(folder / name for name in os.listdir(folder) if name in names or name.startswith(EVENTS_PREFIX))


def remove_run(folder: Path) -> List[Path]:
    """Remove the training's entries of ``folder`` (config, checkpoints, event files, casa's records); returns them."""
    removed = run_entries(folder)
    for path in removed:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)
    return removed


__all__ = ["CALADT_XI_FILE", "CASA_RECORDS", "COMMAND_FILE", "CONFIG_FILE", "EVENTS_PREFIX", "MESH_FILE", "METRICS_FILE",
           "MODEL_DIR", "SAUA_MASS_FILE", "STATUS_FILE", "holds_run", "remove_run", "run_entries"]
