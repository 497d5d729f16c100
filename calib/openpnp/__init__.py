"""OpenPnP: the cell calibration written into a ``machine.xml``, and a cell started from one.

Modules: :mod:`calib.openpnp.model` (OpenPnP's camera and nozzle geometry from its source:
image steps, pixel to machine, the runout model), :mod:`calib.openpnp.xmldoc` (an XML file
edited in place, every other byte kept), :mod:`calib.openpnp.machine` (a machine.xml's
cameras, nozzles, tips, axes, drivers), :mod:`calib.openpnp.source` (what a calibration
file gives), :mod:`calib.openpnp.export` (the settings written, section by section) and
:mod:`calib.openpnp.importer` (a cell configuration from a machine.xml, with
:mod:`calib.openpnp.gcode`: OpenPnP's command templates rendered as OpenPnP renders them,
and :mod:`calib.openpnp.tomlout`: the TOML written with its TODO markers). See
docs/openpnp.md.
"""

from __future__ import annotations

from calib.openpnp.export import ExportOptions, ExportResult, patch_machine, template_machine
from calib.openpnp.machine import MachineXml, read_machine
from calib.openpnp.source import Calibrated, CameraMap, read_calibration

__all__ = ["ExportOptions", "ExportResult", "patch_machine", "template_machine",
           "MachineXml", "read_machine", "Calibrated", "CameraMap", "read_calibration"]
