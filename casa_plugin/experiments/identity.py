"""What makes two ablation rows one experiment: the same method, recipe, data, mesh resolution and flag set (order,
repeats and the checkpoint-saving flags aside; the seed is a flag). The runner keeps a result whose flags are the
same, and lets rows of any table that are one experiment share one run."""

from __future__ import annotations

import json
import shlex
from pathlib import Path
from typing import Dict, List, Optional, Sequence


#: ns-train flags that choose which checkpoints are kept, not what is optimised
SAVE_FLAGS = ("--steps-per-save", "--save-only-latest-checkpoint")


def flag_pairs(argv: Sequence[str]) -> Optional[Dict[str, str]]:
    """``["--key", "value", ...]`` -> {key: value} (the last one wins, as in ns-train), save flags left out;
    None when ``argv`` is not a list of pairs."""
    if len(argv) % 2:
        return None
    pairs: Dict[str, str] = {}
    for key, value in zip(argv[::2], argv[1::2]):
        if not key.startswith("--") or value.startswith("--"):
            return None
        if key not in SAVE_FLAGS:
            pairs[key] = value
    return pairs


def same_flag_set(a: Optional[Sequence[str]], b: Sequence[str]) -> bool:
    """Whether two flag lists set the same values (order, repeats and checkpoint-saving flags aside)."""
    if a is None:
        return False
    pairs_a, pairs_b = flag_pairs(a), flag_pairs(b)
    return pairs_a == pairs_b if pairs_a is not None and pairs_b is not None else list(a) == list(b)


def run_identity(status: Dict) -> Optional[str]:
    """What makes two rows (of any tables) one experiment: the method, recipe, data and mesh resolution of
    their commands and their flag set (order-free, the checkpoint-saving flags left out; the seed is a
    flag). E.g. the schedules table's "Static Threshold" IS the components table's "Baseline". None when
    the record does not say (no reuse then)."""
    commands, flags = status.get("commands") or [], flag_pairs(status.get("flags") or [])
    if len(commands) < 2 or flags is None:
        return None
    train, extract = shlex.split(commands[0]), shlex.split(commands[1])
    train = train[:train.index("--")] if "--" in train else train

    def value(tokens: List[str], key: str) -> Optional[str]:
        return tokens[tokens.index(key) + 1] if key in tokens[:-1] else None

    return json.dumps({"method": status.get("method"), "recipe": value(train, "--recipe"),
                       "data": value(train, "--data"), "resolution": value(extract, "--resolution"),
                       "flags": sorted(flags.items())})


def task_identity(row: Dict, seed: int, study) -> Optional[str]:
    """:func:`run_identity` of a row x seed before it runs, with ``study``'s settings (a
    :class:`~.study.StudySettings`); None for a xi_constant_from row, whose flags depend on another row's result:
    what makes two tasks one experiment."""
    if row.get("xi_constant_from"):
        return None
    commands = [shlex.join(["casa", "train", "--method", row["method"], "--recipe", study.recipe, "--data",
                            str(study.data)]),
                shlex.join(["casa", "extract-mesh", "--resolution", str(study.resolution)])]
    return run_identity({"method": row["method"], "commands": commands, "flags": study.row_flags(row, seed)})
