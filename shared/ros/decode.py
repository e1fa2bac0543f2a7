"""``sensor_msgs`` images and camera info in our conventions: RGB uint8, depth float32 metres (0 =
invalid), K 3x3 pixels. Every refusal raises :class:`~shared.ros.msgs.RosDecodeError` with a short
reason (a counter name) and a message that says what was wrong.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared.ros.msgs import RosDecodeError

COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}


def _pixels(msg: Any, dtype: np.dtype, channels: int) -> np.ndarray:
    """``[H, W, C]`` view of an Image's data honouring ``step`` (row padding) and ``is_bigendian``."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(dtype).itemsize
    row = w * channels * item
    if h <= 0 or w <= 0:
        raise RosDecodeError("bad_size", f"image is {w}x{h}")
    if step < row:
        raise RosDecodeError("bad_size", f"step {step} is shorter than a {w}-pixel {msg.encoding} row ({row} bytes)")
    data = np.asarray(msg.data, dtype=np.uint8)
    if data.size < step * h:
        raise RosDecodeError("bad_size", f"{msg.encoding} {w}x{h} with step {step} needs {step * h} bytes, "
                                         f"data holds {data.size}")
    rows = data[: step * h].reshape(h, step)[:, :row]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    return np.ascontiguousarray(rows).view(dt).reshape(h, w, channels).astype(dtype, copy=False)


def decode_colour(msg: Any) -> np.ndarray:
    """uint8 ``[H, W, 3]`` RGB of a ``sensor_msgs/Image`` in rgb8 / bgr8 / rgba8 / bgra8 / mono8."""
    enc = str(msg.encoding).lower()
    if enc not in _CHANNELS:
        raise RosDecodeError("unsupported_encoding", f"colour encoding {msg.encoding!r} is not one of "
                                                     f"{', '.join(COLOUR_ENCODINGS)}")
    px = _pixels(msg, np.uint8, _CHANNELS[enc])
    if enc == "rgb8":
        return px
    if enc == "mono8":
        return np.repeat(px, 3, axis=2)
    if enc == "rgba8":
        return np.ascontiguousarray(px[:, :, :3])
    return np.ascontiguousarray(px[:, :, 2::-1])  # bgr8 / bgra8


def clean_depth(d: np.ndarray) -> tuple[np.ndarray, int]:
    """float32 metres with NaN, inf and negative values set to 0 (invalid), and how many there were."""
    bad = ~np.isfinite(d) | (d < 0)
    n = int(bad.sum())
    if n:
        d = d.copy()
        d[bad] = 0.0
    return d.astype(np.float32, copy=False), n


def depth_units(msg: Any) -> np.ndarray | None:
    """uint16 ``[H, W]`` raw units of a 16UC1 / mono16 depth Image (a view when rows are unpadded and
    little-endian), None for other encodings: a consumer that takes integer depth skips the conversion."""
    if str(msg.encoding) not in ("16UC1", "mono16"):
        return None
    return _pixels(msg, np.uint16, 1)[:, :, 0]


def decode_depth(msg: Any, depth_scale: float = 0.001) -> tuple[np.ndarray, int]:
    """float32 ``[H, W]`` metres of a depth Image (16UC1 / mono16 in units of ``depth_scale`` m,
    32FC1 metres), and the number of invalid (NaN / inf / negative) pixels set to 0."""
    enc = str(msg.encoding)
    if enc in ("16UC1", "mono16"):
        raw = _pixels(msg, np.uint16, 1)[:, :, 0]
        return raw.astype(np.float32) * np.float32(depth_scale), 0
    if enc == "32FC1":
        return clean_depth(_pixels(msg, np.float32, 1)[:, :, 0])
    raise RosDecodeError("unsupported_encoding", f"depth encoding {enc!r} is not one of {', '.join(DEPTH_ENCODINGS)}")


def _imdecode(data: Any, flags: int, what: str) -> np.ndarray:
    import cv2

    buf = np.asarray(data, dtype=np.uint8)
    im = cv2.imdecode(buf, flags) if buf.size else None
    if im is None:
        raise RosDecodeError("undecodable", f"{what}: {buf.size} bytes are not a readable image")
    return im


def decode_compressed_colour(msg: Any) -> np.ndarray:
    """uint8 ``[H, W, 3]`` RGB of a ``sensor_msgs/CompressedImage`` (jpeg / png; ``format`` such as
    ``jpeg``, ``png`` or ``bgr8; jpeg compressed bgr8``)."""
    import cv2

    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt:
        raise RosDecodeError("unsupported_encoding", f"format {msg.format!r} is depth, expected colour")
    if fmt and not any(k in fmt for k in ("jpeg", "jpg", "png")):
        raise RosDecodeError("unsupported_encoding", f"compressed format {msg.format!r} is neither jpeg nor png")
    im = _imdecode(msg.data, cv2.IMREAD_COLOR, f"compressed image ({msg.format})")
    return np.ascontiguousarray(im[:, :, ::-1])


