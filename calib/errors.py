"""Typed exceptions of the ``calib`` package.

Every error a user can act on derives from :class:`CalibError`, so a script can
catch the whole family at once, and each subclass says which kind of mistake it
is. Messages always name the offending frame, file, line, key or value.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator

__all__ = [
    "reword",
    "in_words",
    "CalibError",
    "FrameError",
    "FrameMismatchError",
    "UnknownFrameError",
    "DisconnectedFramesError",
    "InvalidInputError",
    "InsufficientDataError",
    "DegenerateGeometryError",
    "DetectionError",
    "NoMarkError",
    "WrongIdError",
    "AmbiguousMarkError",
    "ImageReadError",
    "CameraError",
    "ConfigError",
    "RecordingError",
    "CalibrationFileError",
    "OutputError",
    "MachineFileError",
    "Terminated",
]


class CalibError(Exception):
    """Base class of every error raised by ``calib``."""


# --- frames -----------------------------------------------------------------
class FrameError(CalibError):
    """Base class for errors about coordinate frames."""


class FrameMismatchError(FrameError, ValueError):
    """A transform was applied to (or composed with) something in the wrong frame.

    Raised by ``a_T_b @ c_T_d`` when ``b != c`` and by ``a_T_b @ points_in_c``.
    """


class UnknownFrameError(FrameError, KeyError):
    """A frame name that the frame graph has never seen."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class DisconnectedFramesError(FrameError):
    """Both frames are known, but no chain of transforms joins them."""


# --- input and geometry -----------------------------------------------------
class InvalidInputError(CalibError, ValueError):
    """Arrays of the wrong shape, different lengths, NaN/inf, bad option values."""


class InsufficientDataError(InvalidInputError):
    """Fewer points (or pairs, or frames) than the model needs."""


class DegenerateGeometryError(CalibError, ValueError):
    """Points are coincident or collinear where the model needs spread."""


# --- detection --------------------------------------------------------------
class DetectionError(CalibError):
    """Base class for marker-detection failures."""


class NoMarkError(DetectionError):
    """No marker of the requested family was found in the image."""


class WrongIdError(DetectionError):
    """Markers were found, but none with the expected id."""


class AmbiguousMarkError(DetectionError):
    """More than one candidate for the expected marker."""


class ImageReadError(DetectionError, OSError):
    """An image file is missing, unreadable or empty."""


class CameraError(CalibError, OSError):
    """A camera cannot be opened or stops delivering frames (names the device)."""


# --- files ------------------------------------------------------------------
class ConfigError(CalibError, ValueError):
    """A configuration file is invalid; the message names file, key and expectation."""


class RecordingError(CalibError):
    """A session folder is missing data or is inconsistent."""


class CalibrationFileError(CalibError, ValueError):
    """A ``calibration.json`` file is invalid or of an unsupported schema version."""


class MachineFileError(CalibError, ValueError):
    """An OpenPnP ``machine.xml`` that cannot be read, patched or imported as asked; the
    message names the file, the element (and its line) and what was expected."""


class OutputError(CalibError):
    """An output that may not be written there: a device, a named pipe, a folder, a file
    the command reads or one of a recording's own files (see :mod:`calib.output`)."""


class Terminated(KeyboardInterrupt):
    """The process was asked to stop by a signal (SIGTERM from systemd, ``docker stop`` or
    a CI cancel; SIGHUP when the terminal closes): handled exactly like Ctrl-C, so the
    recording is marked ``interrupted`` and the message says how to continue.

    Attributes
    ----------
    signum : int
        The signal received.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = int(signum)

    @property
    def name(self) -> str:
        """The signal's name (``SIGTERM``)."""
        import signal

        try:
            return signal.Signals(self.signum).name
        except ValueError:
            return f"signal {self.signum}"


def reword(text: str, words: Iterable[tuple[str, str]]) -> str:
    """A library message in a caller's words: each ``(library's, caller's)`` pair replaced.

    The fitting library speaks of keyword arguments (``mirror='auto'``); ``calib fit``
    rewords them as its options and the session as configuration keys.
    """
    for lib, own in words:
        text = text.replace(lib, own)
    return text


@contextlib.contextmanager
def in_words(words: Iterable[tuple[str, str]]) -> Iterator[None]:
    """Re-raise a :class:`CalibError` from the block in a caller's words (:func:`reword`):
    a command says ``--scale`` where the library said ``scale``."""
    try:
        yield
    except CalibError as exc:
        worded = reword(str(exc), words)
        if worded == str(exc):
            raise
        raise type(exc)(worded) from None
