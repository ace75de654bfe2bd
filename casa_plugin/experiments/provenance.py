"""Where and from what a ``casa ablate`` run came: the code's commit (and whether the tree was dirty), the
machine (CPU model, the training's thread count) and the versions of torch, nerfstudio and casa-sdf. Each row's
``status.json`` records it as ``provenance``; the tables show it and ``--report-only`` warns about a difference
between a row and its reference row whose runs came from different machines or commits.

Standard library only (the versions through ``importlib.metadata``): importing this module imports no torch.
"""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Dict, List, Mapping, Optional

#: the package's source tree (its parent is the checkout's root when installed in editable mode)
PACKAGE_DIR = Path(__file__).resolve().parents[1]
#: seconds a git command may take before the commit is recorded as unknown
GIT_TIMEOUT_S = 5.0
#: the distributions whose versions are recorded (their names in the status: ``versions``)
DISTRIBUTIONS = ("torch", "nerfstudio", "casa-sdf")


def _git(args, cwd: Path) -> Optional[str]:
    """git's stdout (stripped) for ``args`` in ``cwd``; None when git is missing, fails or takes too long."""
    try:
        done = subprocess.run(["git", *args], cwd=str(cwd), capture_output=True, text=True, timeout=GIT_TIMEOUT_S,
                              env=dict(os.environ, GIT_OPTIONAL_LOCKS="0"))
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def git_commit(source: Path = PACKAGE_DIR) -> Optional[str]:
    """The commit (40 hex digits) checked out in the git work tree holding ``source``; None outside one."""
    commit = _git(["rev-parse", "HEAD"], source)
    return commit if commit and len(commit) == 40 and all(c in "0123456789abcdef" for c in commit) else None


def git_dirty(source: Path = PACKAGE_DIR, commit: Optional[str] = "") -> Optional[bool]:
    """Whether a tracked file under ``source`` differs from the commit (``git status --porcelain``, untracked
    files left out); None when it cannot be told (no git, not a checkout). ``commit``: :func:`git_commit` of
    ``source`` when the caller has it already."""
    if (git_commit(source) if commit == "" else commit) is None:
        return None
    changes = _git(["status", "--porcelain", "--untracked-files=no", "--", "."], source)
    return None if changes is None else bool(changes)


def cpu_model() -> str:
    """The CPU model ('model name' of /proc/cpuinfo, else ``platform.processor()``, else 'unknown CPU')."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and ":" in line:
                return " ".join(line.split(":", 1)[1].split())
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def training_threads(env: Optional[Mapping[str, str]] = None) -> int:
    """The thread count a training run with ``env`` (None: this process's environment) uses: its
    ``OMP_NUM_THREADS`` when set to a positive integer, else the machine's cores (``os.cpu_count()``)."""
    value = (os.environ if env is None else env).get("OMP_NUM_THREADS", "")
    try:
        threads = int(value)
    except ValueError:
        threads = 0
    return threads if threads > 0 else (os.cpu_count() or 1)


def versions() -> Dict[str, Optional[str]]:
    """The installed versions of :data:`DISTRIBUTIONS` (None for one that is not installed)."""
    found: Dict[str, Optional[str]] = {}
    for name in DISTRIBUTIONS:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = None
    return found


def collect(env: Optional[Mapping[str, str]] = None, source: Path = PACKAGE_DIR) -> Dict:
    """The provenance of a run whose training runs with ``env`` (None: this process's environment), from the
    code in ``source``: ``commit``, ``dirty``, ``cpu``, ``threads`` and ``versions``."""
    commit = git_commit(source)
    return {"commit": commit, "dirty": git_dirty(source, commit), "cpu": cpu_model(),
            "threads": training_threads(env), "versions": versions()}


def run_provenance(env: Optional[Mapping[str, str]] = None, earlier: Optional[Dict] = None) -> Dict:
    """:func:`collect` for a training about to run with ``env``; ``earlier``: the provenance of the run it may
    resume, kept as ``resumed_from`` when it differs (the caller drops it when the training starts afresh)."""
    record = collect(env)
    if earlier and differences(record, earlier):
        record["resumed_from"] = {k: v for k, v in earlier.items() if k != "resumed_from"}
    return record


def _commit_only(provenance: Dict) -> str:
    commit = provenance.get("commit")
    return commit[:7] + ("+dirty" if provenance.get("dirty") else "") if commit else "unknown commit"


def _machine_only(provenance: Dict) -> str:
    threads = provenance.get("threads")
    return f"{provenance.get('cpu') or 'unknown CPU'}, " + (
        f"{threads} thread{'s' if threads != 1 else ''}" if threads is not None else "threads unknown")


def _shown(provenance: Optional[Dict], text) -> str:
    if not provenance:
        return "before provenance"
    earlier = provenance.get("resumed_from")
    began = f" (began on {text(earlier)})" if earlier and text(earlier) != text(provenance) else ""
    return text(provenance) + began


def commit_text(provenance: Optional[Dict]) -> str:
    """The commit as a table shows it: the short hash, ``+dirty`` when the tree was dirty ('unknown commit'
    outside a git checkout; ``(began on X)`` for a run resumed from a checkpoint of other code); 'before
    provenance' for a run recorded before runs had one."""
    return _shown(provenance, _commit_only)


def machine_text(provenance: Optional[Dict]) -> str:
    """The machine as a table shows it: 'CPU model, N thread(s)' (``(began on X)`` for a run resumed from a
    checkpoint trained elsewhere); 'before provenance' without a record."""
    return _shown(provenance, _machine_only)


def differences(a: Optional[Dict], b: Optional[Dict]) -> List[str]:
    """What differs between two runs' provenance: 'machine' (CPU model or thread count) and/or 'commit' (the
    commit, or a clean tree against a dirty one at the same commit); empty when they agree or either has no
    record (nothing can be told)."""
    if not a or not b:
        return []
    found = []
    if (a.get("cpu"), a.get("threads")) != (b.get("cpu"), b.get("threads")):
        found.append("machine")
    if (a.get("commit"), bool(a.get("dirty"))) != (b.get("commit"), bool(b.get("dirty"))):
        found.append("commit")
    return found
