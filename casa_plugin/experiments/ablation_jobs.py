"""How ``casa ablate`` runs its row x seed tasks: one at a time, N at once on this machine (``--jobs N``), or as
SLURM jobs through submitit (``--executor slurm``). The runner's rules hold in every mode (they live in
:func:`casa_plugin.experiments.ablation.run_row`, which every task calls):

* a task whose row is the same experiment as an earlier task's (:func:`task_identity`) runs after it, and so
  shares its run instead of training a copy; a ``xi_constant_from`` row runs after its source row (same seed);
* ``--jobs N`` runs N tasks at once, each child with ``OMP_NUM_THREADS = cores / N`` (at least 1), so the N
  trainings do not spin their thread pools against each other;
* a runner that is interrupted (Ctrl-C, SIGINT or SIGTERM sent to it alone, as a script or a scheduler does)
  stops its running children (:data:`CHILDREN`: SIGTERM, a bounded wait, SIGKILL), starts no other task, and
  raises :class:`Interrupted` naming the rows it interrupted (the next
  ``casa ablate`` with the same command resumes them);
* ``--executor slurm`` submits every ready task as one job (its own log under ``OUT/slurm/``) with the given
  partition, GPUs, CPUs and time; the runner waits for the jobs and submits the tasks that depended on them,
  or with ``--no-wait`` submits what is ready and returns. A later ``casa ablate`` with the same arguments
  collects the results (the jobs write each row's ``status.json``), leaves running jobs alone
  (``OUT/slurm/jobs.json`` holds their ids), and resubmits a job that was preempted, timed out or failed:
  its ``casa train --resume`` continues from the newest checkpoint. ``OUT/slurm`` also holds submitit's
  pickles of the submitted calls; ``casa ablate`` never unpickles them.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import json
import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

from casa_plugin.fileio import atomic_write_json, pid_alive

#: submitit states of a job that is still queued or running (anything else: finished, or needs a resubmission)
ACTIVE_STATES = ("PENDING", "RUNNING", "REQUEUED", "CONFIGURING", "COMPLETING", "RESIZING", "SUSPENDED")


@dataclass(frozen=True)
class Task:
    """One row of one table, for one seed; ``identity``: what makes it the same experiment as another task (None
    when it is only known once another task has run, e.g. a xi_constant_from row)."""

    table: str
    row: Dict
    seed: int
    identity: Optional[str] = None

    @property
    def key(self) -> str:
        return f"{self.table} / {self.row['name']} / seed {self.seed}"


def dependencies(tasks: Sequence[Task]) -> List[List[int]]:
    """For each task, the indices of the earlier tasks it must wait for: the first task of the same experiment
    (its run is shared, not repeated) and the source of a ``xi_constant_from`` row (same table and seed)."""
    first_of: Dict[str, int] = {}
    deps: List[List[int]] = []
    for i, task in enumerate(tasks):
        mine = []
        source = task.row.get("xi_constant_from")
        if source:
            mine += [j for j, other in enumerate(tasks[:i])
                     if other.table == task.table and other.row["name"] == source and other.seed == task.seed]
        identity = task.identity
        if identity is not None:
            if identity in first_of:
                mine.append(first_of[identity])
            else:
                first_of[identity] = i
        deps.append(mine)
    return deps


def threads_per_job(jobs: int) -> int:
    """OMP threads of each of ``jobs`` trainings running at once on this machine."""
    return max(1, (os.cpu_count() or 1) // max(1, jobs))


class Interrupted(KeyboardInterrupt):
    """A child was interrupted (exit 130 or a signal): the runner stops, the row resumes next time."""


#: seconds an interrupted runner gives its children to end by themselves (a Ctrl-C that reached the process group
#: reached them too), then after SIGTERM (each ends as on Ctrl-C: exit 130, its checkpoints kept), before SIGKILL
CHILD_EXIT_S, CHILD_TERM_S = 2.0, 20.0


class Children:
    """The child processes (``casa train``, ``extract-mesh``, ``eval``, ...) the runner started
    (:func:`casa_plugin.experiments.ablation._run` starts each through :meth:`start`), so that an interrupted runner
    stops them instead of waiting for their trainings to end. While it stops them, no new child starts."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._running: List[subprocess.Popen] = []
        self.stopping = False

    def start(self, cmd: List[str], **popen) -> Optional[subprocess.Popen]:
        """``subprocess.Popen(cmd, **popen)``, remembered; None (nothing started) while the runner stops."""
        with self._lock:
            if self.stopping:
                return None
            proc = subprocess.Popen(cmd, **popen)
            self._running.append(proc)
            return proc

    def finish(self, proc: subprocess.Popen) -> bool:
        """Forget an ended child; True when the runner stopped it (an interruption, whatever its exit status)."""
        with self._lock:
            if proc in self._running:
                self._running.remove(proc)
        return bool(getattr(proc, "casa_stopped", False))

    def stop(self, procs: Optional[Sequence[subprocess.Popen]] = None, exit_s: float = CHILD_EXIT_S,
             term_s: float = CHILD_TERM_S) -> None:
        """Stop ``procs`` (default: every running child, and start no new one until :meth:`reset`): a wait of
        ``exit_s`` for those that end by themselves, SIGTERM, a wait of ``term_s``, SIGKILL."""
        with self._lock:
            if procs is None:
                self.stopping = True
                procs = list(self._running)
            for proc in procs:
                proc.casa_stopped = True
        _wait_all(procs, exit_s)
        for sig, wait_s in ((signal.SIGTERM, term_s), (signal.SIGKILL, 10.0)):
            alive = [proc for proc in procs if proc.returncode is None]
            for proc in alive:
                with contextlib.suppress(OSError):
                    proc.send_signal(sig)
            _wait_all(alive, wait_s)

    def reset(self) -> None:
        with self._lock:
            self.stopping = False


