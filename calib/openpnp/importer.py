"""A cell configuration (``calib cell``) started from an OpenPnP ``machine.xml``.

:func:`import_machine` reads what OpenPnP knows of the machine — the controller's port and
baud, the driver's dialect, the axes' letters, soft limits, feed rates and Safe Z, the
vacuum (and blow-off) actuator's G-code from the driver's command templates, the vacuum
sense, the cameras, the nozzle's and cameras' head offsets — and writes it as a cell
configuration in :mod:`calib.pnp.config`'s keys, every value with the OpenPnP setting it
comes from. What the file does not say (where the slide lies, the pick height, ...) is
written as ``"TODO: ..."``: the configuration loader refuses such a file naming the first
key left (:func:`calib.pnp.config.refuse_todo`), so an unfilled configuration never runs.

Where each mapping comes from in OpenPnP's source (``openpnp/openpnp``, ``src/main/java/
org/openpnp``) is cited beside it. Lengths are converted to millimetres from the units
OpenPnP stores with them (``model/LengthUnit``); a driver that speaks inches is refused
(this project's drivers command millimetres).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from calib.errors import MachineFileError
from calib.openpnp.gcode import (
    TemplateError,
    command_lines,
    java_regex_to_python,
    leftover_variables,
    render_template,
)
from calib.openpnp.machine import CONTROLLER_AXIS, MachineXml, Mountable
from calib.openpnp.tomlout import TODO, Todo, TomlOut, key_text, toml_value, with_markers
from calib.openpnp.xmldoc import Node

__all__ = ["ImportResult", "import_machine", "TODO"]

_PKG = "org.openpnp.machine.reference."
#: ``model/LengthUnit``: millimetres per unit.
_MM = {"Millimeters": 1.0, "Centimeters": 10.0, "Meters": 1000.0, "Inches": 25.4,
       "Feet": 304.8, "Microns": 0.001}
_MAPPED_AXIS = _PKG + "axis.ReferenceMappedAxis"


@dataclass
class ImportResult:
    """The configuration's text, the keys left to fill in and what the reader noticed."""

    text: str
    todos: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- reading
@dataclass
class _Axis:
    """A nozzle's or camera's axis as the controller sees it: height = sign·raw + offset."""

    node: Node | None  # the ReferenceControllerAxis (None: not resolvable)
    letter: str
    sign: float = 1.0
    offset: float = 0.0
    why: str = ""  # why it is not resolvable


class _Reader:
    def __init__(self, mx: MachineXml) -> None:
        self.mx = mx
        self.where = mx.where
        self.notes: list[str] = []
        self.axes = mx.axes()

    def length(self, node: Node | None, what: str, attr: str = "value") -> float | None:
        """A ``Length`` / ``Location`` value in mm (``model/Length``: value + units)."""
        if node is None or attr not in node.attrs:
            return None
        units = node.attrs.get("units", "Millimeters")
        if units not in _MM:
            raise MachineFileError(f"{self.where}: {what}: <{node.tag} units=\"{units}\"> (line "
                                   f"{node.line}): not a unit OpenPnP knows "
                                   f"({', '.join(_MM)})")
        try:
            v = float(node.attrs[attr])
        except ValueError:
            raise MachineFileError(f"{self.where}: {what}: <{node.tag} {attr}="
                                   f"\"{node.attrs[attr]}\"> (line {node.line}) is not a "
                                   "number") from None
        if units != "Millimeters":
            self.notes.append(f"{what}: {v:g} {units.lower()} (line {node.line}) converted to "
                              f"{v * _MM[units]:g} mm")
        return v * _MM[units]

    def xy(self, hm: Node | None, what: str) -> tuple[float, float] | None:
        """The x, y of a mountable's ``<head-offsets>`` in mm."""
        ho = hm.child("head-offsets") if hm is not None else None
        if ho is None:
            return None
        x, y = self.length(ho, what + " head-offsets x", "x"), self.length(ho, what +
                                                                             " head-offsets y",
                                                                             "y")
        return None if x is None or y is None else (x, y)

    def raw_axis(self, axis_id: str | None, depth: int = 0) -> _Axis:
        """Follow mapped axes down to the controller's axis (``spi/base/
        AbstractSingleTransformedAxis``: ``input-axis-id``; ``machine/reference/axis/
        ReferenceMappedAxis``: out = (in − in0)·(out1 − out0)/(in1 − in0) + out0)."""
        if not axis_id:
            return _Axis(None, "", why="no axis assigned")
        ax = self.axes.get(axis_id)
        if ax is None:
            return _Axis(None, "", why=f"axis id {axis_id!r} names no <axis>")
        cls = ax.attrs.get("class", "")
        label = f"axis {ax.attrs.get('name', axis_id)!r} (line {ax.line})"
        if cls == CONTROLLER_AXIS:
            letter = ax.attrs.get("letter", "")
            return _Axis(ax, letter, why="" if letter else f"{label} has no letter")
        if cls == _MAPPED_AXIS and depth < 8:
            def el(*names: str, default: float) -> float:
                for n in names:
                    v = self.length(ax.child(n), f"{label} {n}")
                    if v is not None:
                        return v
                return default
            i0 = el("map-input0", "map-input-0", default=0.0)
            o0 = el("map-output0", "map-output-0", default=0.0)
            i1 = el("map-input1", "map-input-1", default=1.0)
            o1 = el("map-output1", "map-output-1", default=1.0)
            scale = (o1 - o0) / (i1 - i0) if i1 != i0 and o1 != o0 else 1.0
            inner = self.raw_axis(ax.attrs.get("input-axis-id"), depth + 1)
            if inner.node is None:
                return inner
            if abs(abs(scale) - 1.0) > 1e-9:
                return _Axis(None, inner.letter, why=f"{label} scales its axis by {scale:g} "
                             "(a nozzle height here is ±1 × the controller's axis + offset)")
            s = 1.0 if scale > 0 else -1.0
            return _Axis(inner.node, inner.letter, s * inner.sign,
                         s * inner.offset + o0 - s * i0)
        short = cls.rsplit(".", 1)[-1]
        return _Axis(None, "", why=f"{label} is a {short}, not a plain or mapped controller "
                     "axis")

    def enabled_range(self, ax: Node, lo: str, hi: str, what: str) -> tuple[float, float] | None:
        """``ReferenceControllerAxis``'s ``soft-limit-low/high`` (or ``safe-zone-...``) when
        both are enabled (``soft-limit-low-enabled``, ...)."""
        if ax.attrs.get(f"{lo}-enabled") != "true" or ax.attrs.get(f"{hi}-enabled") != "true":
            return None
        a, b = self.length(ax.child(lo), f"{what} {lo}"), self.length(ax.child(hi),
                                                                      f"{what} {hi}")
        return None if a is None or b is None else (a, b)

    def feed_mm_min(self, ax: Node | None, what: str) -> float | None:
        """``feedrate-per-second`` (mm/s; ReferenceControllerAxis, default 250) in mm/min."""
        if ax is None:
            return None
        node = ax.child("feedrate-per-second")
        v = 250.0 if node is None else self.length(node, f"{what} feedrate-per-second")
        return None if v is None or v <= 0 else v * 60.0


