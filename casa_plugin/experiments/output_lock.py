"""One writer per output folder: :class:`OutputLock`. Two ``casa ablate`` runners on one folder would destroy
each other's runs (the second's clean start of a row removes the folder the first is training in), and two
``casa train`` into one run folder would delete each other's checkpoints; each command holds its own lock file
(:data:`LOCK_FILE` for the runner, :data:`TRAIN_LOCK_FILE` in a run folder)."""

from __future__ import annotations

import json
import os
import shlex
import socket
import sys
import time
from pathlib import Path
from typing import Dict, Optional

from casa_plugin.fileio import pid_alive

#: the lock file of casa ablate's output folder
LOCK_FILE = ".casa-ablate.lock"
#: the lock file of a run folder that casa train (or casa demo) trains in
TRAIN_LOCK_FILE = ".casa-train.lock"


class LockHeld(RuntimeError):
    """Another runner holds the output folder's lock."""


class OutputLock:
    """One ``owner`` (a command, e.g. ``casa ablate``) per output folder: ``OUT/<lock_file>`` holds the holder's PID, host, start time
    and command (created atomically: written to a temporary file, then hard-linked into place, which fails when
    the lock exists). A second runner refuses with one line naming the holder, or with ``wait`` waits until
    it is gone. A lock of this host whose PID no longer runs (a runner that was killed) is taken over, with a
    line that says so; a lock of another host is never guessed stale."""

    def __init__(self, out: Path, wait: bool = False, poll: float = 5.0, log=print, lock_file: str = LOCK_FILE,
                 owner: str = "casa ablate") -> None:
        self.path = Path(out) / lock_file
        self.wait, self.poll, self.log, self.owner = wait, poll, log, owner
        self.held = False

    def record(self) -> Dict:
        return {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "command": shlex.join(["casa", *sys.argv[1:]]) if sys.argv[1:] else self.owner}

    def _holder(self) -> Optional[Dict]:
        try:
            return json.loads(self.path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return {}

    def acquire(self) -> "OutputLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        waited = False
        while True:
            tmp = self.path.with_name(f"{self.path.name}.tmp-{os.getpid()}")
            tmp.write_text(json.dumps(self.record()))
            try:
                os.link(tmp, self.path)
                self.held = True
                return self
            except FileExistsError:
                pass
            finally:
                tmp.unlink(missing_ok=True)
            holder = self._holder()
            if holder is None:
                continue  # released meanwhile
            pid, host = holder.get("pid"), holder.get("host")
            if host == socket.gethostname() and isinstance(pid, int) and not pid_alive(pid):
                self.log(f"{self.owner}: taking over the lock of {self.path.parent}: its holder (PID {pid}, started "
                         f"{holder.get('started')}) no longer runs")
                self.path.unlink(missing_ok=True)
                continue
            who = (f"PID {pid} on {host} since {holder.get('started')} ({holder.get('command')})" if holder else
                   f"a runner whose lock file {self.path} is unreadable (remove it if no runner uses the folder)")
            if not self.wait:
                raise LockHeld(f"{self.path.parent} is in use by another {self.owner}: {who}; wait for it to finish"
                               + (" or pass --wait (two runners on one output folder would destroy each other's runs)"
                                  if self.owner == "casa ablate" else
                                  " (two trainings in one run folder would delete each other's checkpoints)"))
            if not waited:
                self.log(f"{self.owner}: waiting for {who} to release {self.path.parent}")
                waited = True
            time.sleep(self.poll)

    def release(self) -> None:
        if self.held and (self._holder() or {}).get("pid") == os.getpid():
            self.path.unlink(missing_ok=True)
        self.held = False

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
