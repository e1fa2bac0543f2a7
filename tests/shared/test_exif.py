"""The field of view of a photo from its EXIF focal length, on JPEGs the test writes itself."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
from PIL import Image

from shared.exif import DIAGONAL_35MM, exif_hfov_deg


def _jpeg(w: int, h: int, tags: dict[int, float] | None, fmt: str = "JPEG") -> bytes:
    im = Image.fromarray(np.full((h, w, 3), 128, np.uint8))
    buf = io.BytesIO()
    if tags is None:
        im.save(buf, fmt)
    else:
        ex = Image.Exif()
        ifd = ex.get_ifd(0x8769)  # the Exif sub-IFD, where the camera writes its focal length
        for k, v in tags.items():
            ifd[k] = v
        im.save(buf, fmt, exif=ex)
    return buf.getvalue()


def test_35mm_equivalent_focal_length():
    # 26 mm equivalent (a phone's main camera) on a 4:3 photo: f_px = 26 x diagonal_px / 43.27 mm
    data = _jpeg(640, 480, {0xA405: 26})
    got = exif_hfov_deg(data, 640, 480)
    f_px = 26 * 800.0 / DIAGONAL_35MM
    assert got.tag == "FocalLengthIn35mmFilm"
    assert got.focal_px == pytest.approx(f_px, rel=1e-9)
    assert got.hfov_deg == pytest.approx(math.degrees(2 * math.atan(320 / f_px)), rel=1e-9)
    assert 60 < got.hfov_deg < 70


def test_focal_length_and_sensor_resolution_scale_with_the_decoded_size():
    # 4.25 mm lens, 1000 sensor pixels per mm (unit 4 = mm), recorded at 4000 x 3000, sent at 640 x 480
    tags = {0x920A: 4.25, 0xA20E: 1000.0, 0xA210: 4, 0xA002: 4000, 0xA003: 3000}
    got = exif_hfov_deg(_jpeg(640, 480, tags), 640, 480)
    assert got.tag == "FocalLength+FocalPlaneXResolution"
    assert got.focal_px == pytest.approx(4.25 * 1000.0 * 640 / 4000, rel=1e-9)
    # inches (unit 2): 25400 px per inch = 1000 per mm, the same camera
    tags_in = {**tags, 0xA20E: 25400.0, 0xA210: 2}
    assert exif_hfov_deg(_jpeg(640, 480, tags_in), 640, 480).focal_px == pytest.approx(got.focal_px, rel=1e-9)


def test_no_focal_length_is_none():
    assert exif_hfov_deg(_jpeg(64, 48, None), 64, 48) is None
    assert exif_hfov_deg(_jpeg(64, 48, None, "PNG"), 64, 48) is None
    assert exif_hfov_deg(_jpeg(64, 48, {0x920A: 4.0}), 64, 48) is None  # a focal length without the sensor's size
    assert exif_hfov_deg(b"not an image", 64, 48) is None