def _commands(driver: Node) -> list[Node]:
    return driver.all("command")


def _command(driver: Node, hm_id: str | None, kind: str) -> Node | None:
    """``GcodeDriver.getCommand(hm, type, checkDefaults=true)``: the command for the head
    mountable's id first, else one with no (or ``*``) head-mountable-id."""
    cmds = [c for c in _commands(driver) if c.attrs.get("type") == kind]
    if hm_id is not None:
        hit = [c for c in cmds if c.attrs.get("head-mountable-id") == hm_id]
        if hit:
            return hit[0]
    hit = [c for c in cmds if c.attrs.get("head-mountable-id") in (None, "*")]
    return hit[0] if hit else None


def _command_text(cmd: Node | None) -> str | None:
    """``Command.getCommand()``: its ``<text>`` lines joined by newlines."""
    if cmd is None:
        return None
    return "\n".join(t.text for t in cmd.all("text"))


def _driver_kind(driver: Node) -> tuple[str, str, str] | None:
    """(driver, dialect, why) of this project's drivers for an OpenPnP driver, or None."""
    cls = driver.attrs.get("class", "")
    short = cls.rsplit(".", 1)[-1]
    if short == "GrblDriver":
        return "grbl", "", f"OpenPnP's {short}"
    if short == "MarlinDriver":
        return "gcode", "marlin", f"OpenPnP's {short}"
    fw_node = driver.child("detected-firmware")
    fw = fw_node.text if fw_node is not None else ""
    # GcodeDriverSolutions reads M115 into <detected-firmware> (FIRMWARE_NAME:...)
    for word, kind in (("grblhal", ("grbl", "")), ("grbl", ("grbl", "")),
                       ("marlin", ("gcode", "marlin")), ("smoothie", ("gcode", "smoothieware"))):
        if word in fw.lower():
            return (*kind, f"its <detected-firmware> (M115) names {word}")
    home = (_command_text(_command(driver, None, "HOME_COMMAND")) or "").strip()
    report = _command_text(_command(driver, None, "POSITION_REPORT_REGEX")) or ""
    if home.startswith("$H") or "MPos" in report:
        return "grbl", "", "its HOME_COMMAND ($H) / POSITION_REPORT_REGEX (MPos) are GRBL's"
    if home.upper().startswith("G28.2"):
        return "gcode", "smoothieware", "its HOME_COMMAND is G28.2 (Smoothieware's homing)"
    return None


def _pick_driver(r: _Reader, x_axis: _Axis) -> Node:
    drivers = [d for d in r.mx.drivers() if not d.attrs.get("class", "").endswith("NullDriver")]
    if not drivers:
        raise MachineFileError(f"{r.where}: no G-code driver in the file (<drivers><driver "
                               "class=\"...GcodeDriver\">): nothing says how the controller is "
                               "reached; set the machine up in OpenPnP first (Machine Setup → "
                               "Drivers), or start from configs/pnp_*.toml")
    want = x_axis.node.attrs.get("driver-id") if x_axis.node is not None else None
    for d in drivers:
        if want and d.attrs.get("id") == want:
            return d
    return drivers[0]


