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
#: Largest black square, mm, and highest resolution accepted (a PNG of the largest
#: page at the highest resolution would not fit in memory: see ``MAX_PNG_PIXELS``).
MAX_SIZE_MM = 1000.0
MAX_DPI = 9600
MAX_PNG_PIXELS = 200_000_000
_MM_PER_INCH = 25.4


def write_target(
    path: str | os.PathLike[str],
    *,
    family: str = "tag36h11",
    tag_id: int = 0,
    size_mm: float = 10.0,
    dpi: int = 600,
    format: str | None = None,  # noqa: A002 - the word of savefig and of --format
) -> Path | None:
    """Write a printable target.

    The rule of every output (:mod:`calib.output`): written atomically, an existing file
    with other content kept as ``NAME.<time>.EXT`` first; ``-`` or ``/dev/stdout`` is
    standard output; a device, a named pipe or a folder is refused, never replaced.

    Parameters
    ----------
    path : str or path-like
        Output file; the format follows the suffix (.png, .pdf or .svg) unless ``format``.
    format : {"png", "pdf", "svg"}, optional
        The format (needed for standard output, which has no suffix).
    family : str
        Any accepted family spelling (must be known to OpenCV, which supplies the bits).
    tag_id : int
    size_mm : float
        Side of the black square, mm.
    dpi : int
        Resolution of the PNG (also stated on the page).

    Returns
    -------
    Path or None
        The file written (None: standard output).

    Raises
    ------
    InvalidInputError
        Unknown family or id, unsupported suffix, size outside (0, 1000] mm, DPI
        outside 72..9600, a PNG of more than 200 Mpx, or a file that cannot be written
        (a device, a pipe, a folder, no permission).
    """
    import io

    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from calib.output import STDOUT_NAMES, check_output, write_output

    out = Path(path)
    to_stdout = os.fspath(path) in STDOUT_NAMES
    suffix = f".{format.lower().lstrip('.')}" if format else out.suffix.lower()
    if suffix not in FORMATS:
        how = ("give the format (--format png, pdf or svg): standard output has no suffix"
               if to_stdout and not format else f"expected one of {', '.join(FORMATS)}")
        raise InvalidInputError(
            f"target file {str(out)!r}: unsupported format {suffix or '(none)'!r}; {how}"
        )
    if not (isinstance(size_mm, int | float | np.number) and 0 < size_mm <= MAX_SIZE_MM):
        raise InvalidInputError(
            f"size_mm must be > 0 and <= {MAX_SIZE_MM:g} (mm, a finite number), got {size_mm!r}"
        )
    if isinstance(dpi, bool) or not isinstance(dpi, int | np.integer) or not 72 <= dpi <= MAX_DPI:
        raise InvalidInputError(f"dpi must be an integer in 72..{MAX_DPI}, got {dpi!r}")
    fam = resolve_family(family)
    bits = marker_bitmap(fam, tag_id)
    n = bits.shape[0]
    cell = size_mm / n
    quiet = 2 * cell
    text_w = max(62.0, size_mm + 4.0)  # mm of room for the label and the scale bar
    label_h = 14.0  # mm: four lines of 7 pt text
    page_w = 2 * quiet + size_mm + text_w + 4.0
    page_h = max(2 * quiet + size_mm, label_h + 6.0)
    n_px = (page_w / _MM_PER_INCH * dpi) * (page_h / _MM_PER_INCH * dpi)
    if suffix == ".png" and n_px > MAX_PNG_PIXELS:
        raise InvalidInputError(
            f"target file {str(out)!r}: a {size_mm:g} mm mark at {int(dpi)} dpi would be a "
            f"{n_px / 1e6:.0f} Mpx PNG (at most {MAX_PNG_PIXELS / 1e6:.0f}); lower --dpi or "
            "write a .pdf or .svg, which are exact at any printer resolution"
        )
    try:  # where it goes, before drawing (a missing folder is made, as for any new file)
        if not to_stdout:
            Path(os.path.realpath(out)).parent.mkdir(parents=True, exist_ok=True)
        target = check_output(path, error=InvalidInputError)
    except OSError as exc:
        raise InvalidInputError(
            f"cannot write target file {str(out)!r}: {exc.strerror or exc}") from None
    except InvalidInputError as exc:
        raise InvalidInputError(f"cannot write target file {str(out)!r}: {exc}") from None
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
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format=suffix[1:], dpi=int(dpi), facecolor="white")
    finally:
        plt.close(fig)
    try:
        write_output(target, buf.getvalue(), error=InvalidInputError)
    except InvalidInputError as exc:
        raise InvalidInputError(f"cannot write target file {str(out)!r}: {exc}") from None
    return None if to_stdout else out
