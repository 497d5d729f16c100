"""``calib target``: write a printable mark at an exact size."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "target",
        help="write a printable target (PNG, PDF or SVG) with one mark",
        description="Write one mark at an exact physical size, with its family, id, size "
        "and a scale bar printed beside it. Print at 100 % scale and check the bar.",
    )
    p.add_argument("--family", default="tag36h11", help="marker family (default tag36h11)")
    p.add_argument("--id", dest="tag_id", type=int, default=0, help="marker id (default 0)")
    p.add_argument("--size-mm", type=float, default=10.0,
                   help="side of the black square in mm (default 10)")
    p.add_argument("--dpi", type=int, default=600, help="PNG resolution (default 600)")
    p.add_argument("--out", required=True,
                   help="output file: .png, .pdf or .svg (- for stdout, with --format); an "
                        "existing one is kept as NAME.<time>.EXT")
    p.add_argument("--format", choices=("png", "pdf", "svg"),
                   help="file format (default: from the --out suffix)")
    p.set_defaults(func=run)


#: The library's words for an argument, and the command line's.
_CLI_WORDS = (("size_mm must", "--size-mm must"), ("dpi must", "--dpi must"))


def run(args: argparse.Namespace) -> int:
    import sys

    from calib.errors import in_words
    from calib.target import write_target

    with in_words(_CLI_WORDS):
        path = write_target(args.out, family=args.family, tag_id=args.tag_id,
                            size_mm=args.size_mm, dpi=args.dpi, format=args.format)
    what = f"({args.family} id {args.tag_id}, {args.size_mm:g} mm, {args.dpi} dpi)"
    if path is None:  # the target itself is on standard output
        print(f"calib target: wrote standard output {what}", file=sys.stderr)
    else:
        print(f"wrote {path} {what}")
    return 0