# --------------------------------------------------------------------------- actuators
def _find_actuator(r: _Reader, name: str) -> Node | None:
    """An actuator by name (``ReferenceNozzle``'s ``vacuum-actuator-name`` etc. hold names;
    ``ReferenceHead.getActuatorByName``, then the machine's)."""
    acts = [a for _, a in r.mx.actuators()]
    return next((a for a in acts if a.attrs.get("name") == name),
                next((a for a in acts if a.attrs.get("id") == name), None))


def _actuator_states(r: _Reader, act: Node, driver: Node) -> tuple[Any, Any, str]:
    """(on, off, why) for an actuator: OpenPnP's template rendered for each state
    (``GcodeDriver.actuate(Actuator, boolean|double)``), or TODOs saying why not."""
    aid, name = act.attrs.get("id", ""), act.attrs.get("name", "")
    index = int(act.attrs.get("index", "0") or 0)
    label = f"actuator {name or aid} (line {act.line})"
    vtype = act.attrs.get("value-type", "Boolean")  # AbstractActuator: valueType = Boolean
    if vtype == "Double":
        kind = "ACTUATE_DOUBLE_COMMAND"
        try:
            on_v = float(act.attrs.get("default-on-double", "0"))
            off_v = float(act.attrs.get("default-off-double", "0"))
        except ValueError:
            t = Todo(f"{label}: its default-on/off-double are not numbers")
            return t, t, ""
        vals = [{"Id": aid, "Name": name, "Index": index, "DoubleValue": v,
                 "IntegerValue": int(v)} for v in (on_v, off_v)]
    elif vtype == "Boolean":
        kind = "ACTUATE_BOOLEAN_COMMAND"
        # "This substitution must come first": True, False, then Id, Name, Index, BooleanValue
        vals = [{"True": True if on else None, "False": None if on else False, "Id": aid,
                 "Name": name, "Index": index, "BooleanValue": on} for on in (True, False)]
    else:
        t = Todo(f"{label} has value-type {vtype}: write its on and off G-code lines")
        return t, t, ""
    cmd = _command(driver, aid, kind)
    if cmd is None:
        t = Todo(f"OpenPnP's driver {driver.attrs.get('id', '')} has no {kind} for {label}: "
                  "write the G-code line(s) that switch it")
        return t, t, ""
    text = _command_text(cmd) or ""
    out = []
    for state, v in zip(("on", "off"), vals, strict=True):
        try:
            rendered = render_template(text, v)
        except TemplateError as exc:
            out.append(Todo(f"{kind} of {label} (line {cmd.line}) does not render "
                             f"({exc}): write the {state} line(s)"))
            continue
        left = leftover_variables(rendered)
        lines = command_lines(rendered)
        if left:
            out.append(Todo(f"{kind} of {label} (line {cmd.line}) keeps {', '.join(left)}: "
                             f"write the {state} line(s)"))
        elif not lines:
            out.append(Todo(f"{kind} of {label} (line {cmd.line}) sends nothing {state}: "
                             f"write the {state} line(s)"))
        else:
            esc = [ln.replace("{", "{{").replace("}", "}}") for ln in lines]
            out.append(esc[0] if len(esc) == 1 else esc)
    return out[0], out[1], f"{kind} of {name or aid} (line {cmd.line})"


def _sense(r: _Reader, act: Node, driver: Node, tip: Node | None) -> tuple[dict[str, Any], str]:
    """The vacuum sense table from ``ACTUATOR_READ_COMMAND`` / ``ACTUATOR_READ_REGEX``
    (``GcodeDriver.actuatorRead``) and the tip's part-on / part-off levels
    (``ReferenceNozzleTip``: vacuum-level-part-on-low/high, ...; ``ReferenceNozzle``: a part
    is on when low ≤ level ≤ high)."""
    aid, name = act.attrs.get("id", ""), act.attrs.get("name", "")
    label = f"actuator {name or aid}"
    rd, rx = _command(driver, aid, "ACTUATOR_READ_COMMAND"), _command(driver, aid,
                                                                       "ACTUATOR_READ_REGEX")
    if rd is None or rx is None:
        return {}, ""
    rendered = render_template(_command_text(rd) or "", {"Id": aid, "Name": name,
                                                         "Index": int(act.attrs.get("index",
                                                                                    "0") or 0)})
    lines = command_lines(rendered)
    table: dict[str, Any] = {}
    if leftover_variables(rendered) or not lines:
        table["read"] = Todo(f"ACTUATOR_READ_COMMAND of {label} (line {rd.line}) does not "
                              "render to a command: write the line(s) that read the sensor")
    else:
        table["read"] = lines[0] if len(lines) == 1 else lines
    table["pattern"] = java_regex_to_python((_command_text(rx) or "").strip())
    level: Any = Todo(f"the level that means a part is held ({label}'s reading with the "
                       "nozzle covered vs open); OpenPnP's nozzle tip gives no part-on/part-"
                       "off levels to take it from")
    key = "holding_below"
    if tip is not None and (tip.child("method-part-on") is not None):
        def num(tag: str) -> float | None:
            n = tip.child(tag)
            try:
                return float(n.text) if n is not None else None
            except ValueError:
                return None
        on = (num("vacuum-level-part-on-low"), num("vacuum-level-part-on-high"))
        off = (num("vacuum-level-part-off-low"), num("vacuum-level-part-off-high"))
        method = tip.child("method-part-on")
        if None not in on and None not in off and method is not None \
                and method.text.strip() not in ("", "None"):
            if on[1] < off[0]:  # type: ignore[operator]
                key, level = "holding_below", (on[1] + off[0]) / 2  # type: ignore[operator]
            elif off[1] < on[0]:  # type: ignore[operator]
                key, level = "holding_above", (off[1] + on[0]) / 2  # type: ignore[operator]
    table[key] = level
    return table, (f"ACTUATOR_READ_COMMAND/REGEX of {name or aid} (lines {rd.line}, {rx.line})")


