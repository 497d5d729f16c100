"""Recalibration: re-detect and re-fit a recorded folder offline."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from calib.cell import cell_meta, truth_lens, truth_transform
from calib.config import Config, parse_config
from calib.errors import ConfigError, InvalidInputError
from calib.observe import DetectSettings, Observation, detect_settings, observations_from_folder
from calib.solve import Solution, SolveSettings, solve, solve_settings

__all__ = ["RecalibrationResult", "recalibrate"]


@dataclass
class RecalibrationResult:
    """The outcome of :func:`recalibrate`."""

    folder: Path
    solution: Solution
    skipped: list[dict[str, str]]
    observations: list[Observation]

    def to_json(self) -> dict[str, Any]:
        """The ``calib fit --json`` keys plus ``skipped`` (image names)."""
        return {**self.solution.result.to_dict(),
                "skipped": [s["image"] for s in self.skipped]}


def recalibrate(
    folder: str | Path,
    cfg: Config | None = None,
    *,
    family: str | None = None,
    tag_id: int | None = None,
    model: str | None = None,
    workers: int | None = None,
) -> RecalibrationResult:
    """Re-detect and re-fit a recorded folder.

    Settings come from (first wins): the arguments, ``cfg``, the folder's own
    ``config.toml`` (a session folder), the defaults of the configuration schema.

    Parameters
    ----------
    folder : path
        Images plus ``poses.csv`` (``image,x,y[,theta]``), or a session folder.
    cfg : Config, optional
    family, tag_id, model : optional overrides.
    workers : int, optional
        Detection threads.

    Raises
    ------
    RecordingError
        Missing or malformed ``poses.csv``.
    InsufficientDataError
        Too few images with a usable mark.
    """
    from calib.config import FIT_MODELS as MODELS

    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise InvalidInputError(f"workers: expected a number of threads ≥ 1, got {workers!r}")
    f = Path(folder)
    if cfg is None and (f / "config.toml").is_file() and (f / "session.json").is_file():
        # a session folder's own settings (mount mode, mark, intrinsics, model); when they
        # do not load, falling back to the defaults would fit silently wrong: say so
        try:
            cfg = parse_config((f / "config.toml").read_text(encoding="utf-8"),
                               path=f / "config.toml")
        except (ConfigError, OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{exc} (the settings of session folder {f}; pass --config "
                              "CFG to recalibrate it with another configuration)") from None
    if cfg is not None:
        dset, sset = detect_settings(cfg), solve_settings(cfg)
        meta = cell_meta(cfg)
    else:
        dset, sset = DetectSettings(), SolveSettings(max_rms_mm=None, max_rejected_fraction=None)
        meta = {}
    if family is not None or tag_id is not None:
        dset = DetectSettings(family or dset.family, tag_id if tag_id is not None else dset.tag_id,
                              dset.backend, dset.intrinsics)
        if family is not None:
            meta["mark"] = {**meta.get("mark", {"size_mm": sset.mark_size_mm}),
                            "family": family, "id": dset.tag_id}
    if model is not None:
        if model not in ("auto", *MODELS):
            raise ConfigError(f"--model: expected auto or one of {', '.join(MODELS)}, got "
                              f"{model!r}")
        sset = dataclasses.replace(sset, model=model)
    meta.setdefault("mark", {"family": dset.family, "id": dset.tag_id,
                             "size_mm": sset.mark_size_mm})
    meta.setdefault("camera", {"id": "", "source": "folder", "intrinsics": dset.intrinsics})
    meta.setdefault("cell", {"name": "", "config_sha256": None, "config_file": None})
    meta["source"] = {"kind": "recalibrate", "folder": str(f)}
    obs, skipped, size = observations_from_folder(f, dset, workers=workers)
    if cfg is not None and cfg.is_simulated:
        meta["truth_transform"] = truth_transform(cfg)
        # with camera.intrinsics the fit's pixels are undistorted (ideal) already
        meta["truth_lens"] = None if cfg.camera.intrinsics else truth_lens(cfg)
    sol = solve(obs, sset, skipped=skipped, image_size=size, meta=meta)
    return RecalibrationResult(f, sol, skipped, obs)
