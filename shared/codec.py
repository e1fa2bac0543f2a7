"""Stable binary encoding of :class:`shared.messages.Message` objects (no pickle).

Layout, version 1 (all integers little-endian)::

    offset 0   4 bytes  magic b"GSM\\x01"
    offset 4   u32      header length J (bytes of UTF-8 JSON)
    offset 8   J bytes  header JSON: {"type": name, "v": version, "body": {...}, "arrays": [...]}
    ...        padding  zero bytes up to the next multiple of 64
    ...        buffers  one per array, each starting on a multiple of 64

In ``body`` every numpy array field is replaced by ``{"$nd": i}``, and ``arrays[i]`` is
``{"dtype": "<u1", "shape": [...], "offset": o, "nbytes": n}`` (offset from the start of the payload,
little-endian C order). Bytes fields are ``{"$bytes": i}`` with ``dtype "|u1"``. Decoding validates the
message again, so a payload that decodes is a valid message. The Zenoh encoding of a payload is
``application/octet-stream`` with schema ``gsm/<Type>/<version>``.
"""

from __future__ import annotations

import json
import math
import re
import struct
from typing import Any, TypeVar

import numpy as np
from pydantic import ValidationError

from shared.messages import REGISTRY, Message

MAGIC = b"GSM\x01"
ALIGN = 64
_HDR = struct.Struct("<4sI")
SCHEMA_PREFIX = "gsm/"
M = TypeVar("M", bound=Message)
MAX_DEPTH = 32  # nesting of lists / objects in a body (ours need 4)
MAX_NDIM = 32
_DTYPE = re.compile(r"[<>|=]?[biufc][1-9][0-9]?")
_NONFINITE = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}  # the encoder's repr() of each


class CodecError(ValueError):
    """A payload that is not a valid encoded message (the reason says why)."""


def schema_of(cls: type[Message]) -> str:
    """Zenoh encoding schema naming a message type and version, e.g. ``gsm/RgbdFrame/1``."""
    return f"{SCHEMA_PREFIX}{cls.msg_type}/{cls.msg_version}"


def parse_schema(schema: str) -> tuple[str, int]:
    """``"gsm/RgbdFrame/1" -> ("RgbdFrame", 1)``; raises CodecError otherwise."""
    parts = schema.split("/")
    if len(parts) != 3 or parts[0] + "/" != SCHEMA_PREFIX or not parts[2].isdigit():
        raise CodecError(f"encoding schema {schema!r} is not gsm/<Type>/<version>")
    return parts[1], int(parts[2])


def _pad(n: int) -> int:
    return (-n) % ALIGN


def encode(msg: Message) -> bytes:
    """Encode a message to bytes (one copy of each array buffer)."""
    buffers: list[memoryview] = []
    specs: list[dict[str, Any]] = []

    def strip(x: Any) -> Any:
        if isinstance(x, np.ndarray):
            a = np.ascontiguousarray(x)
            if a.dtype.byteorder == ">":
                a = a.astype(a.dtype.newbyteorder("<"))
            specs.append({"dtype": a.dtype.str, "shape": list(a.shape), "nbytes": a.nbytes})
            buffers.append(a.reshape(-1).view(np.uint8).data)
            return {"$nd": len(specs) - 1}
        if isinstance(x, (bytes, bytearray)):
            specs.append({"dtype": "|u1", "shape": [len(x)], "nbytes": len(x), "bytes": True})
            buffers.append(memoryview(bytes(x)))
            return {"$bytes": len(specs) - 1}
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [strip(v) for v in x]
        if isinstance(x, float) and not np.isfinite(x):
            return {"$f": repr(float(x))}
        return x

    body = strip(msg.model_dump(mode="python"))
    # Offsets depend on the header length, which depends on the offsets' digits: iterate to a fixed point.
    header = b""
    for _ in range(4):
        start = _HDR.size + len(header)
        off = start + _pad(start)
        for s in specs:
            s["offset"] = off
            off += s["nbytes"] + _pad(s["nbytes"])
        new = json.dumps(
            {"type": msg.msg_type, "v": msg.msg_version, "body": body, "arrays": specs},
            separators=(",", ":"),
            default=_json_default,
        ).encode()
        done = len(new) == len(header)
        header = new
        if done:
            break
    else:
        raise AssertionError("codec header length did not settle")  # cannot happen: digits grow monotonically
    # One join: a single allocation and one copy per buffer (no zero-fill of the whole payload).
    start = _HDR.size + len(header)
    parts: list[bytes | memoryview] = [_HDR.pack(MAGIC, len(header)), header, bytes(_pad(start))]
    for s, b in zip(specs, buffers):
        parts += [b, bytes(_pad(s["nbytes"]))]
    return b"".join(parts)


