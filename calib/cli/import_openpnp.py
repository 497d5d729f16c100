"""``calib import-openpnp MACHINE_XML --out CELL.toml``: a cell configuration from OpenPnP's."""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``import-openpnp`` subcommand."""
    p = subparsers.add_parser(
        "import-openpnp",
        help="start a cell configuration (calib cell) from OpenPnP's machine.xml",
        description=(
            "Read OpenPnP's machine.xml and write a cell configuration for `calib cell`: the "
            "controller's port and baud, the driver (grbl or gcode with its dialect), the "
            "axis letters, soft limits, feed rates and Safe Z, the nozzles' Z mapping, the "
            "vacuum and blow-off actuators' G-code rendered from the driver's command "
            "templates, the vacuum sense, the cameras, the nozzle's nominal offset and the "
            "bottom camera's place. Every value it cannot find is written as \"TODO: ...\"; "
            "`calib cell` refuses the file, naming the key, until each is filled in. Written "
            "to --out (an existing, different file is kept as NAME.<its time>.toml first; "
            "never over the machine.xml), or stdout with --out - or without --out. See "
            "docs/openpnp.md."),
    )
    p.add_argument("machine", metavar="MACHINE_XML",
                   help="OpenPnP's machine.xml (~/.openpnp2/machine.xml by default); only read")
    p.add_argument("--out", metavar="PATH",
                   help="the cell configuration to write (default, or -: stdout)")
    p.add_argument("--nozzle", metavar="ID",
                   help="the nozzle to calibrate (id or name); default: the only nozzle on the "
                        "head camera's head")
    p.add_argument("--head-camera", metavar="ID",
                   help="the head camera (id or name); default: the only camera looking Down")
    p.add_argument("--bottom-camera", metavar="ID",
                   help="the bottom camera (id or name); default: the only camera looking Up")
    p.add_argument("--rehearsal", action="store_true",
                   help="write rendered cameras (source \"sim\" and a [sim] table from "
                        "OpenPnP's units per pixel and head offsets): a rehearsal of the motion "
                        "with the real controller, before the cameras are set up")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; returns the exit status."""
    from calib.openpnp import read_machine
    from calib.openpnp.importer import import_machine
    from calib.output import check_output, write_output

    out = check_output(args.out or "-", reads=[args.machine], example="cell.toml")
    mx = read_machine(args.machine)
    res = import_machine(mx, nozzle=args.nozzle, head_camera=args.head_camera,
                         bottom_camera=args.bottom_camera,
                         real_cameras=False if args.rehearsal else None)
    backup = write_output(out, res.text)
    err = sys.stderr
    for note in res.notes:
        print(f"calib import-openpnp: note: {note}", file=err)
    if out.path is not None:
        if backup is not None:
            print(f"calib import-openpnp: kept the previous {out.path.name} as {backup}",
                  file=err)
        print(f"calib import-openpnp: wrote {out.path}", file=err)
    if res.todos:
        print(f"calib import-openpnp: {len(res.todos)} value(s) to fill in (\"TODO: ...\" in "
              "the file; calib cell refuses it until each is set):", file=err)
        for key, why in res.todos:
            print(f"  {key}: {why}", file=err)
    name = out.given if out.path is not None else "CELL.toml"
    print(f"calib import-openpnp: then check it with: calib cell --config {name} --dry-run",
          file=err)
    return 0