# --------------------------------------------------------------------------- cameras
def _camera(r: _Reader, cam: Mountable | None, what: str) -> dict[str, Any]:
    """What a camera element says: device, size, units per pixel, head offsets."""
    if cam is None:
        return {"device": Todo(f"the {what}'s device: the machine.xml has none"),
                "width": None, "height": None, "scale": None, "xy": None, "label": "none"}
    a = cam.node.attrs
    short = a.get("class", "").rsplit(".", 1)[-1]
    dev: Any
    width = height = None
    if short == "OpenCvCamera":  # machine/reference/camera/OpenCvCamera: deviceIndex
        dev = int(a.get("device-index", "0"))
        width = int(a.get("preferred-width", "0") or 0) or None
        height = int(a.get("preferred-height", "0") or 0) or None
    elif short == "OpenPnpCaptureCamera":  # OpenPnpCaptureCamera: uniqueId, formatId
        uid = a.get("unique-id", "")
        m = re.search(r"/dev/video\d+", uid)
        dev = m.group(0) if m else Todo(f"{cam.label()}: OpenPnP's capture device "
                                         f"{uid!r}: its OpenCV index or path")
    else:
        dev = Todo(f"{cam.label()} is a {short}: its OpenCV index, path or URL")
    upp = cam.node.child("units-per-pixel")
    sx, sy = r.length(upp, f"{cam.label()} units-per-pixel x", "x"), \
        r.length(upp, f"{cam.label()} units-per-pixel y", "y")
    scale = (abs(sx) + abs(sy)) / 2 if sx and sy else None
    return {"device": dev, "width": width, "height": height, "scale": scale,
            "xy": r.xy(cam.node, cam.label()), "label": f"{cam.label()}, {short}"}


def _pick_cam(mx: MachineXml, looking: str, given: str | None, option: str) -> Mountable | None:
    if given is None and not any(c.looking == looking for c in mx.cameras()):
        return None
    return mx.pick_camera(looking, given, option)


def _real_cameras() -> bool:
    """The cell's configuration takes real cameras (``[head_camera] device = ...``)."""
    import dataclasses

    from calib.pnp.config import PnpCameraConfig

    return "device" in {f.name for f in dataclasses.fields(PnpCameraConfig)}


def _write_cameras(out: TomlOut, cam: dict[str, Any], bot: dict[str, Any],
                   nxy: tuple[float, float] | None, real: bool) -> None:
    """``[head_camera]``, ``[bottom_camera]``, ``[output]`` and, for rendered cameras, the
    ``[sim]`` table of a rehearsal (OpenPnP's nominal values: units per pixel, head
    offsets)."""
    for tname, c in (("head_camera", cam), ("bottom_camera", bot)):
        size = f"{c['width'] or '?'} × {c['height'] or '?'} px"
        what = tname.replace("_", " ")
        if real:
            out.table(tname, f"OpenPnP's {what}: {c['label']}.")
            out.set("source", "opencv")
            out.set("device", c["device"], "OpenCvCamera device-index / OpenPnpCaptureCamera "
                    "unique-id")
            for k in ("width", "height"):
                out.set(k, c[k] or Todo(f"the {what}'s image {k} in px: OpenPnP keeps a "
                                         "capture format id, not the resolution (`calib "
                                         "devices` lists what the camera offers)"),
                        f"preferred-{k}" if c[k] else "")
        else:
            out.table(tname, f"OpenPnP's {what}: {c['label']}: device "
                      f"{toml_value(with_markers(c['device']))}, {size}.\n`calib cell` renders "
                      "this camera (a rehearsal of the motion: [sim] below) until it drives "
                      "real ones.")
            out.set("source", "sim")
        if tname == "bottom_camera":
            if bot["xy"] is not None and nxy is not None:
                out.set("head_xy", [bot["xy"][0] - nxy[0], bot["xy"][1] - nxy[1]],
                        "its head-offsets (its location) − the nozzle's")
            else:
                out.set("head_xy", Todo("[x, y]: the head position that puts the nozzle "
                                         "over the bottom camera"))
            out.set("flip", True, "it looks up: the image is mirrored")
    out.table("output")
    out.set("folder", "runs")
    if real:
        return
    out.table("sim", "What the rehearsal renders, from OpenPnP's nominal values.")
    out.set("seed", 0)
    for tname, c, mirrored in (("head_camera", cam, True), ("bottom_camera", bot, False)):
        out.table(f"sim.{tname}")
        out.set("scale", c["scale"] or Todo("mm per pixel"), "units-per-pixel")
        if c["width"] and c["height"]:
            out.set("width", c["width"], "preferred-width")
            out.set("height", c["height"], "preferred-height")
        out.set("mirrored", mirrored)
        out.set("center_xy", list(c["xy"]) if c["xy"] else [0.0, 0.0], "head-offsets")
    out.table("sim.nozzle")
    out.set("offset_mm", list(nxy) if nxy else Todo("[x, y]"), "the nozzle's head-offsets")
    out.table("sim.slide")
    cxy = cam["xy"] or (0.0, 0.0)
    out.set("xy", Todo(f"slide.park_xy + [{cxy[0]:g}, {cxy[1]:g}] (the head camera's "
                        "head-offsets): where the rendered slide lies"))


