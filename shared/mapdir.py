"""A map is a directory.

Layout (every file written atomically: temp file in the same folder, fsync, rename, fsync dir)::

    MAPDIR/
      meta.json                 map id, format version, map version, counts, bounds, settings,
                                status of each stage (mapping / lifting / training), free "extra"
      gaussians.ply             standard 3DGS binary PLY (opens in common splat viewers)
      gaussians.attrs.npz       optional sidecar: Gaussian ids and extra per-Gaussian fields
      keyframes/
        000042.rgb.png          uint8 RGB (stored as an ordinary 8-bit PNG)
        000042.depth.png        16-bit PNG, millimetres (0 = invalid)
        000042.json             {id, stamp_ns, world_from_camera 4x4, K 3x3, width, height,
                                 depth_scale (units per metre, 1000), submap, extra}; written
                                 last, so a keyframe exists exactly when its json exists
      artifacts/                outputs of later stages, by name (e.g. "lifting/features.npz",
                                "localization/scorer.pt"): use artifact_path() + atomic helpers

Writers of other stages::

    md = MapDir.open("maps/home")
    with atomic_output(md.artifact_path("localization/scorer.pt")) as tmp:
        torch.save(state, tmp)                  # any library that writes to a path
    md.write_artifact_npz("lifting/features.npz", features=f, ids=ids)
    md.set_status("lifting", "done", features="lifting/features.npz")

Readers never see a half-written file. Read-modify-write of ``meta.json`` holds an advisory
lock (``.lock``). :meth:`MapDir.export_archive` / :meth:`MapDir.import_archive` move a whole map
as one tar file, byte-exact.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import tarfile
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

__all__ = [
    "MapDirError",
    "MapDir",
    "Keyframe",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_npz",
    "atomic_output",
    "rigid_pose_problem",
    "FORMAT_NAME",
    "FORMAT_VERSION",
]

FORMAT_NAME = "gauscoremap-map"
FORMAT_VERSION = 1
STAGES = ("mapping", "lifting", "training")
STATUS_VALUES = ("absent", "running", "done", "failed", "stale")


class MapDirError(ValueError):
    """A map directory that is missing, malformed, or a request that does not fit it."""


# atomic file writes live in shared.fsutil (re-exported here for the map's users)
from shared.fsutil import _fsync_dir, atomic_output, atomic_write_bytes, atomic_write_json, atomic_write_npz  # noqa: E402,F401


# ----------------------------------------------------------------------------------------------
# keyframes


@dataclass
class Keyframe:
    """One stored keyframe. ``depth`` float32 metres (0 = invalid), ``rgb`` uint8 HxWx3 RGB,
    ``world_from_camera`` 4x4 float64 (optical camera), ``K`` 3x3 float64."""

    id: int
    stamp_ns: int
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    world_from_camera: np.ndarray
    submap: int = -1
    extra: dict = field(default_factory=dict)

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])


@dataclass
class KeyframeInfo:
    """A keyframe's metadata without its images (cheap to list)."""

    id: int
    stamp_ns: int
    K: np.ndarray
    world_from_camera: np.ndarray
    width: int
    height: int
    submap: int
    extra: dict
    rgb_path: Path
    depth_path: Path
    depth_scale: float

    def load(self) -> Keyframe:
        import cv2

        bgr = cv2.imread(str(self.rgb_path), cv2.IMREAD_COLOR)
        d16 = cv2.imread(str(self.depth_path), cv2.IMREAD_UNCHANGED)
        if bgr is None or d16 is None:
            raise MapDirError(f"keyframe {self.id}: cannot read {self.rgb_path.name} / {self.depth_path.name}")
        if d16.dtype != np.uint16:
            raise MapDirError(f"keyframe {self.id}: depth png is {d16.dtype}, expected uint16")
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        depth = (d16.astype(np.float32) / np.float32(self.depth_scale)).astype(np.float32)
        return Keyframe(self.id, self.stamp_ns, rgb, depth, self.K.copy(), self.world_from_camera.copy(),
                        self.submap, dict(self.extra))


