"""Reading a checkpoint's state dict (a file, a dict holding it, or the state dict itself), and comparing
its tensors with a network's: which names are missing, unexpected, or of another shape, as one readable
line per kind (for the loaders' refusals)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, List, Mapping, Tuple, Type, Union


def read_state_dict(checkpoint: Union[str, Path, Mapping], key: str, error: Type[Exception],
                    missing: Callable[[Path], str], unreadable: Callable[[Path, Exception], str],
                    expected: str) -> Tuple[str, Mapping]:
    """The state dict of ``checkpoint`` and how messages name it (the path, or "the given state dict").

    ``checkpoint`` is a path (read on the CPU with ``torch.load(weights_only=True)``: tensors and plain
    containers only), or what such a file holds: a dict with the state dict under ``key``, or the bare
    state dict. Raises ``error``: ``missing(path)`` when there is no such file, ``unreadable(path, err)``
    when ``torch.load`` refuses it, ``"<source>: <expected>"`` when what it holds is not a mapping.
    """
    source = str(checkpoint) if isinstance(checkpoint, (str, Path)) else "the given state dict"
    if isinstance(checkpoint, (str, Path)):
        import torch

        path = Path(checkpoint)
        if not path.is_file():
            raise error(missing(path))
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # noqa: BLE001 - any unpickling failure is a bad or unsafe checkpoint
            raise error(unreadable(path, UnsafeOrBroken(err))) from None
    else:
        obj = checkpoint
    state = obj[key] if isinstance(obj, Mapping) and key in obj else obj
    if not isinstance(state, Mapping):
        raise error(f"{source}: {expected}")
    return source, state


class UnsafeOrBroken(Exception):
    """Why ``torch.load(weights_only=True)`` refused a file, in one line: torch's own text is several lines and
    advises ``weights_only=False``, which would run whatever the file holds.

    Two causes are told apart (``carries_code``): a pickle naming Python objects (a class, a function such as
    ``os.system`` that ``__reduce__`` put there) that the weights-only reader refuses to build, i.e. a file
    that carries code, which must not be loaded; and a file that is truncated, empty or not a checkpoint at
    all (an interrupted write, a wrong file)."""

    def __init__(self, err: Exception) -> None:
        text = str(err)
        first = (text.strip().splitlines() or [""])[0][:200]
        found = None
        if "Weights only load failed" in text or "weights_only" in text:
            import re

            found = re.search(r"(?:Unsupported global:\s*GLOBAL|unsupported GLOBAL)\s+([\w.]+)", text)
        #: True when the file holds Python objects that only an unrestricted unpickler builds (it carries code)
        self.carries_code = found is not None
        if self.carries_code:
            message = (f"refused by the weights-only reader: this file carries code (a pickle with objects the "
                       f"weights-only reader refuses: {found.group(1)}; building them would run code): do not load "
                       "it; delete it or retrain (a file from a trusted source can be re-saved as tensors only, "
                       "torch.save(state_dict, path))")
        elif "Weights only load failed" in text or "weights_only" in text:
            after = text.split("WeightsUnpickler error:", 1)[-1] if "WeightsUnpickler error:" in text else ""
            detail = next((line.strip() for line in after.splitlines() if line.strip()), "")
            message = (f"the weights-only reader cannot parse it{f' ({detail[:200]})' if detail else ''}: the file "
                       "is truncated or not a checkpoint written by torch.save (an interrupted write?)")
        else:
            message = f"{type(err).__name__}: {first or 'no data (an empty file)'}"
        super().__init__(message)


class CarriesCode(ValueError):
    """A checkpoint the weights-only reader refused because it carries code (:class:`UnsafeOrBroken`
    ``carries_code``); the message says not to load it."""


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


__all__ = ["CarriesCode", "UnsafeOrBroken", "format_keys", "layout_mismatches", "read_state_dict"]