def _json_default(x: Any) -> Any:
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if hasattr(x, "value"):  # enums
        return x.value
    raise TypeError(f"cannot encode {type(x).__name__}")


def peek_type(payload: bytes | memoryview) -> tuple[str, int]:
    """Message type and version of a payload without decoding its arrays."""
    header = _read_header(memoryview(payload))
    return header["type"], header["v"]


def _read_header(buf: memoryview) -> dict[str, Any]:
    if len(buf) < _HDR.size:
        raise CodecError(f"payload of {len(buf)} bytes is shorter than the {_HDR.size}-byte preamble")
    magic, hlen = _HDR.unpack_from(buf, 0)
    if magic != MAGIC:
        raise CodecError(f"bad magic {bytes(magic)!r} (not a gsm v1 payload)")
    if _HDR.size + hlen > len(buf):
        raise CodecError("header length runs past the end of the payload")
    try:
        header = json.loads(bytes(buf[_HDR.size : _HDR.size + hlen]))
    except (ValueError, RecursionError) as exc:  # bad UTF-8 / JSON, an integer of too many digits, deep nesting
        raise CodecError(f"header is not JSON: {str(exc)[:200] or type(exc).__name__}") from None
    if not isinstance(header, dict) or not {"type", "v", "body", "arrays"} <= header.keys():
        raise CodecError("header lacks type / v / body / arrays")
    if _too_deep(header["body"], MAX_DEPTH):
        raise CodecError(f"body nests deeper than {MAX_DEPTH} levels")
    return header


def _too_deep(x: Any, limit: int) -> bool:
    """Whether JSON value ``x`` nests lists / objects more than ``limit`` levels (iterative: no recursion)."""
    stack = [(x, 0)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, (dict, list)):
            if d >= limit:
                return True
            stack.extend((c, d + 1) for c in (v.values() if isinstance(v, dict) else v))
    return False


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _array_of(i: int, s: Any, buf: memoryview) -> np.ndarray | bytes:
    """The array (a read-only view into ``buf``) or bytes that descriptor ``s`` names, or a CodecError."""
    if not isinstance(s, dict):
        raise CodecError(f"array {i}: descriptor is not an object")
    dtype, shape, off, nbytes = s.get("dtype"), s.get("shape"), s.get("offset"), s.get("nbytes")
    # Plain numbers only (no objects, records, sub-arrays, dates, strings or zero-size items), named the
    # way the encoder names them: checked before numpy parses the text.
    if not isinstance(dtype, str) or not _DTYPE.fullmatch(dtype):
        raise CodecError(f"array {i}: dtype {str(dtype)[:40]!r} is not a plain numeric type like '<f4'")
    try:
        dt = np.dtype(dtype)
    except TypeError as exc:  # e.g. '<f3'
        raise CodecError(f"array {i}: bad dtype {dtype!r} ({exc})") from None
    if dt.kind not in "biufc" or dt.itemsize == 0:
        raise CodecError(f"array {i}: dtype {dtype!r} is not a plain numeric type like '<f4'")
    if not isinstance(shape, list) or len(shape) > MAX_NDIM or not all(_is_int(d) and d >= 0 for d in shape):
        raise CodecError(f"array {i}: shape must be a list of at most {MAX_NDIM} non-negative integers")
    if not (_is_int(off) and _is_int(nbytes) and off >= 0 and nbytes >= 0):
        raise CodecError(f"array {i}: offset and nbytes must be non-negative integers")
    if math.prod(shape) * dt.itemsize != nbytes:  # exact (Python integers): a huge shape cannot wrap around
        raise CodecError(f"array {i}: dtype/shape do not match {nbytes} bytes")
    if off + nbytes > len(buf):
        raise CodecError(f"array {i}: buffer runs past the end of the payload")
    raw = buf[off : off + nbytes]
    if s.get("bytes"):
        if dt != np.uint8 or len(shape) != 1:
            raise CodecError(f"array {i}: a bytes buffer must be |u1 of one dimension")
        return bytes(raw)
    try:
        return np.frombuffer(raw, dtype=dt).reshape(shape)
    except ValueError as exc:  # e.g. an empty array of shape (0, 2**62): "array is too big"
        raise CodecError(f"array {i}: {exc}") from None


