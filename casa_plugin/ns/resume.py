"""Resume a run to its ORIGINAL end (``casa train --resume RUN_DIR``).

nerfstudio's ``--load-dir`` starts a new run from a checkpoint: it trains ``max-num-iterations``
MORE steps after the loaded one, so a run of T steps interrupted at step k and resumed with the
same flags ends at k + T. For casa-sdf that is wrong twice: tau = step / T passes 1 (CALADT's gate
and SAUA's annealing clip there), and the cosine learning-rate schedule, whose state is restored
with the checkpoint, runs past its end.

``resume_run`` continues the same run instead: it reads the run's own ``config.yml`` (T, the
data, every flag), finds the newest readable checkpoint k of its ``nerfstudio_models/`` and loads
exactly that file, weights-only, through casa's trainer (``casa_plugin.ns.trainer``), and trains steps
k + 1 ... E - 1 in the same folder, where E is the run's end recorded in its checkpoints (``RUN_END_KEY``:
T for a run trained from scratch, S + T for one started from another run's checkpoint at step S - 1).
tau is measured against T (the model takes T from the config at setup) and the learning rate
continues the restored schedule (its max steps are T's), so both equal those of an
uninterrupted run at every step. The random streams are seeded anew (from the config's seed), so
batches after k differ from the uninterrupted run's. Single process only.
"""

from __future__ import annotations

from pathlib import Path

from casa_plugin.ns.checkpoint import CheckpointError


class ResumeError(CheckpointError):
    """The run folder cannot be resumed; the message says why and what to do."""


def resume_run(run_dir: Path) -> int:
    """Train ``run_dir``'s run from its newest readable checkpoint to its original last step.

    Returns the number of steps trained (0 when the run had already finished)."""
    from nerfstudio.scripts.train import _set_random_seed

    from casa_plugin.ns.checkpoint import checkpoint_files, newest_readable_checkpoint
    from casa_plugin.ns.run_reader import load_run_config
    from casa_plugin.ns.trainer import RUN_END_KEY

    run_dir = Path(run_dir)
    config = load_run_config(run_dir)
    total = int(config.max_num_iterations)
    ckpt_dir = run_dir / config.relative_model_dir
    if not checkpoint_files(ckpt_dir):
        raise ResumeError(f"no checkpoint (step-*.ckpt) in {ckpt_dir}: nothing to resume from; start the run again")
    try:
        checked, state = newest_readable_checkpoint(ckpt_dir)
    except ValueError as err:
        raise ResumeError(str(err)) from None
    step = int(state["step"])
    end = int(state.get(RUN_END_KEY, total))  # a run started from another run's checkpoint ends after its own steps
    del state
    if step >= end - 1:
        print(f"casa train: {run_dir} already finished (checkpoint step {step}, the run's last step {end - 1}): "
              "nothing to resume")
        return 0
    data = Path(config.pipeline.datamanager.data or config.pipeline.datamanager.dataparser.data)
    if not (data / "meta_data.json").is_file():
        raise ResumeError(f"the run's dataset {data} is not there (relative paths are read from the current folder): "
                          "run --resume from the folder the run was started in")
    # exactly the file checked above, through casa's trainer (the run folder's reader admits no other trainer),
    # which reads it weights-only whatever TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD says
    config.load_dir, config.load_step, config.load_checkpoint = None, None, checked
    print(f"casa train: resuming {run_dir} from step {step} to its end (step {end - 1}); tau and the learning "
          f"rate continue the schedule of {total} steps", flush=True)
    _set_random_seed(config.machine.seed)
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.continues_run = True  # the checkpoint is this run's: its tau counts as it was trained
    trainer.setup()  # builds the model (tau against T), loads the checkpoint (optimisers, LR schedulers)
    trainer.show_progress_to(end)  # the run's own end, recorded in its checkpoints
    remaining = end - trainer._start_step
    # the host's loop runs config.max_num_iterations steps from the loaded one: only the steps left.
    # Everything that measures progress (tau, the LR schedule) was set up with T above.
    config.max_num_iterations = remaining
    try:
        trainer.train()
    finally:
        config.max_num_iterations = total
    return remaining
