"""Marker family names: one canonical spelling, both libraries' spellings accepted.

Canonical names are AprilTag's for the AprilTag families (``"tag36h11"``) and
OpenCV's for the ArUco dictionaries (``"DICT_4X4_50"``). Either library's
spelling is accepted, case-insensitively: ``tag36h11``, ``DICT_APRILTAG_36h11``,
``APRILTAG_36H11``, ``36h11``; ``DICT_4X4_50``, ``4x4_50``.

Orientation: OpenCV's ``DICT_APRILTAG_*`` marker images are the official AprilTag
images rotated by 180 degrees (checked bit by bit for tag36h11 id 0 against the
AprilTag C library's code table). :func:`marker_bitmap` therefore returns the
*official* AprilTag image for AprilTag families (OpenCV's image rotated by 180°)
and OpenCV's image for the ArUco dictionaries, and every corner order in this
package refers to that printed image.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
from numpy.typing import NDArray

from calib.errors import InvalidInputError

__all__ = [
    "Family",
    "FAMILIES",
    "resolve_family",
    "known_families",
    "marker_bitmap",
    "family_size",
    "check_tag_id",
]


@dataclass(frozen=True)
class Family:
    """A marker family known to at least one backend.

    Attributes
    ----------
    name : str
        Canonical name (``"tag36h11"``, ``"DICT_4X4_50"``).
    cv_name : str or None
        Name of the ``cv2.aruco`` dictionary constant, None if OpenCV lacks it.
    apriltag_name : str or None
        Name in the AprilTag C library, None for the ArUco dictionaries.
    """

    name: str
    cv_name: str | None
    apriltag_name: str | None

    @property
    def is_apriltag(self) -> bool:
        """True for AprilTag families (OpenCV stores their images rotated 180°)."""
        return self.apriltag_name is not None

    @property
    def cv_rotated_180(self) -> bool:
        """True when OpenCV's marker image is the official one rotated by 180°."""
        return self.is_apriltag and self.cv_name is not None


_APRILTAG_IN_CV = ("16h5", "25h9", "36h10", "36h11")
_APRILTAG_ONLY = (
    "tagCircle21h7",
    "tagCircle49h12",
    "tagStandard41h12",
    "tagStandard52h13",
    "tagCustom48h12",
)
_ARUCO = tuple(
    f"DICT_{n}X{n}_{k}" for n in (4, 5, 6, 7) for k in (50, 100, 250, 1000)
) + ("DICT_ARUCO_ORIGINAL", "DICT_ARUCO_MIP_36h12")


def _build() -> dict[str, Family]:
    fams: list[Family] = []
    for s in _APRILTAG_IN_CV:
        fams.append(Family(f"tag{s}", f"DICT_APRILTAG_{s}", f"tag{s}"))
    for name in _APRILTAG_ONLY:
        fams.append(Family(name, None, name))
    for name in _ARUCO:
        fams.append(Family(name, name, None))
    return {f.name: f for f in fams}


#: Every family known to some backend, by canonical name.
FAMILIES: dict[str, Family] = _build()


def _aliases() -> dict[str, str]:
    table: dict[str, str] = {}
    for fam in FAMILIES.values():
        keys = {fam.name.upper()}
        if fam.cv_name:
            keys |= {fam.cv_name.upper(), fam.cv_name.upper().removeprefix("DICT_")}
        if fam.is_apriltag:
            suffix = fam.name.upper().removeprefix("TAG")
            keys |= {f"APRILTAG_{suffix}", f"DICT_APRILTAG_{suffix}"}
            if fam.cv_name:
                keys.add(suffix)  # "36H11"
        for key in keys:
            table[key] = fam.name
    return table


_ALIASES = _aliases()


def known_families() -> list[str]:
    """Canonical names of every known family, sorted."""
    return sorted(FAMILIES)


