"""``calib check CALIBRATION [CFG]``: is a stored calibration still good?"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``check`` subcommand."""
    p = subparsers.add_parser(
        "check",
        help="drift check: revisit a few points and compare with a stored calibration",
        description=(
            "Visit 1..N stage positions spread over the field of view, measure the mark "
            "(move, settle, capture, detect, as in a session), compare with where the stored "
            "calibration predicts it, and print the drift in µm per point and overall. Exit "
            "status 0 when every point is within tolerances.drift_mm, 1 when one exceeds it "
            "(or the mark is not found), 2 on errors. The result is appended to "
            "drift_history.jsonl beside the calibration (plotted by calib report)."
        ),
    )
    p.add_argument("files", nargs="*", metavar="FILE",
                   help="the calibration (calibration.json or its session folder) and, "
                        "optionally, the cell configuration (a .toml file), in either order")
    p.add_argument("--config", metavar="CFG",
                   help="cell configuration (default: the one the calibration was made with, "
                        "else config.toml beside it, else the simulated cell)")
    p.add_argument("--calibration", metavar="FILE",
                   help="the calibration, as an option")
    p.add_argument("--points", type=int, default=3, metavar="N",
                   help="number of positions to visit (default 3)")
    p.add_argument("--frames", type=int, default=None, metavar="K",
                   help="frames averaged per position (default pattern.frames_per_point)")
    p.add_argument("--tolerance-um", type=float, default=None, metavar="UM",
                   help="override tolerances.drift_mm (µm)")
    p.add_argument("--no-history", action="store_true",
                   help="do not append the result to the history file")
    p.add_argument("--json", action="store_true", help="print the history entry as JSON")
    p.add_argument("--allow-rehearsal", action="store_true",
                   help="also check a REHEARSAL calibration (a real stage with the simulated "
                        "camera), as a rehearsal of the check")
    p.set_defaults(func=run)


