"""``calib cell``: calibrate a whole pick-and-place cell (head camera, nozzle, bottom camera)."""

from __future__ import annotations

import argparse

from calib.cli.options import add_config_argument, config_path


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``cell`` subcommand."""
    p = subparsers.add_parser(
        "cell",
        help="calibrate a pick-and-place cell: head camera, nozzle, θ axis, bottom camera",
        description=(
            "Run every step of the cell calibration (the slide on the bed under the head "
            "camera, picked, carried over the bottom camera, turned, put back, the bare "
            "tip) in one crash-safe recording and write cell_calibration.json with every "
            "link, its 1σ and covariance, the frame graph and the loop closures. Without a "
            "configuration the simulated cell configs/pnp_sim.toml is used. Exit status: 0 "
            "accepted, 1 a check failed, 2 error (the recording survives; --resume)."
        ),
    )
    add_config_argument(p, default="the simulated cell configs/pnp_sim.toml")
    p.add_argument("--out", metavar="DIR", help="recording folder (new or empty); default "
                   "<output.folder>/<cell>-<UTC timestamp>")
    p.add_argument("--resume", metavar="DIR", help="continue an interrupted run at the "
                   "failed point (uses the recorded configuration)")
    p.add_argument("--dry-run", action="store_true", help="print every move and actuator "
                   "command the run would send, in order, each checked against the limits "
                   "and the Safe Z rule, without opening the port; exit 2 naming the first "
                   "violation")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; returns the exit status."""
    from calib.errors import ConfigError
    from calib.pnp.config import load_pnp_config
    from calib.pnp.procedure import run_cell

    if args.resume and args.out:
        raise ConfigError("--resume DIR continues that folder; do not pass --out with it")
    path = config_path(args)
    cfg = load_pnp_config(path) if path else None
    if args.dry_run:
        from calib.pnp.config import default_pnp_config_path
        from calib.pnp.dryrun import dry_run, print_dry_run

        if args.resume:
            raise ConfigError("--dry-run walks a new run; it does not take --resume")
        print_dry_run(dry_run(cfg or load_pnp_config(default_pnp_config_path())))
        return 0
    result = run_cell(cfg, out=args.out, resume=args.resume, quiet=args.quiet)
    if args.quiet:
        print(result.calibration_path)
    return 0 if result.data["accepted"] else 1
