"""``calib recalibrate DIR``: re-detect and re-fit a recorded folder offline."""

from __future__ import annotations

import argparse

from calib.cli.options import add_config_argument, config_path


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``recalibrate`` subcommand."""
    from calib.misfit import ASSUMED_REPEATABILITY_MM

    p = subparsers.add_parser(
        "recalibrate",
        help="re-detect and re-fit a recorded folder (images + poses.csv)",
        description=(
            "Re-detect the mark in every image of DIR and re-fit. DIR needs poses.csv with a "
            "header and columns image,x,y (stage mm at capture; optional theta in degrees, "
            "optional point to group frames); a session folder works as is. Frames without "
            "a usable mark are skipped and listed. Settings: the options below, else the "
            "configuration CFG, else DIR/config.toml of a session folder, else the defaults. "
            "Exit status 0 good, 1 outside the configured tolerances (NOT ACCEPTED), 2 error."
        ),
    )
    p.add_argument("folder", metavar="DIR", help="recorded folder")
    add_config_argument(p, default="DIR/config.toml of a session folder, else the defaults")
    p.add_argument("--family", metavar="F", help="marker family (e.g. tag36h11, DICT_4X4_50)")
    p.add_argument("--tag-id", type=int, metavar="N", help="expected marker id")
    p.add_argument("--model", metavar="M",
                   help="auto, rigid, rigid_scale, similarity, anisotropic, affine or "
                        "projective")
    p.add_argument("--out", metavar="FILE",
                   help="also write the calibration there (- for stdout, the summary then "
                        "on stderr; an existing file is kept as FILE-stem.<time>.json; "
                        "never over the recording's own files)")
    p.add_argument("--workers", type=int, metavar="N", help="detection threads")
    p.add_argument("--repeatability-mm", type=float, metavar="MM",
                   help="the stage's positioning repeatability (1σ per axis, mm) the misfit "
                        "check compares the residuals with (default: tolerances."
                        "repeatability_mm, else a healthy stage's "
                        f"{ASSUMED_REPEATABILITY_MM:g} mm is assumed)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object on stdout (the keys of calib fit --json plus "
                        "skipped, warnings, misfit, accepted, failed_checks)")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no summary: print only the calibration file written (with --out); "
                        "a result that is not accepted is still said on stderr")
    p.set_defaults(func=run)


#: The library's words for an argument, and the command line's.
_CLI_WORDS = (("workers: expected", "--workers: expected"),)


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; returns the exit status."""
    from calib.errors import in_words

    with in_words(_CLI_WORDS):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    import json
    import sys

    from calib.calibration import write_calibration
    from calib.config import load_config
    from calib.errors import CalibrationFileError, ConfigError
    from calib.output import check_output
    from calib.recalibrate import recalibrate, recording_inputs
    from calib.recording import finite_json
    from calib.summary import print_summary

    args.config = config_path(args)
    to_stdout = False
    reads: list = []
    if args.out:  # checked before anything is detected: never over an input
        reads = recording_inputs(args.folder, args.config)
        to_stdout = check_output(args.out, reads=reads, recordings=[args.folder],
                                 example="calibration.json",
                                 error=CalibrationFileError).is_stdout
        if to_stdout and args.json:
            raise ConfigError("--json and --out - both write to standard output: give --out "
                              "a file name, or drop one of them")
    cfg = load_config(args.config) if args.config else None
    res = recalibrate(args.folder, cfg, family=args.family, tag_id=args.tag_id,
                      model=args.model, workers=args.workers,
                      repeatability_mm=args.repeatability_mm)
    backup = None
    if args.out:
        backup = write_calibration(args.out, res.solution.data, reads=reads,
                                   recordings=[args.folder])
    status = 1 if res.solution.failed else 0  # 1: outside the configured tolerances
    if args.json or args.quiet:
        if args.json:
            print(json.dumps(finite_json(res.to_json()), allow_nan=False))
        elif args.out and not to_stdout:
            print(args.out)
        if backup is not None:
            print(f"calib recalibrate: previous {args.out} kept as {backup}", file=sys.stderr)
        if status:
            why = "; ".join(res.solution.data.get("failed_checks") or [])
            print(f"calib recalibrate: NOT ACCEPTED: {why}", file=sys.stderr)
        return status
    from calib.cli.console import make_console

    console = make_console(stderr=to_stdout)  # the calibration itself is on stdout
    print_summary(console, res.solution, "standard output" if to_stdout else args.out, backup)
    return status
