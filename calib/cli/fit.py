"""``calib fit PAIRS.csv``: fit stage_T_pixel from point pairs and report it."""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

_MODELS = ("rigid", "rigid_scale", "similarity", "anisotropic", "affine", "projective",
           "lens_similarity", "lens", "lens_similarity_k3", "lens_k3", "auto")


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``fit`` subcommand."""
    p = subparsers.add_parser(
        "fit",
        help="fit stage_T_pixel from a CSV of point pairs (u,v,x,y)",
        description=(
            "Fit the transform stage_T_pixel from PAIRS.csv (header and columns u,v,x,y: "
            "pixel coordinates and the matching stage coordinates in mm). Prints the "
            "parameters with 1-sigma, the residuals, rejected pairs and a model "
            "recommendation; --json prints one JSON object instead."
        ),
    )
    p.add_argument("pairs", metavar="PAIRS.csv", help="CSV file with columns u,v,x,y")
    p.add_argument(
        "--model",
        choices=_MODELS,
        default="auto",
        help="transform model; 'auto' (default) fits several and keeps the recommended one",
    )
    p.add_argument(
        "--scale",
        type=float,
        metavar="LAMBDA",
        help="known scale in mm/px: fits rigid_scale (rigid with this scale)",
    )
    p.add_argument(
        "--mirror",
        choices=("auto", "yes", "no"),
        default="auto",
        help="handedness: auto (default) fits both and keeps the better one",
    )
    p.add_argument(
        "--ransac",
        type=float,
        metavar="THRESHOLD",
        help="reject pairs farther than THRESHOLD mm from the best RANSAC (MSAC) fit",
    )
    p.add_argument(
        "--image-size",
        type=int,
        nargs=2,
        metavar=("W", "H"),
        help="image width and height in px: needed by the lens models (nominal focal length "
        "max(W, H), principal point at the centre); with it, auto also compares them",
    )
    p.add_argument(
        "--principal-point",
        type=float,
        nargs=2,
        metavar=("CX", "CY"),
        help="lens models: principal point in px (default: the image centre)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


_SUSPECT_K = 5.0


def _suspects(result: Any) -> tuple[Any, float]:
    """Inlier pairs whose leave-one-out error is far beyond the robust residual scale.

    Returns their indices and a RANSAC threshold to suggest. For 2-D Gaussian
    residuals the median residual length is σ·sqrt(2 ln 2) (Rayleigh).
    """
    import numpy as np

    norms = result.residual_norms[result.inliers]
    if norms.size < 6:
        return np.zeros(0, dtype=int), math.nan
    sigma = float(np.median(norms)) / math.sqrt(2.0 * math.log(2.0))
    limit = _SUSPECT_K * sigma
    with np.errstate(invalid="ignore"):
        bad = np.flatnonzero(result.inliers & (result.loo_errors > limit))
    return bad, 3.0 * sigma * math.sqrt(2.0)


def _without_repeats(uv: Any, xy: Any, lines: Any) -> tuple[Any, Any, Any, list[str]]:
    """The pairs with rows that repeat an earlier row exactly (u, v, x, y all equal: a file
    pasted twice) dropped, and the warning that says so: a pair counted twice would
    weigh double and make the fit's 1σ √2 too small."""
    import numpy as np

    _, first = np.unique(np.column_stack([uv, xy]), axis=0, return_index=True)
    keep = np.sort(first)
    if keep.size == len(lines):
        return uv, xy, lines, []
    rep = np.setdiff1d(np.arange(len(lines)), keep)
    shown = ", ".join(map(str, lines[rep][:10].tolist())) + (" ..." if rep.size > 10 else "")
    return uv[keep], xy[keep], lines[keep], [
        f"{rep.size} row(s) repeat an earlier row exactly (CSV line(s) {shown}): each pair is "
        "used once (counted twice it would make the 1σ √2 too small)"]


#: The library's words for an option, and the command line's.
_CLI_WORDS = (
    ("pass mirror=True or False", "pass --mirror yes or --mirror no"),
    ("pass mirror explicitly", "pass --mirror yes or --mirror no"),
    ("mirror='auto'", "--mirror auto"),
    ("ransac=", "--ransac "),
    ("ransac threshold must", "--ransac must"),
    ("scale must be a positive finite", "--scale must be a positive finite"),
    ("image size must", "--image-size must"),
)


def cli_words(text: str) -> str:
    """A library message in the words of ``calib fit``'s options."""
    from calib.errors import reword

    return reword(text, _CLI_WORDS)


