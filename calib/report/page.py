"""The report page: head, title, acceptance banner, warnings, the sections, and writing it."""

from __future__ import annotations

from pathlib import Path

import calib
from calib.errors import CalibError
from calib.report.inputs import ReportInput, gather
from calib.report.markup import CSS, esc, fmt
from calib.report.sections import SECTIONS

__all__ = ["build_report", "write_report"]


def build_report(inp: ReportInput) -> str:
    """The HTML text of the report."""
    cal = inp.cal
    d = cal.data
    res = d.get("residuals") or {}
    rms_um = fmt(res.get("rms_mm"), 1000, 3)
    title = (f"Calibration report — {(d.get('cell') or {}).get('name', '')} "
             f"{d.get('created', '')}")
    if not cal.accepted:
        title = "NOT ACCEPTED — " + title
    if cal.rehearsal:
        title = "REHEARSAL — " + title
    parts = [f"<!DOCTYPE html><html lang=en><head><meta charset='utf-8'><title>{esc(title)}"
             f"</title><meta name=viewport content='width=device-width,initial-scale=1'>"
             f"<style>{CSS}</style></head><body>"]
    parts.append(f"<h1>{esc(title)}</h1><p class=muted>{esc(cal.transform.target)}_T_pixel, "
                 f"model <b>{esc(cal.model)}</b>, {'mirrored, ' if cal.mirrored else ''}"
                 f"{esc(cal.mount_mode)}; RMS residual <b>{rms_um} µm</b></p>")
    if not cal.accepted:
        why = cal.failed_checks or ["no reason recorded"]
        parts.append("<div class=failed id=not-accepted><b>NOT ACCEPTED: do not use this "
                     "calibration.</b> It failed its acceptance checks:<ul>"
                     + "".join(f"<li>{esc(w)}</li>" for w in why)
                     + "</ul>Scripts (<code>calib.load</code>) refuse it and "
                     "<code>calib check</code> will not check against it; fix the cause and "
                     "run the session again."
                     "</div>")
    if cal.rehearsal:
        parts.append("<div class=failed id=rehearsal><b>REHEARSAL: not a calibration of any "
                     "camera.</b> The real stage moved; the simulated camera rendered the "
                     "mark where the stage said it was. Scripts (<code>calib.load</code>), "
                     "<code>calib export</code> and <code>calib check</code> refuse it unless "
                     "asked (<code>allow_rehearsal=True</code>, <code>--allow-rehearsal</code>)"
                     "; calibrate with the real camera for use.</div>")
    notes = list(inp.notes)
    body = [section(inp, notes) for section in SECTIONS]  # sections may add notes
    failed = set(cal.failed_checks)
    warns = [w for w in d.get("warnings") or [] if w not in failed] + notes
    parts += [f"<div class=warn>{esc(w)}</div>" for w in warns]
    parts += body
    parts.append(f"<p class=muted>calib {esc(calib.__version__)}; pixel coordinates follow "
                 "OpenCV (centre of the top-left pixel = (0, 0)); stage in mm.</p>"
                 "</body></html>\n")
    return "".join(parts)


def _schema_name() -> str:
    from calib.calibration import schema_path

    return f"calib/schemas/{schema_path().name}"


def write_report(session_dir: str | Path, out: str | Path | None = None) -> Path | None:
    """Write the HTML report of a session folder (or of a calibration.json).

    Parameters
    ----------
    session_dir : path
        A session folder with ``calibration.json``, or the file itself.
    out : path, optional
        Output file (default ``report.html`` beside the calibration); ``-`` or
        ``/dev/stdout``: standard output. The rule of every output
        (:mod:`calib.output`): an existing report is kept as ``report.<time>.html``;
        a device, a pipe, a folder, the calibration and the recording's own files are
        refused, never written over.

    Returns
    -------
    Path or None
        The report written (atomically); None on standard output.

    Raises
    ------
    CalibrationFileError
        No readable calibration at ``session_dir``.
    RecordingError
        The output cannot be written (a folder, a device, a missing folder, an input, no
        permission).
    """
    from calib.drift import history_path
    from calib.errors import CalibrationFileError, RecordingError
    from calib.output import check_output, write_output

    inp = gather(session_dir)
    where = inp.cal.path
    target = check_output(out if out is not None else inp.folder / "report.html",
                          reads=[where, history_path(where)], recordings=[inp.folder],
                          example="report.html", error=RecordingError)
    try:
        text = build_report(inp)
    except CalibrationFileError:
        raise
    except CalibError as exc:  # e.g. NaN in the recorded points: say which file
        raise type(exc)(f"{where}: {exc}") from None
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        # calib.load checks what a calibration needs to map points, not every field the
        # report shows: a hand-edited file can still lack one or have the wrong type
        raise CalibrationFileError(
            f"{where}: cannot make a report: {type(exc).__name__} {exc} (a field missing or "
            f"of the wrong type; the layout is in {_schema_name()})") from None
    write_output(target, text, error=RecordingError)
    return target.path
