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
            "as scalars) or toml (tomllib-readable). Written to --out, or stdout without it."
        ),
    )
    p.add_argument("file", metavar="FILE", help="calibration.json (or its session folder)")
    p.add_argument("--format", required=True, choices=("json", "yaml-opencv", "toml"),
                   help="output format")
    p.add_argument("--out", metavar="PATH", help="output file (default: stdout)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; returns the exit status."""
    import sys

    from calib.export import export_file, export_text

    if args.out:
        path = export_file(args.file, args.format, args.out)
        print(f"calib export: wrote {path}", file=sys.stderr)
    else:
        sys.stdout.write(export_text(args.file, args.format))
    return 0
