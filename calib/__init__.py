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
    CameraError,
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
from calib.fit import FitResult, ModelComparison, compare_models, fit
from calib.frames import FrameGraph, LoopClosure
from calib.transform import Points, Transform2D, compose

__version__ = "0.1.0"

# ``fit`` is imported eagerly above: it is both a submodule and the function, and the
# function must win (``calib.fit(...)``). The rest is served lazily from its module, so
# `import calib` stays light (no OpenCV, no scipy). ``calib.detect`` is the detection
# subpackage (its function is ``calib.detect.detect``).
_LAZY: dict[str, str] = {
    "fit_circle": "calib.circle",
    "CircleFit": "calib.circle",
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
    "CameraError",
    "ConfigError",
    "RecordingError",
    "CalibrationFileError",
    "fit",
    "FitResult",
    "compare_models",
    "ModelComparison",
    "detect",
    *_LAZY,
]


def __dir__() -> list[str]:
    """The public API (``__all__``) and ``__version__``, not the module's helpers."""
    return sorted({*__all__, "__version__"})


def __getattr__(name: str) -> Any:
    if name == "detect":
        return importlib.import_module("calib.detect")
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'calib' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
