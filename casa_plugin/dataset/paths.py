"""The dataset's file names and paths, and its one error type: the base of the dataset reader
(:mod:`.validate` reads ``meta_data.json`` and the priors, :mod:`.pairs` its ``pairs`` entry)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import List, Optional

META_NAME = "meta_data.json"


class DataFormatError(ValueError):
    """The dataset on disk does not match the sdfstudio layout; the message says where and how to fix."""


def require(condition: bool, message: str) -> None:
    """Raise a DataFormatError with ``message`` unless ``condition``."""
    if not condition:
        raise DataFormatError(message)


def dataset_path(data_dir: Path, value, where: str, allow_external: bool, external: Optional[List[str]] = None
                 ) -> Path:
    """The file a path entry of meta_data.json names, refusing one outside the dataset root.

    A relative path that stays inside ``data_dir`` is fine. Symbolic links are resolved first: a path
    whose real location (every link followed, the root's own included) is outside the root's real
    location is outside, whatever its name says. An absolute path, one whose ``..`` leave the root, or
    one that leads out through a link, is refused unless ``allow_external``; then it is appended to
    ``external``.
    """
    require(isinstance(value, str) and value.strip() != "", f"{where}: expected a file name, got {value!r}")
    rel = Path(value)
    root = os.path.normpath(os.path.abspath(data_dir))
    full = os.path.normpath(os.path.join(root, value))
    inside = not rel.is_absolute() and (full == root or full.startswith(root + os.sep))
    real_root, real = os.path.realpath(root), os.path.realpath(full)
    through_link = inside and not (real == real_root or real.startswith(real_root + os.sep))
    if not inside or through_link:
        how = f"is a link to {real}, outside" if through_link else "points outside"
        require(allow_external, f"{where} = {value!r} {how} the dataset root {root}: move the file into the dataset "
                 "(a copy or a hard link, not a symbolic link) and use a relative path, or pass --allow-external-paths "
                 "to accept it")
        if external is not None:
            external.append(f"{where} = {real if through_link else full}")
    return Path(full)


__all__ = ["META_NAME", "DataFormatError", "dataset_path", "require"]
