"""``casa ablate``'s runner: every row x seed of the ablation tables (:mod:`.ablation_tables`), trained,
meshed and evaluated, and the tables written (:mod:`.ablation_report`).

Each row x seed runs ``casa train`` in a subprocess (a crash fails that row only), then ``casa
extract-mesh`` and ``casa eval`` (ScanNet protocol, frustum-depth culling, region-aware F-scores from
``casa regions fit`` on the GT, thin-part recall/precision where the GT has part labels). Extra flags
(``extra``) are appended to every row.

A row's outcome is a RESULT (``finished``: its mesh evaluated; ``no-surface``: the trained field has
no zero level set in the scene box, which scores F = 0) or not (``failed`` at a stage; ``running``:
the process was killed; ``interrupted``: Ctrl-C). Work is never done twice, and none is lost:
- a result whose flags are unchanged (the same values, in any order, repeats included) is kept on
  a rerun; changed flags run the row again, and the earlier result is moved to ``seedN.replaced-K``,
  never overwritten;
- rows of different tables that are the same experiment (same method, recipe, data, mesh
  resolution and flag set, whatever the order; e.g. schedules' "Static Threshold" and components'
  "Baseline") share ONE run: the later row records ``same_run_as`` and the first row's result;
- a training killed or interrupted part-way continues from its newest checkpoint (``casa train
  --resume``) to its original end; an unfinished training is never a result (the mesh must come from
  the last step), and a finished training whose mesh or evaluation failed is not trained again;
- one runner per output folder: :class:`OutputLock` (the holder's PID and host in ``OUT/.casa-ablate.lock``;
  another runner refuses or, with ``wait``, waits; a lock whose PID no longer runs is taken over);
- a training child dies with its runner (``CASA_DIE_WITH_PARENT``: the child asks the kernel for SIGTERM
  when the runner dies, even of SIGKILL), and the next run resumes it.

With ``curve_every`` the runs keep a checkpoint every N steps, and each one is meshed and evaluated
too: ``OUT/<table>_curve.csv`` and ``.png`` hold F-score, high-frequency F and thin-part
recall against iterations (mean over seeds).
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from casa_plugin import exit_codes
from casa_plugin.experiments.ablation_jobs import CHILDREN, Interrupted  # noqa: F401 (importers)
from casa_plugin.experiments.ablation_report import (RESULT_STATES, REGIONS, outcome, provenance_warnings,
                                                   write_curve, write_table)
from casa_plugin.experiments.ablation_tables import XI_CONSTANT_FLAG, load_table, row_slug, selected_rows
from casa_plugin.experiments.config_diff import COMMAND_FILE
from casa_plugin.experiments.identity import run_identity, same_flag_set, task_identity
from casa_plugin.experiments.output_lock import LOCK_FILE, LockHeld, OutputLock  # noqa: F401 (importers)
from casa_plugin.experiments.provenance import run_provenance
from casa_plugin.experiments.study import RunnerSettings, StudySettings
from casa_plugin.fileio import atomic_write_json
from casa_plugin.run_folder import (CALADT_XI_FILE, CONFIG_FILE, MESH_FILE, METRICS_FILE, MODEL_DIR, SAUA_MASS_FILE,
                                    STATUS_FILE)

#: per-face part labels of the GT mesh (casa synth writes them; casa eval --parts reads them)
GT_PARTS_FILE = "gt_mesh_parts.npz"
#: the protocol's scores of a run with no surface: nothing is recalled (F = 0); accuracy, completeness
#: and precision are undefined (no reconstructed point) and left empty
NO_SURFACE_METRICS = {"acc": None, "comp": None, "prec": None, "recall": 0.0, "fscore": 0.0}
#: the environment a child gets: it dies with this runner (casa_plugin.cli.die_with_parent reads it)
DIE_WITH_PARENT = exit_codes.DIE_WITH_PARENT


def _casa(*args: str) -> List[str]:
    """What the runner executes: this interpreter's ``casa`` (the tables record ``casa ...``: :func:`_shown`)."""
    return [sys.executable, "-m", "casa_plugin.cli", *args]