# --------------------------------------------------------------------------- the import
@dataclass
class _Import:
    """What the sections share: the reader, the output, the chosen parts and their axes."""

    r: _Reader
    out: TomlOut
    head: Mountable
    noz: Mountable
    bottom: Mountable | None
    driver: Node
    x_ax: _Axis
    y_ax: _Axis
    z_ax: _Axis
    rot_ax: _Axis
    max_feed: Any = None
    theta: Any = None

    @property
    def mx(self) -> MachineXml:
        return self.r.mx


def _header(c: _Import, now: datetime | None) -> None:
    stamp = (now or datetime.now(UTC)).strftime("%Y-%m-%d %H:%M UTC")
    c.out.comment(f"A cell configuration for `calib cell`, imported from {c.mx.where}\n"
                  f"by `calib import-openpnp` on {stamp}. Each value names the OpenPnP setting"
                  " it\ncomes from. Values OpenPnP does not know are \"TODO: ...\": fill each "
                  "in;\n`calib cell` refuses this file, naming the key, while one is left. "
                  "Then:\n"
                  "  calib cell --config THIS.toml --dry-run   (every command checked, no port)\n"
                  "  calib cell --config THIS.toml\n"
                  "Heights are the nozzle's Z as OpenPnP shows it (its head offsets included),\n"
                  "larger is higher. See docs/openpnp.md.")
    c.out.table("cell")
    hid = c.head.head.attrs.get("id", "head") if c.head.head is not None else "head"
    c.out.set("name", f"openpnp-{hid}")


def _port(driver: Node) -> tuple[Any, str, int | None]:
    """(port, where from, baud or None) from ``AbstractReferenceDriver``'s communications
    (``serial``: ``SerialPortCommunications`` port-name / baud; ``tcp``:
    ``TcpCommunications`` ip-address / port; a driver of OpenPnP 1 has them on itself)."""
    comm = driver.attrs.get("communications", "serial")
    serial = driver.child("serial")
    if comm == "tcp":
        tcp = driver.child("tcp")
        ta = tcp.attrs if tcp is not None else {}
        return (f"socket://{ta.get('ip-address', '127.0.0.1')}:{ta.get('port', '23')}",
                "<tcp ip-address port> (TcpCommunications)", None)
    if comm != "serial":
        return (Todo(f"OpenPnP's driver uses {comm} communications (no controller): the "
                      "controller's serial port"), f"communications=\"{comm}\"", None)
    name = (serial.attrs.get("port-name") if serial is not None else None) \
        or driver.attrs.get("port-name")
    baud = (serial.attrs.get("baud") if serial is not None else None) \
        or driver.attrs.get("baud") or "115200"
    try:
        rate = int(baud)
    except ValueError:
        rate = 115200
    return (name or Todo("the controller's serial port: OpenPnP's driver names none (python "
                          "-m serial.tools.list_ports)"),
            "<serial port-name> (SerialPortCommunications)", rate)


