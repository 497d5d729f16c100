"""A rehearsal's calibration is marked as one and refused unless asked (issue 18, item 11).

A rehearsal (a real stage with the simulated camera, tests/test_rehearsal.py) writes a
calibration of no camera: calibration.json, the report and the summary say REHEARSAL;
``calib.load``, ``calib export`` and ``calib check`` refuse it unless asked.
"""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import pytest
from rich.console import Console

import calib
import drivers.sim as dsim
from calib.cli import main
from calib.errors import CalibrationFileError
from calib.export import export_text
from calib.recalibrate import recalibrate
from calib.session import run_session
from tests.test_rehearsal import rehearsal_config


@pytest.fixture(scope="module")
def rehearsal(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A finished rehearsal session folder, and its printed summary."""
    tmp = tmp_path_factory.mktemp("rehearsal")
    sim = dsim.SimController(time_scale=1.0, homing=False, axes="XYZA",
                             travel={"X": (0, 300), "Y": (0, 200), "A": (-180, 180)})
    with dsim.PtyServer(sim) as server:
        cfg = rehearsal_config(tmp, server.path)
        buf = io.StringIO()
        run_session(cfg, out=tmp / "s", console=Console(file=buf, width=200))
    return tmp / "s", buf.getvalue()


def test_a_rehearsal_is_marked_in_the_file_the_summary_and_the_session(rehearsal) -> None:
    folder, summary = rehearsal
    data = json.loads((folder / "calibration.json").read_text())
    assert data["rehearsal"] is True
    assert data["camera"]["source"] == "sim"
    assert json.loads((folder / "session.json").read_text())["rehearsal"] is True
    assert "REHEARSAL: the real stage with the simulated camera: not a calibration of any " \
           "camera" in summary
    assert "REHEARSAL OK: wrote" in summary


def test_calib_load_refuses_a_rehearsal_unless_asked(rehearsal) -> None:
    folder, _ = rehearsal
    with pytest.raises(CalibrationFileError, match=r"calibration.json: this is a REHEARSAL "
                       r"calibration .*pass allow_rehearsal=True to inspect it anyway"):
        calib.load(folder)
    cal = calib.load(folder, allow_rehearsal=True)
    assert cal.rehearsal and cal.accepted


def test_export_refuses_a_rehearsal_unless_asked_and_marks_it(rehearsal, tmp_path: Path,
                                                              capsys) -> None:
    folder, _ = rehearsal
    cal = folder / "calibration.json"
    assert main(["export", str(cal), "--format", "toml"]) == 2
    assert "this is a REHEARSAL calibration" in capsys.readouterr().err
    with pytest.raises(CalibrationFileError, match="REHEARSAL"):
        export_text(cal, "yaml-opencv")
    assert main(["export", str(cal), "--format", "toml", "--allow-rehearsal"]) == 0
    out, err = capsys.readouterr()
    assert "REHEARSAL: the real stage with the simulated camera" in out
    assert "rehearsal = true" in out and "is a REHEARSAL" in err
    yml = export_text(cal, "yaml-opencv", allow_rehearsal=True)
    assert "rehearsal: 1" in yml and "# REHEARSAL" in yml
    assert json.loads(export_text(cal, "json", allow_rehearsal=True))["rehearsal"] is True


def test_check_refuses_a_rehearsal_unless_asked(rehearsal, capsys) -> None:
    folder, _ = rehearsal
    assert main(["check", "--calibration", str(folder), "--no-history"]) == 2
    err = capsys.readouterr().err
    assert "this is a REHEARSAL calibration" in err and "--allow-rehearsal" in err


def test_the_report_says_rehearsal_in_its_title_and_a_box(rehearsal, tmp_path: Path) -> None:
    folder, _ = rehearsal
    out = tmp_path / "r.html"
    assert main(["report", str(folder), "--out", str(out)]) == 0
    page = out.read_text()
    assert "<title>REHEARSAL — Calibration report" in page
    assert "id=rehearsal><b>REHEARSAL: not a calibration of any camera.</b>" in page


def test_recalibrating_a_rehearsal_stays_a_rehearsal(rehearsal, tmp_path: Path) -> None:
    folder, _ = rehearsal
    from calib.config import parse_config
    from tests.simcfg import ideal_sim_text

    copy = Path(shutil.copytree(folder, tmp_path / "s"))
    assert recalibrate(copy).solution.data["rehearsal"] is True
    simulated = parse_config(ideal_sim_text())  # another configuration: still rendered images
    assert recalibrate(copy, simulated).solution.data["rehearsal"] is True


def test_a_simulated_session_is_no_rehearsal(tmp_path: Path) -> None:
    from tests.test_session_errors import fast_config

    res = run_session(fast_config(tmp_path), out=tmp_path / "s", quiet=True)
    assert res.solution.data["rehearsal"] is False
    assert not calib.load(res.folder).rehearsal