def _shown(cmd: List[str]) -> str:
    """A command as a user types it: ``casa SUBCOMMAND ...`` (no interpreter path)."""
    return shlex.join(["casa", *cmd[3:]])


def _run(cmd: List[str], log: Path, env: Optional[Dict[str, str]] = None) -> int:
    """Run a child (its output appended to ``log``) that dies with this process; its exit code.

    The child is one of the runner's :data:`~.ablation_jobs.CHILDREN`: an interrupted runner stops it (SIGTERM,
    then SIGKILL after a bounded wait) and then this returns 130 (interrupted) whatever the child's own status;
    while the runner stops, no child starts (130 at once). Interrupted while waiting here (the main thread), it
    stops its child the same way before the interruption goes on."""
    child_env = dict(os.environ if env is None else env)
    child_env[DIE_WITH_PARENT] = str(os.getpid())
    with log.open("a") as handle:
        handle.write(f"\n$ {shlex.join(cmd)}\n")
        handle.flush()
        proc = CHILDREN.start(cmd, stdout=handle, stderr=subprocess.STDOUT, env=child_env)
        if proc is None:  # the runner is stopping
            return exit_codes.INTERRUPTED
        try:
            code = proc.wait()
        except BaseException:  # Ctrl-C / SIGTERM reached this runner while it waited here
            CHILDREN.stop([proc])
            raise
        finally:
            stopped = CHILDREN.finish(proc)
        return exit_codes.INTERRUPTED if stopped else code


def interrupted(code: int) -> bool:
    """Whether a child's exit code says it was interrupted (casa's 130, or killed by SIGINT / SIGTERM)."""
    import signal

    return code in (exit_codes.INTERRUPTED, -signal.SIGINT, -signal.SIGTERM)


def ensure_uncertainty(data: Path, log: Path) -> None:
    """SAUA rows need the caches; for datasets with simulated kappa (casa synth) make them here."""
    from casa_plugin.dataset.validate import read_meta
    from casa_plugin.saua.cache import MANIFEST_NAME, default_cache_dir

    if (default_cache_dir(data) / MANIFEST_NAME).is_file():
        return
    meta = read_meta(data, allow_external_paths=True, check_files=False)
    if not all("kappa_path" in f for f in meta["frames"]):
        raise RuntimeError(f"{data} has no SAUA caches: run `casa precompute --data {data} --kappa angmf "
                           "--angmf-checkpoint scannet.pt` first")
    if _run(_casa("precompute", "--data", str(data), "--kappa", "synthetic"), log) != 0:
        raise RuntimeError(f"casa precompute failed on {data}; see {log}")


def _row_dir(out: Path, table: str, row_name: str, seed: int) -> Path:
    return out / "runs" / table / row_slug(row_name) / f"seed{seed}"


def _run_dir(row_dir: Path, method: str) -> Path:
    """The nerfstudio run folder of a row (config.yml, saua_mass.json, caladt_xi.json)."""
    return row_dir / "run" / method / "run"


def _xi_constant(table: str, row: Dict, seed: int, out: Path) -> float:
    """c for a ``xi_constant_from`` row: the mean near-surface xi logged by the source row's run."""
    source = row["xi_constant_from"]
    status = _read_json(_row_dir(out, table, source, seed) / STATUS_FILE) or {}
    state = status.get("state")
    if state != "finished":
        raise RuntimeError(f"row '{row['name']}' needs the mean xi of row '{source}' (seed {seed}), which has not "
                           f"finished (state: {state or 'not run'})")
    xi = (status.get("caladt_xi") or {}).get("xi_mean")  # the run's caladt_xi.json, recorded when it finished
    if xi is None:
        raise RuntimeError(f"row '{row['name']}': the '{source}' run (seed {seed}) logged no mean xi (did it open "
                           "CALADT's gate?)")
    return float(xi)