def decode_compressed_depth(msg: Any, depth_scale: float = 0.001) -> tuple[np.ndarray, int]:
    """float32 ``[H, W]`` metres of ``image_transport``'s ``compressedDepth`` (a 12-byte header:
    int32 format, float32 quantisation a, b; then a PNG), or of a plain 16-bit PNG.

    ``16UC1`` PNGs hold the raw units (``depth_scale`` m); ``32FC1`` ones hold quantised inverse depth
    ``q`` with ``depth = a / (q - b)`` (``q = 0`` invalid)."""
    import cv2

    fmt = str(msg.format)
    data = np.asarray(msg.data, dtype=np.uint8)
    if "compressedDepth" in fmt:
        if "rvl" in fmt.lower():
            raise RosDecodeError("unsupported_encoding", f"compressedDepth {fmt!r}: RVL is not supported, use png")
        if data.size < 12:
            raise RosDecodeError("undecodable", f"compressedDepth message of {data.size} bytes has no header")
        _, qa, qb = struct.unpack("<iff", data[:12].tobytes())
        png = data[12:]
    else:
        qa = qb = 0.0
        png = data
    im = _imdecode(png, cv2.IMREAD_UNCHANGED, f"compressed depth ({fmt})")
    if im.ndim != 2 or im.dtype != np.uint16:
        raise RosDecodeError("unsupported_encoding", f"compressed depth decodes to {im.dtype} {im.shape}, "
                                                     "expected a 16-bit single-channel PNG")
    if fmt.startswith("32FC1"):
        q = im.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.where(q > 0, np.float32(qa) / (q - np.float32(qb)), 0.0).astype(np.float32)
        return clean_depth(d)
    return im.astype(np.float32) * np.float32(depth_scale), 0


# ----------------------------------------------------------------------------------- camera info
_DISTORTION = {"plumb_bob": "plumb_bob", "rational_polynomial": "rational_polynomial", "": "none", "none": "none"}


@dataclass
class CameraModel:
    """A ``sensor_msgs/CameraInfo`` made usable: K (3x3, pixels), size, distortion.

    ``undistort`` remaps images taken through a distorted lens to the pinhole ``K`` (OpenCV's
    model: plumb_bob = k1 k2 p1 p2 k3, rational_polynomial = 8 coefficients); depth with nearest
    neighbour so that no depth is invented across edges.
    """

    K: np.ndarray
    width: int
    height: int
    distortion_model: str = "none"
    D: np.ndarray | None = None
    frame_id: str = ""
    _maps: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def distorted(self) -> bool:
        return self.D is not None and bool(np.any(self.D != 0))

    def undistort(self, im: np.ndarray, nearest: bool = False) -> np.ndarray:
        import cv2

        if not self.distorted:
            return im
        if self._maps is None:
            self._maps = cv2.initUndistortRectifyMap(self.K, self.D, None, self.K, (self.width, self.height),
                                                     cv2.CV_32FC1)
        return cv2.remap(im, self._maps[0], self._maps[1], cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def camera_model(msg: Any, allow_distortion: bool = True) -> CameraModel:
    """:class:`CameraModel` of a ``sensor_msgs/CameraInfo``; refuses a singular K, an unknown
    distortion model, or any distortion when ``allow_distortion`` is False."""
    K = np.array(msg.k, dtype=np.float64).reshape(3, 3)
    w, h = int(msg.width), int(msg.height)
    if w <= 0 or h <= 0:
        raise RosDecodeError("bad_camera_info", f"camera_info size {w}x{h}")
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise RosDecodeError("bad_camera_info", f"camera_info K {K.ravel().tolist()} is not a pinhole matrix "
                                                "(uncalibrated camera?)")
    K[1, 0] = 0.0
    model = _DISTORTION.get(str(msg.distortion_model))
    D = np.asarray(msg.d, dtype=np.float64)
    if not np.isfinite(D).all():
        raise RosDecodeError("bad_camera_info", "camera_info D holds non-finite values")
    if model is None:
        if np.any(D != 0):
            raise RosDecodeError("unsupported_distortion",
                                 f"distortion model {msg.distortion_model!r} cannot be undistorted "
                                 "(plumb_bob and rational_polynomial can)")
        model = "none"
    cam = CameraModel(K=K, width=w, height=h, distortion_model=model, D=D if D.size else None,
                      frame_id=str(msg.header.frame_id))
    if cam.distorted and not allow_distortion:
        raise RosDecodeError("distorted", f"camera_info has {model} distortion {D.tolist()} and undistortion is off")
    return cam