def decode(payload: bytes | bytearray | memoryview, expected: type[M] | None = None, max_bytes: int | None = None) -> M:
    """Decode and validate a payload. Arrays are zero-copy, read-only views into ``payload``.

    Raises :class:`CodecError` with a reason for anything malformed, oversized, of another type than
    ``expected``, or invalid as a message.
    """
    buf = memoryview(payload)
    if max_bytes is not None and len(buf) > max_bytes:
        raise CodecError(f"payload of {len(buf)} bytes exceeds the limit of {max_bytes}")
    header = _read_header(buf)
    name, version = header["type"], header["v"]
    cls = REGISTRY.get(name) if isinstance(name, str) else None
    if cls is None:
        raise CodecError(f"unknown message type {name!r}")
    if expected is not None and cls is not expected:
        raise CodecError(f"expected {expected.msg_type}, got {name}")
    if version != cls.msg_version:
        raise CodecError(f"{name} version {version} is not supported (this build speaks {cls.msg_version})")
    specs = header["arrays"]
    if not isinstance(specs, list):
        raise CodecError("arrays is not a list")
    arrays = [_array_of(i, s, buf) for i, s in enumerate(specs)]

    def fill(x: Any) -> Any:
        if isinstance(x, dict):
            if len(x) == 1:
                (k, v), = x.items()
                if k in ("$nd", "$bytes"):
                    if not _is_int(v) or not 0 <= v < len(arrays):
                        raise CodecError(f"array reference {str(v)[:40]!r} out of range")
                    if isinstance(arrays[v], bytes) != (k == "$bytes"):
                        raise CodecError(f"{k} reference {v} names a buffer of the other kind")
                    return arrays[v]
                if k == "$f":
                    if not isinstance(v, str) or v not in _NONFINITE:
                        raise CodecError(f"$f marker {str(v)[:40]!r} is not one of {sorted(_NONFINITE)}")
                    return _NONFINITE[v]
            return {k: fill(v) for k, v in x.items()}
        if isinstance(x, list):
            return [fill(v) for v in x]
        return x

    body = fill(header["body"])
    try:
        return cls.model_validate(body)  # type: ignore[return-value]
    except ValidationError as exc:
        raise CodecError(f"invalid {name}: {_short(exc)}") from None
    except (TypeError, ValueError, ArithmeticError, LookupError, RecursionError) as exc:
        # A validator that trips over a value pydantic let through: still the payload's fault.
        raise CodecError(f"invalid {name}: {type(exc).__name__}: {str(exc)[:200]}") from None


def _short(exc: ValidationError) -> str:
    errs = exc.errors(include_url=False)
    parts = [f"{'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}" for e in errs[:5]]
    more = f" (+{len(errs) - 5} more)" if len(errs) > 5 else ""
    return "; ".join(parts) + more