def _checkpoint_steps(folder: Path) -> List[int]:
    from casa_plugin.ns.checkpoint import checkpoint_files

    return sorted(step for step, _ in checkpoint_files(folder))


def _curve_point(step: int, result: Dict) -> Dict:
    return {"step": step, "fscore": result["metrics"]["fscore"],
            **{f"fscore_{k}": (result.get("regions") or {}).get(k, {}).get("fscore") for k in REGIONS},
            "thin_recall": ((result.get("parts") or {}).get("thin") or {}).get("recall")}


def run_row(table: str, row: Dict, seed: int, study: StudySettings) -> Dict:
    """Train, extract and evaluate one row for one seed (and, with ``study.curve_every``, every N-th step's
    checkpoint: ``status["curve"]``); returns its status record (``state``: see :data:`RESULT_STATES`,
    else "failed" or, for a run that was killed, "running"). A child that was interrupted (Ctrl-C) records
    "interrupted" and raises :class:`Interrupted`: the runner stops, and the next run resumes the row.

    Work is never done twice: a result with the same flags is kept; a run with the same identity in
    another table is that row's result too (:func:`run_identity`); a training killed part-way is
    resumed from its newest checkpoint (``casa train --resume``), and a finished training whose mesh
    or evaluation failed is not trained again."""
    run = RowRun(table, row, seed, study)
    return run.earlier_result() or run.train_mesh_and_evaluate()


