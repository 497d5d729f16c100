"""``calib session``: run (or resume) a calibration session on a cell."""

from __future__ import annotations

import argparse

from calib.cli.options import add_config_argument, config_path


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``session`` subcommand."""
    p = subparsers.add_parser(
        "session",
        help="run a calibration session (default: the simulated cell)",
        description=(
            "Plan the point pattern, move the stage to each point, capture and detect the "
            "mark, record everything crash-safely into a session folder, fit, and write "
            "calibration.json there. Without a configuration the packaged simulated cell "
            "(configs/sim.toml) is used. Exit status: 0 good, 1 outside the configured "
            "tolerances, 2 error (the recording survives; continue with --resume)."
        ),
    )
    add_config_argument(p, default="the simulated cell configs/sim.toml")
    p.add_argument("--out", metavar="DIR",
                   help="session folder (must not exist or be empty); default "
                        "<output.folder>/<cell>-<UTC timestamp>")
    p.add_argument("--resume", metavar="DIR",
                   help="continue an interrupted session from its next point (uses the "
                        "recorded configuration)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; returns the exit status."""
    from calib.cli.console import make_console
    from calib.config import load_config
    from calib.errors import ConfigError
    from calib.session import run_session

    if args.resume and args.out:
        raise ConfigError("--resume DIR continues that folder; do not pass --out with it")
    path = config_path(args)
    cfg = load_config(path) if path else None
    console = None if args.quiet else make_console(stderr=True)
    result = run_session(cfg, out=args.out, resume=args.resume, quiet=args.quiet,
                         console=console)
    if args.quiet:
        print(result.calibration_path)
    return 1 if result.solution.failed else 0
