"""Printable calibration targets: one mark at an exact physical size.

The mark is drawn as vector rectangles on a page of exact physical size
(matplotlib), so PDF and SVG are exact at any printer resolution and PNG is
rasterised at the stated DPI (written into the file). Beside the mark: family,
id, the size of the black square, the DPI and a scale bar of the same length,
so a print can be checked with a ruler. ``size_mm`` is the side of the black
square (outer edge of the black border), the size the detectors measure; a
white quiet zone of two cells surrounds it.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from calib.detect.families import marker_bitmap, resolve_family
from calib.errors import InvalidInputError

__all__ = ["write_target", "FORMATS"]

FORMATS = (".png", ".pdf", ".svg")
_MM_PER_INCH = 25.4


def write_target(
    path: str | os.PathLike[str],
    *,
    family: str = "tag36h11",
    tag_id: int = 0,
    size_mm: float = 10.0,
    dpi: int = 600,
) -> Path:
    """Write a printable target.

    Parameters
    ----------
    path : str or path-like
        Output file; the format follows the suffix (.png, .pdf or .svg).
    family : str
        Any accepted family spelling (must be known to OpenCV, which supplies the bits).
    tag_id : int
    size_mm : float
        Side of the black square, mm.
    dpi : int
        Resolution of the PNG (also stated on the page).

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    InvalidInputError
        Unknown family or id, unsupported suffix, non-positive size or DPI.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    out = Path(path)
    if out.suffix.lower() not in FORMATS:
        raise InvalidInputError(
            f"target file {str(out)!r}: unsupported format {out.suffix!r}; "
            f"expected one of {', '.join(FORMATS)}"
        )
    if not size_mm > 0:
        raise InvalidInputError(f"size_mm must be > 0, got {size_mm!r}")
    if int(dpi) < 72:
        raise InvalidInputError(f"dpi must be >= 72, got {dpi!r}")
    fam = resolve_family(family)
    bits = marker_bitmap(fam, tag_id)
    n = bits.shape[0]
    cell = size_mm / n
    quiet = 2 * cell
    text_w = max(62.0, size_mm + 4.0)  # mm of room for the label and the scale bar
    label_h = 14.0  # mm: four lines of 7 pt text
    page_w = 2 * quiet + size_mm + text_w + 4.0
    page_h = max(2 * quiet + size_mm, label_h + 6.0)
    fig = plt.figure(figsize=(page_w / _MM_PER_INCH, page_h / _MM_PER_INCH), dpi=dpi)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, page_w)
    ax.set_ylim(page_h, 0)  # y down, as printed
    ax.set_axis_off()
    x0, y0 = quiet, (page_h - size_mm) / 2
    ty = (page_h - label_h - 2.0) / 2
    ax.add_patch(Rectangle((x0, y0), size_mm, size_mm, facecolor="black", edgecolor="none"))
    for i, j in zip(*np.nonzero(bits), strict=True):
        ax.add_patch(Rectangle((x0 + j * cell, y0 + i * cell), cell, cell,
                               facecolor="white", edgecolor="none"))
    tx = x0 + size_mm + quiet + 2.0
    label = (
        f"{fam.name}  id {int(tag_id)}\n"
        f"black square {size_mm:g} mm\n"
        f"printed at {int(dpi)} dpi, scale 100 %\n"
        f"check: bar below = {size_mm:g} mm"
    )
    ax.text(tx, ty, label, va="top", ha="left", fontsize=7, family="monospace")
    ax.add_patch(Rectangle((tx, ty + label_h), size_mm, 0.6, facecolor="black",
                           edgecolor="none"))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=int(dpi), facecolor="white")
    plt.close(fig)
    return out
