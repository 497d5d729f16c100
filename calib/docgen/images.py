"""The pictures of the documentation, made by the project itself: a session of the default
simulated cell, and two of its report's plots (``python -m calib.docgen --images``).

Binary and dependent on matplotlib's version, so they are not part of ``--check``; the
tests make them from a recording and check that the README's picture exists.
"""

from __future__ import annotations

import base64
import re
import tempfile
from pathlib import Path

__all__ = ["IMAGES", "write_images", "make_images"]

#: The pictures, by file name under docs/images/.
IMAGES = ("sigma_map.png", "residuals.png")


def write_images(calibration: str | Path, folder: Path) -> list[Path]:
    """Save the report's predicted-1σ map and residual plot of a calibration as PNG files."""
    from calib.calibration import load
    from calib.report.plots import fig_quiver, fig_sigma

    cal = load(calibration, allow_failed=True)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    sigma = fig_sigma(cal)
    for name, png in (("sigma_map.png", sigma[0] if sigma else None),
                      ("residuals.png", fig_quiver(cal))):
        if png is None:
            continue
        path = folder / name
        path.write_bytes(base64.b64decode(png))
        out.append(path)
    return out


def make_images(root: Path) -> list[Path]:
    """Run the default simulated session (100x faster in simulated time: the same images,
    noise and result) and save its pictures under ``docs/images``."""
    from calib.config import default_config_path, parse_config
    from calib.session import run_session

    text = default_config_path().read_text(encoding="utf-8")
    text = re.sub(r"(?m)^time_scale = .*$", "time_scale = 0.01", text, count=1)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = parse_config(text, path=Path(tmp) / "sim.toml")
        result = run_session(cfg, out=Path(tmp) / "run", quiet=True)
        return write_images(result.calibration_path, root / "docs" / "images")
