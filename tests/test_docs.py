"""The documentation: every relative link resolves, the README stays short, and every ``casa ...`` and
``ns-train casa-monosdf|casa-sdf ...`` command quoted in a code block parses with the real parsers (the
commands are parsed, never run)."""

from __future__ import annotations

import contextlib
import io
import re
import shlex
from pathlib import Path
from typing import Iterator, List, Tuple

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_MAX_LINES = 180
#: the methods whose ns-train commands are parsed (other methods are nerfstudio's, not ours)
from casa_plugin.ns.methods import METHODS as NS_METHODS  # noqa: E402

_FENCE = re.compile(r"^\s*(```+|~~~+)\s*([\w+-]*)")
_LINK = re.compile(r"(?<!!)\[(?:[^\]\[]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_IMAGE = re.compile(r"!\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_INLINE_CODE = re.compile(r"(`+)(?:(?!\1).)+?\1")
_PLACEHOLDER = re.compile(r"<[^<>\s]*>")
#: shell operators that separate commands on one line
_SEPARATORS = {"&&", "||", ";", "|"}
#: code-block languages that hold shell commands
_SHELL_LANGS = {"", "bash", "sh", "shell", "console"}


def _markdown_files() -> List[Path]:
    return [README] + sorted((ROOT / "docs").rglob("*.md"))


def _command_files() -> List[Path]:
    """README.md and the pages directly under docs/ (docs/results/ holds recorded results)."""
    return [README] + sorted((ROOT / "docs").glob("*.md"))


def _split_blocks(text: str) -> Tuple[List[Tuple[int, str]], List[Tuple[str, int, List[str]]]]:
    """(prose lines with their numbers, code blocks as (language, first line number, lines))."""
    prose: List[Tuple[int, str]] = []
    blocks: List[Tuple[str, int, List[str]]] = []
    fence = None
    for number, line in enumerate(text.splitlines(), start=1):
        match = _FENCE.match(line)
        if fence is None:
            if match:
                fence = match.group(1)
                blocks.append((match.group(2).lower(), number + 1, []))
            else:
                prose.append((number, line))
        elif match and match.group(1).startswith(fence[0]) and len(match.group(1)) >= len(fence) \
                and not match.group(2):
            fence = None
        else:
            blocks[-1][2].append(line)
    return prose, blocks


def _links(path: Path) -> Iterator[Tuple[int, str]]:
    prose, _ = _split_blocks(path.read_text(encoding="utf-8"))
    for number, line in prose:
        line = _INLINE_CODE.sub("", line)
        for pattern in (_LINK, _IMAGE):
            for match in pattern.finditer(line):
                yield number, match.group(1)


def _is_external(target: str) -> bool:
    return bool(re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target)) or target.startswith("#") \
        or target.startswith("//")


def test_relative_links_resolve():
    broken = []
    for path in _markdown_files():
        for number, target in _links(path):
            if _is_external(target):
                continue
            file_part = target.split("#", 1)[0].split("?", 1)[0]
            if not file_part:
                continue
            if file_part.startswith("/"):
                broken.append(f"{path.relative_to(ROOT)}:{number}: {target} (absolute path: use a relative link)")
                continue
            if not (path.parent / file_part).exists():
                broken.append(f"{path.relative_to(ROOT)}:{number}: {target}")
    assert not broken, "links that do not resolve:\n" + "\n".join(broken)


def test_readme_is_short():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines (at most {README_MAX_LINES})"


def _commands(path: Path) -> Iterator[Tuple[int, str, List[str]]]:
    """(line number, command text, tokens) of every command in the file's shell code blocks; a line
    ending in a backslash continues on the next; comments after an unquoted '#' are dropped."""
    _, blocks = _split_blocks(path.read_text(encoding="utf-8"))
    for language, first, lines in blocks:
        if language not in _SHELL_LANGS:
            continue
        pending, start = "", first
        for offset, line in enumerate(lines):
            if not pending:
                start = first + offset
            stripped = line.rstrip()
            if stripped.endswith("\\") and not stripped.lstrip().startswith("#"):
                pending += stripped[:-1] + " "
                continue
            text = (pending + stripped).strip()
            pending = ""
            if not text:
                continue
            tokens = shlex.split(_PLACEHOLDER.sub("X", text), comments=True)
            command: List[str] = []
            for token in tokens + [";"]:
                if token in _SEPARATORS:
                    if command:
                        yield start, text, command
                    command = []
                else:
                    command.append(token)


def _quoted(prefix: str) -> List[Tuple[str, int, str, List[str]]]:
    found = []
    for path in _command_files():
        for number, text, tokens in _commands(path):
            if tokens and tokens[0] == prefix:
                found.append((str(path.relative_to(ROOT)), number, text, tokens[1:]))
    return found


def test_the_docs_quote_commands():
    """The scan finds the commands (a broken scan would make the parse tests pass vacuously)."""
    assert len(_quoted("casa")) >= 20
    assert any(tokens and tokens[0] in NS_METHODS for _, _, _, tokens in _quoted("ns-train"))


def test_casa_commands_parse():
    from casa_plugin.cli import build_parser

    failures = []
    for where, number, text, argv in _quoted("casa"):
        if "..." in argv:
            continue  # an elided command ("casa precompute ... --force"), not a runnable one
        parser = build_parser()
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                parser.parse_args(argv)
        except SystemExit as exit_:
            if exit_.code not in (0, None):  # 0: --help
                message = err.getvalue().strip().splitlines()
                failures.append(f"{where}:{number}: {text}\n    {message[-1] if message else exit_}")
    assert not failures, "casa commands in the docs that do not parse:\n" + "\n".join(failures)


def _ns_train_argv(argv: List[str]) -> List[str]:
    """ns-train's ``--data X`` alias is ``--pipeline.datamanager.data X``."""
    out = []
    for token in argv:
        if token == "--data":
            out.append("--pipeline.datamanager.data")
        elif token.startswith("--data="):
            out.append("--pipeline.datamanager.data=" + token[len("--data="):])
        else:
            out.append(token)
    return out


@pytest.mark.filterwarnings("ignore")
def test_ns_train_commands_parse():
    """One test for all of them: importing nerfstudio takes seconds."""
    commands = [c for c in _quoted("ns-train") if c[3] and c[3][0] in NS_METHODS]
    if not commands:
        pytest.skip("no ns-train command of a casa method in the docs")
    from casa_plugin.experiments.stages import build_config

    for method in {tokens[0] for _, _, _, tokens in commands}:
        build_config(method, [])  # imports nerfstudio (and its import-time warnings) outside the capture
    failures = []
    for where, number, text, tokens in commands:
        method, argv = tokens[0], tokens[1:]
        if "..." in argv or any(t in ("-h", "--help") for t in argv):
            continue
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                build_config(method, _ns_train_argv(argv))
        except SystemExit as exit_:
            if exit_.code not in (0, None):
                message = " ".join(re.sub(r"[─━│╭╮╰╯|]+|-{3,}", " ", err.getvalue()).split())[-600:]
                failures.append(f"{where}:{number}: {text}\n    {message or exit_}")
    assert not failures, "ns-train commands in the docs that do not parse:\n" + "\n".join(failures)
