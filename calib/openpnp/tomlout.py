"""A cell configuration written as TOML by hand: comments beside the values, and values
left to fill in marked ``"TODO: what it is"`` (:class:`Todo`), which the cell's
configuration loader refuses naming the key (:func:`calib.pnp.config.refuse_todo`)."""

from __future__ import annotations

import json
import re
from typing import Any

__all__ = ["TODO", "Todo", "TomlOut", "toml_value", "key_text", "with_markers"]

#: The marker of a value to fill in (a string value that starts with it).
TODO = "TODO"


def toml_value(v: Any) -> str:
    """``v`` as a TOML value (floats rounded to 6 decimals, tables inline)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        r = round(v, 6) + 0.0
        return repr(float(int(r))) if r == int(r) and abs(r) < 1e15 else repr(r)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{key_text(k)} = {toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML for {v!r}")


def key_text(k: str) -> str:
    """``k`` as a TOML key: bare when it can be, else quoted."""
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


class Todo(str):
    """A value to fill in: written as ``"TODO: why"``."""


class TomlOut:
    """A TOML file built line by line: tables with a comment, keys with the reason beside
    them; :attr:`todos` collects every :class:`Todo` set, by dotted key."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.todos: list[tuple[str, str]] = []
        self.table_name = ""

    def comment(self, text: str) -> None:
        self.lines.extend(f"# {t}".rstrip() for t in text.split("\n"))

    def table(self, name: str, comment: str = "") -> None:
        self.lines.append("")
        if comment:
            self.comment(comment)
        self.lines.append(f"[{name}]")
        self.table_name = name

    def set(self, key: str, value: Any, why: str = "") -> None:
        """``key = value  # why`` in the current table."""
        dotted = f"{self.table_name}.{key}" if self.table_name else key
        self._note_todos(dotted, value)
        line = f"{key_text(key)} = {toml_value(with_markers(value))}"
        if why:
            pad = " " * max(1, 30 - len(line))
            first, *rest = why.split("\n")
            line += f"{pad}# {first}"
            self.lines.append(line)
            self.lines.extend(" " * (len(line) - len(first) - 2) + f"# {r}" for r in rest)
        else:
            self.lines.append(line)

    def _note_todos(self, dotted: str, value: Any) -> None:
        if isinstance(value, Todo):
            self.todos.append((dotted, str(value)))
        elif isinstance(value, dict):
            for k, v in value.items():
                self._note_todos(f"{dotted}.{k}", v)

    def text(self) -> str:
        return "\n".join(self.lines).lstrip("\n") + "\n"


def with_markers(v: Any) -> Any:
    """``v`` with every :class:`Todo` (also inside a table) as its ``"TODO: ..."`` string."""
    if isinstance(v, Todo):
        return f"{TODO}: {str(v)}"
    if isinstance(v, dict):
        return {k: with_markers(x) for k, x in v.items()}
    return v
