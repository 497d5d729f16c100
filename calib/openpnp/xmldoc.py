"""An XML file edited in place: every byte not edited stays as it was.

OpenPnP's ``machine.xml`` is written by Simple XML and read back strictly; users keep
comments, CDATA G-code, their own indentation. Re-serialising the file through a DOM would
rewrite all of that. :class:`XmlDoc` parses with :mod:`xml.parsers.expat` only to *locate*
elements (byte offsets of each start tag, its end, its attributes' values), and edits are
byte-range replacements applied at the end: an attribute value set, an attribute added,
an element's text or whole element replaced, a child inserted with its siblings'
indentation.
"""

from __future__ import annotations

import re
import xml.parsers.expat
from collections.abc import Iterator
from dataclasses import dataclass, field

from calib.errors import MachineFileError

__all__ = ["Node", "XmlDoc", "escape_attr", "escape_text"]

_ATTR = re.compile(rb"""([^\s=/>]+)\s*=\s*("[^"]*"|'[^']*')""")


def escape_attr(v: str) -> str:
    """An attribute value, quoted with ``"``."""
    return (v.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            .replace('"', "&quot;"))


def escape_text(v: str) -> str:
    """Element text."""
    return v.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


@dataclass(eq=False)
class Node:
    """One element: its name, attributes and where it is in the file (byte offsets).

    ``start`` is the ``<`` of its start tag, ``start_end`` just past that tag's ``>``,
    ``end`` just past the element (its end tag, or the start tag when it is empty
    ``<x/>``); ``line`` is the start tag's line (1-based).
    """

    tag: str
    attrs: dict[str, str]
    start: int
    line: int
    parent: Node | None
    start_end: int = -1
    end: int = -1
    self_closing: bool = False
    children: list[Node] = field(default_factory=list)
    text: str = ""

    def child(self, tag: str) -> Node | None:
        """The first child element named ``tag`` (None if there is none)."""
        return next((c for c in self.children if c.tag == tag), None)

    def all(self, tag: str) -> list[Node]:
        """Every child element named ``tag``."""
        return [c for c in self.children if c.tag == tag]

    def path(self, *tags: str) -> list[Node]:
        """Descendants along a path of child names (``path("heads", "head")``)."""
        nodes = [self]
        for t in tags:
            nodes = [c for n in nodes for c in n.all(t)]
        return nodes

    def walk(self) -> Iterator[Node]:
        """This element and every element below it, in document order."""
        yield self
        for c in self.children:
            yield from c.walk()

    def describe(self) -> str:
        """``<tag id="…" name="…">`` (line N), for messages."""
        keys = [f'{k}="{self.attrs[k]}"' for k in ("id", "name") if k in self.attrs]
        return f"<{' '.join([self.tag, *keys])}> (line {self.line})"


