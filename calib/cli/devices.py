"""``calib devices``: the serial ports, cameras and (asked) controllers of this computer."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``devices`` subcommand."""
    p = subparsers.add_parser(
        "devices",
        help="list serial ports and cameras (and, asked, what each controller is)",
        description=(
            "The first command on a new machine: lists the serial ports (USB vendor and "
            "product ids, serial number) and the OpenCV camera indices that give frames, "
            "with the resolutions each gives (plain and in MJPG) and one still's exposure "
            "and focus figures: the values for stage.port and [head_camera] / "
            "[bottom_camera] device, width, height, fourcc. With --probe-controllers it "
            "also asks each port what controller answers (GRBL / grblHAL / Marlin / "
            "Smoothieware, version, axes, steps per mm) with read-only queries — opening a "
            "port resets many boards, so only when asked (e.g. `calib devices "
            "--probe-controllers --port /dev/ttyACM0 --json`). Exit status 0; 2 on errors."
        ),
    )
    p.add_argument("--probe-controllers", action="store_true",
                   help="open each serial port (or those of --port) and ask the controller "
                        "what it is (read-only; opening a port may reset the board)")
    p.add_argument("--port", action="append", default=[], metavar="PORT",
                   help="the port (or pyserial URL) to probe; repeatable (default: every "
                        "port listed)")
    p.add_argument("--baud", type=int, default=115200, metavar="BAUD",
                   help="baud rate of the probe (default 115200)")
    p.add_argument("--no-cameras", action="store_true", help="do not look for cameras")
    p.add_argument("--max-index", type=int, default=9, metavar="N",
                   help="camera indices 0..N to try where there is no /dev/video* (default 9)")
    p.add_argument("--stills", metavar="DIR",
                   help="save one still per camera there (camera<i>.png)")
    p.add_argument("--json", action="store_true", help="print everything as one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; returns the exit status."""
    import json
    from pathlib import Path

    from calib import devices
    from calib.errors import InvalidInputError

    if args.baud <= 0:
        raise InvalidInputError(f"--baud: expected a positive baud rate, got {args.baud}")
    if args.port and not args.probe_controllers:
        raise InvalidInputError("--port names a port to probe: add --probe-controllers")
    stills = None
    if args.stills:
        stills = Path(args.stills)
        if stills.exists() and not stills.is_dir():
            raise InvalidInputError(f"--stills {stills}: not a folder")
        stills.mkdir(parents=True, exist_ok=True)
    out: dict = {"schema": "calib.devices", "schema_version": 1,
                 "serial_ports": devices.serial_ports()}
    if not args.no_cameras:
        out["cameras"] = devices.cameras(devices.camera_indices(args.max_index),
                                         stills=stills)
    if args.probe_controllers:
        ports = args.port or [p["device"] for p in out["serial_ports"]]
        out["controllers"] = [devices.probe_controller(p, baud=args.baud) for p in ports]
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    _print(out)
    return 0


def _print(out: dict) -> None:
    from rich.markup import escape
    from rich.table import Table

    from calib.cli.console import make_console

    console = make_console()
    ports = out["serial_ports"]
    if ports:
        t = Table(title="serial ports (stage.port)", title_justify="left")
        for col in ("device", "description", "USB vid:pid", "serial number", "manufacturer"):
            t.add_column(col)
        for p in ports:
            ids = f"{p['vid']}:{p['pid']}" if p["vid"] else "—"
            t.add_row(escape(p["device"]), escape(p["description"] or ""), ids,
                      escape(p["serial_number"] or "—"), escape(p["manufacturer"] or "—"))
        console.print(t)
    else:
        console.print("serial ports: none found")
    if "cameras" in out:
        cams = out["cameras"]
        if not cams:
            console.print("cameras: none gives frames (OpenCV VideoCapture)")
        for c in cams:
            d = c["default"]
            where = f" ({c['path']})" if c.get("path") else ""
            console.print(f"camera {c['device']}{escape(where)}: default {d['width']}×"
                          f"{d['height']} {d['fourcc'] or ''}".rstrip())
            sizes = ", ".join(f"{r['width']}×{r['height']}"
                              + (f" {r['fourcc']}" if r["fourcc"] else "")
                              for r in c["resolutions"]) or "none of the usual sizes"
            console.print(f"  gives: {sizes}")
            s = c.get("still")
            if s:
                from calib.viewcheck import ViewFigures, exposure_problem

                problem = exposure_problem(ViewFigures(
                    **{k: s[k] for k in ViewFigures.__dataclass_fields__}))
                console.print(f"  still: mean {s['mean']:.0f}/255, {s['saturated']:.1%} "
                              f"saturated, focus figure {s['focus']:.0f}"
                              + (f" -> {escape(s['file'])}" if s.get("file") else ""))
                if problem:
                    console.print(f"  [yellow]{escape(problem)}[/]")
    for ctl in out.get("controllers", []):
        if ctl.get("firmware"):
            steps = ", ".join(f"{a} {v:g}" for a, v in ctl.get("steps_per_mm", {}).items())
            console.print(f"controller on {escape(ctl['port'])}: {ctl['firmware']} "
                          f"{ctl.get('version') or ''}, axes {ctl.get('axes') or '?'}"
                          + (f", steps/mm {steps}" if steps else ""))
        else:
            console.print(f"controller on {escape(ctl['port'])}: {escape(ctl.get('error', ''))}")
