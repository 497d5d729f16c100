"""``calib session`` when things go wrong at the operator's end: a missing port or
camera, a full disk, a file size limit, Ctrl-C. Clear message, exit status 2 (130 for
Ctrl-C), what was kept and the command that continues; never a traceback, never an empty
folder left behind by a start that failed."""

from __future__ import annotations

import errno
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import calib.recording as recording_module
from calib.cli import main
from calib.config import load_config
from calib.recording import Recording
from calib.session import PointEvent, expected_session_bytes, free_space_warning, run_session
from tests.simcfg import ideal_sim_text

ROOT = Path(__file__).resolve().parent.parent
FAST = {"time_scale": "0.01", "nx": "3", "ny": "3", "frames_per_point": "2",
        "theta_deg": "[]"}


def fast_config(tmp_path: Path, name: str = "cell.toml") -> Path:
    text = ideal_sim_text()
    for key, value in FAST.items():
        old = r"\[.*\]" if value.startswith("[") else ".*"  # (not sim.truth.theta_deg)
        text, n = re.subn(rf"(?m)^{key} = {old}$", f"{key} = {value}", text)
        assert n == 1, key
    text += "\n[motion]\nbacklash_points = 0\n"  # (the machinery: no backlash points)
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def real_cell_config(tmp_path: Path, **set_: str) -> Path:
    text = (ROOT / "configs" / "grbl_usb.toml").read_text(encoding="utf-8")
    for key, value in set_.items():
        text, n = re.subn(rf"(?m)^{key} = [^#\n]*", f"{key} = {value} ", text)
        assert n == 1, key
    p = tmp_path / "real.toml"
    p.write_text(text, encoding="utf-8")
    return p


# ------------------------------------------------------------------ failed starts
def test_a_missing_port_leaves_no_folder_and_names_the_key(tmp_path, capsys):
    cfg = real_cell_config(tmp_path, port='"/dev/ttyNOPE9"')
    out = tmp_path / "runs" / "s"
    assert main(["session", "--config", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "calib session: error:" in err and "/dev/ttyNOPE9" in err
    assert f"`stage.port` = '/dev/ttyNOPE9' in {cfg.resolve()}" in err
    assert "python -m serial.tools.list_ports" in err and "Traceback" not in err
    assert not out.exists() and not (tmp_path / "runs").exists()


def test_a_missing_camera_leaves_no_folder_names_the_key_and_no_opencv_warning(tmp_path,
                                                                               capfd):
    from drivers.sim import PtyServer, SimController

    with PtyServer(SimController()) as server:
        cfg = real_cell_config(tmp_path, port=f'"{server.path}"', home="false", device="97")
        out = tmp_path / "s"
        assert main(["session", "--config", str(cfg), "--out", str(out)]) == 2
    err = capfd.readouterr().err
    assert "calib session: error: camera 97: cannot open" in err
    assert f"`camera.device` = 97 in {cfg.resolve()}" in err and "/dev/video" in err
    assert "[ WARN" not in err and "Traceback" not in err
    assert not out.exists()


# ------------------------------------------------------------------ a full disk
def _fill_the_disk_after(index: int, monkeypatch: pytest.MonkeyPatch):
    """An on_point hook: once point ``index`` is committed every write fails (ENOSPC)."""
    real = recording_module.atomic_write_bytes

    def full(path, data, **kw):
        p = Path(path)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC),
                      str(p.with_name(f".{p.name}.0123456789abcdef.tmp")))

    def hook(ev: PointEvent) -> None:
        if ev.record.index == index:
            monkeypatch.setattr(recording_module, "atomic_write_bytes", full)

    return hook, lambda: monkeypatch.setattr(recording_module, "atomic_write_bytes", real)


