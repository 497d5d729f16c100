"""One run per session folder: the lock of calib.recording (issue 10, item 2)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from calib.cli import main
from calib.errors import RecordingError
from calib.plan import PlannedPoint
from calib.recording import Recording

PLAN = [PlannedPoint(i, "grid", 10.0 + i, 20.0, None) for i in range(3)]


def folder(tmp_path: Path) -> Path:
    rec = Recording.create(tmp_path / "s", config_text="# cfg\n", plan=PLAN, meta={})
    rec.set_status("interrupted")  # the run ends: the folder is free
    return rec.folder


def test_a_second_run_on_a_held_folder_is_refused_naming_the_holder(tmp_path: Path) -> None:
    f = folder(tmp_path)
    first = Recording.open(f, lock=True)
    with pytest.raises(RecordingError, match=rf"in use by another run \(pid {os.getpid()}\)"):
        Recording.open(f, lock=True)
    Recording.open(f)  # reading it is fine
    first.set_status("interrupted")
    Recording.open(f, lock=True).close()  # released by the end of the run


def test_a_new_session_folder_is_held_from_its_creation(tmp_path: Path) -> None:
    rec = Recording.create(tmp_path / "s", config_text="# cfg\n", plan=PLAN, meta={})
    with pytest.raises(RecordingError, match="in use by another run"):
        Recording.open(rec.folder, lock=True)
    rec.close()


def test_calib_session_resume_of_a_held_folder_is_an_error(tmp_path: Path, capsys) -> None:
    f = folder(tmp_path)
    held = Recording.open(f, lock=True)
    assert main(["session", "--resume", str(f), "-q"]) == 2
    assert "in use by another run" in capsys.readouterr().err
    held.close()


def test_the_lock_of_a_killed_run_does_not_block_resume(tmp_path: Path) -> None:
    f = folder(tmp_path)
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(f"""
            import sys, time
            from calib.recording import Recording
            rec = Recording.open({str(f)!r}, lock=True)
            print("held", flush=True)
            time.sleep(60)
        """)],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(RecordingError, match=rf"pid {holder.pid}\b"):
            Recording.open(f, lock=True)
        holder.send_signal(signal.SIGKILL)
        holder.wait(10)
    finally:
        if holder.poll() is None:
            holder.kill()
    assert (f / ".lock").exists()  # the file stays behind, the lock does not
    Recording.open(f, lock=True).close()
