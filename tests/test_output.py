"""One output rule for every command that writes (issue 18, items 1-2; :mod:`calib.output`).

A regular file is written atomically and an existing one kept as a backup; ``-`` and
``/dev/stdout`` are standard output; a device, a named pipe, a socket or a folder is
refused — never replaced, renamed or read; no command writes over a file it reads or over
a recording's own files.

The tests run as root on this machine: a command whose check were wrong would replace a
real ``/dev`` node. So no test hands a real device to a command: the character device
and the FIFO are made in a temporary folder, the real ``/dev/null`` and ``/dev/stdout``
only meet the pure check (which writes nothing), and standard output is exercised through
a stand-in name for ``/dev/stdout`` (a link to the process's fd 1 in a temporary folder).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import stat
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

import calib
from calib.cli import main
from calib.errors import CalibrationFileError, OutputError
from calib.output import check_output, write_output
from calib.session import run_session
from tests.test_session_errors import fast_config

ROOT = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished session folder (calibration.json, report.html, the recording)."""
    tmp = tmp_path_factory.mktemp("out")
    run_session(fast_config(tmp), out=tmp / "s", quiet=True)
    return tmp / "s"


@pytest.fixture
def folder(session: Path, tmp_path: Path) -> Path:
    """A private copy of the session folder (a test may try to spoil it)."""
    return Path(shutil.copytree(session, tmp_path / "s"))


def _char_device(where: Path) -> Path:
    """A character device like /dev/null (1, 3), made in a temporary folder."""
    p = where / "null"
    try:
        os.mknod(p, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    except (PermissionError, OSError) as exc:
        pytest.skip(f"cannot make a device node here ({exc})")
    return p


@contextlib.contextmanager
def _fifo(where: Path) -> Iterator[tuple[Path, int]]:
    """A named pipe held open at both ends (non-blocking): a command that opened it could
    not hang the test, and anything written into it is seen."""
    p = where / "pipe"
    os.mkfifo(p)
    fd = os.open(p, os.O_RDWR | os.O_NONBLOCK)
    try:
        yield p, fd
    finally:
        os.close(fd)


def _nothing_written(fd: int) -> bool:
    try:
        return os.read(fd, 1) == b""
    except BlockingIOError:
        return True


def _identity(p: Path) -> tuple[int, int, int]:
    st = os.lstat(p)
    return st.st_mode, st.st_ino, st.st_rdev


# ------------------------------------------------------------------ the check itself
@pytest.mark.parametrize("name", ["/dev/null", "/dev/zero", "/dev/full"])
def test_a_real_device_is_refused_by_the_check_saying_what_it_is(name: str) -> None:
    if not os.path.exists(name):
        pytest.skip(f"no {name}")
    before = _identity(Path(name))
    with pytest.raises(OutputError, match=rf"{name}: is a character device, not a regular "
                                          r"file; --out writes a file .*`-` for standard"):
        check_output(name)  # (the check writes nothing: safe on the real node)
    assert _identity(Path(name)) == before


def test_dash_and_dev_stdout_mean_standard_output() -> None:
    assert check_output("-").is_stdout
    assert check_output("/dev/stdout").is_stdout
    with pytest.raises(OutputError, match="needs a file name here"):
        check_output("-", stdout=False)


def test_a_fifo_a_socket_and_a_folder_are_refused(tmp_path: Path) -> None:
    with _fifo(tmp_path) as (p, fd):
        with pytest.raises(OutputError, match=r"pipe: is a named pipe \(FIFO\)"):
            check_output(p)
        assert _nothing_written(fd)
    s = socket.socket(socket.AF_UNIX)
    try:
        s.bind(str(tmp_path / "sock"))
        with pytest.raises(OutputError, match="sock: is a socket"):
            check_output(tmp_path / "sock")
    finally:
        s.close()
    with pytest.raises(OutputError, match=r"is a folder; --out needs a file name \(e.g\. "):
        check_output(tmp_path, example="report.html")
    with pytest.raises(OutputError, match="folder .*nowhere does not exist"):
        check_output(tmp_path / "nowhere" / "x.json")


def test_a_link_to_a_file_is_followed_and_stays_a_link(tmp_path: Path) -> None:
    real = tmp_path / "real.txt"
    real.write_text("old")
    link = tmp_path / "link.txt"
    link.symlink_to(real)
    backup = write_output(check_output(link), "new")
    assert link.is_symlink() and real.read_text() == "new"
    assert backup is not None and backup.read_text() == "old"
    assert backup.name.startswith("real.") and backup.suffix == ".txt"


def test_a_link_to_a_pipe_is_refused(tmp_path: Path) -> None:
    with _fifo(tmp_path) as (p, fd):
        (tmp_path / "to-pipe").symlink_to(p)
        with pytest.raises(OutputError, match="is a named pipe"):
            check_output(tmp_path / "to-pipe")
        assert _nothing_written(fd)


def test_an_existing_file_is_kept_as_a_backup_an_identical_one_left(tmp_path: Path) -> None:
    p = tmp_path / "out.html"
    assert write_output(check_output(p), "one") is None
    assert write_output(check_output(p), "one") is None  # same content: nothing to keep
    backup = write_output(check_output(p), "two")
    assert backup is not None and backup.read_text() == "one" and p.read_text() == "two"
    assert sorted(q.name for q in tmp_path.iterdir()) == sorted(["out.html", backup.name])


def test_a_file_that_became_a_pipe_after_the_check_is_not_replaced(tmp_path: Path) -> None:
    out = check_output(tmp_path / "pipe")  # (absent when checked)
    with _fifo(tmp_path) as (p, fd):
        with pytest.raises(OutputError, match="is a named pipe .*now.*never replaced"):
            write_output(out, "data")
        assert stat.S_ISFIFO(os.lstat(p).st_mode) and _nothing_written(fd)


def test_inputs_and_a_recording_s_own_files_are_never_written_over(folder: Path) -> None:
    cal = folder / "calibration.json"
    with pytest.raises(OutputError, match="is one of this command's inputs; an input is "
                                          "never written over: choose another --out"):
        check_output(cal, reads=[cal])
    os.link(cal, folder / "hard.json")  # another name of the same file
    with pytest.raises(OutputError, match=r"inputs \(.*calibration.json under another name"):
        check_output(folder / "hard.json", reads=[cal])
    for own in ("poses.csv", "session.json", "config.toml", "images/p0000_f0.png",
                "points/p0000.json"):
        with pytest.raises(OutputError, match="one of its own files"):
            check_output(folder / own, recordings=[folder])
    assert check_output(cal, recordings=[folder]).path == cal.resolve()  # a result: allowed


# ------------------------------------------------------------------ every command
def _cli(*argv: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "calib", *argv], capture_output=True,
                          text=True, env=env, timeout=300)


