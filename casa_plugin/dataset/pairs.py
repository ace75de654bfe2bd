"""The ``pairs`` entry of ``meta_data.json``: which source views each image has (SAUA's photometric uncertainty).

Part of the dataset reader (:mod:`casa_plugin.dataset.validate` calls :func:`read_pairs`); refusals are one-line
:class:`~casa_plugin.dataset.paths.DataFormatError`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence

from casa_plugin.dataset.paths import META_NAME, DataFormatError, dataset_path, require


def _frame_of_name(token: str, by_name: Dict[str, int], num: int, where: str) -> int:
    """Frame index of a pairs token: an index, an RGB file name of the dataset, or (sdfstudio's
    rule) an image name whose part before the first '.' is the frame index (``000032.png``)."""
    if token.lstrip("-").isdigit():
        return int(token)
    if token in by_name:
        return by_name[token]
    stem = token.split(".")[0]
    require(stem.isdigit(), f"{where}: {token!r} is neither a frame index nor an image name of the dataset")
    return int(stem)


def read_pairs(data_dir: Path, meta: dict, allow_external_paths: bool = False) -> Optional[List[List[int]]]:
    """Source views per image from ``meta['pairs']``: ``pairs[ref] = [src, ...]`` best first, or None.

    Accepted forms:

    * ``null`` or absent: no pairs;
    * a file name, one line per reference view: ``ref src1 src2 ...``. Tokens are frame indices
      (``3`` or ``000003``, casa's own files) or image names (``000003.png``, sdfstudio's
      ``pairs.txt``; a name is matched against the frames' RGB file names, else its part before
      the first '.' is the frame index, as sdfstudio reads it). Order: index files are read best
      first; name files follow sdfstudio's ``pairs_sorted_ascending`` (sources sorted by
      ascending similarity, the best last) and are flipped. ``"pairs_sorted_ascending"`` in
      meta_data.json overrides either default. (sdfstudio's own flip, ``[:1:-1]``, also drops
      the least similar source; casa keeps it, last.)
    * an inline list, one row per frame (row i = the sources of frame i, best first): lists of
      ints, or strings of space-separated ints.

    Refused, each with one line: ``pairs: true`` or other types, negative or out-of-range
    indices, a source equal to its reference, a row for a frame that does not exist, two rows
    for the same frame.
    """
    if "pairs" not in meta or meta["pairs"] is None:
        return None
    pairs = meta["pairs"]
    num = len(meta["frames"])
    meta_path = Path(data_dir) / META_NAME
    ascending = meta.get("pairs_sorted_ascending")
    require(ascending is None or isinstance(ascending, bool),
             f"{meta_path}: pairs_sorted_ascending must be true or false, got {ascending!r}")
    rows: Dict[int, List[int]] = {}
    if isinstance(pairs, str):
        path = dataset_path(data_dir, pairs, "pairs", allow_external_paths)
        require(path.is_file(), f"{meta_path}: pairs -> {path} does not exist")
        by_name = {Path(f["rgb_path"]).name: i for i, f in enumerate(meta["frames"]) if isinstance(f, dict)}
        names = False
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            tokens = line.split()
            if not tokens:
                continue
            where = f"{path}: line {lineno}"
            names = names or any(not t.lstrip("-").isdigit() for t in tokens)
            row = [_frame_of_name(t, by_name, num, where) for t in tokens]
            ref = row[0]
            require(0 <= ref < num, f"{where}: reference {tokens[0]!r} is not a frame of the dataset "
                     f"(it has {num} frames, 0..{num - 1}); remove the line or add the frame")
            require(ref not in rows, f"{where}: a second row for frame {ref}; keep one line per reference view")
            rows[ref] = _checked_sources(row[1:], ref, num, where, tokens[1:])
        if ascending if ascending is not None else names:
            rows = {ref: src[::-1] for ref, src in rows.items()}
    elif isinstance(pairs, list):
        require(len(pairs) <= num, f"{meta_path}: pairs has {len(pairs)} rows for {num} frames; row i holds the "
                 "sources of frame i")
        for ref, row in enumerate(pairs):
            where = f"{meta_path}: pairs[{ref}]"
            if isinstance(row, str):
                tokens = row.split()
            elif isinstance(row, list):
                tokens = row
            else:
                raise DataFormatError(f"{where}: expected a list of frame indices or a string of space-separated "
                                      f"indices, got {row!r}")
            values = []
            for t in tokens:
                ok = (isinstance(t, int) and not isinstance(t, bool)) or (isinstance(t, str) and t.lstrip("-").isdigit())
                require(ok, f"{where}: {t!r} is not a frame index")
                values.append(int(t))
            rows[ref] = _checked_sources(values, ref, num, where, tokens)
            if ascending:
                rows[ref] = rows[ref][::-1]
    else:
        raise DataFormatError(f"{meta_path}: pairs must be null, a file name (pairs.txt) or a list of rows, got "
                              f"{pairs!r}")
    return [rows.get(i, []) for i in range(num)]


def _checked_sources(values: Sequence[int], ref: int, num: int, where: str, tokens: Sequence) -> List[int]:
    for v, t in zip(values, tokens):
        require(0 <= v < num, f"{where}: source {t!r} is out of range (frames 0..{num - 1}); fix or drop it")
        require(v != ref, f"{where}: frame {ref} lists itself as a source")
    require(len(set(values)) == len(values), f"{where}: a source is listed twice ({list(values)})")
    return list(values)


__all__ = ["read_pairs"]