_ARTIFACT_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*(/[A-Za-z0-9_][A-Za-z0-9_.\-]*)*$")


def rigid_pose_problem(T: np.ndarray, atol: float = 1e-3) -> str | None:
    """Why a 4x4 ``T`` is not a finite rigid transform (None if it is): shape, non-finite entries,
    last row, |R R^T - I| above ``atol``, or a reflection. The one pose check of the map and the
    mapper's input validation."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return f"must be a finite 4x4 matrix, got shape {T.shape}"
    R = T[:3, :3]
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if not np.allclose(T[3], [0, 0, 0, 1]) or err > atol or np.linalg.det(R) < 0:
        return f"is not a rigid transform (|R R^T - I| = {err:.2e}, det {np.linalg.det(R):.3f}, last row {T[3].tolist()})"
    return None


def _check_pose(T: np.ndarray, what: str) -> np.ndarray:
    problem = rigid_pose_problem(T)
    if problem is not None:
        raise MapDirError(f"{what} {problem}")
    return np.asarray(T, dtype=np.float64)


class MapDir:
    """Handle to a map directory (see the module docstring). Create with :meth:`create`, open an
    existing one with :meth:`open`."""

    META = "meta.json"
    PLY = "gaussians.ply"
    ATTRS = "gaussians.attrs.npz"
    KEYFRAMES = "keyframes"
    ARTIFACTS = "artifacts"

    def __init__(self, path: Path, meta: dict):
        self.path = Path(path)
        self._meta = meta

    # ---- lifecycle ----------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | os.PathLike, map_id: str | None = None, settings: dict | None = None,
               exist_ok: bool = False) -> "MapDir":
        path = Path(path)
        if (path / cls.META).exists():
            if exist_ok:
                return cls.open(path)
            raise MapDirError(f"a map already exists at {path}")
        if path.exists() and any(p for p in path.iterdir() if not p.name.startswith(".")):
            raise MapDirError(f"{path} exists and is not an empty directory")
        path.mkdir(parents=True, exist_ok=True)
        (path / cls.KEYFRAMES).mkdir(exist_ok=True)
        (path / cls.ARTIFACTS).mkdir(exist_ok=True)
        now = time.time_ns()
        meta = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "map_id": map_id or path.resolve().name,
            "version": 0,
            "created_ns": now,
            "updated_ns": now,
            "num_gaussians": 0,
            "num_keyframes": 0,
            "bounds": None,
            "settings": dict(settings or {}),
            "status": {s: {"state": "absent"} for s in STAGES},
            "extra": {},
        }
        atomic_write_json(path / cls.META, meta)
        return cls(path, meta)

    @classmethod
    def open(cls, path: str | os.PathLike) -> "MapDir":
        path = Path(path)
        mp = path / cls.META
        if not mp.is_file():
            raise MapDirError(f"no map at {path} (missing {cls.META})")
        meta = cls._read_meta(mp)
        return cls(path, meta)

    @staticmethod
    def _read_meta(mp: Path) -> dict:
        try:
            meta = json.loads(mp.read_text())
        except json.JSONDecodeError as e:
            raise MapDirError(f"{mp} is not valid JSON: {e}") from e
        if meta.get("format") != FORMAT_NAME:
            raise MapDirError(f"{mp} is not a {FORMAT_NAME} meta file (format={meta.get('format')!r})")
        if int(meta.get("format_version", -1)) > FORMAT_VERSION:
            raise MapDirError(f"{mp} has format_version {meta.get('format_version')}, this code reads <= {FORMAT_VERSION}")
        return meta

    def reload(self) -> "MapDir":
        self._meta = self._read_meta(self.path / self.META)
        return self

    @property
    def meta(self) -> dict:
        """A copy of the metadata as last read or written by this handle (see :meth:`reload`)."""
        return json.loads(json.dumps(self._meta))

    @property
    def map_id(self) -> str:
        return str(self._meta["map_id"])

    @property
    def version(self) -> int:
        return int(self._meta["version"])

    @contextlib.contextmanager
    def _locked(self):
        with open(self.path / ".lock", "a+") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def update_meta(self, fn) -> dict:
        """Read-modify-write meta.json under the lock: ``fn(meta_dict)`` edits it in place."""
        with self._locked():
            meta = self._read_meta(self.path / self.META)
            fn(meta)
            meta["updated_ns"] = time.time_ns()
            atomic_write_json(self.path / self.META, meta)
            self._meta = meta
        return self.meta

    def set_status(self, stage: str, state: str, **info: Any) -> dict:
        """Record a stage's state (``absent|running|done|failed|stale``) plus free info."""
        if state not in STATUS_VALUES:
            raise MapDirError(f"status {state!r} not in {STATUS_VALUES}")

        def f(meta):
            meta.setdefault("status", {})[stage] = {"state": state, "updated_ns": time.time_ns(), **info}

        return self.update_meta(f)

    def status(self, stage: str) -> str:
        return str(self._meta.get("status", {}).get(stage, {}).get("state", "absent"))

    # ---- Gaussians ----------------------------------------------------------------------------
    def save_gaussians(self, gmap, meta_update: dict | None = None) -> int:
        """Write the Gaussians (PLY + sidecar when ids/extra exist) atomically and bump the map
        version; returns the new version. Later-stage statuses become ``stale`` if they were done."""
        from shared.gaussians import GaussianMap, attrs_bytes, ply_bytes

        if not isinstance(gmap, GaussianMap):
            raise MapDirError(f"save_gaussians expects a GaussianMap, got {type(gmap).__name__}")
        gmap.validate()
        with self._locked():
            atomic_write_bytes(self.path / self.PLY, ply_bytes(gmap))
            if gmap.ids is not None or gmap.extra:
                atomic_write_bytes(self.path / self.ATTRS, attrs_bytes(gmap))
            elif (self.path / self.ATTRS).exists():
                (self.path / self.ATTRS).unlink()
            meta = self._read_meta(self.path / self.META)
            meta["version"] = int(meta.get("version", 0)) + 1
            meta["num_gaussians"] = len(gmap)
            lo, hi = gmap.bounds()
            meta["bounds"] = None if len(gmap) == 0 else {"lo": lo.tolist(), "hi": hi.tolist()}
            for stage in ("lifting", "training"):
                st = meta.setdefault("status", {}).setdefault(stage, {"state": "absent"})
                if st.get("state") == "done":
                    st["state"] = "stale"
            if meta_update:
                _deep_update(meta, meta_update)
            meta["updated_ns"] = time.time_ns()
            atomic_write_json(self.path / self.META, meta)
            self._meta = meta
        return self.version

    def has_gaussians(self) -> bool:
        return (self.path / self.PLY).is_file()

    def load_gaussians(self):
        """The stored GaussianMap (with ids / extra fields from the sidecar when present)."""
        from shared.gaussians import load_attrs, load_ply

        if not self.has_gaussians():
            raise MapDirError(f"map {self.path} has no {self.PLY} yet")
        g = load_ply(self.path / self.PLY)
        if (self.path / self.ATTRS).is_file():
            g = load_attrs(self.path / self.ATTRS, g)
        return g

    # ---- keyframes ----------------------------------------------------------------------------
    def _kf_dir(self) -> Path:
        d = self.path / self.KEYFRAMES
        d.mkdir(exist_ok=True)
        return d

    def add_keyframe(self, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray,
                     stamp_ns: int, submap: int = -1, kf_id: int | None = None, extra: dict | None = None,
                     depth_scale: float = 1000.0) -> int:
        """Store a keyframe; returns its id (next free id unless given). Depth is stored as 16-bit
        PNG in 1/depth_scale metres (values beyond 65.535 m at mm scale, NaN, inf or <= 0 -> 0)."""
        import cv2

        rgb = np.asarray(rgb)
        depth = np.asarray(depth)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise MapDirError(f"rgb must be uint8 HxWx3, got {rgb.dtype} {rgb.shape}")
        if depth.shape != rgb.shape[:2]:
            raise MapDirError(f"depth shape {depth.shape} does not match rgb {rgb.shape[:2]}")
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise MapDirError(f"K must be a finite 3x3 intrinsic matrix with positive focal lengths")
        T = _check_pose(world_from_camera, "world_from_camera")
        d = np.asarray(depth, dtype=np.float64) * depth_scale
        d = np.where(np.isfinite(d) & (d > 0) & (d < 65535.5), np.rint(d), 0).astype(np.uint16)
        kdir = self._kf_dir()
        with self._locked():
            if kf_id is None:
                ids = self.keyframe_ids()
                kf_id = (ids[-1] + 1) if ids else 0
            kf_id = int(kf_id)
            stem = f"{kf_id:06d}"
            ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
            ok2, dpng = cv2.imencode(".png", d)
            if not (ok and ok2):
                raise MapDirError("PNG encoding failed")
            atomic_write_bytes(kdir / f"{stem}.rgb.png", png.tobytes())
            atomic_write_bytes(kdir / f"{stem}.depth.png", dpng.tobytes())
            atomic_write_json(kdir / f"{stem}.json", {
                "id": kf_id, "stamp_ns": int(stamp_ns), "world_from_camera": T.tolist(), "K": K.tolist(),
                "width": int(rgb.shape[1]), "height": int(rgb.shape[0]), "depth_scale": float(depth_scale),
                "submap": int(submap), "rgb": f"{stem}.rgb.png", "depth": f"{stem}.depth.png",
                "extra": dict(extra or {}),
            })
            n = len(self.keyframe_ids())
            meta = self._read_meta(self.path / self.META)
            meta["num_keyframes"] = n
            meta["updated_ns"] = time.time_ns()
            atomic_write_json(self.path / self.META, meta)
            self._meta = meta
        return kf_id

    def keyframe_ids(self) -> list[int]:
        d = self.path / self.KEYFRAMES
        if not d.is_dir():
            return []
        out = []
        for p in d.glob("[0-9]*.json"):
            try:
                out.append(int(p.stem))
            except ValueError:
                continue
        return sorted(out)

    def keyframe_info(self, kf_id: int) -> KeyframeInfo:
        d = self.path / self.KEYFRAMES
        p = d / f"{int(kf_id):06d}.json"
        if not p.is_file():
            raise MapDirError(f"no keyframe {kf_id} in {self.path}")
        j = json.loads(p.read_text())
        return KeyframeInfo(
            id=int(j["id"]), stamp_ns=int(j["stamp_ns"]), K=np.array(j["K"], dtype=np.float64),
            world_from_camera=np.array(j["world_from_camera"], dtype=np.float64), width=int(j["width"]),
            height=int(j["height"]), submap=int(j.get("submap", -1)), extra=dict(j.get("extra", {})),
            rgb_path=d / j["rgb"], depth_path=d / j["depth"], depth_scale=float(j.get("depth_scale", 1000.0)),
        )

    def keyframe_infos(self) -> list[KeyframeInfo]:
        return [self.keyframe_info(i) for i in self.keyframe_ids()]

    def keyframe(self, kf_id: int) -> Keyframe:
        return self.keyframe_info(kf_id).load()

    def keyframes(self) -> Iterator[Keyframe]:
        """All keyframes in id order, images loaded lazily one at a time."""
        for i in self.keyframe_ids():
            yield self.keyframe(i)

    # ---- artifacts of other stages ------------------------------------------------------------
    def artifact_path(self, name: str) -> Path:
        """Path of artifact ``name`` (relative, '/'-separated, letters/digits/._-) under
        ``artifacts/``; parent folders are created. Write it atomically: :func:`atomic_output`,
        :meth:`write_artifact_bytes`, :meth:`write_artifact_json` or :meth:`write_artifact_npz`."""
        if not isinstance(name, str) or not _ARTIFACT_RE.match(name) or ".." in name.split("/"):
            raise MapDirError(f"bad artifact name {name!r}")
        p = self.path / self.ARTIFACTS / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def has_artifact(self, name: str) -> bool:
        return self.artifact_path(name).is_file()

    def write_artifact_bytes(self, name: str, data: bytes) -> Path:
        return atomic_write_bytes(self.artifact_path(name), data)

    def write_artifact_json(self, name: str, obj: Any) -> Path:
        return atomic_write_json(self.artifact_path(name), obj)

    def write_artifact_npz(self, name: str, **arrays: np.ndarray) -> Path:
        return atomic_write_npz(self.artifact_path(name), **arrays)

    def read_artifact_json(self, name: str) -> Any:
        p = self.artifact_path(name)
        if not p.is_file():
            raise MapDirError(f"map {self.path} has no artifact {name!r}")
        return json.loads(p.read_text())

    def read_artifact_npz(self, name: str) -> dict[str, np.ndarray]:
        p = self.artifact_path(name)
        if not p.is_file():
            raise MapDirError(f"map {self.path} has no artifact {name!r}")
        with np.load(p, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    # ---- export / import ----------------------------------------------------------------------
    def files(self) -> list[Path]:
        """Every regular file of the map (relative paths, sorted), lock and temp files excluded."""
        out = []
        for p in sorted(self.path.rglob("*")):
            if p.is_file() and not any(part.startswith(".") for part in p.relative_to(self.path).parts):
                out.append(p.relative_to(self.path))
        return out

    def export_archive(self, out: str | os.PathLike) -> Path:
        """Write the whole map as one tar (``.tar``, or gzip-compressed when ``out`` ends in
        ``.tar.gz`` / ``.tgz``) atomically. Files are stored byte-exact in sorted order."""
        out = Path(out)
        mode = "w:gz" if out.name.endswith((".tar.gz", ".tgz")) else "w"
        with self._locked(), atomic_output(out, suffix="") as tmp:
            with tarfile.open(tmp, mode) as tf:
                for rel in self.files():
                    tf.add(self.path / rel, arcname=str(rel), recursive=False)
        return out

    @classmethod
    def import_archive(cls, archive: str | os.PathLike, dest: str | os.PathLike) -> "MapDir":
        """Unpack an archive written by :meth:`export_archive` into ``dest`` (must not hold a map);
        unpacked into a temp folder first, then renamed into place."""
        archive = Path(archive)
        dest = Path(dest)
        if dest.exists() and any(dest.iterdir()):
            raise MapDirError(f"{dest} exists and is not empty")
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.import-", dir=dest.parent))
        try:
            with tarfile.open(archive, "r:*") as tf:
                for m in tf.getmembers():
                    if not (m.isfile() or m.isdir()) or m.name.startswith("/") or ".." in Path(m.name).parts:
                        raise MapDirError(f"archive member {m.name!r} is not a plain relative file")
                tf.extractall(tmp, filter="data")
            cls._read_meta(tmp / cls.META)
            (tmp / cls.KEYFRAMES).mkdir(exist_ok=True)
            (tmp / cls.ARTIFACTS).mkdir(exist_ok=True)
            if dest.exists():
                dest.rmdir()
            os.replace(tmp, dest)
            _fsync_dir(dest.parent)
        except Exception:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return cls.open(dest)

    def __repr__(self) -> str:
        return (f"MapDir({str(self.path)!r}, id={self.map_id!r}, v{self.version}, "
                f"{self._meta.get('num_gaussians', 0)} Gaussians, {self._meta.get('num_keyframes', 0)} keyframes)")


def _deep_update(d: dict, u: dict) -> None:
    for k, v in u.items():
        if isinstance(v, dict) and isinstance(d.get(k), dict):
            _deep_update(d[k], v)
        else:
            d[k] = v
