"""Every way a session is stopped leaves an honest folder (issue 18, item 6).

SIGTERM (systemd, ``docker stop``, a CI cancel) is handled like Ctrl-C: the folder is
marked ``interrupted`` and the message says what was kept and how to continue; Ctrl-C
during the final solve too; resuming a finished session (a re-fit) keeps the acquisition
timing it recorded.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import calib.session as session_module
from calib.cli import main
from calib.recording import Recording
from calib.session import run_session
from tests.test_session_errors import fast_config

ROOT = Path(__file__).resolve().parent.parent


def test_sigterm_stops_a_session_like_ctrl_c_with_the_resume_command(tmp_path: Path) -> None:
    cfg = fast_config(tmp_path)
    text = cfg.read_text().replace("time_scale = 0.01", "time_scale = 0.5")
    cfg.write_text(text)
    out = tmp_path / "s"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "calib", "session", "--config", str(cfg),
                             "--out", str(out), "-q"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while len(list((out / "points").glob("p*.json"))) < 2:
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "session did not record 2 points in 60 s"
            time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert err.startswith("calib session: terminated (SIGTERM)\n"), err
    assert "Traceback" not in err
    rec = Recording.open(out)
    assert rec.meta["status"] == "interrupted"
    n = len(rec.records)
    assert 2 <= n < 9
    assert f"{n} of 9 points are kept in {out}; continue with: calib session --resume {out}" \
        in err
    res = run_session(resume=out, quiet=True)  # and the hint works
    assert Recording.open(out).meta["status"] == "complete"
    assert len(res.solution.data["points"]) == 9


def test_a_sigterm_in_process_is_raised_as_an_interrupt_and_the_handler_restored(
    tmp_path: Path, capsys, monkeypatch
) -> None:
    def not_handled(signum, frame) -> None:  # (instead of dying, should main not handle it)
        raise AssertionError("SIGTERM reached the handler outside calib's main")

    def terminate_after_3(ev) -> None:
        if ev.record.index == 3:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(session_module, "run_session",
                        lambda *a, **kw: run_session(*a, **kw, on_point=terminate_after_3))
    out = tmp_path / "s"
    before = signal.signal(signal.SIGTERM, not_handled)
    try:
        assert main(["session", "--config", str(fast_config(tmp_path)), "--out", str(out),
                     "-q"]) == 143
        assert signal.getsignal(signal.SIGTERM) is not_handled
    finally:
        signal.signal(signal.SIGTERM, before)
    err = capsys.readouterr().err
    assert err.startswith("calib session: terminated (SIGTERM)\n")
    assert "continue with: calib session --resume" in err
    assert Recording.open(out).meta["status"] == "interrupted"


def test_ctrl_c_during_the_final_solve_marks_the_folder_interrupted_with_the_hint(
    tmp_path: Path, capsys, monkeypatch
) -> None:
    real = session_module.solve

    def interrupted(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(session_module, "solve", interrupted)
    out = tmp_path / "s"
    assert main(["session", "--config", str(fast_config(tmp_path)), "--out", str(out),
                 "-q"]) == 130
    err = capsys.readouterr().err
    assert err.startswith("calib session: interrupted\n")
    assert f"9 of 9 points are kept in {out}; continue with: calib session --resume {out}" \
        in err
    assert Recording.open(out).meta["status"] == "interrupted"
    assert not (out / "calibration.json").exists()
    monkeypatch.setattr(session_module, "solve", real)
    assert main(["session", "--resume", str(out), "-q"]) == 0  # the hint works
    assert Recording.open(out).meta["status"] == "complete"


def test_resuming_a_finished_session_keeps_its_acquisition_timing(tmp_path: Path) -> None:
    out = tmp_path / "s"
    first = run_session(fast_config(tmp_path), out=out, quiet=True)
    recorded = json.loads((out / "session.json").read_text())["timing"]
    assert recorded["wall_s"] > 0 and recorded["points"] == 9
    again = run_session(resume=out, quiet=True)
    after = json.loads((out / "session.json").read_text())
    assert after["status"] == "complete"
    assert after["timing"] == recorded
    assert again.timing == pytest.approx(first.timing, nan_ok=True)
