"""Goal-image uploads: the size from the file's header before any decoding, a bounded number of
decodes at a time, and the decode itself (pure logic: no HTTP here; errors are :class:`UploadError`).

A compressed image can be tiny and still decode to gigabytes (a 124 KB PNG of 32000x32000 pixels is
3 GB as RGB), so width and height are read from the PNG ``IHDR`` chunk or the JPEG frame header
(``SOFn``) and checked against the pixel limit before a decoder allocates anything.
"""

from __future__ import annotations

import struct
import threading

import cv2
import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SOI = b"\xff\xd8\xff"
# JPEG frame headers: SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC), which share the range.
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_STANDALONE = {0x01, *range(0xD0, 0xD8)}  # TEM, RST0..7: no length field


class UploadError(Exception):
    """An upload refused: ``status`` is the HTTP status the gateway answers with."""

    def __init__(self, status: int, code: str, reason: str):
        super().__init__(reason)
        self.status, self.code, self.reason = status, code, reason


def image_size(data: bytes) -> tuple[str, int, int]:
    """``(kind, width, height)`` in pixels from a PNG or JPEG header (``kind`` "png" / "jpeg"); no pixel
    is decoded. Raises ValueError with the reason for anything that is neither, or whose header is cut."""
    if data.startswith(PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ValueError("PNG without an IHDR chunk first")
        w, h = struct.unpack(">II", data[16:24])
        return "png", w, h
    if data.startswith(JPEG_SOI):
        return ("jpeg", *_jpeg_size(data))
    raise ValueError("the file is neither a JPEG nor a PNG")


def _jpeg_size(data: bytes) -> tuple[int, int]:
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise ValueError(f"JPEG marker expected at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _STANDALONE:
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            break
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if length < 2:
            raise ValueError(f"JPEG segment of length {length} at byte {i}")
        if marker in _SOF:
            if i + 9 > len(data):
                break
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            if h == 0:
                raise ValueError("JPEG whose height comes later (DNL) is not supported")
            return w, h
        i += 2 + length
    raise ValueError("JPEG without a frame header")


class DecodeSlots:
    """At most ``n`` decodes at once, so that parallel uploads cannot add their decoded sizes up;
    a caller waits up to ``wait_s`` for a slot."""

    def __init__(self, n: int, wait_s: float):
        self.n, self.wait_s = n, wait_s
        self._sem = threading.BoundedSemaphore(n)

    def __enter__(self) -> "DecodeSlots":
        if not self._sem.acquire(timeout=self.wait_s):
            raise UploadError(503, "unavailable", f"{self.n} goal images are being decoded; none finished within "
                                                  f"{self.wait_s:.1f} s")
        return self

    def __exit__(self, *exc: object) -> None:
        self._sem.release()


def decode_goal_image(data: bytes, max_pixels: int, slots: DecodeSlots, min_side: int = 16) -> np.ndarray:
    """RGB uint8 HxWx3 of a JPEG / PNG file's bytes, or an :class:`UploadError` that says what is wrong.
    The pixel limit is checked on the header, before decoding."""
    try:
        kind, w, h = image_size(data)
    except ValueError as exc:
        raise UploadError(422, "unreadable_image", str(exc)) from None
    if w * h > max_pixels:
        raise UploadError(413, "too_large", f"goal image has {w}x{h} pixels, more than {max_pixels}")
    if min(w, h) < min_side:
        raise UploadError(422, "unreadable_image", f"goal image of {w}x{h} pixels is too small ({min_side} at least)")
    with slots:
        try:
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        except cv2.error:
            bgr = None
    # EXIF orientation may swap the sides of a JPEG; any other size than the header's is a forgery.
    if bgr is None or sorted(bgr.shape[:2]) != sorted((h, w)):
        raise UploadError(422, "unreadable_image", f"the {kind.upper()} image could not be decoded")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