def _commands(folder: Path) -> dict[str, list[str]]:
    """Every command that writes a file, with its --out left for the test to add."""
    return {
        "report": ["report", str(folder)],
        "recalibrate": ["recalibrate", str(folder), "-q"],
        "export": ["export", str(folder / "calibration.json"), "--format", "toml"],
        "target": ["target", "--size-mm", "5", "--dpi", "72", "--format", "svg"],
    }


@pytest.mark.parametrize("command", ["report", "recalibrate", "export", "target"])
def test_every_command_refuses_a_device_and_a_fifo_leaving_them_as_they_are(
    command: str, folder: Path, tmp_path: Path, capsys
) -> None:
    dev = _char_device(tmp_path)
    before = _identity(dev)
    argv = _commands(folder)[command]
    assert main([*argv, "--out", str(dev)]) == 2
    err = capsys.readouterr().err
    assert f"{dev}: is a character device, not a regular file" in err, err
    assert _identity(dev) == before
    assert not [q for q in tmp_path.iterdir() if q.name.startswith("null")
                and q != dev]  # nothing renamed away as a "backup"
    with _fifo(tmp_path) as (p, fd):
        assert main([*argv, "--out", str(p)]) == 2
        assert "is a named pipe (FIFO)" in capsys.readouterr().err
        assert stat.S_ISFIFO(os.lstat(p).st_mode) and _nothing_written(fd)


@pytest.mark.parametrize("command", ["report", "recalibrate", "export", "target"])
def test_every_command_writes_standard_output_as_a_stream(
    command: str, folder: Path, tmp_path: Path, capsysbinary, monkeypatch
) -> None:
    # a stand-in for /dev/stdout (a link to fd 1 in a temporary folder): were the rule
    # wrong, the link in tmp_path would be replaced, not the system's /dev/stdout
    stand_in = tmp_path / "stdout"
    stand_in.symlink_to("/proc/self/fd/1")
    monkeypatch.setattr("calib.output.STDOUT_NAMES", ("-", str(stand_in)))
    argv = _commands(folder)[command]
    for name in ("-", str(stand_in)):
        assert main([*argv, "--out", name]) == 0
        assert stand_in.is_symlink()
        out = capsysbinary.readouterr().out
        if command == "report":
            assert out.lstrip().startswith(b"<!DOCTYPE html>") and out.rstrip().endswith(
                b"</html>")
        elif command == "recalibrate":
            assert json.loads(out)["schema"] == "calib.calibration"
        elif command == "export":
            assert b"stage_T_pixel" in out
        else:
            assert out.startswith(b"<?xml") and b"<svg" in out
    assert sorted(q.name for q in tmp_path.iterdir()) == ["s", "stdout"]


