"""``calib export FILE --format json|yaml-opencv|toml|openpnp``: a calibration for other tools."""

from __future__ import annotations

import argparse
import sys
from typing import Any

FORMATS = ("json", "yaml-opencv", "toml", "openpnp")


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``export`` subcommand."""
    p = subparsers.add_parser(
        "export",
        help="export a calibration as normalised JSON, OpenCV FileStorage YAML, TOML, or "
             "into OpenPnP's machine.xml",
        description=(
            "Export calibration.json: json (normalised: sorted keys, NaN as null), yaml-opencv "
            "(cv2.FileStorage: the 3×3 matrix and its inverse as CV_64F matrices, parameters "
            "as scalars) or toml (tomllib-readable). Written to --out, or stdout without it (or "
            "with --out -); an existing, different --out file is kept as NAME.<its time>.EXT "
            "first; a device, a named pipe or a folder is refused, never replaced. A "
            "calibration that was NOT ACCEPTED (failed its acceptance checks) is refused "
            "unless --allow-failed, a REHEARSAL (real stage, simulated camera) unless "
            "--allow-rehearsal; either marks the output. "
            "--format openpnp writes cell_calibration.json (or a camera-on-head "
            "calibration.json) into OpenPnP's machine.xml: with --machine FILE the user's file "
            "is patched (only the settings the calibration gives; --out equal to --machine "
            "writes it in place, the previous file kept byte for byte as "
            "machine.<its time>.xml), without it OpenPnP's default machine shape; the settings "
            "changed are listed old → new. See docs/openpnp.md."
        ),
    )
    p.add_argument("file", metavar="FILE",
                   help="calibration.json or cell_calibration.json (or its folder)")
    p.add_argument("--format", required=True, choices=FORMATS, help="output format")
    p.add_argument("--out", metavar="PATH",
                   help="output file (default, or -: stdout); an existing one is kept as a backup")
    p.add_argument("--allow-failed", action="store_true",
                   help="also export a calibration that was NOT ACCEPTED (failed its "
                        "acceptance checks); the output is marked so")
    p.add_argument("--allow-rehearsal", action="store_true",
                   help="also export a REHEARSAL (a real stage with the simulated camera); "
                        "the output is marked so")
    o = p.add_argument_group("openpnp (--format openpnp)")
    o.add_argument("--machine", metavar="MACHINE_XML",
                   help="the machine.xml to patch (OpenPnP's, ~/.openpnp2/machine.xml by "
                        "default; close OpenPnP first: it rewrites the file when it exits)")
    o.add_argument("--head-camera", metavar="ID",
                   help="the head camera's id (or name); default: the only camera looking Down")
    o.add_argument("--bottom-camera", metavar="ID",
                   help="the bottom camera's id (or name); default: the only camera looking Up")
    o.add_argument("--nozzle", metavar="ID",
                   help="the calibrated nozzle's id (or name); default: the only nozzle on the "
                        "head camera's head")
    o.add_argument("--nozzle-tip", metavar="ID",
                   help="the nozzle tip that gets the runout; default: the one loaded on the "
                        "nozzle (current-nozzle-tip-id)")
    o.add_argument("--frame", choices=("calibration", "head-camera"),
                   help="calibration: OpenPnP's machine frame becomes the calibration's stage "
                        "frame (the head camera's head offsets are written); head-camera: they "
                        "are kept and the nozzle and bottom camera written in that frame. "
                        "Default: calibration when the head camera moves ≤ 0.05 mm, else asked")
    o.add_argument("--max-loss-um", type=float, default=1.0, metavar="UM",
                   help="largest error accepted where OpenPnP's camera model cannot represent "
                        "the calibration (default 1 µm)")
    o.add_argument("--replace-advanced-calibration", action="store_true",
                   help="turn off a camera's advanced calibration, which would override what "
                        "the export writes (it is kept in the file, only not applied)")
    o.add_argument("--no-heights", action="store_true",
                   help="write a camera measured at two heights at one (no 3D units per pixel)")
    o.add_argument("--z-offset", type=float, default=0.0, metavar="MM",
                   help="OpenPnP's nozzle Z = the calibration's heights + MM (default 0: the "
                        "cell's configuration uses OpenPnP's nozzle Z, as calib import-openpnp "
                        "writes it)")
    o.add_argument("--no-backlash", action="store_true",
                   help="leave the axes' backlash compensation as it is")
    p.set_defaults(func=run)


def _check_marks(args: argparse.Namespace, path: Any, rehearsal: bool, accepted: bool,
                 failed: Any) -> None:
    from calib.calibration import REHEARSAL_WORDS
    from calib.errors import CalibrationFileError

    if rehearsal:
        if not args.allow_rehearsal:
            raise CalibrationFileError(f"{path}: {REHEARSAL_WORDS}; it is not exported for "
                                       "use: pass --allow-rehearsal to export it anyway (the "
                                       "output is marked REHEARSAL)")
        print(f"calib export: warning: {path} is a REHEARSAL (the simulated camera); the "
              "export is marked so", file=sys.stderr)
    if not accepted:
        why = "; ".join(failed) or "no reason recorded"
        if not args.allow_failed:
            raise CalibrationFileError(
                f"{path}: this calibration was NOT accepted ({why}); it is not exported "
                "for use. Fix the cause and calibrate again, or pass "
                "--allow-failed to export it anyway (the output is marked NOT ACCEPTED)")
        print(f"calib export: warning: {path} was NOT accepted ({why}); the export is "
              "marked so", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; returns the exit status."""
    if args.format == "openpnp":
        return _run_openpnp(args)
    for flag in ("machine", "head_camera", "bottom_camera", "nozzle", "nozzle_tip", "frame"):
        if getattr(args, flag) is not None:
            from calib.errors import InvalidInputError

            raise InvalidInputError(f"--{flag.replace('_', '-')} belongs to --format openpnp")

    from calib.calibration import load
    from calib.export import export_text, write_export

    cal = load(args.file, allow_failed=True, allow_rehearsal=True)  # names file and field
    _check_marks(args, cal.path, cal.rehearsal, cal.accepted, cal.failed_checks)
    if args.out:
        path, backup = write_export(args.file, args.format, args.out, allow_failed=True,
                                    allow_rehearsal=True)
        if backup is not None and path is not None:
            print(f"calib export: kept the previous {path.name} as {backup}", file=sys.stderr)
        if path is not None:
            print(f"calib export: wrote {path}", file=sys.stderr)
    else:
        sys.stdout.write(export_text(cal, args.format, allow_failed=True,
                                     allow_rehearsal=True))
    return 0


