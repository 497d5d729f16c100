"""``calib heights``: one camera model from calibrations made at two or more heights."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``heights`` subcommand."""
    p = subparsers.add_parser(
        "heights",
        help="fit a camera model that knows heights from calibrations at two or more heights",
        description=(
            "Fit one pinhole camera (focal length, principal point, pose over the stage) to "
            "calibrations of the same camera made at two or more heights (the mark on the "
            "bed and on a spacer; for a fixed camera looking up, the stage carrying the mark "
            "at two Z) and write the first calibration with a height_model: "
            "pixel_to_stage(uv, z=...) then maps at any height, with its 1σ there."
        ),
    )
    p.add_argument("sources", metavar="CAL", nargs="+",
                   help="calibration.json files or session folders, one per height; the "
                        "first one's 2D map and frame are kept")
    p.add_argument("--z", metavar="MM", type=float, nargs="+", default=None,
                   help="the mark's height in each, mm, in the same order; absent = the "
                        "heights the calibrations recorded (mark.height_mm of the session's "
                        "configuration)")
    frame = p.add_mutually_exclusive_group()
    frame.add_argument("--same-frame", dest="same_frame", action="store_const", const=True,
                       help="the target positions share one frame (the stage carried the "
                            "mark between heights): the tilt is measured. Default for "
                            "fixed_camera")
    frame.add_argument("--placed-anew", dest="same_frame", action="store_const", const=False,
                       help="the mark was placed anew at each height (its xy there unknown, "
                            "fitted): default for camera_on_stage")
    p.add_argument("--out", metavar="FILE", required=True,
                   help="the calibration.json to write (an existing one is kept as "
                        "FILE-stem.<time>.json)")
    p.add_argument("--json", action="store_true", help="print the model's summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the subcommand; returns the exit status."""
    import json

    from calib.calibration import Calibration, load, write_calibration
    from calib.errors import InvalidInputError

    if args.z is not None and len(args.sources) != len(args.z):
        raise InvalidInputError(f"--z: {len(args.z)} heights for {len(args.sources)} "
                                "calibrations (one height per calibration)")
    cals = [load(s) for s in args.sources]
    from calib.height import add_height_model

    heights = _heights(cals, args.z)
    data = add_height_model(cals[0], cals[1:], heights, same_frame=args.same_frame, key="--z")
    kept = write_calibration(args.out, data, reads=[c.path for c in cals if c.path])
    hm = Calibration(data).height_model
    assert hm is not None
    s = hm.summary()
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        print(f"height model: measured at {', '.join(f'{h:g}' for h in hm.heights)} mm; "
              f"focal length {s['focal_px']:.1f} px, working distance "
              f"{s['working_distance_mm']:.2f} mm, tilt {s['tilt_x_deg']:+.3f}° about X, "
              f"{s['tilt_y_deg']:+.3f}° about Y; rms {s['rms_px']:.3f} px")
        print(f"wrote {args.out}" + (f" (the previous one kept as {kept})" if kept else ""))
    return 0


def _recorded_height(cal: object) -> float | None:
    """The mark's height a calibration recorded (``mark.height_mm``; None before it)."""
    h = (cal.data.get("mark") or {}).get("height_mm")  # type: ignore[attr-defined]
    return None if h is None else float(h)


def _heights(cals: list, given: list[float] | None) -> list[float]:
    """``--z``, or the heights the calibrations recorded; a given height that contradicts a
    recorded one is named on stderr (the given one is used)."""
    import sys

    from calib.errors import InvalidInputError

    recorded = [_recorded_height(c) for c in cals]
    if given is None:
        if all(h is None for h in recorded):
            raise InvalidInputError(
                "--z: give the mark's height in each calibration (mm): none of them records "
                "one (set mark.height_mm in the session's configuration, e.g. the spacer's "
                "thickness, and it is recorded)")
        return [0.0 if h is None else h for h in recorded]
    for c, z, h in zip(cals, given, recorded, strict=True):
        if h is not None and abs(h - z) > 1e-6:
            print(f"calib heights: warning: --z {z:g} mm for {c.path or 'a calibration'}, "
                  f"which records mark.height_mm = {h:g} mm: using {z:g}", file=sys.stderr)
    return list(given)