class RowRun:
    """One row x seed of :func:`run_row`, step by step: its flags and commands, an earlier result it can keep or
    share, then train -> extract the mesh -> evaluate (-> the curve), each outcome written to ``status.json``."""

    def __init__(self, table: str, row: Dict, seed: int, study: StudySettings) -> None:
        out = study.out
        self.table, self.row, self.seed, self.study = table, row, seed, study
        self.data, self.out, self.resolution, self.curve_every = study.data, out, study.resolution, study.curve_every
        self.thresholds = study.thresholds
        self.label = f"{table} / {row['name']} / seed {seed}"
        threads = study.threads
        self.env = None if threads is None else dict(os.environ, OMP_NUM_THREADS=str(threads),
                                                     MKL_NUM_THREADS=str(threads))
        self.row_dir = _row_dir(out, table, row["name"], seed)
        self.row_dir.mkdir(parents=True, exist_ok=True)
        self.status_path, self.log = self.row_dir / STATUS_FILE, self.row_dir / "log.txt"
        self.run_dir = _run_dir(self.row_dir, row["method"])
        self.status: Dict = {"table": table, "row": row["name"], "seed": seed, "method": row["method"]}
        self.setup_error: Optional[str] = None
        xi_constant: List[str] = []
        try:
            if row.get("xi_constant_from"):
                xi_constant = [XI_CONSTANT_FLAG, repr(_xi_constant(table, row, seed, out))]
        except RuntimeError as err:
            self.setup_error = str(err)
        self.flags: List[str] = study.row_flags(row, seed, xi_constant)
        self.train = _casa("train", "--method", row["method"], "--recipe", study.recipe, "--data", str(study.data),
                           "--output-dir", str(self.row_dir), "--experiment-name", "run", "--timestamp", "run", "--",
                           *self.flags)
        if self.curve_every:  # intermediate checkpoints only; the optimisation is the same
            self.train += ["--steps-per-save", str(self.curve_every), "--save-only-latest-checkpoint", "False"]
        self.mesh, self.metrics = self.row_dir / MESH_FILE, self.row_dir / METRICS_FILE

    # ------------------------------------------------------------------ commands
    def extract_cmd(self, mesh_path: Path, step: Optional[int] = None) -> List[str]:
        return _casa("extract-mesh", "--load-config", str(self.run_dir / CONFIG_FILE), "--resolution",
                     str(self.resolution), *(["--step", str(step)] if step is not None else []), "--output",
                     str(mesh_path))

    def eval_cmd(self, mesh_path: Path, metrics_path: Path) -> List[str]:
        data = self.data
        return _casa("eval", "--mesh", str(mesh_path), "--gt", str(data / "gt_mesh.ply"), "--data", str(data),
                     "--protocol", "scannet", "--cull", "frustum-depth", "--regions", str(self.thresholds),
                     *(["--parts", str(data / GT_PARTS_FILE)] if (data / GT_PARTS_FILE).is_file() else []),
                     "--output", str(metrics_path))

    def _write(self, **fields) -> Dict:
        self.status.update(fields)
        atomic_write_json(self.status_path, self.status)
        return self.status

    # ------------------------------------------------------------------ what need not run
    def earlier_result(self) -> Optional[Dict]:
        """A result this row may keep (same flags) or share (another row's run of the same experiment); None when
        it must run. A result whose flags changed is set aside (``seedN.replaced-K``), never overwritten."""
        if self.setup_error is not None:
            return self._write(state="failed", failed_stage="setup", error=self.setup_error)
        self.previous = _read_json(self.status_path) or {}
        self.same_flags = same_flag_set(self.previous.get("flags"), self.flags)
        if (self.previous.get("state") in RESULT_STATES and self.same_flags
                and (self.curve_every is None or self.previous.get("curve_every") == self.curve_every)):
            return self.previous
        if self.previous.get("state") in RESULT_STATES:
            kept = _set_aside(self.row_dir)
            print(f"casa ablate: {self.label}: flags changed since the finished run, running it again (the earlier "
                  f"result is kept in {kept})", flush=True)
            self.row_dir.mkdir(parents=True)
            self.previous, self.same_flags = {}, False
        self.status.update(flags=self.flags, commands=[_shown(c) for c in (self.train, self.extract_cmd(self.mesh),
                                                                           self.eval_cmd(self.mesh, self.metrics))])
        same = _same_run(self.out, self.row_dir, self.seed, run_identity(self.status), self.curve_every)
        if same is None:
            return None
        source_dir, source = same
        shared = f"{source_dir.relative_to(self.out).as_posix()}"
        with self.log.open("a") as handle:
            handle.write(f"\nsame run as {shared} (same method, recipe, data, resolution and flags): its result is "
                         "this row's\n")
        self.status = dict(source, table=self.table, row=self.row["name"], flags=self.flags, same_run_as=shared)
        return self._write()

    # ------------------------------------------------------------------ the stages
    def train_mesh_and_evaluate(self) -> Dict:
        self.start = time.time()
        # where and from what code it trains (a resume on other code or another machine keeps the earlier record)
        self.status["provenance"] = run_provenance(self.env, self.previous.get("provenance"))
        self._write(state="running")  # a killed run is recognised (and resumed) next time
        # resume only a run of these very flags; anything else left in the folder is removed, never mixed in
        resumable = (self.previous.get("state") in ("running", "failed", "interrupted") and self.same_flags
                     and (self.run_dir / CONFIG_FILE).is_file()
                     and bool(_checkpoint_steps(self.run_dir / MODEL_DIR)))
        code = _train(self.train, self.run_dir, self.row_dir, self.log, resumable, self.status, self.label, self.env)
        if not self.status.get("resumed"):  # trained from the start: nothing of an earlier run's code or machine
            self.status["provenance"].pop("resumed_from", None)
        total = (_read_json(self.run_dir / COMMAND_FILE) or {}).get("max_num_iterations")
        if code == 0 and total and not self.status.get("resumed"):  # a whole training in one go: time per step
            self.status["seconds_per_step"] = round((time.time() - self.start) / int(total), 4)
        for stage, cmd in (("train", None), ("extract-mesh", self.extract_cmd(self.mesh)),
                           ("eval", self.eval_cmd(self.mesh, self.metrics))):
            if cmd is not None:
                code = _run(cmd, self.log, self.env)
            stop = self._stage_outcome(stage, code)
            if stop is not None:
                return stop
        result = json.loads(self.metrics.read_text())
        if self.curve_every:
            failed = self._curve(result)
            if failed is not None:
                return failed
        return self._write(state="finished", seconds=round(time.time() - self.start, 1), metrics=result["metrics"],
                           regions={k: v.get("fscore") for k, v in result.get("regions", {}).items()},
                           parts=result.get("parts"), **self._run_records())

    def _stage_outcome(self, stage: str, code: int) -> Optional[Dict]:
        """The row's outcome when a stage ends it (interrupted, unfinished, no surface, failed), else None."""
        if interrupted(code):  # Ctrl-C or a kill: not a result; the next run resumes the row
            self._write(state="interrupted", failed_stage=stage, returncode=code, log=str(self.log))
            raise Interrupted(f"{self.label} was interrupted at {stage}")
        if stage == "train" and code == 0:
            unfinished = _unfinished_training(self.run_dir)
            if unfinished:  # never a result: the next run resumes it
                return self._write(state="failed", failed_stage="train", error=unfinished, log=str(self.log))
        if stage == "extract-mesh" and code == exit_codes.NO_SURFACE:
            return self._write(state="no-surface", seconds=round(time.time() - self.start, 1),
                               metrics=dict(NO_SURFACE_METRICS), regions={k: 0.0 for k in REGIONS},
                               parts={"thin": {"recall": 0.0, "prec": None}}, **self._run_records())
        if code != 0:
            return self._write(state="failed", failed_stage=stage, returncode=code, log=str(self.log))
        return None

    def _run_records(self) -> Dict:
        """What the run folder says about the run: the reproducing command, prior mass, mean xi."""
        return {"reproduce": (_read_json(self.run_dir / COMMAND_FILE) or {}).get("command"),
                "prior_mass": _read_json(self.run_dir / SAUA_MASS_FILE),
                "caladt_xi": _read_json(self.run_dir / CALADT_XI_FILE)}

    def _curve(self, result: Dict) -> Optional[Dict]:
        """Every kept checkpoint but the last meshed and evaluated (``status["curve"]``); the failure, if any."""
        curve = []
        steps = _checkpoint_steps(self.run_dir / MODEL_DIR)
        for step in steps[:-1]:  # the last one is the run's own result
            mesh, metrics = self.row_dir / "curve" / f"mesh-{step}.ply", self.row_dir / "curve" / f"metrics-{step}.json"
            for cmd in (self.extract_cmd(mesh, step), self.eval_cmd(mesh, metrics)):
                code = _run(cmd, self.log, self.env)
                if code != 0:
                    return self._write(state="failed", failed_stage=f"curve (step {step})", returncode=code,
                                       log=str(self.log))
            curve.append(_curve_point(step, json.loads(metrics.read_text())))
            mesh.unlink()
        curve.append(_curve_point(steps[-1] if steps else -1, result))
        self.status.update(curve_every=self.curve_every, curve=curve)
        return None


