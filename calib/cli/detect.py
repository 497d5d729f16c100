"""``calib detect``: detect marks in image files; a table or JSON lines."""

from __future__ import annotations

import argparse
import json
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "detect",
        help="detect AprilTag/ArUco marks in images (sub-pixel centres)",
        description="Detect marks and print their centres u, v in pixels (OpenCV convention: "
        "the centre of the top-left pixel is (0, 0)). With --tag-id, more than one mark of "
        "that id in an image is a warning, and so is a mark whose border edges could not be "
        "refined (its centre is the library's quad, good to about a pixel, and is marked "
        "'not refined'). Exit status 0 when every image has a "
        "detection, 1 when some have none, 2 when some cannot be read.",
    )
    p.add_argument("images", nargs="+", metavar="IMAGE", help="image files")
    p.add_argument("--family", default="tag36h11",
                   help="marker family, either library's spelling (default tag36h11)")
    p.add_argument("--tag-id", type=int, default=None, help="keep only this id")
    p.add_argument("--backend", choices=("opencv", "apriltag"), default="opencv")
    p.add_argument("--refine", choices=("edges", "library"), default="edges",
                   help="corner refinement: border-edge fit (default) or the library's own")
    p.add_argument("--intrinsics", default=None, metavar="FILE",
                   help="OpenCV camera_matrix + distortion_coefficients (YAML/JSON): report "
                   "undistorted pixel coordinates")
    p.add_argument("--json", action="store_true", help="one JSON object per image per line")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from calib.detect import Undistorter, detect, resolve_family
    from calib.errors import ImageReadError

    family = resolve_family(args.family).name
    # fail before any output on a bad family, an id out of its range, or a family the
    # backend does not read: the same checks detect() makes, on a blank image
    detect(np.zeros((8, 8), np.uint8), family=family, backend=args.backend, tag_id=args.tag_id,
           refine=args.refine)
    und = Undistorter.from_file(args.intrinsics) if args.intrinsics else None
    status = 0
    if not args.json:
        print(f"{'image':<32} {'id':>4} {'u [px]':>10} {'v [px]':>10} {'margin':>7} "
              f"{'ham':>3} {'sharp':>6} {'contrast':>8}")
    for path in args.images:
        try:
            dets = detect(path, family=family, backend=args.backend, tag_id=args.tag_id,
                          undistorter=und, refine=args.refine)
        except ImageReadError as exc:
            status = 2
            if args.json:
                print(json.dumps({"image": path, "error": str(exc), "detections": []}))
            else:
                print(f"{path:<32} error: {exc}", file=sys.stderr)
            continue
        if not dets:
            status = max(status, 1)
        warning = None
        if args.tag_id is not None and len(dets) > 1:
            at = ", ".join(f"({d.center[0]:.1f}, {d.center[1]:.1f})" for d in dets)
            warning = (f"{len(dets)} marks with id {args.tag_id} in view (at {at} px): "
                       "ambiguous, a session or recalibrate skips such a frame")
            print(f"calib detect: warning: {path}: {warning}", file=sys.stderr)
        unrefined = unrefined_warning(dets) if args.refine == "edges" else None
        if unrefined:
            print(f"calib detect: warning: {path}: {unrefined}", file=sys.stderr)
            warning = unrefined if warning is None else f"{warning}; {unrefined}"
        if args.json:
            rec = {"image": path, "family": family, "backend": args.backend,
                   "detections": [d.to_dict() for d in dets]}
            if warning:
                rec["warning"] = warning
            print(json.dumps(rec))
            continue
        if not dets:
            print(f"{path:<32} {'-':>4} (no {family} mark)")
        for d in dets:
            print(f"{path:<32} {d.id:>4} {d.center[0]:>10.3f} {d.center[1]:>10.3f} "
                  f"{d.decision_margin:>7.1f} {d.hamming:>3} {d.sharpness:>6.3f} "
                  f"{d.contrast:>8.1f}"
                  + ("" if d.refined or args.refine != "edges" else "  not refined"))
    return status


def unrefined_warning(dets: list) -> str | None:
    """The warning for detections whose border edges could not be refined (None if all were).

    Such a centre is the library's quad (about a pixel off), not a sub-pixel measurement;
    a session, check or recalibrate skips the frame with the reason "not refined".
    """
    bad = [d for d in dets if not d.refined]
    if not bad:
        return None
    ids = ", ".join(str(d.id) for d in bad)
    return (f"{len(bad)} mark(s) (id {ids}) whose border edges could not be refined: the "
            "centre is the library's quad, good to about 1 px, not a sub-pixel measurement "
            "(a session skips such a frame: 'not refined'); check focus, contrast and that "
            "the whole border is in view")
