"""An OpenPnP ``machine.xml``: its cameras, nozzles, nozzle tips, axes and drivers.

Element and attribute names are those OpenPnP's Simple XML serializer writes
(``model/Configuration.java``, ``createSerializer()``: ``new Format(new HyphenStyle())``):
each Java field's camel-case name split into hyphenated words (``flipX`` → ``flip-x``,
``headOffsets`` → ``head-offsets``, ``axisXId`` → ``axis-X-id``). The serializer is
strict: a name it does not know makes OpenPnP refuse the file at start-up, so nothing
here invents one.

Where things are (``machine/reference/ReferenceMachine.java``, ``ReferenceHead.java``):
``openpnp-machine/machine`` holds ``axes/axis``, ``heads/head`` (with ``nozzles/nozzle``,
``cameras/camera``, ``actuators/actuator``), ``cameras/camera`` (cameras not on a head:
the up-looking one), ``actuators/actuator``, ``nozzle-tips/nozzle-tip`` and
``drivers/driver``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from calib.errors import MachineFileError
from calib.openpnp.xmldoc import Node, XmlDoc

__all__ = ["MachineXml", "Mountable", "read_machine", "CONTROLLER_AXIS"]

#: The class of an axis that is a controller's own axis (no transform in between).
CONTROLLER_AXIS = "org.openpnp.machine.reference.axis.ReferenceControllerAxis"


@dataclass(eq=False)
class Mountable:
    """A camera or a nozzle: its element and the head it is on (None: on the machine)."""

    node: Node
    head: Node | None
    kind: str  # "camera" | "nozzle"

    @property
    def id(self) -> str:
        return self.node.attrs.get("id", "")

    @property
    def name(self) -> str:
        return self.node.attrs.get("name", "")

    @property
    def looking(self) -> str:
        return self.node.attrs.get("looking", "Down")  # AbstractCamera: looking = Down

    def label(self) -> str:
        """``camera C1 'Top' (line 34)``."""
        name = f" {self.name!r}" if self.name and self.name != self.id else ""
        return f"{self.kind} {self.id}{name} (line {self.node.line})"


class MachineXml:
    """A parsed OpenPnP machine configuration.

    Raises
    ------
    MachineFileError
        Not XML, or not OpenPnP's (the root must be ``<openpnp-machine>`` holding a
        ``<machine class="org.openpnp…">``).
    """

    def __init__(self, data: bytes, where: str) -> None:
        self.where = where
        self.doc = XmlDoc(data, where)
        root = self.doc.root
        if root.tag != "openpnp-machine":
            raise MachineFileError(f"{where}: not an OpenPnP machine.xml: its root element is "
                                   f"<{root.tag}>, OpenPnP's is <openpnp-machine>")
        m = root.child("machine")
        if m is None or not m.attrs.get("class", "").startswith("org.openpnp."):
            raise MachineFileError(f"{where}: not an OpenPnP machine.xml: <openpnp-machine> "
                                   "has no <machine class=\"org.openpnp...\"> element")
        self.machine = m

    # ------------------------------------------------------------------ contents
    @property
    def heads(self) -> list[Node]:
        return self.machine.path("heads", "head")

    def cameras(self) -> list[Mountable]:
        """Every camera: those on a head, then the machine's own."""
        out = [Mountable(c, h, "camera") for h in self.heads for c in h.path("cameras",
                                                                            "camera")]
        return out + [Mountable(c, None, "camera") for c in self.machine.path("cameras",
                                                                              "camera")]

    def nozzles(self) -> list[Mountable]:
        return [Mountable(n, h, "nozzle") for h in self.heads for n in h.path("nozzles",
                                                                             "nozzle")]

    def nozzle_tips(self) -> list[Node]:
        return self.machine.path("nozzle-tips", "nozzle-tip")

    def axes(self) -> dict[str, Node]:
        return {a.attrs.get("id", ""): a for a in self.machine.path("axes", "axis")}

    def drivers(self) -> list[Node]:
        d = self.machine.path("drivers", "driver")
        return d or self.machine.all("driver")  # old files: one <driver> on the machine

    def actuators(self) -> list[tuple[Node | None, Node]]:
        """(head or None, actuator) for every actuator."""
        out = [(h, a) for h in self.heads for a in h.path("actuators", "actuator")]
        return out + [(None, a) for a in self.machine.path("actuators", "actuator")]

    # ------------------------------------------------------------------ choosing
    def _pick(self, items: list[Mountable], given: str | None, option: str, what: str
              ) -> Mountable:
        if given is not None:
            by_id = [i for i in items if i.id == given]
            by_name = [i for i in items if i.name == given]
            hit = by_id or by_name
            if len(hit) == 1:
                return hit[0]
            listed = ", ".join(i.label() for i in items) or "none"
            if len(hit) > 1:
                raise MachineFileError(f"{self.where}: {option} {given}: {len(hit)} {what}s have "
                                       f"that name ({listed}); give the id")
            raise MachineFileError(f"{self.where}: {option} {given}: no such {what} (id or "
                                   f"name); the file has: {listed}")
        if len(items) == 1:
            return items[0]
        if not items:
            raise MachineFileError(f"{self.where}: no {what} in the file")
        listed = ", ".join(i.label() for i in items)
        raise MachineFileError(f"{self.where}: {len(items)} {what}s ({listed}): say which with "
                               f"{option} ID; nothing was written")

    def pick_camera(self, looking: str, given: str | None, option: str) -> Mountable:
        """The camera looking ``Down`` (on a head) or ``Up``: by id/name, or the only one."""
        cams = self.cameras()
        if given is not None:
            cam = self._pick(cams, given, option, "camera")
            if cam.looking != looking:
                raise MachineFileError(f"{self.where}: {option} {given}: {cam.label()} looks "
                                       f"{cam.looking}, this export needs one looking {looking}")
        else:
            pool = [c for c in cams if c.looking == looking]
            if not pool:
                have = ", ".join(f"{c.label()} looking {c.looking}" for c in cams) or "none"
                raise MachineFileError(f"{self.where}: no camera looking {looking} (cameras: "
                                       f"{have}); the export needs the "
                                       f"{'head' if looking == 'Down' else 'bottom'} camera")
            cam = self._pick(pool, None, option, f"camera looking {looking}")
        if looking == "Down" and cam.head is None:
            raise MachineFileError(f"{self.where}: {cam.label()} looks down but is not on a "
                                   "head: the head camera must ride on the head")
        return cam

    def pick_nozzle(self, head: Node | None, given: str | None) -> Mountable:
        """The nozzle (on the head camera's head): by id/name, or the only one."""
        noz = [n for n in self.nozzles() if head is None or n.head is head]
        return self._pick(noz, given, "--nozzle", "nozzle")

    def nozzle_tip(self, nozzle: Mountable, given: str | None) -> Node:
        """The nozzle tip whose runout table gets the nozzle's runout.

        Default: the tip loaded on the nozzle (``current-nozzle-tip-id``, the one
        ``ReferenceNozzle.getCalibrationNozzleTip()`` calibrates).
        """
        tips = self.nozzle_tips()
        want = given if given is not None else nozzle.node.attrs.get("current-nozzle-tip-id")
        if not want:
            listed = ", ".join(t.attrs.get("id", "?") for t in tips) or "none"
            raise MachineFileError(f"{self.where}: {nozzle.label()} has no nozzle tip loaded "
                                   f"(no current-nozzle-tip-id): the runout belongs to the tip "
                                   f"on the nozzle; say which with --nozzle-tip ID (tips: "
                                   f"{listed})")
        hit = [t for t in tips if want in (t.attrs.get("id"), t.attrs.get("name"))]
        if len(hit) != 1:
            listed = ", ".join(t.attrs.get("id", "?") for t in tips) or "none"
            raise MachineFileError(f"{self.where}: nozzle tip {want!r} "
                                   f"{'is not unique' if hit else 'not found'} (tips: {listed})")
        return hit[0]

    # ------------------------------------------------------------------ checks
    def millimetres(self, node: Node, what: str) -> None:
        """Refuse a location or length in other units than millimetres."""
        u = node.attrs.get("units", "Millimeters")
        if u != "Millimeters":
            raise MachineFileError(
                f"{self.where}: {what}: <{node.tag} units=\"{u}\"> (line {node.line}): the "
                "export writes millimetres and does not convert; set this length's units to "
                "Millimeters in OpenPnP (or in the file, with its values converted) and export "
                "again; nothing was written")

    def machine_axes_are_raw(self, hm: Mountable) -> None:
        """Refuse X/Y axes that are transformed (OpenPnP's frame ≠ the controller's)."""
        axes = self.axes()
        for letter in ("X", "Y"):
            aid = hm.node.attrs.get(f"axis-{letter}-id")
            if not aid:
                continue  # an old file without axes: the driver's own coordinates
            ax = axes.get(aid)
            if ax is None:
                raise MachineFileError(f"{self.where}: {hm.label()}: axis-{letter}-id=\"{aid}\" "
                                       "names no <axis> of the machine")
            cls = ax.attrs.get("class", "")
            if cls != CONTROLLER_AXIS:
                raise MachineFileError(
                    f"{self.where}: {hm.label()} moves on axis {ax.attrs.get('name', aid)!r} "
                    f"({cls.rsplit('.', 1)[-1]}, line {ax.line}), a transformed axis: "
                    "OpenPnP's machine coordinates are then not the controller's, and the "
                    "calibration's stage frame is the controller's. Calibrate through that "
                    "transform's raw axes, or remove the transform; nothing was written")


def read_machine(path: str | Path) -> MachineXml:
    """Read and parse a machine.xml (errors name the file)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise MachineFileError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise MachineFileError(f"{p}: is a folder; give OpenPnP's machine.xml (in "
                               "~/.openpnp2/ by default)") from None
    except OSError as exc:
        raise MachineFileError(f"{p}: cannot read: {exc.strerror or exc}") from None
    return MachineXml(data, str(p))