def _unfinished_training(run_dir: Path) -> Optional[str]:
    """Why the run folder's training is not finished (no checkpoint, or none of its last step), else None."""
    steps = _checkpoint_steps(run_dir / MODEL_DIR)
    if not steps:
        return "training wrote no checkpoint"
    total = (_read_json(run_dir / COMMAND_FILE) or {}).get("max_num_iterations")
    if total is not None and steps[-1] < int(total) - 1:
        return f"training stopped at step {steps[-1]} of {total}, before its end"
    return None


def _train(train: List[str], run_dir: Path, row_dir: Path, log: Path, resumable: bool, status: Dict,
           label: str, env: Optional[Dict[str, str]] = None) -> int:
    """The train stage's exit code: ``casa train --resume`` of a resumable run (a finished one trains no
    step; ``status["resumed"]``), else ``train`` from the start in a clean ``row_dir/run``."""
    if resumable:
        code = _run(_casa("train", "--resume", str(run_dir)), log, env)
        if code != exit_codes.REFUSED:
            status.update(resumed=True)
            return code
        # refused (no readable checkpoint, the data moved, ...; the message is in the log)
        print(f"casa ablate: {label}: could not resume (see {log}), training from the start", flush=True)
    shutil.rmtree(row_dir / "run", ignore_errors=True)
    return _run(train, log, env)


