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
            "as scalars) or toml (tomllib-readable). Written to --out, or stdout without it; an "
            "existing, different --out file is kept as NAME.<its time>.EXT first."
        ),
    )
    p.add_argument("file", metavar="FILE", help="calibration.json (or its session folder)")
    p.add_argument("--format", required=True, choices=("json", "yaml-opencv", "toml"),
                   help="output format")
    p.add_argument("--out", metavar="PATH",
                   help="output file (default: stdout); an existing one is kept as a backup")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; returns the exit status."""
    import sys

    from calib.export import export_text, write_export

    if args.out:
        path, backup = write_export(args.file, args.format, args.out)
        if backup is not None:
            print(f"calib export: kept the previous {path.name} as {backup}", file=sys.stderr)
        print(f"calib export: wrote {path}", file=sys.stderr)
    else:
        sys.stdout.write(export_text(args.file, args.format))
    return 0
