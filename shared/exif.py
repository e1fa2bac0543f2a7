"""A photo's horizontal field of view from its EXIF focal length (JPEG / TIFF / PNG eXIf chunk, Pillow).

:func:`exif_hfov_deg` ``(data, width, height) -> ExifFov | None``: from ``FocalLengthIn35mmFilm`` (the
35 mm equivalent, CIPA DC-008: the focal length a 36 x 24 mm frame, diagonal 43.27 mm, would need for the
same angle of view; taken along the diagonal, so it holds for any aspect ratio), else from ``FocalLength``
(mm) and ``FocalPlaneXResolution`` / ``FocalPlaneResolutionUnit`` (sensor pixels per unit, of the image as
recorded: scaled to the decoded size). None when the photo carries neither (most screenshots, renders,
images that passed through an editor that strips metadata).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

#: EXIF tags (CIPA DC-008), in the Exif sub-IFD 0x8769
_EXIF_IFD = 0x8769
_FOCAL_LENGTH = 0x920A
_FOCAL_35MM = 0xA405
_FOCAL_PLANE_XRES = 0xA20E
_FOCAL_PLANE_UNIT = 0xA210
_PIXEL_X = 0xA002
_PIXEL_Y = 0xA003
#: FocalPlaneResolutionUnit -> millimetres per unit (2 inch, 3 cm, 4 mm, 5 um; 1 "none" is read as inch,
#: the tag's default)
_UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}
#: diagonal of the 36 x 24 mm frame (mm)
DIAGONAL_35MM = math.hypot(36.0, 24.0)


@dataclass(frozen=True)
class ExifFov:
    """A field of view read from EXIF: ``hfov_deg`` along the image's width, ``focal_px`` (pixels of the
    decoded image) and ``tag`` (which tags gave it)."""

    hfov_deg: float
    focal_px: float
    tag: str


def _num(v) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return x if math.isfinite(x) and x > 0 else None


def exif_tags(data: bytes) -> dict[int, object]:
    """The EXIF tags of an encoded image (base IFD and Exif sub-IFD merged); {} when it has none or
    cannot be parsed."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            ex = im.getexif()
            tags = dict(ex.items())
            tags.update(ex.get_ifd(_EXIF_IFD).items())
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError):
        return {}
    return tags


def exif_hfov_deg(data: bytes, width: int, height: int) -> ExifFov | None:
    """The horizontal field of view (deg) of an encoded photo (``data``) decoded to ``width`` x ``height``
    pixels, from its EXIF focal length (see the module docstring), or None."""
    tags = exif_tags(data)
    if not tags or width <= 0 or height <= 0:
        return None
    f35 = _num(tags.get(_FOCAL_35MM))
    if f35 is not None:
        f_px = f35 * math.hypot(width, height) / DIAGONAL_35MM
        return ExifFov(_hfov(width, f_px), f_px, "FocalLengthIn35mmFilm")
    f_mm, xres = _num(tags.get(_FOCAL_LENGTH)), _num(tags.get(_FOCAL_PLANE_XRES))
    if f_mm is None or xres is None:
        return None
    unit = _UNIT_MM.get(int(_num(tags.get(_FOCAL_PLANE_UNIT)) or 2))
    if unit is None:
        return None
    f_px = f_mm * xres / unit  # in pixels of the image as recorded
    px, py = _num(tags.get(_PIXEL_X)), _num(tags.get(_PIXEL_Y))
    if px is not None and py is not None:  # resized since: scale by the long sides (a rotation keeps them)
        f_px *= max(width, height) / max(px, py)
    return ExifFov(_hfov(width, f_px), f_px, "FocalLength+FocalPlaneXResolution")


def _hfov(width: int, f_px: float) -> float:
    return math.degrees(2.0 * math.atan(width / (2.0 * f_px)))


__all__ = ["ExifFov", "exif_hfov_deg", "exif_tags", "DIAGONAL_35MM"]
