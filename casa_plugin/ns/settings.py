"""The casa configs' own checks: a setting that makes no sense is refused where the config is built.

Each casa config dataclass (``CaladtConfig``, ``SauaConfig``, the model's loss multipliers, the pixel
sampler) has a ``problem()`` that returns ONE line naming the flag, the value and the allowed range, or
None. Its ``__post_init__`` raises that line as a :class:`SettingsError`, so every way a config is built
refuses it the same way before anything is written: ``ns-train casa-sdf`` (tyro builds the dataclasses
while it parses the command line), ``casa train``, ``casa ablate``'s rows and ``casa demo`` (the same
parse), and code that builds a config in Python. A config read back from a run folder's ``config.yml``
is built without ``__post_init__``; :func:`config_problem` walks it and the run-folder reader refuses it.

Under ``ns-train`` a :class:`SettingsError` is printed as one line (``install_one_line_errors``), not a
traceback. Standard library only.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from typing import Iterator, Optional, Tuple

#: how each config's flags are spelled on the command line (the dotted path of its field in TrainerConfig)
FLAG_PREFIX = {
    "CaladtConfig": "--pipeline.model.caladt.",
    "SauaConfig": "--pipeline.model.saua.",
    "model": "--pipeline.model.",
    "SingleImagePixelSamplerConfig": "--pipeline.datamanager.pixel-sampler.",
}


class SettingsError(Exception):
    """A setting outside its allowed range; the message is one line naming the flag and the range.

    Not a ValueError on purpose: tyro renders a ValueError from ``__post_init__`` as a framed usage box; this one
    reaches casa's commands (one line, exit status 2) and, under ``ns-train``, :func:`install_one_line_errors`."""


def flag(config_kind: str, name: str) -> str:
    """The command-line spelling of a config field: ``flag('SauaConfig', 'lambda_base')`` ->
    ``--pipeline.model.saua.lambda-base``."""
    return FLAG_PREFIX[config_kind] + name.replace("_", "-")


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def number_problem(value, name: str, low: Optional[float] = None, high: Optional[float] = None,
                   low_open: bool = False, high_open: bool = False, why: str = "") -> Optional[str]:
    """One line when ``value`` is not a finite number in the interval (``low``, ``high``; open or closed ends);
    ``name`` is the flag. None when it is."""
    lo = "" if low is None else ("(" if low_open else "[") + f"{low:g}"
    hi = "" if high is None else f"{high:g}" + (")" if high_open else "]")
    if low is not None and high is not None:
        allowed = f"a finite number in {lo}, {hi}"
    elif low is not None:
        allowed = f"a finite number {'>' if low_open else '>='} {low:g}"
    elif high is not None:
        allowed = f"a finite number {'<' if high_open else '<='} {high:g}"
    else:
        allowed = "a finite number"
    ok = _is_number(value) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if ok:
        return None
    return f"{name} must be {allowed} (got {value!r})" + (f": {why}" if why else "")


def integer_problem(value, name: str, low: int, why: str = "") -> Optional[str]:
    """One line when ``value`` is not an integer >= ``low``."""
    if isinstance(value, int) and not isinstance(value, bool) and value >= low:
        return None
    return f"{name} must be an integer >= {low} (got {value!r})" + (f": {why}" if why else "")


def first_problem(*problems: Optional[str]) -> Optional[str]:
    """The first of several checks that found something."""
    return next((p for p in problems if p), None)


def refuse_problem(config) -> None:
    """``__post_init__``'s check: raise the config's ``problem()`` as a SettingsError."""
    problem = config.problem()
    if problem:
        raise SettingsError(problem)


def config_parts(value, where: str = "", seen=None) -> Iterator[Tuple[str, object]]:
    """(dotted path, instance) of every dataclass inside ``value`` (a TrainerConfig read from a run folder, say),
    each once: ``("pipeline.model.caladt", CaladtConfig(...))``; the top level's path is ``""``."""
    seen = set() if seen is None else seen
    if id(value) in seen:
        return
    seen.add(id(value))
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        yield where, value
        items = ((f.name, getattr(value, f.name, None)) for f in dataclasses.fields(value))
    elif isinstance(value, dict):
        items = ((str(k), v) for k, v in value.items())
    elif isinstance(value, (list, tuple)):
        items = ((str(i), v) for i, v in enumerate(value))
    else:
        return
    for name, item in items:
        yield from config_parts(item, f"{where}.{name}" if where else name, seen)


