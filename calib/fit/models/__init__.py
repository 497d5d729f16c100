"""The built-in models, one module each; registered here in order of complexity.

A new model: one new module in this folder and one line in :data:`BUILTIN` (or a
``calib.fit.register_model(MyModel())`` call from anywhere).
"""

from __future__ import annotations

from calib.fit.model import Model
from calib.fit.models.affine import Affine
from calib.fit.models.anisotropic import Anisotropic
from calib.fit.models.lens import LENS_CLASSES, LensModel, LensSimilarity
from calib.fit.models.projective import Projective
from calib.fit.models.rigid import Rigid
from calib.fit.models.rigid_scale import RigidScale
from calib.fit.models.similarity import Similarity

BUILTIN: tuple[Model, ...] = (
    Rigid(),
    RigidScale(),
    Similarity(),
    Anisotropic(),
    Affine(),
    Projective(),
)
#: Models of a camera that need its image size (fit(model=lens_model(size))); registered by
#: name like the built-ins, but not in calib.fit.MODELS (they cannot fit bare pairs).
CAMERA: tuple[Model, ...] = tuple(cls() for cls in LENS_CLASSES)

__all__ = ["BUILTIN", "Rigid", "RigidScale", "Similarity", "Anisotropic", "Affine",
           "Projective", "CAMERA", "LensModel", "LensSimilarity"]
