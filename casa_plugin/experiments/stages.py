"""The stages every experiment runs: train (ns-train's config for a method + recipe), extract the
mesh, evaluate it. ``casa train`` / ``casa demo`` run them in-process, ``casa ablate`` runs the
same commands in subprocesses (a crash fails one row only), the benchmarks call these functions.

The training budget is ONE flag pair: ``--max-num-iterations N`` and the field optimiser's
learning-rate schedule length ``--optimizers.fields.scheduler.max-steps N`` (the cosine decay
must end where training ends); :func:`budget_flags` is the only place that writes it.
"""

from __future__ import annotations

import contextlib
import shlex
from pathlib import Path
from typing import Iterator, List, Optional

from casa_plugin.ns.methods import METHODS  # re-exported: the command line's choices
from casa_plugin.run_folder import CONFIG_FILE


def budget_flags(iterations: int) -> List[str]:
    """ns-train flags for a budget of ``iterations`` steps: the step count and the LR schedule's end."""
    return ["--max-num-iterations", str(iterations), "--optimizers.fields.scheduler.max-steps", str(iterations)]


def trainer_argv(method: str, recipe: str, data: Optional[Path], output_dir: Path,
                 experiment_name: Optional[str], timestamp: str, extra: List[str]) -> List[str]:
    """The ns-train argument list (without the method name) that ``casa train`` runs: the recipe's
    flags, its settings that follow the budget ``extra`` sets (:func:`~.recipes.follow_budget`), the
    dataset, the output folder, ``--vis tensorboard`` unless ``extra`` names a viewer, then ``extra``
    (which overrides the recipe)."""
    from casa_plugin.experiments.recipes import follow_budget, recipe_flags

    argv = recipe_flags(recipe) + follow_budget(recipe, extra)
    if data is not None:
        argv += ["--pipeline.datamanager.data", str(data)]  # what ns-train's --data alias sets
        argv += ["--experiment-name", experiment_name or Path(data).resolve().name]
    argv += ["--output-dir", str(output_dir), "--timestamp", timestamp]
    if "--vis" not in extra:
        argv += ["--vis", "tensorboard"]
    return argv + extra


def build_config(method: str, argv: List[str]):
    """Parse ``argv`` against the method's defaults exactly as ns-train would (tyro)."""
    import tyro

    from casa_plugin.ns.method_configs import method_trainer_config

    default = method_trainer_config(method)
    # ns-train parses with FlagConversionOff (booleans take explicit True/False values)
    return tyro.cli(tyro.conf.FlagConversionOff[type(default)], default=default, args=argv)


def validate_training_data(config) -> None:
    """Validate the dataset a parsed TrainerConfig reads (cameras, images, priors, pairs, paths).

    Raises:
        DataFormatError: the dataset's first problem, one line.
    """
    from casa_plugin.dataset.validate import validate_dataset
    from casa_plugin.ns.data import CasaDataParserConfig

    datamanager = config.pipeline.datamanager
    parser = datamanager.dataparser
    if not isinstance(parser, CasaDataParserConfig):
        return
    data = getattr(datamanager, "data", None) or parser.data
    validate_dataset(Path(data), allow_external_paths=parser.allow_external_paths,
                     include_mono_prior=parser.include_mono_prior)


class RunFolderTaken(RuntimeError):
    """A training was asked to write into a run folder that holds another run (or that another training holds)."""


@contextlib.contextmanager
def own_run_folder(run_dir: Path, overwrite: bool = False, resume: bool = False,
                   owner: str = "casa train") -> Iterator[Path]:
    """Hold ``run_dir`` for one training: a lock with this process's PID and host (a second training into it is
    refused while this one runs), and a folder that holds a run (a checkpoint:
    :func:`casa_plugin.run_folder.holds_run`) is refused unless ``resume`` (continue that run) or ``overwrite``
    (its config, checkpoints, event files and casa's records are removed first, and named). A refusal deletes
    nothing. The files of a training that saved no checkpoint are replaced, with a line; those of a training
    refused at its setup (exit status REFUSED, no checkpoint) are removed when it stops.

    Raises:
        RunFolderTaken: the folder is held by another training, or holds a run and neither flag was given.
    """
    from casa_plugin.experiments.output_lock import TRAIN_LOCK_FILE, LockHeld, OutputLock
    from casa_plugin.run_folder import holds_run, remove_run, run_entries

    run_dir = Path(run_dir)
    lock = OutputLock(run_dir, lock_file=TRAIN_LOCK_FILE, owner=owner)
    try:
        lock.acquire()
    except LockHeld as err:
        raise RunFolderTaken(str(err)) from None
    try:
        if not resume and holds_run(run_dir):
            if not overwrite:
                held = ", ".join(p.name for p in run_entries(run_dir))
                raise RunFolderTaken(
                    f"{run_dir} already holds a run ({held}); nothing was changed. Continue it with `casa train "
                    f"--resume {shlex.quote(str(run_dir))}`, train into another folder (--timestamp NAME), or replace "
                    "it with --overwrite")
            removed = remove_run(run_dir)
            print(f"{owner}: replacing the run in {run_dir} (removed {', '.join(p.name for p in removed)})",
                  flush=True)
        elif not resume and run_entries(run_dir):  # a training that saved no checkpoint: nothing to resume
            removed = remove_run(run_dir)
            print(f"{owner}: {run_dir} held a training that saved no checkpoint; replacing its files (removed "
                  f"{', '.join(p.name for p in removed)})", flush=True)
        try:
            yield run_dir
        except SystemExit as stop:  # the training refused its setup (a checkpoint that does not fit, say)
            from casa_plugin import exit_codes

            if stop.code == exit_codes.REFUSED and not resume and not holds_run(run_dir):
                remove_run(run_dir)  # the config and records of a training that never ran: nothing is left
            raise
    finally:
        lock.release()


def train(config) -> Path:
    """Train a parsed TrainerConfig in this process (nerfstudio's ``ns-train`` main); returns its config.yml. casa
    owns this process (``casa train``, ``casa demo``, the trainings of ``casa ablate``): the allocator keeps freed
    memory (``casa_plugin.ns.host_memory``) unless ``CASA_MALLOC_TUNING=0``."""
    from nerfstudio.scripts.train import main as ns_train_main

    from casa_plugin.ns.host_memory import keep_freed_memory

    keep_freed_memory(by_default=True)
    ns_train_main(config)
    return config.get_base_dir() / CONFIG_FILE


__all__ = ["METHODS", "RunFolderTaken", "budget_flags", "build_config", "own_run_folder", "train", "trainer_argv",
           "validate_training_data"]