def _stage(c: _Import) -> None:
    """``[stage]``: the driver's port, firmware, the nozzle's axis letters, feeds."""
    out, d = c.out, c.driver
    out.table("stage", f"The controller: OpenPnP's driver {d.attrs.get('id', '?')} (line "
                       f"{d.line}), {d.attrs.get('class', '').rsplit('.', 1)[-1]}.")
    port, why, baud = _port(d)
    out.set("port", port, why)
    if baud is not None:
        out.set("baud", baud, "<serial baud>")
    kind = _driver_kind(d)
    if kind is None:
        out.set("driver", Todo("grbl (GRBL, grblHAL) or gcode (Marlin, Smoothieware): "
                                "OpenPnP's driver does not say which firmware it talks to"))
        out.set("dialect", Todo("marlin or smoothieware with driver gcode (remove the line "
                                 "for grbl)"))
    else:
        out.set("driver", kind[0], kind[2])
        if kind[0] == "gcode":
            out.set("dialect", kind[1])
    for what, ax in (("X", c.x_ax), ("Y", c.y_ax)):
        if ax.node is None or ax.letter != what or ax.sign != 1 or ax.offset != 0:
            c.r.notes.append(f"{c.noz.label()} moves {what} on "
                             f"{ax.why or f'the controller letter {ax.letter}'}: this "
                             f"project's stage drives {what} as the controller's {what} axis")
    out.set("theta_axis", c.rot_ax.letter or Todo(f"the nozzle's rotation axis letter "
                                                   f"({c.rot_ax.why})"),
            "the letter of the nozzle's axis-rotation-id axis")
    out.set("z_axis", c.z_ax.letter or Todo(f"the nozzle's Z axis letter ({c.z_ax.why})"),
            "the letter of the nozzle's axis-Z-id axis")
    feeds = [f for f in (c.r.feed_mm_min(c.x_ax.node, "axis X"),
                         c.r.feed_mm_min(c.y_ax.node, "axis Y")) if f is not None]
    try:
        dmax = float(d.attrs.get("max-feed-rate", "0"))  # GcodeDriver: mm/min, 0 = none
    except ValueError:
        dmax = 0.0
    if dmax > 0:
        feeds.append(dmax)
    c.max_feed = min(feeds) if feeds else Todo("the highest X/Y feed (mm/min)")
    out.set("feed_mm_min", c.max_feed, "the axes' feedrate-per-second × 60 (OpenPnP moves at "
            "it)")
    try:
        tmo = float(d.attrs.get("timeout-milliseconds", "5000")) / 1000.0
    except ValueError:
        tmo = 5.0
    out.set("timeout_s", min(max(tmo, 0.5), 3600.0), "timeout-milliseconds")
    has_home = _command(d, None, "HOME_COMMAND") is not None
    out.set("home", has_home, "the driver has a HOME_COMMAND" if has_home else
            "the driver has no HOME_COMMAND")


def _safe_z(r: _Reader, nz: _Axis, hz: float) -> float | None:
    """``AbstractHeadMountable.getSafeZZone()/getSafeZ()``: the controller axis's
    safe-zone-low (and -high) when enabled, through the axis mapping and the head offsets;
    swapped when the mapping reverses them; Safe Z is the lower end (None: not enabled)."""
    assert nz.node is not None
    ends: list[float | None] = []
    for end in ("low", "high"):
        v = None
        if nz.node.attrs.get(f"safe-zone-{end}-enabled") == "true":
            v = r.length(nz.node.child(f"safe-zone-{end}"), f"safe-zone-{end}")
        ends.append(None if v is None else nz.sign * v + nz.offset + hz)
    lo, hi = ends
    if lo is not None and hi is not None and lo > hi:
        lo, hi = hi, lo
    return lo


def _nozzles(c: _Import) -> tuple[list[tuple[float, float]], float | None]:
    """``[stage.nozzles.NAME]`` for every nozzle of the head, the calibrated one first:
    height = z_sign · axis + z_offset; returns their Z ranges and the calibrated one's
    Safe Z."""
    out, r = c.out, c.r
    nozzles = [c.noz] + [n for n in c.mx.nozzles()
                         if n.head is c.noz.head and n.node is not c.noz.node]
    z_ranges: list[tuple[float, float]] = []
    safe = None
    for n in nozzles:
        nz = r.raw_axis(n.node.attrs.get("axis-Z-id"))
        nr = r.raw_axis(n.node.attrs.get("axis-rotation-id"))
        hz = r.length(n.node.child("head-offsets"), f"{n.label()} head-offsets z", "z") or 0.0
        first = n.node is c.noz.node
        out.table(f"stage.nozzles.{key_text(n.name or n.id)}",
                  f"{n.label()}{': calibrated (the first: active)' if first else ''}\n"
                  f"height = z_sign × {nz.letter or '?'} + z_offset: its Z axis"
                  f"{' (mapped)' if nz.sign != 1 or nz.offset else ''} and head-offsets z = "
                  f"{hz:g} (AbstractHeadMountable.rawToHeadMountableZ)")
        if nz.node is None:
            out.set("z_axis", Todo(f"{n.label()}'s Z: {nz.why}"))
        else:
            out.set("z_axis", nz.letter)
            out.set("z_sign", int(nz.sign))
            out.set("z_offset", nz.offset + hz)
            lim = r.enabled_range(nz.node, "soft-limit-low", "soft-limit-high",
                                  f"axis {nz.letter}")
            if lim is not None:
                a, b = (nz.sign * v + nz.offset + hz for v in lim)
                z_ranges.append((min(a, b), max(a, b)))
            if first:
                safe = _safe_z(r, nz, hz)
        out.set("rotation_axis", nr.letter or Todo(f"{n.label()}'s rotation axis: {nr.why}"))
    return z_ranges, safe