def config_problem(config) -> Optional[str]:
    """The first problem of any casa config inside ``config`` (which was built without ``__post_init__``)."""
    for _, part in config_parts(config):
        check = getattr(type(part), "problem", None)
        if callable(check):
            try:
                problem = check(part)
            except (AttributeError, TypeError) as err:  # a field missing or of the wrong type in a read config
                return f"{type(part).__name__}: a setting is missing or of the wrong type ({err})"
            if problem:
                return problem
    return None


def field_docstrings(cls) -> dict:
    """{field name: the docstring written under it} of a dataclass's source (the convention tyro reads too)."""
    import ast
    import inspect
    import textwrap

    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    found = {}
    for node, after in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
            found[node.target.id] = " ".join(after.value.value.split())
    return found


#: the casa settings ``casa train --help-casa`` lists: (heading, config class path, flag kind)
CASA_SETTINGS = (("CALADT (the spatially varying NeuS sharpness)", "casa_plugin.ns.caladt:CaladtConfig", "CaladtConfig"),
                 ("SAUA (the per-pixel prior weights)", "casa_plugin.ns.casa_sdf:SauaConfig", "SauaConfig"),
                 ("Guided rays (ours)", "casa_plugin.ns.data:SingleImagePixelSamplerConfig",
                  "SingleImagePixelSamplerConfig"))


def casa_settings_help(width: int = 100) -> str:
    """CASA's own flags with their defaults and descriptions, as ``casa train --help-casa`` prints them (ns-train's
    --help lists them among several hundred host options)."""
    import dataclasses
    import importlib
    import textwrap
    import typing

    lines = ["CASA's settings (casa-sdf), given after -- to casa train or directly to ns-train casa-sdf; every value",
             "is checked when the config is built (a value out of its range is one line naming its range).", ""]
    for heading, path, kind in CASA_SETTINGS:
        module, name = path.split(":")
        cls = getattr(importlib.import_module(module), name)
        docs = field_docstrings(cls)
        try:
            hints = typing.get_type_hints(cls)
        except Exception:  # noqa: BLE001 - an annotation that cannot be resolved is shown as written
            hints = {}
        lines.append(heading)
        for f in dataclasses.fields(cls):
            if f.name.startswith("_") or f.name not in docs:
                continue
            default = f.default if f.default is not dataclasses.MISSING else (
                f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
            lines.append(f"  {flag(kind, f.name)} {_type_text(hints.get(f.name, f.type))} (default: {default!r})")
            lines += textwrap.wrap(docs[f.name], width=width, initial_indent="      ", subsequent_indent="      ")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _type_text(annotation) -> str:
    """An annotation as a help line shows it: ``{a,b}`` for a Literal, ``float|{matched}`` for a Union."""
    import typing

    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Literal:
        return "{" + ",".join(str(a) for a in args) + "}"
    if origin is typing.Union:
        return "|".join(_type_text(a) for a in args if a is not type(None)) + ("|None" if type(None) in args else "")
    return getattr(annotation, "__name__", str(annotation).replace("typing.", ""))


def install_one_line_errors() -> None:
    """Print an uncaught :class:`SettingsError` as one line (``ns-train: error: ...``), not a traceback.

    nerfstudio's ``ns-train`` builds the config inside its own entry point, where casa cannot catch the
    error; this hook (set once, when nerfstudio loads the casa methods) formats only this exception type
    and hands every other one to the hook that was there before."""
    previous = sys.excepthook
    if getattr(previous, "_casa_settings_hook", False):
        return

    def hook(kind, value, traceback):
        if isinstance(value, SettingsError):
            import os

            from casa_plugin.exit_codes import REFUSED

            print(f"{_program()}: error: {value}", file=sys.stderr, flush=True)
            sys.stdout.flush()
            os._exit(REFUSED)  # the refusal's status; the config is refused before anything is written
        previous(kind, value, traceback)

    hook._casa_settings_hook = True  # type: ignore[attr-defined]
    sys.excepthook = hook


def _program() -> str:
    import os

    return os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "casa"


__all__ = ["CASA_SETTINGS", "FLAG_PREFIX", "SettingsError", "casa_settings_help", "config_parts", "config_problem",
           "field_docstrings", "first_problem", "flag", "install_one_line_errors", "integer_problem", "number_problem",
           "refuse_problem"]
