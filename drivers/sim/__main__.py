"""``python -m drivers.sim --pty``: serve a simulated GRBL controller on a pseudo-terminal.

``--profile NAME`` serves the dialect of a controller profile instead (grblHAL, LumenPnP
Marlin, Smoothieware: :mod:`drivers.profiles`).

``--tcp PORT`` serves it on TCP instead (``socket://localhost:PORT``). Prints the device
path (or URL) on the first line of stdout, then serves until interrupted
(Ctrl-C or SIGTERM). Faults can be switched on with ``--fault name=value``.
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import threading
from collections.abc import Sequence

from drivers.sim.controller import SimController
from drivers.sim.faults import Faults


def _fault(text: str) -> tuple[str, object]:
    name, sep, value = text.partition("=")
    fields = {f.name: f for f in dataclasses.fields(Faults)}
    if not sep or name not in fields:
        raise argparse.ArgumentTypeError(
            f"expected NAME=VALUE with NAME one of {', '.join(fields)}; got {text!r}"
        )
    default = fields[name].default
    try:
        if isinstance(default, bool):
            v: object = value.lower() in ("1", "true", "yes", "on")
        elif name == "alarm_mid_move":
            v = None if value.lower() in ("", "none") else int(value)
        elif isinstance(default, int):
            v = int(value)
        elif isinstance(default, float):
            v = float(value)
        else:
            v = value
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad value for fault {name!r}: {value!r}") from None
    return name, v


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m drivers.sim", description=__doc__)
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true",
                       help="serve on a pseudo-terminal and print its device path")
    where.add_argument("--tcp", type=int, metavar="PORT",
                       help="serve on TCP (0: any free port) and print its socket:// URL")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="wall seconds per simulated second (default 1: real time)")
    p.add_argument("--axes", default=None, help="axis letters (default XYZA, or the profile's)")
    p.add_argument("--profile", default=None, metavar="NAME",
                   help="speak a controller profile's dialect (drivers.profiles: "
                        "grblhal-xyza, lumenpnp, marlin-valve, smoothieware-a)")
    p.add_argument("--no-homing", action="store_true", help="$22=0: power up unlocked")
    p.add_argument("--baud", type=int, default=None, metavar="N",
                   help="--pty: pace the controller's output like a UART at N baud (8N1)")
    p.add_argument("--startup-block", action="append", default=[], metavar="LINE",
                   help="a $N0/$N1 startup block run after every reset (repeatable, max 2)")
    p.add_argument("--fault", action="append", type=_fault, default=[],
                   metavar="NAME=VALUE", help="switch a fault on (repeatable)")
    args = p.parse_args(argv)
    faults = Faults(**dict(args.fault))
    kw: dict[str, object] = {"homing": not args.no_homing, "time_scale": args.time_scale,
                             "faults": faults}
    if args.axes:
        kw["axes"] = args.axes
    if args.profile:
        from drivers.profiles import get_profile

        ctrl = get_profile(args.profile).simulator(**kw)
    else:
        ctrl = SimController(startup_blocks=args.startup_block, **kw)  # type: ignore[arg-type]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    from drivers.sim.pty import PtyServer
    from drivers.sim.tcp import TcpServer

    server = PtyServer(ctrl, baudrate=args.baud) if args.pty else TcpServer(ctrl, port=args.tcp)
    with server:
        print(server.path if isinstance(server, PtyServer) else server.url, flush=True)
        try:
            while not stop.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
