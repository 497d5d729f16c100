"""What the report shows, read from disk: the calibration, the point records, the drift history."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calib.calibration import Calibration, load

__all__ = ["ReportInput", "gather"]


@dataclass
class ReportInput:
    """Everything the report shows, read from disk.

    Attributes
    ----------
    cal : Calibration
    folder : Path
        Where image paths are relative to (the calibration's folder).
    records : dict
        Point index -> the session's point record dict (``points/pNNNN.json``), when
        the folder is a session folder; they carry the detected corners.
    history : list of dict
        Drift checks (``drift_history.jsonl``), oldest first.
    history_bad_lines : list of int
    notes : list of str
        Things the report could not do (shown in it).
    """

    cal: Calibration
    folder: Path
    records: dict[int, dict[str, Any]] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)
    history_bad_lines: list[int] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def gather(source: str | Path) -> ReportInput:
    """Read a session folder or a ``calibration.json`` for the report.

    Raises
    ------
    CalibrationFileError
        No calibration there (missing file, not a calibration, wrong version).
    """
    from calib.drift import history_path, read_history

    cal = load(source, allow_failed=True, allow_rehearsal=True)  # (the page says which)
    assert cal.path is not None
    folder = cal.path.parent
    records: dict[int, dict[str, Any]] = {}
    notes: list[str] = []
    pdir = folder / "points"
    if pdir.is_dir():
        for p in sorted(pdir.glob("p*.json")):
            try:
                d = json.loads(p.read_text(encoding="utf-8"))
                records[int(d["index"])] = d
            except (OSError, ValueError, KeyError, TypeError):
                notes.append(f"{p.name}: unreadable point record, skipped")
    hist, bad = read_history(history_path(cal.path))
    if bad:
        notes.append(f"{history_path(cal.path).name}: line(s) {', '.join(map(str, bad))} "
                     "unreadable, skipped")
    return ReportInput(cal, folder, records, hist, bad, notes)
