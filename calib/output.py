"""Where a command's output goes: one rule for every command that writes a file.

Every command that writes (``calib report``, ``recalibrate --out``, ``export --out``,
``target --out``, the calibration and report a session or a cell run writes) checks its
output with :func:`check_output` before it computes anything, and writes it with
:func:`write_output`:

- a regular file, or a name that does not exist yet, is written atomically (a temporary
  file beside it, then :func:`os.replace`: a reader sees the old file or the new one);
  an existing file with other content is first kept as ``NAME.<time>[-n].EXT`` (a hard
  link, else an exclusive copy; never over another file), one with the same content is
  left as it is;
- ``-`` or ``/dev/stdout`` means standard output, written as a stream;
- any other existing path that is not a regular file — a device (``/dev/null``), a named
  pipe, a socket, a folder — is refused with a message that says what it is: it is never
  replaced, renamed or read;
- a file the command reads, and a recording's own files (``session.json``,
  ``config.toml``, ``poses.csv``, ``images/``, ``points/`` ...: see
  :data:`calib.recording.RECORDING_FILES`), are never written over.

A symbolic link is followed: the file it points to is what is checked, kept and
replaced (the link stays a link).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from calib.errors import CalibError, OutputError
from calib.recording import RECORDING_DIRS, RECORDING_FILES, atomic_write_bytes, describe_path

__all__ = ["STDOUT_NAMES", "Output", "check_output", "write_output", "keep_previous",
           "describe_path"]

#: The names that mean standard output.
STDOUT_NAMES = ("-", "/dev/stdout")


@dataclass(frozen=True)
class Output:
    """A checked output: a regular file to write atomically, or standard output.

    Attributes
    ----------
    given : str
        The name as the user gave it (for messages).
    path : Path or None
        The file to write (symbolic links resolved); None for standard output.
    """

    given: str
    path: Path | None

    @property
    def is_stdout(self) -> bool:
        """The output is standard output (``-`` or ``/dev/stdout``)."""
        return self.path is None


def _stat(p: Path, given: str, error: type[CalibError]) -> os.stat_result | None:
    try:
        return os.stat(p)  # (never opens it: a FIFO or a device is not touched)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise error(f"{given}: cannot check the output: {exc.strerror or exc}") from None


def _is_recording(folder: Path) -> bool:
    return (folder / "session.json").is_file() or (folder / "poses.csv").is_file()


def check_output(path: str | os.PathLike[str], *, option: str = "--out",
                 reads: Iterable[str | os.PathLike[str]] = (),
                 recordings: Iterable[str | os.PathLike[str]] = (),
                 stdout: bool = True, example: str | None = None,
                 error: type[CalibError] = OutputError) -> Output:
    """Check where an output may go, before anything is computed or written.

    Parameters
    ----------
    path : path
        The output as given; ``-`` or ``/dev/stdout`` is standard output.
    option : str
        How the user named it (``--out``), for messages.
    reads : paths
        Files the command reads: never written over (also through another name).
    recordings : paths
        Recording folders involved: their own files are never written over.
    stdout : bool
        Standard output is allowed (False: a command that must write a file).
    example : str, optional
        A file name to suggest when ``path`` is a folder (``report.html``).
    error : CalibError subclass
        The type raised (the caller's documented error; default :class:`OutputError`).

    Returns
    -------
    Output

    Raises
    ------
    error
        The path is a device, a named pipe, a socket or a folder; its folder does not
        exist; it is a file the command reads or one of a recording's own files.
    """
    given = os.fspath(path)
    if given in STDOUT_NAMES:
        if not stdout:
            raise error(f"{given}: {option} needs a file name here (this output cannot go to "
                        "standard output)")
        return Output(given, None)
    p = Path(given).expanduser()
    real = Path(os.path.realpath(p))
    st = _stat(real, given, error)
    if st is not None and stat.S_ISDIR(st.st_mode):
        eg = f" (e.g. {p / example})" if example else ""
        raise error(f"{given}: is a folder; {option} needs a file name{eg}")
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise error(f"{given}: is {describe_path(st.st_mode)}, not a regular file; {option} "
                    "writes a file and never replaces, renames or reads anything else: give "
                    "a file name, or `-` for standard output")
    if not real.parent.is_dir():
        raise error(f"{given}: folder {p.parent} does not exist")
    if st is not None:
        for r in reads:
            with contextlib.suppress(OSError):
                rs = os.stat(r)
                if (rs.st_dev, rs.st_ino) == (st.st_dev, st.st_ino):
                    alias = ("" if Path(os.path.realpath(r)) == real
                             else f" ({os.fspath(r)} under another name)")
                    raise error(f"{given}: is one of this command's inputs{alias}; an input "
                                f"is never written over: choose another {option}")
    for folder in recordings:
        f = Path(os.path.realpath(folder))
        try:
            rel = real.relative_to(f)
        except ValueError:
            continue
        if not rel.parts or not _is_recording(f):
            continue
        if rel.parts[0] in RECORDING_DIRS or (len(rel.parts) == 1 and
                                              rel.name in RECORDING_FILES):
            raise error(f"{given}: is {rel} of the recording {folder}, one of its own files "
                        f"(never written over: the folder must stay a recording): choose "
                        f"another {option}")
    return Output(given, real)


def keep_previous(p: Path, stamp: str) -> Path:
    """Keep ``p`` under the first free name ``<stem>.<stamp>[-n]<suffix>``; returns it.

    A hard link where the file system allows it, else an exclusive-create copy: a
    file that took a name meanwhile (another writer) is never overwritten.
    """
    n = 0
    while True:
        backup = p.with_name(f"{p.stem}.{stamp}{f'-{n}' if n else ''}{p.suffix}")
        n += 1
        if backup.exists():
            continue
        try:
            os.link(p, backup)
            return backup
        except FileExistsError:
            continue
        except OSError:
            pass
        try:
            with open(backup, "xb") as dst, open(p, "rb") as src:
                shutil.copyfileobj(src, dst)
        except FileExistsError:
            continue
        shutil.copystat(p, backup)
        return backup


def _mtime_stamp(p: Path) -> str:
    return datetime.fromtimestamp(p.stat().st_mtime, UTC).strftime("%Y%m%dT%H%M%S")


def write_output(out: Output, data: bytes | str, *,
                 stamp: Callable[[Path], str | None] | None = None, fsync: bool = False,
                 error: type[CalibError] = OutputError) -> Path | None:
    """Write ``data`` where :func:`check_output` said it may go.

    Parameters
    ----------
    out : Output
    data : bytes or str
        The content (str: UTF-8).
    stamp : callable, optional
        ``stamp(existing) -> str`` names a replaced file's backup (default, or when it
        returns None: the file's modification time, ``YYYYmmddTHHMMSS`` UTC).
    fsync : bool
        Flush to disk before the rename (survives a power cut).
    error : CalibError subclass
        The type raised.

    Returns
    -------
    Path or None
        Where the previous file was kept; None when there was none (or it had the same
        content, or the output is standard output).

    Raises
    ------
    error
        The file cannot be written (names it and why), or what is at its name changed
        into something that is not a regular file since it was checked.
    """
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    if out.path is None:
        stream = getattr(sys.stdout, "buffer", None)
        if isinstance(data, str) or stream is None:
            sys.stdout.write(raw.decode("utf-8"))
        else:
            stream.write(raw)
        sys.stdout.flush()
        return None
    p = out.path
    st = _stat(p, out.given, error)
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise error(f"{out.given}: is {describe_path(st.st_mode)} now, not a regular file; "
                    "it is never replaced")
    backup = None
    try:
        if st is not None:
            if st.st_size == len(raw) and p.read_bytes() == raw:
                return None
            backup = keep_previous(p, (stamp(p) if stamp else None) or _mtime_stamp(p))
        atomic_write_bytes(p, raw, fsync=fsync)
    except OSError as exc:
        where = f" (the previous one is kept as {backup})" if backup else ""
        raise error(f"{out.given}: cannot write: {exc.strerror or exc}{where}") from None
    return backup
