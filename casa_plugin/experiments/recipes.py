"""Named recipes: flag sets over a method's defaults, stored as TOML files in ``configs/``.

A recipe is data, not a code path: ``configs/NAME.toml`` holds a ``description`` and a
``[flags]`` table mapping ``ns-train`` option names (without the leading ``--``) to values.
``recipe_flags("cpu")`` turns it into an argv list for ``ns-train``.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Dict, List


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