class XmlDoc:
    """A parsed XML file whose edits keep every other byte.

    Parameters
    ----------
    data : bytes
        The file's content.
    where : str
        The file's name, for messages.

    Raises
    ------
    MachineFileError
        Not well-formed XML (the message names the line and column).
    """

    def __init__(self, data: bytes, where: str) -> None:
        self.data = bytes(data)
        self.where = where
        self._edits: list[tuple[int, int, bytes]] = []
        stack: list[Node] = []
        roots: list[Node] = []
        parser = xml.parsers.expat.ParserCreate()
        parser.buffer_text = True

        def start(name: str, attrs: dict[str, str]) -> None:
            node = Node(name, dict(attrs), parser.CurrentByteIndex, parser.CurrentLineNumber,
                        stack[-1] if stack else None)
            node.start_end = self._tag_end(node.start)
            node.self_closing = self.data[node.start_end - 2:node.start_end] == b"/>"
            (stack[-1].children if stack else roots).append(node)
            stack.append(node)

        def end(name: str) -> None:
            node = stack.pop()
            if node.self_closing:
                node.end = node.start_end
            else:
                node.end = self._tag_end(parser.CurrentByteIndex)

        def chars(text: str) -> None:
            if stack:
                stack[-1].text += text

        parser.StartElementHandler = start
        parser.EndElementHandler = end
        parser.CharacterDataHandler = chars
        try:
            parser.Parse(self.data, True)
        except xml.parsers.expat.ExpatError as exc:
            why = xml.parsers.expat.errors.messages.get(exc.code, str(exc))
            raise MachineFileError(f"{where}: not well-formed XML (line {exc.lineno}, column "
                                   f"{exc.offset + 1}: {why})") from None
        if not roots:
            raise MachineFileError(f"{where}: no XML element in the file")
        self.root = roots[0]

    def _tag_end(self, i: int) -> int:
        """Just past the ``>`` of the tag that starts at ``i`` (quotes respected)."""
        q = None
        d = self.data
        for j in range(i, len(d)):
            c = d[j]
            if q is not None:
                if c == q:
                    q = None
            elif c in (0x22, 0x27):
                q = c
            elif c == 0x3E:
                return j + 1
        return len(d)  # pragma: no cover - expat has accepted the tag

    # ------------------------------------------------------------------ reading
    def attr_span(self, node: Node, name: str) -> tuple[int, int] | None:
        """Byte range of an attribute's value (inside its quotes), or None if absent."""
        head = self.data[node.start:node.start_end]
        first = re.match(rb"<[^\s/>]+", head)
        pos = first.end() if first else 1
        for m in _ATTR.finditer(head, pos):
            if m.group(1).decode("utf-8", "replace") == name:
                return node.start + m.start(2) + 1, node.start + m.end(2) - 1
        return None

    def indent_of(self, node: Node) -> bytes:
        """The whitespace before ``node`` on its line (b"" when it does not start a line)."""
        i = self.data.rfind(b"\n", 0, node.start) + 1
        lead = self.data[i:node.start]
        return lead if lead.strip() == b"" else b""

    def child_indent(self, parent: Node) -> bytes:
        """Indentation for a new child: its siblings', else the parent's plus three spaces."""
        for c in parent.children:
            ind = self.indent_of(c)
            if ind:
                return ind
        return self.indent_of(parent) + b"   "

    # ------------------------------------------------------------------ editing
    def _edit(self, a: int, b: int, new: bytes) -> None:
        for x, y, _ in self._edits:
            if a < y and x < b:
                raise MachineFileError(f"{self.where}: two changes to the same place "
                                       f"(bytes {a}-{b}); this is a bug of the export")
        self._edits.append((a, b, new))

    def set_attr(self, node: Node, name: str, value: str) -> None:
        """Set (or add) an attribute; other attributes and their order stay as they were."""
        span = self.attr_span(node, name)
        enc = escape_attr(value).encode("utf-8")
        if span is not None:
            self._edit(span[0], span[1], enc)
        else:
            at = node.start_end - (2 if node.self_closing else 1)
            while at > node.start and self.data[at - 1:at].isspace():
                at -= 1
            self._edit(at, at, b" " + name.encode("utf-8") + b'="' + enc + b'"')
        node.attrs[name] = value

    def set_text(self, node: Node, text: str) -> None:
        """Replace an element's content (a text-only element such as a number list)."""
        enc = escape_text(text).encode("utf-8")
        if node.self_closing:
            self._edit(node.start_end - 2, node.start_end,
                       b">" + enc + b"</" + node.tag.encode("utf-8") + b">")
        else:
            close = self.data.rfind(b"</", node.start_end, node.end)
            self._edit(node.start_end, close, enc)
        node.text = text

    def replace(self, node: Node, xml_text: str) -> None:
        """Replace a whole element by ``xml_text``."""
        self._edit(node.start, node.end, xml_text.encode("utf-8"))

    def insert_child(self, parent: Node, xml_text: str) -> None:
        """Add an element (one or more lines of XML) as the last child of ``parent``.

        Lines after the first are indented relative to the new child's indentation.
        """
        ind = self.child_indent(parent)
        lines = xml_text.encode("utf-8").split(b"\n")
        body = b"\n".join([lines[0]] + [ind + ln if ln else ln for ln in lines[1:]])
        tag = parent.tag.encode("utf-8")
        if parent.self_closing:
            close_ind = self.indent_of(parent)
            self._edit(parent.start_end - 2, parent.start_end,
                       b">\n" + ind + body + b"\n" + close_ind + b"</" + tag + b">")
            return
        if parent.children:
            self._edit(parent.children[-1].end, parent.children[-1].end, b"\n" + ind + body)
            return
        close = self.data.rfind(b"</", parent.start_end, parent.end)
        gap = self.data[parent.start_end:close]
        tail = b"" if b"\n" in gap else b"\n" + self.indent_of(parent)
        self._edit(parent.start_end, parent.start_end, b"\n" + ind + body + tail)

    @property
    def changed(self) -> bool:
        """True when an edit is pending."""
        return bool(self._edits)

    def result(self) -> bytes:
        """The file with every edit applied."""
        out = self.data
        order = sorted(range(len(self._edits)), key=lambda i: (self._edits[i][0],
                                                                self._edits[i][1], i))
        for i in reversed(order):  # from the end; insertions at one place keep their order
            a, b, new = self._edits[i]
            out = out[:a] + new + out[b:]
        return out