def _limits(c: _Import, z_ranges: list[tuple[float, float]]) -> None:
    """``[stage.limits]``: ReferenceControllerAxis soft-limit-low/high (when enabled)."""
    out, r, rot = c.out, c.r, c.rot_ax
    out.table("stage.limits", "ReferenceControllerAxis soft-limit-low/-high (used only when "
                              "both are enabled in OpenPnP)")
    for what, ax in (("x", c.x_ax), ("y", c.y_ax)):
        rng = r.enabled_range(ax.node, "soft-limit-low", "soft-limit-high",
                              f"axis {what.upper()}") if ax.node is not None else None
        out.set(what, list(rng) if rng else Todo(f"the {what.upper()} travel [lo, hi] in mm: "
                                                  "OpenPnP's axis has no soft limits enabled"),
                f"axis {ax.letter or '?'}")
    trng = r.enabled_range(rot.node, "soft-limit-low", "soft-limit-high", "rotation axis") \
        if rot.node is not None else None
    if trng is not None:
        c.theta, why = list(trng), f"axis {rot.letter} soft limits"
    elif rot.node is not None and rot.node.attrs.get("limit-rotation") == "true":
        c.theta, why = [-180.0, 180.0], "limit-rotation: OpenPnP keeps it within ±180°"
    elif rot.node is not None:
        c.theta, why = [-360.0, 360.0], "no limit in OpenPnP: it turns freely (a turn each way)"
    else:
        c.theta, why = Todo(f"the nozzle's rotation range in degrees ({rot.why})"), ""
    out.set("theta", c.theta, why)
    if z_ranges:
        zl: Any = [max(a for a, _ in z_ranges), min(b for _, b in z_ranges)]
        why = "the Z axis's soft limits as nozzle heights"
    else:
        zl, why = Todo("the nozzle's height range [lo, hi] in mm: OpenPnP's Z axis has no "
                        "soft limits enabled"), ""
    out.set("z", zl, why)
    out.set("max_feed_mm_min", c.max_feed, "the slower of X's and Y's feedrate-per-second × 60")


def _heights(c: _Import, safe: float | None) -> None:
    """``[heights]``: Safe Z, the bottom camera's focal plane, Z's feed; the rest TODO."""
    out, r = c.out, c.r
    out.table("heights", "Nozzle heights in mm as OpenPnP shows the nozzle's Z (larger is "
                         "higher).")
    if safe is None:
        out.set("safe_z", Todo("Safe Z: OpenPnP's Z axis has no safe-zone-low enabled"))
    else:
        out.set("safe_z", safe, "the Z axis's safe-zone-low (AbstractHeadMountable.getSafeZ)")
    out.set("pick_z", Todo("the nozzle tip touching the slide on the bed: jog it there and "
                            "read the nozzle's Z"))
    bz = r.length(c.bottom.node.child("head-offsets"), "bottom camera head-offsets z", "z") \
        if c.bottom is not None else None
    out.set("bottom_focus_z", Todo(f"the slide's underside in focus over the bottom camera: "
                                    f"tip_focus_z + the slide's thickness"
                                    f"{f' ({bz:g} + ...)' if bz is not None else ''}"))
    if bz is not None:
        out.set("tip_focus_z", bz, "the bottom camera's head-offsets z (its focal plane)")
    zf = r.feed_mm_min(c.z_ax.node, "axis Z")
    if zf is not None:
        if isinstance(c.max_feed, float):
            zf = min(zf, c.max_feed)
        out.set("z_feed_mm_min", zf, "the Z axis's feedrate-per-second × 60")


def _driver_of(c: _Import, act: Node) -> Node:
    """The driver an actuator is on (``AbstractActuator.driverId``), else the motion's."""
    return next((d for d in c.mx.drivers() if d.attrs.get("id") == act.attrs.get("driver-id")),
                c.driver)


def _actuators(c: _Import) -> None:
    """``[actuators.vacuum]`` (with its sense) and ``[actuators.blow_off]``: the nozzle's
    ``vacuum-actuator-name``, ``vacuum-sense-actuator-name``, ``blow-off-actuator-name``
    (``ReferenceNozzle``)."""
    out, noz = c.out, c.noz
    tip_id = noz.node.attrs.get("current-nozzle-tip-id")
    tip = next((t for t in c.mx.nozzle_tips() if t.attrs.get("id") == tip_id), None)
    dwell_ms = 0.0
    for node in (noz.node, tip):
        try:
            dwell_ms += float(node.attrs.get("pick-dwell-milliseconds", "0")) if node else 0.0
        except ValueError:
            pass
    for role, el, ours in (("vacuum", "vacuum-actuator-name", "vacuum"),
                           ("blow-off", "blow-off-actuator-name", "blow_off")):
        name_el = noz.node.child(el)
        act = _find_actuator(c.r, name_el.text.strip()) if name_el is not None else None
        if act is None:
            if ours == "vacuum":
                out.table("actuators.vacuum", f"{noz.label()} names no vacuum actuator "
                          f"({el}) OpenPnP's file has.")
                t = Todo("the G-code line(s) that switch the nozzle's vacuum on / off")
                out.set("on", t)
                out.set("off", t)
            continue
        on, off, why = _actuator_states(c.r, act, _driver_of(c, act))
        out.table(f"actuators.{ours}", f"The nozzle's {role} actuator "
                  f"{act.attrs.get('name', '')} (line {act.line}): {why or 'no command'}"
                  ", rendered for on and off (GcodeDriver.actuate).")
        out.set("on", on)
        out.set("off", off)
        if ours != "vacuum":
            continue
        out.set("dwell_s", dwell_ms / 1000.0, "the nozzle's + its tip's "
                "pick-dwell-milliseconds (ReferenceNozzle.pick)")
        sense_el = noz.node.child("vacuum-sense-actuator-name")
        sact = _find_actuator(c.r, sense_el.text.strip()) if sense_el is not None else None
        if sact is not None:
            table, swhy = _sense(c.r, sact, _driver_of(c, sact), tip)
            if table:
                out.comment(f"the vacuum sense: {swhy}")
                out.set("sense", table)


