"""The configuration validator: a table checked against its schema's dataclasses.

Every configuration format (:mod:`calib.config`, :mod:`calib.simconfig`,
:mod:`calib.motionconfig`, :mod:`calib.pnp.config`) declares its tables as frozen
dataclasses whose fields come from :func:`calib.configschema._f`; :func:`_build` builds one
from a TOML table, checking every key for type, range and choices, and raises
:class:`~calib.errors.ConfigError` naming the file and the dotted key (``_Ctx.fail``).
:func:`_rows` is the same schema as the rows of the reference table (docs/reference/config.md).

Annotations are resolved in each dataclass's own module (``typing.get_type_hints``).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any

from calib.configschema import _REQUIRED, Pair, Range
from calib.errors import ConfigError

__all__ = ["MAX_MAGNITUDE"]

# Sections that default to all-defaults when absent.
_OPTIONAL_SECTIONS = ("cell", "camera", "mount", "fit", "tolerances", "output", "motion")
_INTERNAL = ("path", "text", "sha256")


def _type_name(v: Any) -> str:
    return {
        bool: "boolean", int: "integer", float: "float", str: "string", list: "array",
        dict: "table",
    }.get(type(v), type(v).__name__)


def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp == Range:
        return "[lo, hi] with lo < hi"
    if tp is Pair:
        return "[a, b] (two numbers)"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(tp) if a is not type(None))
    if origin is list:
        return "array of numbers"
    if origin is dict:
        return "table"
    if dataclasses.is_dataclass(tp):
        return "table"
    return {bool: "boolean", int: "integer", float: "number", str: "string"}.get(
        tp, str(tp)
    )


def _show(v: Any, limit: int = 60) -> str:
    """``repr(v)``, shortened when long (a 200,000-value array is not echoed whole)."""
    r = repr(v)
    if len(r) <= limit + 20:
        return r
    if isinstance(v, list | tuple | dict):
        return f"{r[:max(r.rfind(', ', 0, limit), 1)]}, … ({len(v)} values)"
    return f"{r[:limit]}… ({len(r)} characters)"


class _Ctx:
    def __init__(self, file: str) -> None:
        self.file = file

    def fail(self, key: str, msg: str) -> ConfigError:
        msg = msg if len(msg) < 500 else f"{msg[:460]} … ({len(msg)} characters)"
        return ConfigError(f"{self.file}: `{key}`: {msg}")


def _choices_text(choices: tuple[Any, ...]) -> str:
    shown = ", ".join(f'"{c}"' if isinstance(c, str) else str(c).lower() for c in choices)
    return f"one of {shown}"


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _check_value(ctx: _Ctx, key: str, tp: Any, v: Any, meta: dict[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        errors = []
        for a in args:
            try:
                return _check_value(ctx, key, a, v, meta)
            except ConfigError as exc:
                errors.append(exc)
        if len(args) == 1:
            raise errors[0]
        specific = [e for e in errors
                    if "expected one of" in str(e) or "expected a value" in str(e)]
        if specific:  # the value had the right type for one alternative, but a bad value
            raise specific[0]
        choices = meta.get("choices")
        what = _choices_text(choices) if choices else _describe(tp)
        raise ctx.fail(key, f"expected {what}, got {_show(v)} ({_type_name(v)})")
    if dataclasses.is_dataclass(tp):
        if not isinstance(v, dict):
            raise ctx.fail(key, f"expected a table [{key}], got {_show(v)} ({_type_name(v)})")
        return _build(ctx, tp, v, key)
    if tp == Range or tp is Pair:
        if not (isinstance(v, list) and len(v) == 2 and all(_is_number(e) for e in v)):
            raise ctx.fail(key, f"expected {_describe(tp)}, got {_show(v)}")
        a, b = (float(e) for e in v)
        if not (math.isfinite(a) and math.isfinite(b)):
            raise ctx.fail(key, f"expected finite numbers, got {_show(v)}")
        _plausible(ctx, key, v, meta, a, b)
        if tp == Range and not a < b:
            raise ctx.fail(key, f"expected [lo, hi] with lo < hi, got {_show(v)}")
        return (a, b)
    if origin is list:
        if not isinstance(v, list) or not all(_is_number(e) for e in v):
            raise ctx.fail(key, f"expected an array of numbers, got {_show(v)}")
        _plausible(ctx, key, v, meta, *(float(e) for e in v))
        return [float(e) for e in v]
    if origin is dict:
        if not isinstance(v, dict):
            raise ctx.fail(key, f"expected a table, got {_show(v)} ({_type_name(v)})")
        return dict(v)
    choices = meta.get("choices")
    if tp is bool:
        if not isinstance(v, bool):
            raise ctx.fail(key, f"expected a boolean (true/false), got {_show(v)} "
                           f"({_type_name(v)})")
    elif tp is int:
        if not isinstance(v, int) or isinstance(v, bool):
            raise ctx.fail(key, f"expected an integer, got {_show(v)} ({_type_name(v)})")
    elif tp is float:
        if not _is_number(v):
            raise ctx.fail(key, f"expected a number, got {_show(v)} ({_type_name(v)})")
        v = float(v)
        if not math.isfinite(v):
            raise ctx.fail(key, f"expected a finite number, got {_show(v)}")
        if meta.get("hi") is None:
            _plausible(ctx, key, v, meta, v)
    elif tp is str:
        if not isinstance(v, str):
            raise ctx.fail(key, f"expected a string, got {_show(v)} ({_type_name(v)})")
    if choices is not None:
        matching = [c for c in choices if type(c) is type(v) and c == v]
        if not matching:
            if any(type(c) is type(v) for c in choices) or tp in (str, bool):
                raise ctx.fail(key, f"expected {_choices_text(choices)}, got {_show(v)}")
            raise ctx.fail(key, f"expected {_describe(tp)}, got {_show(v)} ({_type_name(v)})")
    lo, hi = meta.get("lo"), meta.get("hi")
    if _is_number(v):
        unit = f" {meta['unit']}" if meta.get("unit") else ""
        if lo is not None and (v < lo or (meta.get("lo_open") and v == lo)):
            rel = ">" if meta.get("lo_open") else "≥"
            raise ctx.fail(key, f"expected a value {rel} {lo:g}{unit}, got {_show(v)}")
        if hi is not None and v > hi:
            raise ctx.fail(key, f"expected a value ≤ {hi:g}{unit}, got {_show(v)}")
    return v


#: Largest magnitude of a number without a range of its own (1 km in mm, 1e6 degrees,
#: mm/px, s): beyond it a value is no measurement (1e308 passes as finite, then overflows).
MAX_MAGNITUDE = 1e6


def _plausible(ctx: _Ctx, key: str, v: Any, meta: dict[str, Any], *xs: float) -> None:
    if any(abs(x) > MAX_MAGNITUDE for x in xs):
        u = f" {meta['unit']}" if meta.get("unit") else ""
        what = "values" if isinstance(v, list | tuple) else "a value"
        raise ctx.fail(key, f"expected {what} within ±{MAX_MAGNITUDE:g}{u} (a physically "
                       f"meaningful size), got {_show(v)}")


def _build(ctx: _Ctx, cls: type, table: dict[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in _INTERNAL}
    for k in table:
        if k not in fields:
            where = f"[{prefix}]" if prefix else "the top level"
            known = ", ".join(sorted(fields))
            raise ctx.fail(_join(prefix, k), f"unknown key in {where} (known keys: {known})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = _join(prefix, name)
        tp = hints[name]
        if name in table:
            kwargs[name] = _check_value(ctx, key, tp, table[name], dict(f.metadata))
            continue
        required = f.default is _REQUIRED and f.default_factory is _REQUIRED  # type: ignore[misc]
        if not prefix and name in _OPTIONAL_SECTIONS:
            kwargs[name] = _build(ctx, _unwrap(tp), {}, key)
        elif required:
            if dataclasses.is_dataclass(_unwrap(tp)):
                raise ctx.fail(key, f"missing required table [{key}]")
            raise ctx.fail(key, f"missing required key (expected {_describe(tp)}: "
                                f"{f.metadata.get('doc', '')})")
    return cls(**kwargs)


def _unwrap(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return next(a for a in typing.get_args(tp) if a is not type(None))
    return tp


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name

# ------------------------------------------------------------------ documentation
def _rows(cls: type, prefix: str) -> list[tuple[str, str, str, str, str]]:
    hints = typing.get_type_hints(cls)
    plain: list[tuple[str, str, str, str, str]] = []
    nested: list[tuple[str, str, str, str, str]] = []
    for f in dataclasses.fields(cls):
        if f.name in _INTERNAL:
            continue
        tp = hints[f.name]
        key = _join(prefix, f.name)
        if dataclasses.is_dataclass(_unwrap(tp)):
            nested += _rows(_unwrap(tp), key)
            continue
        m = f.metadata
        if f.default is not _REQUIRED:
            d = f.default
            default = "—" if d is None else (
                str(d).lower() if isinstance(d, bool) else
                (f'"{d}"' if isinstance(d, str) else
                 (str(list(d)) if isinstance(d, tuple) else str(d)))
            )
        elif f.default_factory is not _REQUIRED:  # type: ignore[misc]
            default = str(f.default_factory())  # type: ignore[misc]
        else:
            default = "**required**"
        typ = _describe(tp)
        if m.get("choices"):
            typ = " \\| ".join(
                f'"{c}"' if isinstance(c, str) else str(c).lower() for c in m["choices"]
            )
        rng = ""
        if m.get("lo") is not None or m.get("hi") is not None:
            lo = "" if m.get("lo") is None else f"{'>' if m.get('lo_open') else '≥'} {m['lo']:g}"
            hi = "" if m.get("hi") is None else f"≤ {m['hi']:g}"
            rng = ", ".join(s for s in (lo, hi) if s)
        unit = m.get("unit", "")
        typ = f"{typ} ({rng})" if rng else typ
        plain.append((f"`{key}`", typ, unit, default, m.get("doc", "")))
    return plain + nested
