"""The cell's head: what the procedure and the placement operations ask of the nozzle.

:func:`set_vacuum` switches the nozzle's vacuum (``M8`` on, ``M9`` off: GRBL's
flood-coolant output drives the valve of the simulated cell), after the move has ended.
"""

from __future__ import annotations

from typing import Any

__all__ = ["set_vacuum"]


def set_vacuum(rig: Any, on: bool) -> None:
    """Switch the nozzle's vacuum on or off (the stage waits for the move to end first)."""
    line = "M8" if on else "M9"
    send = getattr(rig.stage, "command", None) or rig.stage._command
    send(line)
