"""The configuration schema's building blocks: a documented field, its value types.

:mod:`calib.config` (and the sections in their own modules, :mod:`calib.motionconfig`,
:mod:`calib.pnp.config`) declare their tables as frozen dataclasses whose fields come from
:func:`_f`: the field's documentation, unit, range and choices travel in its metadata, which
the loader checks and the reference table prints.
"""

from __future__ import annotations

import dataclasses
from dataclasses import field
from typing import Any

__all__ = ["MAX_FEED_MM_MIN", "Pair", "Range"]

_REQUIRED = dataclasses.MISSING


def _f(
    doc: str,
    default: Any = _REQUIRED,
    *,
    unit: str = "",
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    choices: tuple[Any, ...] | None = None,
) -> Any:
    """A dataclass field carrying its documentation and range."""
    meta = {"doc": doc, "unit": unit, "lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices}
    if isinstance(default, list | dict):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    if default is _REQUIRED:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


#: Highest feed a configuration may give: 5 m/s, beyond the fastest pick-and-place gantry.
MAX_FEED_MM_MIN = 300_000.0

# Range = a [lo, hi] pair of numbers with lo < hi; Pair = any two numbers.
Range = tuple[float, float]


class Pair(tuple):  # marker type for annotations: two numbers, no ordering
    """Two numbers ``[a, b]``."""
