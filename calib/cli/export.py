"""``calib export FILE --format json|yaml-opencv|toml``: a calibration for other tools."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``export`` subcommand."""
    p = subparsers.add_parser(
        "export",
        help="export a calibration as normalised JSON, OpenCV FileStorage YAML or TOML",
        description=(
            "Export calibration.json: json (normalised: sorted keys, NaN as null), yaml-opencv "
            "(cv2.FileStorage: the 3×3 matrix and its inverse as CV_64F matrices, parameters "
            "as scalars) or toml (tomllib-readable). Written to --out, or stdout without it (or "
            "with --out -); an existing, different --out file is kept as NAME.<its time>.EXT "
            "first; a device, a named pipe or a folder is refused, never replaced. A "
            "calibration that was NOT ACCEPTED (failed its acceptance checks) is refused "
            "unless --allow-failed, a REHEARSAL (real stage, simulated camera) unless "
            "--allow-rehearsal; either marks the output."
        ),
    )
    p.add_argument("file", metavar="FILE", help="calibration.json (or its session folder)")
    p.add_argument("--format", required=True, choices=("json", "yaml-opencv", "toml"),
                   help="output format")
    p.add_argument("--out", metavar="PATH",
                   help="output file (default, or -: stdout); an existing one is kept as a backup")
    p.add_argument("--allow-failed", action="store_true",
                   help="also export a calibration that was NOT ACCEPTED (failed its "
                        "acceptance checks); the output is marked so")
    p.add_argument("--allow-rehearsal", action="store_true",
                   help="also export a REHEARSAL (a real stage with the simulated camera); "
                        "the output is marked so")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; returns the exit status."""
    import sys

    from calib.calibration import REHEARSAL_WORDS, load
    from calib.errors import CalibrationFileError
    from calib.export import export_text, write_export

    cal = load(args.file, allow_failed=True, allow_rehearsal=True)  # names file and field
    if cal.rehearsal:
        if not args.allow_rehearsal:
            raise CalibrationFileError(f"{cal.path}: {REHEARSAL_WORDS}; it is not exported for "
                                       "use: pass --allow-rehearsal to export it anyway (the "
                                       "output is marked REHEARSAL)")
        print(f"calib export: warning: {cal.path} is a REHEARSAL (the simulated camera); the "
              "export is marked so", file=sys.stderr)
    if not cal.accepted:
        why = "; ".join(cal.failed_checks) or "no reason recorded"
        if not args.allow_failed:
            raise CalibrationFileError(
                f"{cal.path}: this calibration was NOT accepted ({why}); it is not exported "
                "for use. Fix the cause and run `calib session` again, or pass "
                "--allow-failed to export it anyway (the output is marked NOT ACCEPTED)")
        print(f"calib export: warning: {cal.path} was NOT accepted ({why}); the export is "
              "marked so", file=sys.stderr)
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