def test_a_full_disk_stops_with_what_was_kept_and_the_resume_command(tmp_path, capsys,
                                                                      monkeypatch):
    import calib.session as session_module

    hook, unfill = _fill_the_disk_after(2, monkeypatch)

    monkeypatch.setattr(session_module, "run_session",
                        lambda *a, **kw: run_session(*a, **kw, on_point=hook))
    out = tmp_path / "s"
    rc = main(["session", "--config", str(fast_config(tmp_path)), "--out", str(out), "-q"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"calib session: error: {out}: cannot write images/p0003_f0.png: the disk is full" in err
    assert (f"nothing recorded is lost: 3 of 9 points are kept in {out}; free some space, then "
            f"continue with: calib session --resume {out}") in err
    assert "Traceback" not in err
    unfill()
    assert sorted(Recording.open(out).records) == [0, 1, 2]
    res = run_session(resume=out, quiet=True)
    assert len(Recording.open(out).records) == 9 and res.calibration_path.is_file()


@pytest.mark.skipif(not hasattr(os, "fork") or sys.platform == "win32",
                    reason="needs POSIX resource limits (ulimit -f)")
def test_a_file_size_limit_is_a_clear_error_exit_2(tmp_path):
    """``ulimit -f`` below one frame: the first image cannot be written (EFBIG)."""
    import resource

    out = tmp_path / "s"
    limit = 200_000  # bytes; a 1280×1024 frame is ~700 kB

    def small_files() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    proc = subprocess.run(
        [sys.executable, "-m", "calib", "session", "--config", str(fast_config(tmp_path)),
         "--out", str(out), "-q"], capture_output=True, text=True, preexec_fn=small_files,
        timeout=300, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert f"{out}: cannot write images/p0000_f0.png: the file is larger than the file size limit" \
        in proc.stderr
    assert (f"no point was recorded yet in {out}; raise the limit, then continue with: "
            f"calib session --resume {out}") in proc.stderr
    rec = Recording.open(out)
    assert rec.records == {} and rec.meta["status"] == "interrupted"
    assert not list(out.rglob("*.tmp"))  # no partial temporary left behind


def test_the_free_space_is_checked_against_the_expected_session_size(tmp_path, monkeypatch):
    cfg = load_config(ROOT / "configs" / "sim.toml")
    need = expected_session_bytes(cfg, None, 30)
    assert 55e6 < need < 80e6  # a default session is ~61 MB
    import shutil

    class Usage:
        free = 5_000_000

    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage)
    msg = free_space_warning(tmp_path / "new" / "s", cfg, None, 30)
    assert msg and "only 5.0 MB free" in msg and f"about {need / 1e6:.0f} MB" in msg
    Usage.free = 10 * need
    assert free_space_warning(tmp_path / "new" / "s", cfg, None, 30) is None


def test_a_session_warns_before_starting_when_the_disk_is_too_small(tmp_path, capsys,
                                                                    monkeypatch):
    import shutil

    real = shutil.disk_usage

    class Usage:
        free = 1_000_000

    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage)
    out = tmp_path / "s"
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage if p != out else real(p))
    assert main(["session", "--config", str(fast_config(tmp_path)), "--out", str(out),
                 "-q"]) == 0
    err = capsys.readouterr().err
    assert "calib session: warning: only 1.0 MB free" in err


# ------------------------------------------------------------------ Ctrl-C
def test_ctrl_c_says_how_many_points_are_kept_and_how_to_continue(tmp_path, capsys,
                                                                   monkeypatch):
    import calib.session as session_module

    def ctrl_c_after_4(ev: PointEvent) -> None:
        if ev.record.index == 4:
            raise KeyboardInterrupt

    monkeypatch.setattr(session_module, "run_session",
                        lambda *a, **kw: run_session(*a, **kw, on_point=ctrl_c_after_4))
    out = tmp_path / "s"
    assert main(["session", "--config", str(fast_config(tmp_path)), "--out", str(out),
                 "-q"]) == 130
    err = capsys.readouterr().err
    assert err.startswith("calib session: interrupted\n")
    n = len(Recording.open(out).records)
    assert n >= 5
    assert f"{n} of 9 points are kept in {out}; continue with: calib session --resume {out}" \
        in err
    assert Recording.open(out).meta["status"] == "interrupted"


# ------------------------------------------------------------------ the CLI's language
def test_a_stage_that_wants_homing_is_told_in_the_configuration_s_words(tmp_path):
    from calib.rig import open_rig
    from drivers.errors import StageAlarmError

    cfg = load_config(fast_config(tmp_path))
    with pytest.raises(StageAlarmError) as info, open_rig(cfg) as cell:
        cell.controller.faults.set(alarm_mid_move=1)
        with pytest.raises(StageAlarmError):
            cell.stage.move_to(105.0, 104.0)
        cell.controller.faults.set(alarm_mid_move=None)
        cell.stage.move_to(106.0, 104.0)  # refused: the controller is in alarm
    msg = str(info.value)
    assert "home()" not in msg and "unlock()" not in msg
    assert f"set `stage.home = true` in {cfg.path} so that calib homes the stage" in msg


def test_calib_fit_speaks_of_its_options_not_of_keyword_arguments(tmp_path, capsys):
    pairs = tmp_path / "two.csv"
    pairs.write_text("u,v,x,y\n0,0,1,1\n10,0,1.1,1\n")
    assert main(["fit", str(pairs), "--model", "similarity"]) == 2
    err = capsys.readouterr().err
    assert "pass --mirror yes or --mirror no" in err and "--mirror auto needs" in err
    assert "mirror=True" not in err and "mirror='auto'" not in err
    assert main(["fit", str(pairs)]) == 2
    assert "pass --mirror yes or --mirror no" in capsys.readouterr().err


def test_a_session_fit_speaks_of_the_configuration_key():
    from calib.solve import config_words

    msg = ("source points are collinear (as 2 pairs always are): mirror='auto' cannot tell "
           "the handedness from them; pass mirror=True or False, or add a pair off the line")
    worded = config_words(msg)
    assert 'fit.mirror = "auto" cannot tell' in worded
    assert "set fit.mirror = true or false in the configuration" in worded
    assert "mirror=True" not in worded


def test_a_calibration_that_cannot_be_written_says_the_points_are_all_kept(tmp_path, capsys,
                                                                           monkeypatch):
    import calib.session as session_module
    from calib.errors import CalibrationFileError

    def full(path, data):
        raise CalibrationFileError(f"{path}: cannot write: No space left on device")

    monkeypatch.setattr(session_module, "write_calibration", full)
    out = tmp_path / "s"
    assert main(["session", "--config", str(fast_config(tmp_path)), "--out", str(out),
                 "-q"]) == 2
    err = capsys.readouterr().err
    assert f"{out / 'calibration.json'}: cannot write: No space left on device" in err
    assert f"9 of 9 points are kept in {out}; continue with: calib session --resume {out}" \
        in err
