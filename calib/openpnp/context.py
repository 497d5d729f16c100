"""The export under way: its options, the machine, the calibration, the edits and notes.

Shared by the sections of :mod:`calib.openpnp.export` (cameras, nozzle, runout),
:mod:`calib.openpnp.heights` (two heights) and :mod:`calib.openpnp.backlash` (axes).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.errors import MachineFileError
from calib.openpnp.machine import MachineXml, Mountable
from calib.openpnp.model import CameraFit
from calib.openpnp.source import Calibrated
from calib.openpnp.xmldoc import Node

__all__ = ["ExportOptions", "Change", "ExportResult", "Context", "num", "same"]


@dataclass(frozen=True)
class ExportOptions:
    """How to find the machine's parts and what to accept.

    Attributes
    ----------
    head_camera, bottom_camera, nozzle, nozzle_tip : str or None
        Ids (or unique names); None: the only camera looking Down / Up, the only nozzle
        on the head camera's head, the tip loaded on the nozzle.
    frame : {"calibration", "head-camera"} or None
        ``calibration``: OpenPnP's machine frame becomes the calibration's stage frame
        (the head camera's head offsets are written). ``head-camera``: the head camera's
        head offsets are kept and the rest written in that frame. None: ``calibration``
        when the head camera's offsets move by at most :data:`FRAME_TOLERANCE_MM`, else
        refused with both choices.
    max_loss_um : float
        Largest loss accepted where OpenPnP's model cannot represent a camera map.
    replace_advanced_calibration : bool
        Turn off a camera's advanced calibration where it overrides what is written.
    heights : bool
        Write a camera's two heights (OpenPnP's 3D units per pixel) when the calibration
        measured it at two heights (False: one height, as for a camera measured at one).
    backlash : bool
        Write the measured backlash into the X, Y (and rotation) axes.
    z_offset_mm : float
        OpenPnP's nozzle Z = the calibration's heights + this (0: the cell's configuration
        uses OpenPnP's nozzle Z, as ``calib import-openpnp`` writes it).
    """

    head_camera: str | None = None
    bottom_camera: str | None = None
    nozzle: str | None = None
    nozzle_tip: str | None = None
    frame: str | None = None
    max_loss_um: float = 1.0
    replace_advanced_calibration: bool = False
    heights: bool = True
    backlash: bool = True
    z_offset_mm: float = 0.0


@dataclass(frozen=True)
class Change:
    """One setting changed: ``what`` (element and attribute), ``old`` (None: added)."""

    what: str
    old: str | None
    new: str
    unit: str = ""

    def __str__(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        return f"{self.what}: {'(absent)' if self.old is None else self.old} → {self.new}{unit}"


@dataclass
class ExportResult:
    """The new file, what changed, and what the user should know."""

    data: bytes
    changes: list[Change]
    notes: list[str]
    fits: dict[str, CameraFit] = field(default_factory=dict)
    #: role → :class:`calib.openpnp.heights.HeightsFit` of a camera written at two heights
    heights: dict[str, Any] = field(default_factory=dict)
    #: role → (whole image, near the centre) mm lost by a tilted camera's keystone
    keystone: dict[str, tuple[float, float]] = field(default_factory=dict)


def num(v: float) -> str:
    """A double as Java's ``Double.parseDouble`` reads it back exactly."""
    f = float(v)
    if f == 0.0:
        return "0.0"
    return repr(f)


def same(old: str | None, new: str) -> bool:
    if old is None:
        return False
    if old == new:
        return True
    try:
        return float(old) == float(new)
    except ValueError:
        return old.strip().lower() == new.strip().lower()


class Context:
    """The export under way: the machine, the calibration, the edits, the notes."""

    def __init__(self, mx: MachineXml, cal: Calibrated, opts: ExportOptions) -> None:
        self.mx, self.cal, self.opts = mx, cal, opts
        self.doc = mx.doc
        self.changes: list[Change] = []
        self.notes: list[str] = []
        self.fits: dict[str, CameraFit] = {}
        self.heights: dict[str, Any] = {}
        self.keystone: dict[str, tuple[float, float]] = {}
        self.shift = np.zeros(2)  # machine frame = stage frame + shift
        self.head_cam: Mountable | None = None
        self.bottom_cam: Mountable | None = None
        self.nozzle: Mountable | None = None

    def fail(self, msg: str) -> MachineFileError:
        return MachineFileError(f"{self.mx.where}: {msg}; nothing was written")

    def set(self, node: Node, name: str, value: str, what: str, unit: str = "") -> None:
        old = node.attrs.get(name)
        if same(old, value):
            return
        self.doc.set_attr(node, name, value)
        self.changes.append(Change(f"{what} {name}", old, value, unit))

    def added(self, what: str, new: str) -> None:
        self.changes.append(Change(what, None, new))


def length_of(node: Node | None, what: str, mx: MachineXml) -> float | None:
    """The ``value`` of a ``Length`` element (``<x value units>``) in mm, or None when the
    element is absent (other units are refused: :meth:`MachineXml.millimetres`)."""
    if node is None:
        return None
    mx.millimetres(node, what)
    try:
        return float(node.attrs.get("value", "nan"))
    except ValueError:
        raise MachineFileError(f"{mx.where}: {what}: <{node.tag} value="
                               f"\"{node.attrs.get('value')}\"> (line {node.line}) is not a "
                               "number; nothing was written") from None