def _positional_files(args: argparse.Namespace) -> None:
    """Sort the positional FILEs into ``args.calibration`` and ``args.config``: a ``.toml``
    file is the configuration, anything else the calibration (a file or its folder)."""
    from pathlib import Path

    from calib.errors import ConfigError

    for f in args.files:
        key = "config" if Path(f).suffix == ".toml" else "calibration"
        given = getattr(args, key)
        if given is not None and Path(given) != Path(f):
            raise ConfigError(f"two {key}s given ({given} and {f}): give one")
        setattr(args, key, f)
    if args.calibration is None:
        raise ConfigError("which calibration? give its calibration.json or session folder: "
                          "`calib check runs/<session>`")


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; returns the exit status."""
    import json

    from rich.markup import escape
    from rich.table import Table

    from calib.calibration import REHEARSAL_WORDS, load
    from calib.cli.console import make_console
    from calib.drift import HISTORY_SCHEMA, HISTORY_VERSION, resolve_check_config, run_check
    from calib.errors import CalibrationFileError, InvalidInputError, RecordingError

    _positional_files(args)
    if args.points < 1:
        raise InvalidInputError(f"--points: expected at least 1, got {args.points}")
    if args.frames is not None and args.frames < 1:
        raise InvalidInputError(f"--frames: expected at least 1, got {args.frames}")
    if args.tolerance_um is not None and not args.tolerance_um > 0:
        raise InvalidInputError(f"--tolerance-um: expected a value > 0, got {args.tolerance_um}")
    cal = load(args.calibration, allow_failed=True, allow_rehearsal=True)
    if cal.rehearsal and not args.allow_rehearsal:
        raise CalibrationFileError(f"{cal.path}: {REHEARSAL_WORDS}; there is no camera "
                                   "calibration to check: pass --allow-rehearsal to rehearse "
                                   "the check")
    if not cal.accepted:
        why = "; ".join(cal.failed_checks) or "no reason recorded"
        raise CalibrationFileError(
            f"{cal.path}: this calibration was NOT accepted ({why}), so there is nothing "
            f"to check against; fix the cause and run `calib session` again (`calib report "
            f"{cal.path.parent}` shows the details)")
    cfg = resolve_check_config(cal, args.config)
    tol = None if args.tolerance_um is None else args.tolerance_um / 1000.0
    console = make_console(stderr=args.json)
    console.print(f"[bold]calib check[/] {escape(str(cal.path))} (created {cal.created}) on "
                  f"cell [cyan]{escape(cfg.cell.name)}[/] ({escape(str(cfg.path))})")
    if cfg.sha256 != (cal.data.get("cell") or {}).get("config_sha256"):
        console.print("[yellow]note:[/] the configuration differs from the one the "
                      "calibration was made with")

    def progress(p: dict) -> None:
        s = p["stage"]
        if p.get("pixel") is None:
            console.print(f"  point {p['index'] + 1}: stage ({s[0]:.3f}, {s[1]:.3f}) mm: "
                          f"[red]no mark[/] ({escape(p['reason'][:120])})")
        else:
            d = p["drift_mm"] * 1000
            console.print(f"  point {p['index'] + 1}: stage ({s[0]:.3f}, {s[1]:.3f}) mm: "
                          f"drift {float((d ** 2).sum()) ** 0.5:.2f} µm")

    out = run_check(cal, cfg, n_points=args.points, frames=args.frames,
                    history=not args.no_history, tolerance_mm=tol, on_point=progress)
    e = out.entry
    if e["n_points"] < args.points:
        console.print(f"[yellow]note:[/] --points {args.points} asked, but only "
                      f"{e['n_points']} distinct position(s) are available (the "
                      "calibration's grid points, or a 3×3 grid without them)")
    tab = Table(box=None, header_style="bold")
    for col in ("point", "stage x [mm]", "stage y [mm]", "u [px]", "v [px]", "dx [µm]",
                "dy [µm]", "|d| [µm]", "1σ cal [µm]"):
        tab.add_column(escape(col), justify="right")  # "[mm]" is not a style
    for j, p in enumerate(e["points"], start=1):
        sig = p["sigma_mm"]
        tab.add_row(str(j), f"{p['stage'][0]:.3f}", f"{p['stage'][1]:.3f}",
                    f"{p['pixel'][0]:.2f}", f"{p['pixel'][1]:.2f}",
                    f"{p['drift_mm'][0] * 1000:+.2f}", f"{p['drift_mm'][1] * 1000:+.2f}",
                    f"{p['drift_norm_mm'] * 1000:.2f}",
                    "—" if sig is None else f"{sig * 1000:.2f}")
    console.print(tab)
    tol_um = e["tolerance_mm"] * 1000
    if out.result is not None:
        r = out.result
        console.print(f"drift: max {r.max_mm * 1000:.2f} µm, rms {r.rms_mm * 1000:.2f} µm, "
                      f"common offset ({r.mean_mm[0] * 1000:+.2f}, {r.mean_mm[1] * 1000:+.2f}) "
                      f"µm; tolerance {tol_um:g} µm")
    if out.missing:
        console.print(f"[red]{len(out.missing)} position(s) without a usable mark[/]")
    if out.history_file is not None:
        console.print(f"appended to [cyan]{escape(str(out.history_file))}[/]")
    if out.passed:
        console.print("[bold green]OK[/]: the calibration holds")
    else:
        console.print(f"[bold red]DRIFT[/]: exceeds the tolerance of {tol_um:g} µm"
                      if out.result is not None and not out.result.passed
                      else "[bold red]FAILED[/]: not every position could be measured")
    if args.json:
        # the history line itself: schema and version first, like drift_history.jsonl
        print(json.dumps({"schema": HISTORY_SCHEMA, "schema_version": HISTORY_VERSION, **e},
                         allow_nan=False))
    if out.history_error is not None:  # the verdict above stands; the record is missing
        raise RecordingError(f"{out.history_error} (the verdict above was not recorded)")
    return 0 if out.passed else 1
