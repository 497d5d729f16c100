"""calib: camera-to-stage calibration for pick-and-place cells.

The public script API. Transforms follow the article's notation: ``a_T_b`` maps
points in frame ``b`` to frame ``a``; see :mod:`calib.transform`.

Examples
--------
>>> import calib
>>> cal = calib.load("runs/sim/calibration.json")          # doctest: +SKIP
>>> cal.pixel_to_stage([[640.0, 512.0]])                    # doctest: +SKIP
"""

from __future__ import annotations

import importlib
from typing import Any

from calib.errors import (
    AmbiguousMarkError,
    CalibError,
    CalibrationFileError,
    ConfigError,
    DegenerateGeometryError,
    DetectionError,
    DisconnectedFramesError,
    FrameError,
    FrameMismatchError,
    ImageReadError,
    InsufficientDataError,
    InvalidInputError,
    NoMarkError,
    RecordingError,
    UnknownFrameError,
    WrongIdError,
)
from calib.frames import FrameGraph, LoopClosure
from calib.transform import Points, Transform2D, compose

__version__ = "0.1.0"

# Names served lazily from their modules, so `import calib` stays light (no OpenCV).
_LAZY: dict[str, str] = {
    "fit": "calib.fit",
    "FitResult": "calib.fit",
    "compare_models": "calib.fit",
    "ModelComparison": "calib.fit",
    "fit_circle": "calib.circle",
    "CircleFit": "calib.circle",
    "detect": "calib.detect",
    "detect_one": "calib.detect",
    "Detection": "calib.detect",
    "load": "calib.calibration",
    "Calibration": "calib.calibration",
}

__all__ = [
    "Transform2D",
    "Points",
    "compose",
    "FrameGraph",
    "LoopClosure",
    "CalibError",
    "FrameError",
    "FrameMismatchError",
    "UnknownFrameError",
    "DisconnectedFramesError",
    "InvalidInputError",
    "InsufficientDataError",
    "DegenerateGeometryError",
    "DetectionError",
    "NoMarkError",
    "WrongIdError",
    "AmbiguousMarkError",
    "ImageReadError",
    "ConfigError",
    "RecordingError",
    "CalibrationFileError",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'calib' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