def run(args: argparse.Namespace) -> int:
    """Run ``calib fit``; returns the exit code."""
    from calib.errors import in_words

    with in_words(_CLI_WORDS):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from calib.errors import CalibError, InvalidInputError
    from calib.fit import compare_models, fit, read_pairs_csv
    from calib.fit.api import check_magnitudes

    uv, xy, lines = read_pairs_csv(args.pairs, return_lines=True)
    for side, pts in (("source", uv), ("target", xy)):
        check_magnitudes(pts, side, [f"{args.pairs} line {ln}" for ln in lines])
    uv, xy, lines, warnings = _without_repeats(uv, xy, lines)
    mirror = {"auto": "auto", "yes": True, "no": False}[args.mirror]
    model = args.model
    if args.scale is not None:
        if model in ("auto", "rigid"):
            model = "rigid_scale"
        elif model != "rigid_scale":
            raise InvalidInputError(
                f"--scale fixes the scale, which model {model!r} fits; use --model "
                "rigid_scale (or leave --model out)"
            )
    common: dict[str, Any] = {"mirror": mirror, "ransac": args.ransac, "unit": "mm"}
    size = tuple(args.image_size) if args.image_size else None
    pp = tuple(args.principal_point) if args.principal_point else None
    if pp is not None and size is None:
        raise InvalidInputError("--principal-point needs --image-size W H as well")
    lens_spec = None
    if model.startswith("lens"):
        if size is None:
            raise InvalidInputError(
                f"--model {model} needs --image-size W H (the camera's image size: it fixes "
                "the nominal focal length and the principal point; --principal-point CX CY "
                "overrides the centre)"
            )
        from calib.fit import get_model
        from calib.fit.models.lens import lens_model

        named = get_model(model)
        lens_spec = lens_model(size, principal_point=pp,  # type: ignore[arg-type]
                               base=named.base, order=named.order)  # type: ignore[attr-defined]

    comparison = None
    comparison_error = None
    try:
        models = None
        if size is not None:
            from calib.fit import default_models
            from calib.fit.models.lens import lens_candidates

            models = [*default_models(uv.shape[0], False, args.scale),
                      *lens_candidates(size, principal_point=pp)]  # type: ignore[arg-type]
        comparison = compare_models(uv, xy, models, scale=args.scale, same_units=False,
                                    **common)
    except CalibError as exc:
        comparison_error = str(exc)
    if model == "auto":
        if comparison is None:
            raise InvalidInputError(f"{args.pairs}: cannot choose a model: {comparison_error}")
        model = comparison.recommended
        result = comparison.results[model]
    else:
        result = fit(uv, xy, lens_spec or model, scale=args.scale, **common)

    suspects, hint = _suspects(result)
    if args.json:
        out = result.to_dict()
        out["file"] = str(args.pairs)
        out["rejected_lines"] = lines[result.rejected].tolist()
        out["suspects"] = suspects.tolist()
        from calib.fit.models.lens import lens_parts

        parts = lens_parts(result)
        if parts is not None:  # raw pixel -> lens.undistort -> matrix (of undistorted pixels)
            out["matrix"] = parts[1].tolist()
            out["lens"] = parts[0].to_dict()
        out["warnings"] = warnings
        if comparison is not None:
            out["recommendation"] = {"model": comparison.recommended, "reason": comparison.reason}
            out["comparison"] = comparison.rows
        from calib.recording import finite_json

        print(json.dumps(finite_json(out), allow_nan=False))
        return 0

    print(f"{args.pairs}: {result.n_points} pairs")
    for w in warnings:
        print(f"  warning: {w}")
    print(cli_words(result.summary(target_unit="mm", source_unit="px")))
    if result.n_rejected:
        print(f"  rejected pairs are on CSV line(s) {lines[result.rejected].tolist()}")
    if suspects.size:
        print(
            f"  suspect pairs (leave-one-out error > {_SUSPECT_K:g}x the robust residual "
            f"scale): CSV line(s) {lines[suspects].tolist()}; try --ransac {hint:.2g} (mm)"
        )
    if comparison is not None:
        print()
        print(comparison.table(unit="mm"))
        print(f"recommended: {comparison.reason}")
        for name, why in comparison.skipped.items():
            print(f"not compared: {name}: {cli_words(str(why))}")
    else:
        print(f"model comparison unavailable: {cli_words(str(comparison_error))}")
    return 0
