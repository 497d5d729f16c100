"""Exports of ``calibration.json`` for other tools: JSON, OpenCV FileStorage YAML, TOML.

``json``
    The whole calibration, normalised: keys sorted, two-space indent, NaN as
    null, UTF-8. Loads back with :func:`calib.load`.
``yaml-opencv``
    An OpenCV FileStorage file written by :class:`cv2.FileStorage` itself (with
    the header the installed OpenCV writes), so
    ``cv2.FileStorage(path, cv2.FILE_STORAGE_READ)`` reads it in C++ and Python:
    ``<frame>_T_pixel`` and its inverse as 3×3 ``CV_64F`` matrices,
    ``<frame>_T_pixel_2x3`` (the affine part, for ``cv2.transform``; absent for a
    projective model), the parameters and their 1σ as scalars, residuals, the
    rotation centre when measured, identification strings, and ``accepted`` (1 or
    0) with ``failed_checks`` (a sequence of strings, only when not accepted): an
    export of a calibration that failed its acceptance checks says so. With a lens
    model also ``camera_matrix`` (3×3) and ``distortion_coefficients`` (1×5, k1 k2 p1
    p2 k3, or 1×8 with k4 k5 k6 for a rational lens: OpenCV's names and layout, as
    ``cv2.calibrateCamera`` writes them), and the
    plane matrix is ``<frame>_T_undistorted``: ``cv2.undistortPoints(uv, K, D, P=K,
    criteria=(COUNT + EPS, 50, 1e-12))`` followed by that matrix is ``pixel_to_stage``
    (OpenCV's default criteria stop after 5 iterations, ~0.01 px short at the corners of
    a strong lens).
``toml``
    The same content as the YAML for configuration-minded users, readable by
    :mod:`tomllib`: top-level identification, ``[transform]`` with the matrix as an
    array of rows, ``[params]``, ``[sigma]``, ``[residuals]``, ``[rotation_centre]``.

Units everywhere: mm, px, degrees (``theta_deg``), mm/px (``scale``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from calib.calibration import REHEARSAL_WORDS, Calibration, load
from calib.errors import CalibrationFileError, InvalidInputError
from calib.recording import finite_json

__all__ = ["FORMATS", "export_text", "export_file", "write_export", "summary_dict",
           "to_toml"]

FORMATS = ("json", "yaml-opencv", "toml")
SUFFIX = {"json": ".json", "yaml-opencv": ".yml", "toml": ".toml"}


def _num(v: Any) -> float | None:
    if v is None or isinstance(v, bool):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def summary_dict(cal: Calibration) -> dict[str, Any]:
    """The content shared by the YAML and TOML exports (plain Python types).

    Returns
    -------
    dict
        ``schema``, ``schema_version``, ``created``, ``accepted``, ``failed_checks``
        (why it was not accepted; empty when it was), ``rehearsal``, ``cell``, ``camera_id``,
        ``image_size``, ``mount_mode``, ``fixed_mark_xy``, ``model``, ``mirrored``,
        ``transform`` (``name``, ``target``, ``source``, ``matrix``, ``inverse``),
        ``params``, ``sigma``, ``residuals``, ``rotation_centre`` (or None) and ``lens``
        (None, or ``camera_matrix`` 3×3 and ``distortion_coefficients`` [k1, k2, p1, p2, k3],
        and k4, k5, k6 for a rational lens).
    """
    d = cal.data
    t = cal.transform
    name = f"{t.target}_T_{t.source}"
    params = {k: p.value for k, p in cal.params.items() if math.isfinite(p.value)}
    sigma = {k: p.sigma for k, p in cal.params.items() if math.isfinite(p.sigma)}
    res = {k: _num(v) if not isinstance(v, int) else v
           for k, v in (d.get("residuals") or {}).items()}
    res = {k: v for k, v in res.items() if v is not None}
    rc = cal.rotation_centre
    rcd = None if rc is None else {
        "pixel": rc.pixel.tolist(), "pixel_sigma": rc.pixel_sigma.tolist(),
        "stage": rc.stage.tolist(), "stage_sigma": rc.stage_sigma.tolist(),
        "measured_at": rc.measured_at.tolist(), "radius_px": rc.radius_px,
        "arc_deg": rc.arc_deg,
    }
    cam = d.get("camera") or {}
    return {
        "schema": d["schema"], "schema_version": int(d["schema_version"]),
        "created": str(d["created"]),
        "accepted": cal.accepted, "failed_checks": [str(w) for w in cal.failed_checks],
        "rehearsal": cal.rehearsal,
        "cell": str((d.get("cell") or {}).get("name") or ""),
        "camera_id": str(cam.get("id") or ""),
        "image_size": list(cal.image_size) if cal.image_size else None,
        "mount_mode": cal.mount_mode,
        "fixed_mark_xy": [float(v) for v in cal.fixed_mark_xy],
        "model": cal.model, "mirrored": cal.mirrored,
        "transform": {"name": name, "target": t.target, "source": t.source,
                      "matrix": np.asarray(t.matrix, float).tolist(),
                      "inverse": np.asarray(t.inverse().matrix, float).tolist()},
        "params": params, "sigma": sigma, "residuals": res, "rotation_centre": rcd,
        "lens": None if cal.lens is None else {
            "camera_matrix": cal.lens.camera_matrix.tolist(),
            "distortion_coefficients": cal.lens.dist_coeffs.tolist(),
        },
    }


# ------------------------------------------------------------------ JSON



def to_json(cal: Calibration) -> str:
    """Normalised JSON of the whole calibration."""
    return json.dumps(finite_json(cal.data), indent=2, sort_keys=True, ensure_ascii=False,
                      allow_nan=False) + "\n"


# ------------------------------------------------------------------ OpenCV YAML
def to_opencv_yaml(cal: Calibration) -> str:
    """OpenCV FileStorage YAML, written by :class:`cv2.FileStorage` in memory."""
    import cv2

    s = summary_dict(cal)
    fs = cv2.FileStorage("calibration.yml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY
                         | cv2.FILE_STORAGE_FORMAT_YAML)
    tr = s["transform"]
    name = tr["name"]
    inv = f"{tr['source']}_T_{tr['target']}"
    if s["rehearsal"]:
        fs.writeComment("REHEARSAL: the real stage with the simulated camera; not for use")
    if not s["accepted"]:
        fs.writeComment("NOT ACCEPTED: " + "; ".join(s["failed_checks"]
                                                      or ["no reason recorded"]))
    fs.write("schema", s["schema"])
    fs.write("schema_version", s["schema_version"])
    fs.write("created", s["created"])
    fs.write("accepted", int(s["accepted"]))  # 0: failed its acceptance checks, see below
    fs.write("rehearsal", int(s["rehearsal"]))  # 1: a rehearsal, of no camera
    if s["failed_checks"]:
        fs.write("failed_checks", s["failed_checks"])
    fs.write("cell", s["cell"])
    fs.write("camera_id", s["camera_id"])
    if s["image_size"]:
        fs.write("image_width", int(s["image_size"][0]))
        fs.write("image_height", int(s["image_size"][1]))
    fs.write("mount_mode", s["mount_mode"])
    fs.write("fixed_mark_xy", np.asarray(s["fixed_mark_xy"], float).reshape(1, 2))
    fs.write("model", s["model"])
    fs.write("mirrored", int(s["mirrored"]))
    if s["lens"]:
        fs.writeComment(
            f"lens model: raw pixel -> cv2.undistortPoints(uv, camera_matrix, "
            f"distortion_coefficients, P=camera_matrix, criteria=(COUNT+EPS, 50, 1e-12)) -> "
            f"{name} -> {tr['target']} mm"
        )
        fs.write("camera_matrix", np.asarray(s["lens"]["camera_matrix"], dtype=np.float64))
        fs.write("distortion_coefficients",
                 np.asarray(s["lens"]["distortion_coefficients"], np.float64).reshape(1, -1))
    fs.write("transform_name", name)
    fs.write(name, np.asarray(tr["matrix"], dtype=np.float64))
    fs.write(inv, np.asarray(tr["inverse"], dtype=np.float64))
    m = np.asarray(tr["matrix"], dtype=np.float64)
    if np.allclose(m[2], [0.0, 0.0, m[2, 2]]) and m[2, 2] != 0:
        fs.write(f"{name}_2x3", m[:2] / m[2, 2])
    for k, v in s["params"].items():
        fs.write(k, float(v))
    for k, v in s["sigma"].items():
        fs.write(f"sigma_{k}", float(v))
    for k, v in s["residuals"].items():
        fs.write(f"residuals_{k}", v)
    rc = s["rotation_centre"]
    if rc:
        for k in ("pixel", "pixel_sigma", "stage", "stage_sigma", "measured_at"):
            fs.write(f"rotation_centre_{k}", np.asarray(rc[k], float).reshape(1, 2))
        fs.write("rotation_centre_radius_px", float(rc["radius_px"]))
        fs.write("rotation_centre_arc_deg", float(rc["arc_deg"]))
    return fs.releaseAndGetString()


# ------------------------------------------------------------------ TOML
def _toml_value(v: Any, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=True)  # a JSON string is a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(e, where) for e in v) + "]"
    raise InvalidInputError(f"{where}: cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    ok = k and all(c.isalnum() and c.isascii() or c in "_-" for c in k)
    return k if ok else json.dumps(k, ensure_ascii=True)


def to_toml(d: dict[str, Any], *, header: str = "") -> str:
    """Serialise a dict of scalars, lists and (one level of nested) tables as TOML.

    None values are left out (TOML has no null).
    """
    lines = [f"# {h}" for h in header.splitlines()] if header else []
    tables = []
    for k, v in d.items():
        if v is None:
            continue
        if isinstance(v, dict):
            tables.append((k, v))
            continue
        lines.append(f"{_toml_key(k)} = {_toml_value(v, k)}")
    for name, tab in tables:
        lines += ["", f"[{_toml_key(name)}]"]
        for k, v in tab.items():
            if v is None:
                continue
            if isinstance(v, dict):
                raise InvalidInputError(f"{name}.{k}: nested tables are not supported")
            lines.append(f"{_toml_key(k)} = {_toml_value(v, f'{name}.{k}')}")
    return "\n".join(lines) + "\n"


def to_toml_text(cal: Calibration) -> str:
    """The TOML export of a calibration."""
    s = summary_dict(cal)
    tr = s.pop("transform")
    lens = s.pop("lens")
    body = {**s, "transform": tr, "lens": lens}
    src = f" from {cal.path}" if cal.path else ""
    head = (f"calib calibration{src}\n{tr['name']} maps {tr['source']} (u, v, 1) to "
            f"{tr['target']} (x, y, 1), mm; inverse is the reverse map")
    if lens:
        head += ("\nlens: undistort raw pixels with [lens] camera_matrix and "
                 "distortion_coefficients (OpenCV's model) first")
    if s["rehearsal"]:
        head += "\nREHEARSAL: the real stage with the simulated camera; not for use"
    if not s["accepted"]:
        head += "\nNOT ACCEPTED: " + "; ".join(s["failed_checks"] or ["no reason recorded"])
    return to_toml(body, header=head)


# ------------------------------------------------------------------ entry points
def export_text(source: str | Path | Calibration, fmt: str, *,
                allow_failed: bool = False, allow_rehearsal: bool = False) -> str:
    """Export a calibration as text.

    Parameters
    ----------
    source : path or Calibration
        ``calibration.json`` (or its folder), or a loaded calibration.
    fmt : {"json", "yaml-opencv", "toml"}
    allow_failed : bool
        Also export a calibration that failed its acceptance checks; the output then
        says so (``accepted`` 0 / false, ``failed_checks``, a ``NOT ACCEPTED`` comment
        in YAML and TOML).
    allow_rehearsal : bool
        Also export a rehearsal (a real stage, the simulated camera); the output says so
        (``rehearsal`` true / 1, a ``REHEARSAL`` comment in YAML and TOML).

    Raises
    ------
    CalibrationFileError
        Missing or invalid file (names the file and the field), a calibration that
        failed its acceptance checks without ``allow_failed``, or a rehearsal without
        ``allow_rehearsal``.
    InvalidInputError
        Unknown format.
    """
    if fmt not in FORMATS:
        raise InvalidInputError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    cal = source if isinstance(source, Calibration) else load(source, allow_failed=True,
                                                                allow_rehearsal=True)
    if cal.rehearsal and not allow_rehearsal:
        raise CalibrationFileError(f"{cal.path or 'calibration'}: {REHEARSAL_WORDS}; it is not "
                                   "exported unless asked with allow_rehearsal=True, which "
                                   "marks the output")
    if not cal.accepted and not allow_failed:
        why = "; ".join(cal.failed_checks) or "no reason recorded"
        raise CalibrationFileError(
            f"{cal.path or 'calibration'}: this calibration was NOT accepted ({why}); it is "
            "not exported unless asked with allow_failed=True, which marks the output")
    if fmt == "json":
        return to_json(cal)
    if fmt == "yaml-opencv":
        return to_opencv_yaml(cal)
    return to_toml_text(cal)


def export_file(source: str | Path, fmt: str, out: str | Path | None = None, *,
                allow_failed: bool = False, allow_rehearsal: bool = False) -> Path | None:
    """Write an export next to the calibration (or to ``out``), atomically.

    An existing, different file at the output path is kept first (see
    :func:`write_export`).

    Returns
    -------
    Path or None
        The file written (default ``calibration.<ext>`` beside the source; the
        JSON export defaults to ``calibration.normalised.json`` so it never
        replaces the original); None when ``out`` is ``-`` (standard output).
    """
    return write_export(source, fmt, out, allow_failed=allow_failed,
                        allow_rehearsal=allow_rehearsal)[0]


def write_export(source: str | Path, fmt: str, out: str | Path | None = None, *,
                 allow_failed: bool = False, allow_rehearsal: bool = False,
                 ) -> tuple[Path | None, Path | None]:
    """:func:`export_file`, also returning where a replaced file was kept.

    The rule of every output (:mod:`calib.output`): an existing file with other content
    is never lost: it is first kept as ``<name>.<its mtime>.<ext>`` (a hard link, or a
    copy), then the new export replaces it atomically; a file with the same content is
    left as it is. ``-`` or ``/dev/stdout`` writes to standard output (``written`` is
    then None); a device, a named pipe, a folder or the source calibration is refused,
    never replaced nor read.

    Returns
    -------
    (written, backup)
        ``backup`` is None when nothing was replaced.

    Raises
    ------
    CalibrationFileError
        The output is the source calibration itself (or one of its recording's own
        files), is a folder, a device or a pipe, or cannot be written (names it); the
        calibration was not accepted (see :func:`export_text`).
    """
    from calib.output import check_output, write_output

    src = Path(source)
    if src.is_dir():
        src = src / "calibration.json"
    if out is None:
        out = src.with_name(src.stem + (".normalised.json" if fmt == "json" else SUFFIX[fmt]))
    target = check_output(out, reads=[src], recordings=[src.parent], example=f"calibration"
                          f"{SUFFIX[fmt]}", error=CalibrationFileError)
    text = export_text(source, fmt, allow_failed=allow_failed, allow_rehearsal=allow_rehearsal)
    backup = write_output(target, text, error=CalibrationFileError)
    return target.path, backup
