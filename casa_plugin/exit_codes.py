"""The exit statuses of ``casa`` and of the casa methods' ``ns-train`` runs: one table.

| status | meaning |
|---|---|
| 0 | done |
| 2 | refused: an input, a file, a folder or a state the user can fix (one line says what, where and how) |
| 3 | training stopped on a non-finite loss, gradient or state (the run diverged) |
| 4 | ``casa extract-mesh``: the trained field has no surface (its zero level set never crosses the scene box): a result of the run, scored F = 0 |
| 130 | interrupted (Ctrl-C / SIGINT, or SIGTERM): the last checkpoint is named; ``casa train --resume`` continues |

Standard library only: every layer may import it.
"""

from __future__ import annotations

#: an input, file, folder or state the user can act on was refused (a one-line message)
REFUSED = 2
#: training stopped on a non-finite value (a loss term, a gradient, or a state about to be saved)
NON_FINITE = 3
#: the trained field has no surface in the scene box: a result, not a crash
NO_SURFACE = 4
#: interrupted by SIGINT (Ctrl-C) or SIGTERM; 128 + SIGINT as shells report it
INTERRUPTED = 130

#: the table above as (status, meaning), for ``--help`` epilogues
TABLE = (
    (0, "done"),
    (REFUSED, "refused input, file, folder or state (one line says what, where and how to fix it)"),
    (NON_FINITE, "training stopped on a non-finite loss, gradient or state"),
    (NO_SURFACE, "casa extract-mesh: the trained field has no surface in the scene box (scored F = 0)"),
    (INTERRUPTED, "interrupted (Ctrl-C or SIGTERM); casa train --resume RUN_DIR continues"),
)

#: the environment variable a runner (``casa ablate``) sets for its children, holding its PID: a child asks the
#: kernel to end it when the runner ends (it then exits as interrupted, :data:`INTERRUPTED`)
DIE_WITH_PARENT = "CASA_DIE_WITH_PARENT"


def epilogue() -> str:
    """The table as the text of an argparse epilogue."""
    return "exit status:\n" + "\n".join(f"  {code:<4d} {meaning}" for code, meaning in TABLE)