def _set_aside(row_dir: Path) -> Path:
    """Move a row folder holding an earlier result to ``seedN.replaced-K`` (the first free K)."""
    k = 1
    while (kept := row_dir.with_name(f"{row_dir.name}.replaced-{k}")).exists():
        k += 1
    row_dir.rename(kept)
    return kept


def _same_run(out: Path, row_dir: Path, seed: int, identity: Optional[str],
              curve_every: Optional[int]) -> Optional[tuple]:
    """(row folder, status) of a result of another row with this identity (and the curve asked for)."""
    if identity is None:
        return None
    for path in sorted((out / "runs").glob(f"*/*/seed{seed}/status.json")):
        if path.parent == row_dir:
            continue
        status = _read_json(path)
        if (status and status.get("state") in RESULT_STATES and not status.get("same_run_as")
                and (curve_every is None or status.get("curve_every") == curve_every)
                and run_identity(status) == identity):
            return path.parent, status
    return None


def _read_json(path: Path) -> Optional[Dict]:
    """The JSON object in ``path``; None when there is none (or it is not readable JSON: a run killed while
    writing it is treated as not written)."""
    try:
        return json.loads(path.read_text()) if path.is_file() else None
    except (OSError, ValueError):
        return None


def run_tables(names: Sequence[str], study: StudySettings, seeds: Sequence[int],
               rows: Optional[Sequence[str]] = None, runner: RunnerSettings = RunnerSettings()) -> List[Path]:
    """Every row x seed of the named tables (``rows``: only these rows, in this order; the tables still list the
    other rows' earlier results), with ``study``'s settings, holding the output folder's lock (:class:`OutputLock`;
    ``runner.wait``: wait for another runner instead of refusing). ``runner.jobs``: this many row x seed runs at
    once on this machine; ``runner.slurm`` (:class:`~.ablation_jobs.SlurmSettings`): as SLURM jobs through
    submitit instead (:mod:`casa_plugin.experiments.ablation_jobs`). ``runner.report_only``: train nothing; write
    the tables from the results already in ``study.out`` (without the lock: it only reads the rows' status.json,
    so it can run beside a runner that is still training)."""
    out = study.out
    if runner.report_only:
        if not out.is_dir():
            raise RuntimeError(f"--report-only: {out} does not exist; it reads the results of an earlier casa ablate")
        return _run_tables(names, study, seeds, rows, runner)
    existed = out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        with OutputLock(out, wait=runner.wait):
            check_settings(names, rows, study.recipe, study.extra)
            return _run_tables(names, study, seeds, rows, runner)
    except SettingsRefused:
        if not existed and not any(out.iterdir()):  # refused before anything was written: leave no folder
            out.rmdir()
        raise


class SettingsRefused(RuntimeError):
    """A flag given to every row (after ``--``) is out of its range; the message names it."""


def check_settings(names: Sequence[str], rows: Optional[Sequence[str]], recipe: str, extra: Sequence[str]) -> None:
    """The flags after ``--`` (every row gets them) checked once per method of the selected rows, before any row
    runs: a setting out of its range is one line here instead of a failed training in every row (the rows' own
    flags are the tables' and are checked by the tests). Raises :class:`SettingsRefused`."""
    from casa_plugin.experiments.stages import build_config, trainer_argv
    from casa_plugin.ns.settings import SettingsError

    methods = sorted({row["method"] for name in names for row in selected_rows(load_table(name), rows)})
    for method in methods:
        try:
            build_config(method, trainer_argv(method, recipe, None, Path("outputs"), None, "run", list(extra)))
        except SettingsError as err:
            raise SettingsRefused(f"{err} (in the flags given to every row)") from None


