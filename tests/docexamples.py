"""The code blocks of README.md and docs/*.md, read and run as a reader would (issue 22
item 4); used by tests/test_docs_examples.py.

The convention, for whoever writes the documentation:

- A fenced block's info string names its language: ```` ```bash ```` (every line a
  command; ``\\`` continues a line), ```` ```console ```` (lines starting with ``$ `` are
  commands, the others their output), ```` ```python ```` (run as a script), ```` ```toml
  ```` (parsed; a whole configuration is validated as one). A plain ```` ``` ```` or
  ```` ```text ```` block is output, a diagram or a signature: never run, and it may
  not contain a ``$ `` command.
- The blocks of a page run in order in one working folder: the repository's
  ``configs/`` (the simulated cells made faster) and ``sample_data/``, and ``runs/``.
  A recording named as a session would name it, ``runs/<cell>-YYYYMMDD-HHMMSS`` (or
  ``runs/<cell>-...``), is the newest one the page has made of that cell, else one
  made for the examples.
- A command is expected to exit 0; ``# exit N`` at the end of its line expects N.
- What cannot run here is marked and named: ``not-run:REASON`` after the language
  (the whole block) or as a comment at the end of a command (that command). REASON is
  one of :data:`REASONS`; the test keeps them few.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: Why an example may not run in the tests.
REASONS = {
    "hardware": "needs a real machine, camera or another tool's installation",
    "long": "a benchmark or a full-size run that takes minutes",
    "named-file": "names a file only a real run names (a time-stamped backup)",
    "recording": "needs recordings no simulated cell makes yet (a camera at two heights)",
}

#: Languages whose blocks are run, and those that are text.
COMMAND_LANGS = ("bash", "sh", "shell", "console")
PYTHON_LANGS = ("python", "py")
TOML_LANGS = ("toml",)
TEXT_LANGS = ("", "text", "output")

_FENCE = re.compile(r"^( *)(```+|~~~+)\s*(.*)$")
_NOT_RUN = re.compile(r"not-run:([a-z-]+)")
_EXIT = re.compile(r"#\s*exit\s+(\d+)\s*$")


@dataclass
class Command:
    """One command of a block: its text, the line it starts on, what it should exit with."""

    text: str
    line: int
    exit: int = 0
    not_run: str | None = None


@dataclass
class Block:
    """One fenced code block."""

    file: Path
    line: int  # the fence's line, 1-based
    lang: str
    tags: tuple[str, ...]
    text: str
    commands: list[Command] = field(default_factory=list)

    @property
    def where(self) -> str:
        return f"{self.file.relative_to(ROOT)}:{self.line}"

    @property
    def not_run(self) -> str | None:
        for t in self.tags:
            m = _NOT_RUN.fullmatch(t)
            if m:
                return m.group(1)
        return None


def doc_files() -> list[Path]:
    """README.md and every page under docs/ (the generated reference pages included)."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def blocks(path: Path) -> list[Block]:
    """The fenced code blocks of a Markdown file, in order (indented ones in lists too)."""
    out: list[Block] = []
    lines = path.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence, info = m.groups()
        words = info.split()
        start, body = i + 1, []
        i += 1
        while i < len(lines) and not lines[i].strip().startswith(fence[:3]):
            line = lines[i]
            body.append(line[len(indent):] if line.startswith(indent) else line.lstrip())
            i += 1
        i += 1
        b = Block(path, start, words[0].lower() if words else "", tuple(words[1:]),
                  "\n".join(body) + "\n")
        if b.lang in COMMAND_LANGS:
            b.commands = _commands(body, start + 1, prompt=b.lang == "console")
        out.append(b)
    return out


def _commands(body: list[str], first_line: int, *, prompt: bool) -> list[Command]:
    out: list[Command] = []
    pending: list[str] = []
    start = first_line
    for n, raw in enumerate(body, start=first_line):
        line = raw.rstrip()
        if not pending:
            if prompt:
                if not line.startswith("$ "):
                    continue  # output
                line = line[2:]
            elif not line.strip() or line.lstrip().startswith("#"):
                continue
            start = n
        pending.append(line[:-1] if line.endswith("\\") else line)
        if line.endswith("\\"):
            continue
        text = " ".join(p.strip() for p in pending)
        pending = []
        m = _EXIT.search(text)
        nr = _NOT_RUN.search(text.split("#", 1)[1]) if "#" in text else None
        out.append(Command(text, start, int(m.group(1)) if m else 0,
                           nr.group(1) if nr else None))
    return out


def words(command: str) -> list[str]:
    """The command's words as the shell would split them (comments dropped)."""
    return shlex.split(command, comments=True)


#: A recording named as a session names it: runs/<cell>-<UTC stamp> (or <cell>-...).
RECORDING = re.compile(r"runs/([A-Za-z0-9_]+(?:-[A-Za-z][A-Za-z0-9_]*)*)-(\d{8}-\d{6}|\.\.\.)")


def recordings_named(text: str) -> list[tuple[str, str]]:
    """(folder as written, cell name) of every recording the text names by its stamp."""
    return [(m.group(0), m.group(1)) for m in RECORDING.finditer(text)]
