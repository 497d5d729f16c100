"""Point pairs from a CSV file (columns u, v, x, y), with errors naming the file and line."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from calib.errors import InvalidInputError

__all__ = ["read_pairs_csv"]


def read_pairs_csv(path: str | Path, *, return_lines: bool = False) -> Any:
    """Read point pairs from a CSV file with a header naming columns u, v, x, y.

    Other columns (e.g. an id) are ignored; blank lines and lines starting with
    ``#`` are skipped.

    Parameters
    ----------
    path : str or Path
    return_lines : bool
        Also return the 1-based file line number of each pair.

    Returns
    -------
    uv : ndarray, shape (N, 2)
        Source (pixel) coordinates.
    xy : ndarray, shape (N, 2)
        Target (stage, mm) coordinates.
    lines : ndarray of int, shape (N,)
        Only with ``return_lines``.

    Raises
    ------
    InvalidInputError
        Unreadable file, missing columns, or a field that is not a finite number
        (the message names the file, line and column).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{path}: cannot read the pairs file: {exc}") from None
    rows = [
        (lineno, row)
        for lineno, row in enumerate(csv.reader(text.splitlines()), start=1)
        if row and any(f.strip() for f in row) and not row[0].lstrip().startswith("#")
    ]
    if not rows:
        raise InvalidInputError(f"{path}: empty file; expected a header line 'u,v,x,y'")
    hline, header = rows[0]
    names = [h.strip().lower() for h in header]
    cols = {}
    for key in ("u", "v", "x", "y"):
        if key not in names:
            raise InvalidInputError(
                f"{path}: line {hline}: header lacks column {key!r} "
                f"(got {', '.join(repr(n) for n in names)}; expected u,v,x,y)"
            )
        cols[key] = names.index(key)
    data = np.empty((len(rows) - 1, 4))
    for i, (lineno, row) in enumerate(rows[1:]):
        if len(row) != len(names):
            raise InvalidInputError(
                f"{path}: line {lineno}: expected {len(names)} fields like the header, "
                f"got {len(row)}"
            )
        for j, key in enumerate(("u", "v", "x", "y")):
            c = cols[key]
            field_ = row[c].strip()
            try:
                val = float(field_)
            except ValueError:
                val = math.nan
            if not math.isfinite(val):
                raise InvalidInputError(
                    f"{path}: line {lineno}, column {c + 1} ({key!r}): expected a finite "
                    f"number, got {field_!r}"
                )
            data[i, j] = val
    if data.shape[0] == 0:
        raise InvalidInputError(f"{path}: no data rows after the header")
    uv, xy = data[:, :2].copy(), data[:, 2:].copy()
    if return_lines:
        return uv, xy, np.array([ln for ln, _ in rows[1:]], dtype=int)
    return uv, xy