def _slide_and_nozzle(c: _Import, cam: dict[str, Any]) -> tuple[float, float] | None:
    """``[slide]`` (not in OpenPnP: TODOs), ``[nozzle]`` (its nominal offset from the head
    offsets), ``[steps]`` when the rotation range is narrower than the tip's angles."""
    out, noz = c.out, c.noz
    out.table("slide", "The calibration slide (one printed mark): not in OpenPnP's file.")
    out.set("family", "tag36h11")
    out.set("id", Todo("the printed mark's id"))
    out.set("size_mm", Todo("the printed side of the mark's black square, mm"))
    out.set("park_xy", Todo("[x, y]: the head position at which the head camera sees the "
                             "slide's mark near its image centre"))
    out.set("grip_mm", Todo("[x, y]: where the nozzle grips the slide, relative to the mark"))
    nxy = c.r.xy(noz.node, noz.label())
    out.table("nozzle")
    out.set("name", noz.name or noz.id, "OpenPnP's nozzle (the first of stage.nozzles)")
    if nxy is not None and cam["xy"] is not None:
        out.set("nominal_offset_mm", [nxy[0] - cam["xy"][0], nxy[1] - cam["xy"][1]],
                "the nozzle's head-offsets − the head camera's (AbstractHeadMountable)")
    else:
        out.set("nominal_offset_mm", Todo("[x, y]: the nozzle's axis from the head camera's "
                                           "image centre (mm)"))
    if isinstance(c.theta, list) and c.theta[1] < 315.0:
        start = -45.0 * int(-c.theta[0] // 45.0) + 0.0
        angles = [a for a in (start + 45.0 * k for k in range(8)) if a <= c.theta[1]]
        out.table("steps", "The bare tip's angles inside stage.limits.theta.")
        out.set("tip_theta_deg", angles)
    return nxy


def import_machine(mx: MachineXml, *, nozzle: str | None = None,
                   head_camera: str | None = None, bottom_camera: str | None = None,
                   now: datetime | None = None, real_cameras: bool | None = None
                   ) -> ImportResult:
    """A cell configuration from a parsed machine.xml.

    ``real_cameras``: write the cameras as OpenCV devices (``source = "opencv"``,
    ``device``, ``width``, ``height``) rather than rendered ones (a rehearsal, with the
    ``[sim]`` table); default: real when the cell's configuration takes them.

    Raises
    ------
    MachineFileError
        No driver, a driver in inches, no head camera or nozzle, an ambiguous choice
        (two nozzles and no ``nozzle``), a value that is not a number.
    """
    r = _Reader(mx)
    head = _pick_cam(mx, "Down", head_camera, "--head-camera")
    if head is None:
        raise MachineFileError(f"{mx.where}: no camera looking down: a cell needs the head "
                               "camera (OpenPnP: a camera on the head, looking Down)")
    noz = mx.pick_nozzle(head.head, nozzle)
    bottom = _pick_cam(mx, "Up", bottom_camera, "--bottom-camera")
    na = noz.node.attrs
    x_ax = r.raw_axis(na.get("axis-X-id"))
    driver = _pick_driver(r, x_ax)
    if driver.attrs.get("units", "Millimeters") != "Millimeters":
        raise MachineFileError(f"{mx.where}: driver {driver.attrs.get('id', '?')} (line "
                               f"{driver.line}) speaks {driver.attrs['units']} (units=...): "
                               "this project's drivers command millimetres (G21). Switch the "
                               "controller and OpenPnP's driver to millimetres and import "
                               "again; nothing was written")
    c = _Import(r, TomlOut(), head, noz, bottom, driver, x_ax, r.raw_axis(na.get("axis-Y-id")),
                r.raw_axis(na.get("axis-Z-id")), r.raw_axis(na.get("axis-rotation-id")))
    _header(c, now)
    _stage(c)
    z_ranges, safe = _nozzles(c)
    _limits(c, z_ranges)
    _heights(c, safe)
    _actuators(c)
    cam, bot = _camera(r, head, "head camera"), _camera(r, bottom, "bottom camera")
    nxy = _slide_and_nozzle(c, cam)
    _write_cameras(c.out, cam, bot, nxy, _real_cameras() if real_cameras is None
                   else real_cameras)
    return ImportResult(c.out.text(), c.out.todos, list(r.notes))
