"""``calib report DIR``: the self-contained HTML report of a calibration."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``report`` subcommand."""
    p = subparsers.add_parser(
        "report",
        help="write the HTML report of a session folder or calibration.json",
        description=(
            "Write one self-contained HTML file (plots embedded as PNG, no network needed): "
            "residual quiver plot and histogram, predicted 1σ error map, parameters with 1σ, "
            "model comparison, mirror and mount mode, rotation centre, thumbnails of the worst "
            "points with the detection drawn, drift history (calib check), the point table."
        ),
    )
    p.add_argument("source", metavar="DIR", help="session folder, or a calibration.json")
    p.add_argument("--out", metavar="FILE",
                   help="output file (default: report.html beside the calibration; - for "
                        "stdout); an existing one is kept as FILE-stem.<time>.html, never "
                        "over the calibration or the recording's own files")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; returns the exit status."""
    from pathlib import Path

    from calib.report import write_report

    src = Path(args.source)
    if (src / "cell_calibration.json").is_file() or src.name.startswith("cell_calibration"):
        from calib.report.cell import write_cell_report  # a `calib cell` folder

        path = write_cell_report(src, args.out)
    else:
        path = write_report(args.source, args.out)
    if path is not None:  # (None: the report itself went to standard output)
        print(path)
    return 0
