"""The ``casa`` command: one entry point, one module per subcommand.

Each subcommand module exposes ``add_parser(subparsers)``, which registers an
argparse sub-parser and sets ``func=run`` on it. Modules are imported here, but they
import heavy libraries (torch, nerfstudio, trimesh) only inside ``run`` so that
``casa --help`` stays fast.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
from pathlib import Path
from typing import List, Optional

from casa_plugin import exit_codes

#: subcommand modules, in the order ``casa --help`` lists them
SUBCOMMANDS = [
    "casa_plugin.cli.synth",
    "casa_plugin.cli.convert",
    "casa_plugin.cli.priors",
    "casa_plugin.cli.precompute",
    "casa_plugin.cli.train",
    "casa_plugin.cli.extract_mesh",
    "casa_plugin.cli.evaluate",
    "casa_plugin.cli.regions",
    "casa_plugin.cli.report",
    "casa_plugin.cli.ablate",
    "casa_plugin.cli.demo",
]


class CasaError(RuntimeError):
    """An error the user can act on; printed as one line without a traceback; ``casa`` exits with
    ``exit_code``."""

    exit_code = exit_codes.REFUSED


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="casa",
        description="CASA-SDF tools: synthetic scenes, training recipes, mesh extraction, evaluation, demo.",
        epilog=exit_codes.epilogue(), formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in SUBCOMMANDS:
        importlib.import_module(name).add_parser(sub)
    for subparser in sub.choices.values():  # every --help names the exit statuses
        subparser.epilog = "\n\n".join(filter(None, [subparser.epilog, exit_codes.epilogue()]))
        if subparser.formatter_class is argparse.HelpFormatter:
            subparser.formatter_class = argparse.RawDescriptionHelpFormatter
    return parser


DIE_WITH_PARENT = exit_codes.DIE_WITH_PARENT  # set by ``casa ablate`` for its children: the runner's PID


def die_with_parent() -> None:
    """A child of ``casa ablate`` asks the kernel for SIGTERM when the runner dies (even of SIGKILL), and stops at
    once when the runner is already gone (it died before this line ran). Linux only; elsewhere a no-op."""
    import os
    import signal

    parent = os.environ.pop(DIE_WITH_PARENT, None)
    if not parent or not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != parent:
        raise SystemExit(exit_codes.INTERRUPTED)


#: the signal that interrupted the running command ("SIGTERM"), or empty for Ctrl-C (SIGINT's own KeyboardInterrupt)
_interrupted_by: List[str] = []


def interrupted_by() -> str:
    """How the running command was interrupted, as its messages name it: ``SIGTERM`` or ``Ctrl-C / SIGINT``."""
    return _interrupted_by[-1] if _interrupted_by else "Ctrl-C / SIGINT"


def _terminate_as_interrupt(signum, frame) -> None:
    """SIGTERM (``kill``, a scheduler, a parent that stops its children) ends a command as Ctrl-C does."""
    import signal

    _interrupted_by.append(signal.Signals(signum).name)
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_interrupt():
    """For the duration of a command: SIGTERM raises KeyboardInterrupt in the main thread, as SIGINT does, so that
    every command stops the same way (exit status 130, one line, context managers such as ``casa ablate``'s
    output lock released); the previous handler is put back after. Nothing changes off the main thread (a command
    run inside another one's worker) or where SIGTERM is ignored."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) == signal.SIG_IGN:
        yield
        return
    del _interrupted_by[:]
    previous = signal.signal(signal.SIGTERM, _terminate_as_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def _interrupt_line(args) -> str:
    """The one line of an interrupted command: the signal, and what was kept."""
    output = getattr(args, "output", None)
    kept = "nothing partial was written (files are renamed into place only when complete)"
    if isinstance(output, Path) and output.suffix and not output.is_dir():
        kept = f"{output} was not written ({kept})"
    return f"casa {args.command}: interrupted ({interrupted_by()}); {kept}; run the same command again to redo it"


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        with sigterm_as_interrupt():
            die_with_parent()
            result = args.func(args)
    except CasaError as err:
        print(f"casa {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(_interrupt_line(args), file=sys.stderr)
        return exit_codes.INTERRUPTED
    return int(result or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