def resolve_family(name: str | Family) -> Family:
    """Look a family up under any accepted spelling.

    Parameters
    ----------
    name : str or Family
        ``"tag36h11"``, ``"DICT_APRILTAG_36h11"``, ``"DICT_4X4_50"``, ... (any case).

    Returns
    -------
    Family

    Raises
    ------
    InvalidInputError
        Unknown name; the message lists the known families.
    """
    if isinstance(name, Family):
        return name
    if not isinstance(name, str):
        raise InvalidInputError(f"marker family must be a string, got {name!r}")
    key = name.strip().upper().replace("-", "_")
    canonical = _ALIASES.get(key)
    if canonical is None:
        raise InvalidInputError(
            f"unknown marker family {name!r}; known families: {', '.join(known_families())} "
            "(OpenCV spellings such as DICT_APRILTAG_36h11 are accepted too)"
        )
    return FAMILIES[canonical]


@cache
def cv_dictionary(name: str):  # noqa: ANN201 - cv2 type
    """The ``cv2.aruco.Dictionary`` of a family (cached).

    Raises
    ------
    InvalidInputError
        OpenCV does not know this family.
    """
    import cv2

    fam = resolve_family(name)
    if fam.cv_name is None:
        with_cv = [f.name for f in FAMILIES.values() if f.cv_name]
        raise InvalidInputError(
            f"marker family {fam.name!r} is not available in OpenCV (use backend='apriltag'); "
            f"OpenCV families: {', '.join(sorted(with_cv))}"
        )
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, fam.cv_name))


def family_size(family: str | Family) -> int | None:
    """Number of ids in a family (OpenCV's dictionary size), None if OpenCV lacks it."""
    fam = resolve_family(family)
    if fam.cv_name is None:
        return None
    return int(cv_dictionary(fam.name).bytesList.shape[0])


def check_tag_id(family: str | Family, tag_id: object) -> int:
    """Validate a marker id for a family.

    Parameters
    ----------
    family : str or Family
    tag_id : int
        Must be an integer in ``0 .. family_size - 1`` (only ``>= 0`` is checked for
        the AprilTag-only families, whose size OpenCV does not know).

    Returns
    -------
    int

    Raises
    ------
    InvalidInputError
        Not an integer, or out of range; the message names the family and the range.
    """
    fam = resolve_family(family)
    n_ids = family_size(fam)
    rng = f"0..{n_ids - 1}" if n_ids is not None else ">= 0"
    if isinstance(tag_id, bool) or not isinstance(tag_id, int | np.integer):
        raise InvalidInputError(
            f"tag id must be an integer ({rng} for family {fam.name}), got {tag_id!r}"
        )
    if tag_id < 0 or (n_ids is not None and tag_id >= n_ids):
        raise InvalidInputError(f"tag id {int(tag_id)} out of range for family {fam.name} ({rng})")
    return int(tag_id)


def marker_bitmap(family: str | Family, tag_id: int) -> NDArray[np.uint8]:
    """The marker as printed, one array element per cell, black border included.

    Parameters
    ----------
    family : str or Family
        Any accepted spelling; must be known to OpenCV.
    tag_id : int
        Marker id within the family.

    Returns
    -------
    ndarray of uint8, shape (n + 2, n + 2)
        0 for black cells and 1 for white cells, row 0 at the top of the printed
        mark. AprilTag families are returned in the official AprilTag orientation.

    Raises
    ------
    InvalidInputError
        Unknown family, family not in OpenCV, or id out of range.
    """
    fam = resolve_family(family)
    d = cv_dictionary(fam.name)
    tag_id = check_tag_id(fam, tag_id)
    cells = d.markerSize + 2
    img = d.generateImageMarker(int(tag_id), cells, borderBits=1)
    bits = (np.asarray(img) > 127).astype(np.uint8)
    if fam.cv_rotated_180:
        bits = np.ascontiguousarray(bits[::-1, ::-1])
    return bits