def _wait_all(procs: Sequence[subprocess.Popen], seconds: float) -> None:
    """Wait up to ``seconds`` in all for ``procs`` to end."""
    end = time.monotonic() + seconds
    for proc in procs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=max(0.0, end - time.monotonic()))


#: the runner's children (one runner per process)
CHILDREN = Children()


@contextlib.contextmanager
def _further_signals_noted():
    """While the runner stops its children (a bounded wait), a second Ctrl-C / SIGTERM does not cut the stop short
    (which would leave children running and the rows' status unwritten); the handlers are put back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, lambda signum, frame: None) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)


def _listed(keys: Sequence[str]) -> str:
    return keys[0] if len(keys) == 1 else ", ".join(keys[:-1]) + " and " + keys[-1]


def run_local(tasks: Sequence[Task], run: Callable[[Task, Optional[int]], Dict], jobs: int = 1,
              log: Callable[[str], None] = print) -> List[Dict]:
    """Every task, ``jobs`` at a time (threads waiting on child processes), each as soon as its dependencies have
    finished; returns the statuses in task order. With ``jobs = 1`` the tasks run in order, one at a time, and
    their children keep the caller's thread count.

    An interruption of a task (its child exited 130: a Ctrl-C that reached it) stops new tasks from starting, lets
    the running ones end, and raises :class:`Interrupted` naming the
    interrupted rows. An interruption of this runner (Ctrl-C, SIGINT or SIGTERM: a KeyboardInterrupt in the main
    thread) stops the running children at once (:meth:`Children.stop`), waits a bounded time for their tasks to
    record "interrupted", and raises Interrupted naming those rows, with ``signalled = True``."""
    threads = None if jobs <= 1 else threads_per_job(jobs)
    deps = dependencies(tasks)
    results: Dict[int, Dict] = {}
    interrupted: List[int] = []
    pending = list(range(len(tasks)))
    running: Dict[concurrent.futures.Future, int] = {}
    signalled = False

    def work(i: int) -> Dict:
        log(f"casa ablate: {tasks[i].key} ...")
        return run(tasks[i], threads)

    def collect(future: concurrent.futures.Future, i: int) -> None:
        try:
            status = future.result()
        except KeyboardInterrupt:  # Interrupted: the task recorded it; it resumes next time
            interrupted.append(i)
            return
        results[i] = status

    CHILDREN.reset()
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, jobs))
    try:
        while pending or running:
            if not interrupted:
                for i in [i for i in pending if all(d in results for d in deps[i])][: max(1, jobs) - len(running)]:
                    pending.remove(i)
                    running[pool.submit(work, i)] = i
            if not running:
                break
            done, _ = concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
            for future in done:
                collect(future, running.pop(future))
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM reached this runner: stop its children now, do not wait for them
        signalled = True
        with _further_signals_noted():
            CHILDREN.stop()
            done, _ = concurrent.futures.wait(running, timeout=CHILD_EXIT_S + CHILD_TERM_S + 30.0)
            for future, i in running.items():
                if future in done:
                    collect(future, i)
                else:  # its task did not end in time (it stays "running": the next run resumes it)
                    interrupted.append(i)
    finally:
        stuck = any(not future.done() for future in running)
        pool.shutdown(wait=not stuck, cancel_futures=True)
        if not stuck:
            CHILDREN.reset()
    if interrupted or signalled:
        keys = [tasks[i].key for i in sorted(set(interrupted))]
        text = (f"{_listed(keys)} {'was' if len(keys) == 1 else 'were'} interrupted" if keys
                else "no row was running")
        if pending:
            text += f" ({len(pending)} more row x seed run{'s' if len(pending) > 1 else ''} not started)"
        error = Interrupted(text)
        error.signalled = signalled
        error.rows = keys
        raise error
    return [results[i] for i in range(len(tasks)) if i in results]


# ----------------------------------------------------------------------------- SLURM (submitit)
@dataclass
class SlurmSettings:
    """What every job asks SLURM for, and how the runner waits."""

    partition: Optional[str] = None
    gpus_per_job: int = 0
    cpus_per_job: int = 4
    time_min: int = 24 * 60
    mem_gb: Optional[int] = None
    wait: bool = True
    poll_s: float = 30.0
    #: submitit's cluster: "slurm" (default), or "local" / "debug" (tests, a machine without SLURM)
    cluster: str = "slurm"


def _executor(folder: Path, settings: SlurmSettings):
    try:
        import submitit
    except ImportError:
        raise RuntimeError("--executor slurm needs submitit: pip install 'casa-sdf[slurm]'") from None
    executor = submitit.AutoExecutor(folder=str(folder), cluster=settings.cluster)
    parameters = {"timeout_min": settings.time_min, "cpus_per_task": settings.cpus_per_job, "name": "casa-ablate"}
    if settings.cluster == "slurm":
        parameters.update(slurm_partition=settings.partition, gpus_per_node=settings.gpus_per_job,
                          **({"mem_gb": settings.mem_gb} if settings.mem_gb else {}))
        parameters = {k: v for k, v in parameters.items() if v is not None}
    executor.update_parameters(**parameters)
    return executor


def _job_active(folder: Path, job_id: str, cluster: str) -> bool:
    """Whether a job of an earlier invocation is still queued or running (no pickle is read)."""
    if cluster == "local":
        return job_id.isdigit() and pid_alive(int(job_id))
    if cluster == "debug":
        return False  # debug jobs run inside the submitting process
    import submitit

    try:
        return submitit.SlurmJob(folder=str(folder), job_id=job_id).state in ACTIVE_STATES
    except Exception:  # noqa: BLE001 - sacct unavailable: treat as not running (a resubmission resumes)
        return False


def run_slurm(tasks: Sequence[Task], job: Callable, job_args: Callable[[Task], tuple],
              status_of: Callable[[Task], Optional[Dict]], is_result: Callable[[Optional[Dict]], bool], folder: Path,
              settings: SlurmSettings, log: Callable[[str], None] = print) -> List[Optional[Dict]]:
    """Submit every task whose dependencies have results as one submitit job ``job(*job_args(task))``, and (with
    ``settings.wait``) wait for the jobs, submitting the dependent tasks as their sources finish. Returns each
    task's status as the jobs wrote it (None for a task not finished yet, e.g. with ``--no-wait``)."""
    folder.mkdir(parents=True, exist_ok=True)
    record_path = folder / "jobs.json"
    try:
        record: Dict[str, str] = json.loads(record_path.read_text()) if record_path.is_file() else {}
    except ValueError:
        record = {}
    executor = _executor(folder, settings)
    deps = dependencies(tasks)
    ours: Dict[int, object] = {}  # jobs submitted now, until they end
    ended: set = set()  # tasks whose job (of this invocation) ended without a result: not resubmitted again now
    while True:
        results = {i for i, t in enumerate(tasks) if is_result(status_of(t))}
        for i, handle in list(ours.items()):
            if handle.done():
                del ours[i]
                if i not in results:
                    log(f"casa ablate: {tasks[i].key}: job {handle.job_id} ended without a result (its log: {folder})")
                    ended.add(i)
        elsewhere = []  # jobs of an earlier invocation still queued or running
        for i, task in enumerate(tasks):
            if i in results or i in ours or i in ended or not all(d in results for d in deps[i]):
                continue
            old = record.get(task.key)
            if old is not None and _job_active(folder, old, settings.cluster):
                elsewhere.append(i)
                continue
            if old is not None:
                log(f"casa ablate: {task.key}: job {old} ended without a result; resubmitting it (it resumes from "
                    "its newest checkpoint)")
            ours[i] = executor.submit(job, *job_args(task))
            record[task.key] = str(ours[i].job_id)
            atomic_write_json(record_path, record)
            log(f"casa ablate: {task.key}: submitted as job {record[task.key]}")
        if not settings.wait or (not ours and not elsewhere):
            break
        time.sleep(settings.poll_s)
    return [status_of(t) for t in tasks]