def _slurm_job(table: str, row: Dict, seed: int, study: StudySettings) -> Dict:
    """What one SLURM job runs: :func:`run_row` (on the node; it writes the row's status.json)."""
    return run_row(table, row, seed, study)


def _run_tables(names: Sequence[str], study: StudySettings, seeds: Sequence[int], rows: Optional[Sequence[str]],
                runner: RunnerSettings) -> List[Path]:
    from casa_plugin.experiments import ablation_jobs as J
    from casa_plugin.experiments.ablation_report import machine_line

    data, out, report_only, slurm = study.data, study.out, runner.report_only, runner.slurm
    log = out / "setup_log.txt"
    thresholds = study.thresholds
    if not report_only:
        ensure_uncertainty(data, log)
    if not report_only and not thresholds.is_file():
        if _run(_casa("regions", "fit", "--gt", str(data / "gt_mesh.ply"), "--output", str(thresholds)), log) != 0:
            raise RuntimeError(f"casa regions fit failed; see {log}")
    header = (f"Data `{data.name}`, recipe `{study.recipe}`, "
              + (f"{study.iterations} iterations" if study.iterations else "recipe iterations")
              + f", seeds {list(seeds)}, mesh {study.resolution}^3, ScanNet protocol (5 cm, 2 cm down-sampling), "
              f"frustum-depth culling" + (f", extra flags `{shlex.join(study.extra)}`" if study.extra else "")
              + f"; machine: {machine_line()}.")
    tables = [load_table(name) for name in names]
    tasks = [J.Task(table["table"], row, seed, task_identity(row, seed, study))
             for table in tables for row in selected_rows(table, rows) for seed in seeds]

    missing = f"no result in {out}" if report_only else "not finished (a job is queued or running)"

    def report(task: J.Task, status: Optional[Dict]) -> None:
        print(f"casa ablate: {task.key}: " + (outcome(status) if status else missing), flush=True)

    if report_only:
        statuses = [_read_json(_row_dir(out, t.table, t.row["name"], t.seed) / STATUS_FILE) for t in tasks]
        for task, status in zip(tasks, statuses):
            report(task, status)
    elif slurm is not None:
        statuses = J.run_slurm(
            tasks, _slurm_job,
            lambda t: (t.table, t.row, t.seed, study.with_threads(slurm.cpus_per_job)),
            lambda t: _read_json(_row_dir(out, t.table, t.row["name"], t.seed) / STATUS_FILE),
            lambda s: bool(s) and s.get("state") in RESULT_STATES, out / "slurm", slurm)
        for task, status in zip(tasks, statuses):
            report(task, status)
    else:
        def run(task: J.Task, threads: Optional[int]) -> Dict:
            status = run_row(task.table, task.row, task.seed, study.with_threads(threads))
            report(task, status)
            return status

        statuses = J.run_local(tasks, run, jobs=runner.jobs)
    by_task = {(t.table, t.row["name"], t.seed): s for t, s in zip(tasks, statuses) if s}
    written = []
    for table in tables:
        name = table["table"]
        statuses_of = {row["name"]: [by_task[(name, row["name"], seed)] for seed in seeds
                                     if (name, row["name"], seed) in by_task] for row in table["rows"]}
        for row in table["rows"]:  # rows not run now: their earlier results, where there are any
            if not statuses_of[row["name"]]:
                statuses_of[row["name"]] = [
                    s for s in (_read_json(_row_dir(out, name, row["name"], seed) / STATUS_FILE) for seed in seeds)
                    if s is not None]
        written.append(write_table(table, statuses_of, out, header))
        if report_only:  # a difference between runs of other machines or code is not the rows' alone
            for line in provenance_warnings(table, statuses_of):
                print(f"casa ablate: warning: {line}", file=sys.stderr, flush=True)
        curve = write_curve(table, statuses_of, out)
        if curve is not None:
            written.append(curve)
    return written
