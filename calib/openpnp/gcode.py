"""OpenPnP's G-code command templates, rendered as OpenPnP renders them.

A GcodeDriver keeps its commands as ``<command type="..." head-mountable-id="...">`` with
one ``<text>`` per line (``GcodeDriver.Command``). OpenPnP fills a template's variables
``{Name}`` / ``{Name:format}`` one name at a time (``util/TextUtils.substituteVar``: the
regex ``\\{(\\w+)(?::(.+?))?\\}``, the value formatted with Java's ``String.format(format,
value)``, an absent (null) value rendering as nothing; ``<((`` and ``))>`` unescape to
braces). ``GcodeDriver.actuate(actuator, boolean)`` substitutes ``True`` (the value when
switching on, else null), ``False`` (the value when switching off, else null), ``Id``,
``Name``, ``Index``, ``BooleanValue``: so ``{True:M8}{False:M9}`` is ``M8`` on, ``M9`` off.
Comments are removed as ``GcodeDriver.preProcessCommand`` removes them (``(...)`` and
``;`` to the end of the line). Pure functions on strings.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from decimal import ROUND_HALF_UP, Decimal
from typing import Any

__all__ = ["render_template", "strip_comments", "java_format", "java_regex_to_python",
           "command_lines"]

#: ``TextUtils.substituteVar``'s variable pattern.
_VAR = re.compile(r"\{(\w+)(?::(.+?))?\}")

#: The part of Java's ``Formatter`` syntax the templates use: %[flags][width][.prec]conv.
_SPEC = re.compile(r"%([-#+ 0,(]*)(\d+)?(?:\.(\d+))?([sSdfeEgGxXbBc%n])")


class TemplateError(ValueError):
    """A template OpenPnP itself could not render (a format that does not fit the value)."""


def java_format(fmt: str, value: Any) -> str:
    """``String.format(fmt, value)`` for one value (``%s``, ``%d``, ``%.3f``, ``%b``, ...)."""
    def one(m: re.Match[str]) -> str:
        flags, width, prec, conv = m.groups()
        if conv == "%":
            return "%"
        if conv == "n":
            return "\n"
        v = value
        if conv in "sS":
            text = ("true" if v else "false") if isinstance(v, bool) else str(v)
            if prec is not None:
                text = text[:int(prec)]
            text = text.upper() if conv == "S" else text
        elif conv in "bB":
            text = "false" if v is None or v is False else "true"
            text = text.upper() if conv == "B" else text
        elif isinstance(v, bool) or v is None:
            raise TemplateError(f"%{conv} does not format the value {v!r}")
        elif conv in "dxX":
            if not isinstance(v, int):
                raise TemplateError(f"%{conv} needs an integer, the value is {v!r}")
            text = format(v, {"d": "d", "x": "x", "X": "X"}[conv])
        elif conv == "c":
            text = chr(int(v))
        elif conv == "f":
            # Java rounds the shortest decimal form of the double half up (Formatter with
            # FormattedFloatingDecimal): String.format("%.1f", 2.25) is 2.3, 0.15 gives 0.2
            p = 6 if prec is None else int(prec)
            q = Decimal(repr(float(v))).quantize(Decimal(1).scaleb(-p), rounding=ROUND_HALF_UP)
            text = f"{q:f}"
        else:
            p = 6 if prec is None else int(prec)
            text = format(float(v), f".{p}{conv}")
        if "+" in flags and conv in "dfeEgG" and not text.startswith("-"):
            text = "+" + text
        if width:
            w = int(width)
            text = text.ljust(w) if "-" in flags else (
                text.rjust(w, "0") if "0" in flags else text.rjust(w))
        return text

    return _SPEC.sub(one, fmt)


def render_template(template: str, values: Mapping[str, Any]) -> str:
    """Substitute every variable of ``template`` as OpenPnP does, name by name in the order
    of ``values`` (a name missing from ``values``, or whose value is None, renders as
    nothing; a variable not named in ``values`` stays as it is, as in OpenPnP)."""
    text = template
    for name, value in values.items():
        def sub(m: re.Match[str], name: str = name, value: Any = value) -> str:
            if m.group(1) != name:
                return m.group(0)
            if value is None:
                return ""
            return java_format(m.group(2) or "%s", value).replace("<((", "{").replace("))>",
                                                                                       "}")
        text = _VAR.sub(sub, text)
    return text


def strip_comments(line: str) -> str:
    """The line without its G-code comments (``(...)``, ``; ...``), trimmed."""
    out, depth = [], 0
    for ch in line:
        if ch == ";" and depth == 0:
            break
        if ch == "(":
            depth += 1
            continue
        if ch == ")" and depth:
            depth -= 1
            continue
        if depth == 0:
            out.append(ch)
    return "".join(out).strip()


def command_lines(text: str) -> list[str]:
    """A rendered command's lines as sent (``GcodeDriver.sendGcode``: split at newlines,
    trimmed, empty lines skipped), their comments removed."""
    lines = [strip_comments(t) for t in text.replace("\r", "").split("\n")]
    return [t for t in lines if t]


def leftover_variables(text: str) -> list[str]:
    """Variables still in a rendered text (OpenPnP would send them as they are)."""
    return [m.group(0) for m in _VAR.finditer(text)]


def java_regex_to_python(regex: str) -> str:
    """An ``ACTUATOR_READ_REGEX`` as a pattern :class:`drivers.actuators.Sense` takes.

    OpenPnP matches the whole line (``Matcher.matches()``) and reads the group ``Value``
    (``GcodeDriver.actuatorRead``); here the line is searched (``re.search``) and the group
    is ``value``: the pattern is anchored at both ends and Java's ``(?<Name>`` becomes
    Python's ``(?P<name>`` (``Value`` → ``value``).
    """
    py = re.sub(r"\(\?<([A-Za-z]\w*)>", lambda m: "(?P<" + ("value" if m.group(1) == "Value"
                                                             else m.group(1)) + ">", regex)
    return f"^(?:{py})$"
