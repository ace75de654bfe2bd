"""The flags that turn a method's default TrainerConfig into a given one: a command that reproduces a run.

A recorded command such as ``casa train --recipe cpu --data D -- --pipeline.model.caladt.lambda-h 1.0``
means another run once a recipe file or a default changes. :func:`config_flags` instead lists EVERY
option whose value differs from the method's defaults of the running code, as ns-train flags
(``--pipeline.model.saua.lambda-base matched``), so that ``casa train --method M --recipe paper --data D
-- FLAGS`` (the ``paper`` recipe has no flags) reproduces the run with this code.

Where a run goes (output folder, experiment name, timestamp, data path, viewer) is left out: it does
not change what is trained.
"""

from __future__ import annotations

import dataclasses
from enum import Enum
from pathlib import PurePath
from typing import Any, List, Optional

from casa_plugin.run_folder import COMMAND_FILE  # the file casa train writes beside config.yml

#: options that say where a run goes or how it is watched, not what is trained
LOCATION_OPTIONS = frozenset({"output-dir", "experiment-name", "timestamp", "vis", "relative-model-dir",
                              "pipeline.datamanager.data", "pipeline.datamanager.dataparser.data",
                              "load-dir", "load-step", "load-config", "load-checkpoint", "viewer.relative-log-filename",
                              "logging.relative-log-dir"})


def format_value(value: Any) -> List[str]:
    """A config value as tyro reads it on the command line (a list: tuples take several tokens)."""
    if isinstance(value, bool):
        return ["True" if value else "False"]
    if value is None:
        return ["None"]
    if isinstance(value, Enum):
        return [str(value.value)]
    if isinstance(value, PurePath):
        return [str(value)]
    if isinstance(value, (tuple, list)):
        return [token for item in value for token in format_value(item)]
    return [repr(value) if isinstance(value, float) else str(value)]


def _walk(config: Any, default: Any, prefix: str, out: List[str]) -> None:
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        if type(config) is not type(default):
            raise ValueError(f"config_flags: {prefix or 'the config'} is a {type(config).__name__}, the default a "
                             f"{type(default).__name__}: not expressible as flags")
        for field in dataclasses.fields(config):
            if field.name.startswith("_"):
                continue
            name = field.name.replace("_", "-")
            _walk(getattr(config, field.name), getattr(default, field.name), f"{prefix}.{name}" if prefix else name,
                  out)
        return
    if isinstance(config, dict) and isinstance(default, dict) and set(config) == set(default):
        for key in config:
            _walk(config[key], default[key], f"{prefix}.{key}", out)
        return
    if prefix in LOCATION_OPTIONS:
        return
    if config != default:
        out += [f"--{prefix}", *format_value(config)]


def config_flags(config: Any, default: Any) -> List[str]:
    """ns-train flags (argv) for every option of ``config`` that differs from ``default`` (the method's
    default TrainerConfig), in field order; see the module docstring.

    Example: the default casa-sdf config with ``pipeline.model.caladt.lambda_h = 1.0`` ->
    ``["--pipeline.model.caladt.lambda-h", "1.0"]``.
    """
    out: List[str] = []
    _walk(config, default, "", out)
    return out


def reproducing_command(method: str, data: Any, flags: List[str]) -> str:
    """``casa train --method M --recipe paper --data D -- FLAGS`` (the ``paper`` recipe has no flags)."""
    import shlex

    return shlex.join(["casa", "train", "--method", method, "--recipe", "paper", "--data", str(data), "--", *flags])


def write_command_file(config: Any, default: Any, method: str, data: Any, typed: Optional[str] = None) -> Any:
    """Write RUN_DIR/casa_command.json (``flags``, ``command``: every option that differs from the code's defaults,
    ``typed``: the command as the user typed it, recipe and all, ``max_num_iterations``: a run is finished when it
    has a checkpoint of its last step) for a parsed TrainerConfig; returns its path."""
    from pathlib import Path

    from casa_plugin.fileio import atomic_write_json

    flags = config_flags(config, default)
    path = Path(config.get_base_dir()) / COMMAND_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"method": method, "flags": flags, "command": reproducing_command(method, data, flags),
              "max_num_iterations": int(config.max_num_iterations)}
    if typed:
        record["typed"] = typed
    atomic_write_json(path, record)
    return path