def test_the_real_dev_stdout_streams_into_a_pipe(folder: Path) -> None:
    assert check_output("/dev/stdout").is_stdout  # (else this test would not run it)
    r = _cli("export", str(folder / "calibration.json"), "--format", "json", "--out",
             "/dev/stdout")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["schema"] == "calib.calibration"


def test_recalibrate_to_standard_output_prints_its_summary_on_stderr(folder: Path,
                                                                     capsys) -> None:
    assert main(["recalibrate", str(folder), "--out", "-"]) == 0
    r = capsys.readouterr()
    assert json.loads(r.out)["schema"] == "calib.calibration"
    assert "OK: wrote standard output" in r.err
    assert main(["recalibrate", str(folder), "--out", "-", "--json"]) == 2
    assert "--json and --out - both write to standard output" in capsys.readouterr().err


def test_report_never_writes_over_the_calibration_it_reads(folder: Path, capsys) -> None:
    cal = folder / "calibration.json"
    before = cal.read_bytes()
    assert main(["report", str(folder), "--out", str(cal)]) == 2
    err = capsys.readouterr().err
    assert f"{cal}: is one of this command's inputs; an input is never written over" in err
    assert cal.read_bytes() == before
    assert calib.load(cal) is not None


@pytest.mark.parametrize("own", ["poses.csv", "session.json", "config.toml",
                                 "images/p0000_f0.png", "points/p0001.json"])
def test_recalibrate_never_writes_over_the_recording_s_own_files(folder: Path, own: str,
                                                                  capsys) -> None:
    before = (folder / own).read_bytes()
    assert main(["recalibrate", str(folder), "--out", str(folder / own)]) == 2
    assert "never written over" in capsys.readouterr().err
    assert (folder / own).read_bytes() == before
    assert not list(folder.glob(f"{Path(own).stem}.2*"))  # no "backup" made either
    assert main(["recalibrate", str(folder), "-q"]) == 0  # the folder still recalibrates


def test_export_never_writes_over_the_recording_beside_the_calibration(folder: Path,
                                                                       capsys) -> None:
    before = (folder / "poses.csv").read_bytes()
    assert main(["export", str(folder), "--format", "toml", "--out",
                 str(folder / "poses.csv")]) == 2
    assert "one of its own files" in capsys.readouterr().err
    assert (folder / "poses.csv").read_bytes() == before


@pytest.mark.parametrize("command", ["report", "recalibrate", "export", "target"])
def test_every_command_keeps_an_existing_output_the_same_way(command: str, folder: Path,
                                                             tmp_path: Path) -> None:
    out = tmp_path / "mine.txt"
    out.write_text("the user's own file\n")
    argv = _commands(folder)[command]
    assert main([*argv, "--out", str(out)]) == 0
    kept = [q for q in tmp_path.iterdir() if q.name.startswith("mine.") and q != out]
    assert len(kept) == 1 and kept[0].read_text() == "the user's own file\n", kept
    assert kept[0].suffix == ".txt" and out.read_text() != "the user's own file\n"


def test_a_session_refit_keeps_the_previous_report_too(folder: Path) -> None:
    first = (folder / "report.html").read_bytes()
    run_session(resume=folder, quiet=True)
    kept = list(folder.glob("report.2*.html"))
    assert len(kept) == 1 and kept[0].read_bytes() == first


def test_write_calibration_to_a_device_is_a_calibration_file_error(folder: Path,
                                                                   tmp_path: Path) -> None:
    from calib.calibration import write_calibration

    dev = _char_device(tmp_path)
    data = json.loads((folder / "calibration.json").read_text())
    with pytest.raises(CalibrationFileError, match="is a character device"):
        write_calibration(dev, data)
    assert stat.S_ISCHR(os.lstat(dev).st_mode)


def test_a_session_s_folder_cannot_be_a_device_or_standard_output(tmp_path: Path,
                                                                   capsys) -> None:
    dev = _char_device(tmp_path)
    cfg = str(fast_config(tmp_path))
    assert main(["session", "--config", cfg, "--out", str(dev), "-q"]) == 2
    assert f"{dev}: is a character device, not a folder" in capsys.readouterr().err
    assert stat.S_ISCHR(os.lstat(dev).st_mode)
    assert main(["session", "--config", cfg, "--out", "-", "-q"]) == 2
    assert "not onto standard output" in capsys.readouterr().err
    assert not (Path.cwd() / "-").exists()
