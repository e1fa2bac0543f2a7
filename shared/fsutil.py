"""Crash-safe file writes: a temporary file in the same folder, fsync, an atomic rename, fsync of the
folder. Readers see the old file or the new one, never a torn one. The one home of these helpers."""

from __future__ import annotations

import contextlib
import io
import json
import os
import secrets
from pathlib import Path
from typing import Any, Iterator

import numpy as np


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# Read once at import: os.umask can only be read by setting it, and setting it to 0 for a moment on
# every write would give files that other threads create meanwhile mode 0666.
_UMASK = _read_umask()


def fsync_dir(path: Path) -> None:
    """fsync a directory, so that a rename inside it survives a crash (a no-op where it cannot be opened)."""
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, suffix: str | None = None, mode: int | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it is fsynced, given ``mode`` (default: the
    usual 0666 minus the umask) and renamed onto ``path`` (parents created); on an exception it is removed
    and ``path`` is untouched. ``suffix`` (default: ``path``'s own) lets libraries that pick a format by
    extension write to it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sfx = path.suffix if suffix is None else suffix
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}{sfx}"
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"nothing was written to the temporary file for {path}")
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK if mode is None else mode)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    finally:
        if tmp.exists():
            with contextlib.suppress(OSError):
                tmp.unlink()


def atomic_write_bytes(path: str | os.PathLike, data: bytes | bytearray | memoryview, mode: int | None = None) -> Path:
    """``mode`` (e.g. 0o600 for a secret) applies from the temporary file's creation on."""
    path = Path(path)
    with atomic_output(path, mode=mode) as tmp:
        with open(tmp, "wb", opener=lambda p, flags: os.open(p, flags, 0o666 if mode is None else mode)) as f:
            f.write(data)
    return path


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for files: numpy arrays and scalars as lists and numbers, anything
    else (paths, enums) as its string. (The wire codec is strict instead: shared/codec.py.)"""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    return str(o)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    return atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, default=json_default) + "\n").encode())


def atomic_write_npz(path: str | os.PathLike, **arrays: np.ndarray) -> Path:
    bio = io.BytesIO()
    np.savez(bio, **arrays)
    return atomic_write_bytes(path, bio.getvalue())


def format_mismatch(head: dict, name: str, version: int, path: str | os.PathLike) -> str | None:
    """Why the JSON header ``head`` read from ``path`` is not a ``name`` file that this code reads (its
    ``format`` differs, or its ``version`` is newer than ``version``), or None."""
    if head.get("format") != name:
        return f"{path} is not a {name} file"
    if int(head.get("version", 0)) > version:
        return f"{path}: {name} version {head.get('version')} is newer than {version}"
    return None
