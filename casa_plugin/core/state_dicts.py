"""Comparing a checkpoint's tensors with a network's: which names are missing, unexpected, or of
another shape, as one readable line per kind (for the loaders' refusals; pure, no I/O)."""

from __future__ import annotations

from typing import Callable, List, Mapping


def format_keys(keys: List[str], limit: int = 20) -> str:
    """The first ``limit`` keys, comma-separated, and how many more there are."""
    return ", ".join(keys[:limit]) + (f", ... ({len(keys) - limit} more)" if len(keys) > limit else "")


def layout_mismatches(expected: Mapping, state: Mapping, optional: Callable[[str], bool] = lambda key: False,
                      limit: int = 20) -> List[str]:
    """What differs between a network's ``expected`` state dict and a checkpoint's ``state``: one
    phrase each for missing keys (except ``optional`` ones), unexpected keys and shape mismatches;
    empty when the checkpoint fits."""
    missing = [k for k in expected if k not in state and not optional(k)]
    unexpected = [k for k in state if k not in expected]
    wrong = [f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}" for k, v in expected.items()
             if k in state and tuple(state[k].shape) != tuple(v.shape)]
    parts = []
    for what, keys in (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatches", wrong)):
        if keys:
            parts.append(f"{what} ({len(keys)}): {format_keys(keys, limit)}")
    return parts


__all__ = ["format_keys", "layout_mismatches"]
