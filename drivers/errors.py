"""Typed exceptions of the ``drivers`` package.

Every error names the axis, command or port it concerns, so an operator can act
on it. :class:`StageError` is the base; catch it to handle any stage problem.
"""

from __future__ import annotations

__all__ = [
    "StageError",
    "StageTimeoutError",
    "StageAlarmError",
    "LimitError",
    "StageDisconnectedError",
    "ProtocolError",
    "CommandError",
    "StageResetError",
    "StageConfigError",
    "InvalidCommandError",
    "PortBusyError",
    "StageWarning",
]


class StageError(Exception):
    """Base class of every stage/driver error."""


class StageTimeoutError(StageError, TimeoutError):
    """No (complete) answer in time; the message names the command waited for."""


class StageAlarmError(StageError):
    """The controller raised an alarm (``ALARM:N``); it must be cleared or re-homed."""


class LimitError(StageError, ValueError):
    """A requested move or feed lies outside the configured limits; nothing was sent."""


class StageDisconnectedError(StageError, ConnectionError):
    """The port closed or vanished."""


class ProtocolError(StageError):
    """A reply that the protocol does not allow at this point (garbled, unexpected)."""


class CommandError(StageError):
    """The controller rejected a command (``error:N``)."""


class StageResetError(StageError):
    """The controller reset unexpectedly (a new banner arrived); position is lost."""


class StageConfigError(StageError, ValueError):
    """A driver or simulator option has an invalid value; the message names the option."""


class InvalidCommandError(StageError, ValueError):
    """A command line the driver refuses to send: it holds a byte the controller would act on
    at once (a realtime command such as ``?`` ``!`` ``~`` 0x18), a comment (``;``) that would
    cut it short, a control character or non-ASCII text. Nothing was sent."""


class StageWarning(UserWarning):
    """Something about the stage an operator should know that does not stop it (e.g. the
    reported position lies outside the configured limits at open)."""


class PortBusyError(StageDisconnectedError):
    """The port is held by another program (another ``calib session``?): a stage has one
    owner. The message names the port and, where the OS tells, the process holding it."""
