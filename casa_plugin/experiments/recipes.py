"""Named recipes: flag sets over a method's defaults, stored as TOML files in ``configs/``.

A recipe is data, not a code path: ``configs/NAME.toml`` holds a ``description`` and a
``[flags]`` table mapping ``ns-train`` option names (without the leading ``--``) to values.
``recipe_flags("cpu")`` turns it into an argv list for ``ns-train``.

Its ``[follows-budget]`` table lists the settings that follow the step budget (the LR schedule's end
and warm-up, the NeuS cos-anneal end, the save and evaluation cadence) with their values at the
recipe's own ``steps``: a run given another ``--max-num-iterations N`` gets each of them scaled by
N / steps (:func:`follow_budget`), unless it sets that flag itself.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Dict, List, Optional, Sequence


def recipes_dir() -> Path:
    """The folder of recipe files: ``configs/`` of a source checkout (editable install), else the
    copy a wheel installs as the data package ``casa_plugin.configs``."""
    checkout = Path(__file__).resolve().parents[2] / "configs"
    if checkout.is_dir():
        return checkout
    return Path(str(resources.files("casa_plugin.configs")))


def available_recipes() -> List[str]:
    return sorted(p.stem for p in recipes_dir().glob("*.toml"))


def load_recipe(name: str) -> Dict:
    path = recipes_dir() / f"{name}.toml"
    if not path.is_file():
        raise KeyError(f"unknown recipe '{name}'; available: {', '.join(available_recipes())}")
    with path.open("rb") as handle:
        recipe = tomllib.load(handle)
    recipe.setdefault("flags", {})
    return recipe


#: the marching-cubes grid of a recipe without ``mesh_resolution`` (casa ablate, casa extract-mesh)
DEFAULT_MESH_RESOLUTION = 256


def mesh_resolution(name: str) -> int:
    """The marching-cubes grid a study of recipe ``name`` extracts its meshes at: its ``mesh_resolution``, else
    :data:`DEFAULT_MESH_RESOLUTION`."""
    value = load_recipe(name).get("mesh_resolution", DEFAULT_MESH_RESOLUTION)
    if not isinstance(value, int) or isinstance(value, bool) or value < 16:
        raise ValueError(f"recipe '{name}': mesh_resolution must be an integer >= 16, got {value!r}")
    return value


def format_flag(value) -> str:
    """A TOML value as ns-train (tyro) reads it on the command line."""
    if isinstance(value, bool):
        return "True" if value else "False"  # tyro wants explicit booleans
    return str(value)


def flags_to_argv(flags: Dict) -> List[str]:
    """``{"max-num-iterations": 3000, ...}`` -> ``["--max-num-iterations", "3000", ...]``."""
    return [item for key, value in flags.items() for item in (f"--{key}", format_flag(value))]


def recipe_flags(name: str) -> List[str]:
    """``["--max-num-iterations", "3000", ...]`` for recipe ``name``."""
    return flags_to_argv(load_recipe(name)["flags"])


#: the recipe table of the settings that follow ``--max-num-iterations`` (and its ``steps`` entry)
BUDGET_TABLE = "follows-budget"


def flag_value(argv: Sequence[str], flag: str) -> Optional[str]:
    """The value of the last ``flag VALUE`` (or ``flag=VALUE``) in ``argv``, as ns-train takes the last one."""
    found = None
    for i, token in enumerate(argv):
        if token == flag and i + 1 < len(argv):
            found = argv[i + 1]
        elif token.startswith(flag + "="):
            found = token.split("=", 1)[1]
    return found


def follow_budget(name: str, given: Sequence[str]) -> List[str]:
    """The recipe's settings that follow the step budget, as ns-train flags, for a run whose flags ``given`` set
    ``--max-num-iterations N``: each ``[follows-budget]`` value x N / ``steps`` (rounded; at least 1, but a
    warm-up may become 0 and ends before step N), for the flags ``given`` does not set. Empty when ``given`` sets no budget, the recipe's own, or the recipe has no
    such table."""
    table = dict(load_recipe(name).get(BUDGET_TABLE) or {})
    steps = table.pop("steps", None)
    budget = flag_value(given, "--max-num-iterations")
    if not table or steps is None or budget is None:
        return []
    try:
        budget_steps = int(budget)
    except ValueError:
        return []  # not a number: ns-train's parser names it
    if budget_steps == int(steps) or budget_steps < 1:
        return []
    flags: List[str] = []
    for key, value in table.items():
        if f"--{key}" in given or any(token.startswith(f"--{key}=") for token in given):
            continue
        scaled = round(int(value) * budget_steps / int(steps))
        # a warm-up may shrink to none (and ends before the schedule does); every other setting stays >= 1
        scaled = min(scaled, budget_steps - 1) if key.endswith("warm-up-end") else max(1, scaled)
        flags += [f"--{key}", str(scaled)]
    return flags