def _run_openpnp(args: argparse.Namespace) -> int:
    import math
    import os
    import stat
    from pathlib import Path

    from calib.errors import InvalidInputError, MachineFileError
    from calib.openpnp import (
        ExportOptions,
        patch_machine,
        read_calibration,
        read_machine,
        template_machine,
    )
    from calib.output import check_output, write_output

    if not (math.isfinite(args.max_loss_um) and args.max_loss_um >= 0):
        raise InvalidInputError(f"--max-loss-um: expected a number ≥ 0, got {args.max_loss_um}")
    if not math.isfinite(args.z_offset):
        raise InvalidInputError(f"--z-offset: expected a number of mm, got {args.z_offset}")
    cal = read_calibration(args.file)
    _check_marks(args, cal.path, cal.rehearsal, cal.accepted, cal.failed_checks)
    out_name = args.out or "-"
    machine = Path(args.machine) if args.machine else None
    in_place = False
    if machine is not None and out_name not in ("-", "/dev/stdout"):
        try:
            in_place = Path(out_name).exists() and os.path.samefile(out_name, machine)
        except OSError:
            in_place = False
    mx = read_machine(machine) if machine is not None else template_machine()
    reads = [cal.path] + ([machine] if machine is not None and not in_place else [])
    target = check_output(out_name, reads=reads, recordings=[cal.path.parent],
                          example="machine.xml", error=MachineFileError)
    mode = None
    if target.path is not None and target.path.exists():
        st = target.path.stat()
        mode = stat.S_IMODE(st.st_mode)
        if not (mode & 0o222) or not os.access(target.path, os.W_OK):
            raise MachineFileError(
                f"{out_name}: is read-only (mode {mode:04o}): OpenPnP could not save it "
                "either; make it writable (chmod u+w) or give another --out; nothing was "
                "written")
    opts = ExportOptions(head_camera=args.head_camera, bottom_camera=args.bottom_camera,
                         nozzle=args.nozzle, nozzle_tip=args.nozzle_tip, frame=args.frame,
                         max_loss_um=float(args.max_loss_um),
                         replace_advanced_calibration=args.replace_advanced_calibration,
                         heights=not args.no_heights, backlash=not args.no_backlash,
                         z_offset_mm=float(args.z_offset))
    result = patch_machine(mx, cal, opts)
    data = result.data
    marks = (["REHEARSAL (the simulated cameras)"] if cal.rehearsal else []) + (
        ["NOT ACCEPTED (" + "; ".join(cal.failed_checks or ["no reason recorded"]) + ")"]
        if not cal.accepted else [])
    if marks:
        data = (f"<!-- calib export from {cal.path}: " + ", ".join(marks).replace("--", "- -")
                + " -->\n").encode("utf-8") + data
    backup = write_output(target, data, error=MachineFileError)
    if target.path is not None and mode is not None:
        os.chmod(target.path, mode)  # the file keeps its permissions
    report = sys.stdout if target.path is not None else sys.stderr
    where = target.path if target.path is not None else "standard output"
    print(f"calib export: {'patched' if machine is not None else 'wrote'} {where} "
          f"({len(result.changes)} setting{'s' if len(result.changes) != 1 else ''} changed"
          f"{', in place' if in_place else ''}):", file=report)
    for c in result.changes:
        print(f"  {c}", file=report)
    for n in result.notes:
        print(f"  note: {n}", file=report)
    if backup is not None:
        print(f"calib export: the previous file is kept as {backup} (to undo: copy it back)",
              file=report)
    return 0
