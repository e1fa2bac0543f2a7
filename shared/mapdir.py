"""A map is a directory; a map version is one atomic step.

Layout (see docs/map-storage.md for the commit protocol, recovery and what a reader verifies)::

    MAPDIR/
      meta.json                 the one pointer: map id, format version, map version, counts, bounds,
                                settings, status of each stage (mapping / lifting / training), free
                                "extra", and the manifest of the current Gaussians ("gaussians": their
                                folder and each file's size and sha256) plus the kept older versions
                                ("previous")
      versions/000012/          one folder per committed version, immutable once named in meta.json:
        gaussians.ply           standard 3DGS binary PLY (opens in common splat viewers)
        gaussians.attrs.npz     optional sidecar: Gaussian ids and extra per-Gaussian fields
      gaussians.ply             symlink to the current version's PLY, for viewers (the code reads the
                                manifest, never this link)
      keyframes/
        000042.rgb.png          uint8 RGB (stored as an ordinary 8-bit PNG)
        000042.depth.png        16-bit PNG, millimetres (0 = invalid)
        000042.json             {id, stamp_ns, world_from_camera 4x4, K 3x3, width, height,
                                 depth_scale (units per metre, 1000), submap, extra}; written
                                 last, so a keyframe exists exactly when its json exists
      artifacts/                outputs of later stages, by name (e.g. "lifting/features.npz",
                                "localization/scorer.pt"): use artifact_path() + atomic helpers; an
                                artifact derived from the Gaussians records the map version it was
                                made from, and its reader compares it with the version it loaded

Writers of other stages::

    md = MapDir.open("maps/home")
    version = md.version                        # the handle's version: load_gaussians() reads it
    g = md.load_gaussians(version)              # even after a newer version is committed
    with atomic_output(md.artifact_path("localization/scorer.pt")) as tmp:
        torch.save({"map_version": version, ...}, tmp)   # any library that writes to a path
    md.set_status("lifting", "done", map_version=version)

Readers never see a half-written file. Read-modify-write of ``meta.json`` holds an advisory lock
(``.lock``); :meth:`MapDir.open` clears what a crashed writer left (staging folders, temp files,
versions no manifest names) when nobody holds that lock. A stage ``running`` records its writer
(pid, host, process start, heartbeat); readers see ``interrupted`` with the reason once that writer
is gone. :meth:`MapDir.export_archive` / :meth:`MapDir.import_archive` move a whole map as one tar
file, byte-exact.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import secrets
import shutil
import socket
import tarfile
import tempfile
import threading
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
FORMAT_VERSION = 2  # 2: versions/<n>/ + a manifest with checksums in meta.json (1: files at the top)
STAGES = ("mapping", "lifting", "training")
#: ``interrupted`` is never stored: readers see it for a ``running`` stage whose writer is gone
STATUS_VALUES = ("absent", "running", "done", "failed", "stale", "interrupted")
#: committed versions kept on disk (the current one included): older ones are garbage-collected
KEEP_VERSIONS = 3
#: artifact temp files (written without the map lock) older than this are a crashed writer's
ORPHAN_TEMP_AGE_S = 600.0


class MapDirError(ValueError):
    """A map directory that is missing, malformed, or a request that does not fit it."""


#: fault injection for the crash tests: called with a step name after every file operation of a
#: commit (the tests make it ``os._exit`` at step k); None in normal use
STEP_HOOK = None


def _step(name: str) -> None:
    if STEP_HOOK is not None:
        STEP_HOOK(name)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _tmp_name(name: str) -> str:
    return f".{name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"


# ----------------------------------------------------------------------------------------------
# writers of a stage: who runs it, and whether it is still alive


def _proc_start(pid: int) -> int | None:
    """Start time of process ``pid`` (clock ticks since boot, Linux /proc), None when unknown; a
    zombie counts as gone (-1)."""
    try:
        raw = Path(f"/proc/{int(pid)}/stat").read_text()
    except (OSError, ValueError):
        return None
    rest = raw[raw.rfind(")") + 2:].split()
    if not rest or rest[0] in ("Z", "X"):
        return -1
    try:
        return int(rest[19])
    except (IndexError, ValueError):
        return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return _proc_start(pid) != -1


def writer_info(heartbeat_s: float | None = None) -> dict:
    """This process as the writer of a stage: pid, host, process start (to tell a reused pid), start
    and heartbeat time (ns) and, when it beats, the heartbeat interval (s)."""
    now = time.time_ns()
    return {"pid": os.getpid(), "host": socket.gethostname(), "proc_start": _proc_start(os.getpid()),
            "started_ns": now, "heartbeat_ns": now, "heartbeat_s": heartbeat_s}


def _is_me(w: dict) -> bool:
    return w.get("pid") == os.getpid() and w.get("host") == socket.gethostname()


def writer_gone(w: dict, now_ns: int | None = None) -> str | None:
    """Why the writer ``w`` (:func:`writer_info`) is known to be dead, or None. On its own host the pid
    (and its start time) says so; from elsewhere only a missed heartbeat (4 intervals, 30 s at least)."""
    host, pid = w.get("host"), w.get("pid")
    if host == socket.gethostname() and isinstance(pid, int):
        if not _pid_alive(pid):
            return f"its writer (pid {pid} on {host}) is gone"
        start = _proc_start(pid)
        if w.get("proc_start") is not None and start is not None and start != w["proc_start"]:
            return f"its writer (pid {pid} on {host}) is gone (the pid now belongs to another process)"
        return None
    hb, every = w.get("heartbeat_ns"), w.get("heartbeat_s")
    if hb and every:
        age = ((now_ns or time.time_ns()) - int(hb)) / 1e9
        if age > max(4 * float(every), 30.0):
            return f"its writer (pid {pid} on {host}) sent no heartbeat for {age:.0f} s"
    return None


def effective_status(st: dict) -> dict:
    """A stage's status as readers see it: ``running`` with a dead writer becomes ``interrupted``
    (``reason`` says why)."""
    w = st.get("writer")
    if not isinstance(w, dict) and isinstance(st.get("pid"), int) and st.get("host"):
        w = {"pid": st["pid"], "host": st["host"]}  # a stage that names its own pid / host (training)
    if st.get("state") == "running" and isinstance(w, dict):
        why = writer_gone(w)
        if why:
            return {**st, "state": "interrupted", "reason": f"{why} while it was running"}
    return st


# atomic file writes live in shared.fsutil (re-exported here for the map's users)
from shared.datasets.frame import RgbSized  # noqa: E402
from shared.fsutil import atomic_output, atomic_write_bytes, atomic_write_json, atomic_write_npz, json_default  # noqa: E402,F401
from shared.fsutil import fsync_dir as _fsync_dir  # noqa: E402


# ----------------------------------------------------------------------------------------------
# keyframes


@dataclass
class Keyframe(RgbSized):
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
    existing one with :meth:`open`. The handle's :attr:`version` is the one last read (open,
    :meth:`reload`, or a write through it); :meth:`load_gaussians` reads that version."""

    META = "meta.json"
    PLY = "gaussians.ply"
    ATTRS = "gaussians.attrs.npz"
    VERSIONS = "versions"
    KEYFRAMES = "keyframes"
    ARTIFACTS = "artifacts"

    def __init__(self, path: Path, meta: dict):
        self.path = Path(path)
        self._meta = meta
        self._beats: dict[str, float] = {}  # stage -> heartbeat interval (s) while this object beats it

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
            "gaussians": None,
            "previous": [],
            "settings": dict(settings or {}),
            "status": {s: {"state": "absent"} for s in STAGES},
            "extra": {},
        }
        md = cls(path, meta)
        with md._locked():
            md._commit_meta(meta)  # first: a folder with meta.json is a map, whatever else exists
        for sub in (cls.KEYFRAMES, cls.ARTIFACTS, cls.VERSIONS):
            (path / sub).mkdir(exist_ok=True)
        return md

    @classmethod
    def open(cls, path: str | os.PathLike) -> "MapDir":
        """Open the map at ``path``. What a crashed writer left in the version store (staging
        folders, meta temp files, versions the manifest does not name, a format-1 layout) is cleared
        first when no writer holds the lock (:meth:`recover` does the full sweep)."""
        path = Path(path)
        mp = path / cls.META
        if not mp.is_file():
            raise MapDirError(f"no map at {path} (missing {cls.META})")
        md = cls(path, cls._read_meta(mp))
        if md._store_leftovers():
            try:
                with md._locked(blocking=False) as got:
                    if got:
                        md._recover_store()
            except OSError:
                pass  # a read-only mount: read what the manifest names, leave the rest
        return md

    @staticmethod
    def _read_meta(mp: Path) -> dict:
        try:
            meta = json.loads(mp.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise MapDirError(f"{mp} is not valid JSON: {e}") from e
        except OSError as e:
            raise MapDirError(f"cannot read {mp}: {e}") from e
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
            raise MapDirError(f"{mp} is not a {FORMAT_NAME} meta file")
        if int(meta.get("format_version", -1)) > FORMAT_VERSION:
            raise MapDirError(f"{mp} has format_version {meta.get('format_version')}, this code reads <= {FORMAT_VERSION}")
        return meta

    def reload(self) -> "MapDir":
        self._meta = self._read_meta(self.path / self.META)
        return self

    @property
    def meta(self) -> dict:
        """A copy of the metadata as last read or written by this handle (see :meth:`reload`), with
        each stage's status as readers see it (:func:`effective_status`)."""
        m = json.loads(json.dumps(self._meta))
        m["status"] = {k: effective_status(v) for k, v in m.get("status", {}).items()}
        return m

    @property
    def map_id(self) -> str:
        return str(self._meta["map_id"])

    @property
    def version(self) -> int:
        return int(self._meta["version"])

    @contextlib.contextmanager
    def _locked(self, blocking: bool = True):
        with open(self.path / ".lock", "a+") as f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
                got = True
            except BlockingIOError:
                got = False  # a writer holds it (only with blocking=False)
            try:
                yield got
            finally:
                if got:
                    fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def _commit_meta(self, meta: dict) -> None:
        """Switch meta.json (the pointer) in one rename: temp file, fsync, rename, fsync of the folder.
        Hold the lock."""
        meta["updated_ns"] = time.time_ns()
        tmp = self.path / _tmp_name(self.META)
        try:
            _write_synced(tmp, (json.dumps(meta, indent=2, sort_keys=True, default=json_default) + "\n").encode())
            _step("meta: temp written")
            os.replace(tmp, self.path / self.META)
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        _step("meta: renamed")
        _fsync_dir(self.path)
        _step("meta: folder synced")
        self._meta = meta

    def update_meta(self, fn) -> dict:
        """Read-modify-write meta.json under the lock: ``fn(meta_dict)`` edits it in place (the
        version manifest is the store's: leave ``version``, ``gaussians`` and ``previous`` alone)."""
        with self._locked():
            meta = self._read_meta(self.path / self.META)
            fn(meta)
            self._commit_meta(meta)
        return self.meta

    def set_status(self, stage: str, state: str, **info: Any) -> dict:
        """Record a stage's state (``absent|running|done|failed|stale``) plus free info. ``running``
        records this process as the stage's writer (kept while the same process stays running)."""
        if state not in STATUS_VALUES or state == "interrupted":
            raise MapDirError(f"status {state!r} not in {STATUS_VALUES[:-1]}")
        beats = self._beats.get(stage)

        def f(meta):
            st = meta.setdefault("status", {})
            if state == "running" and "writer" not in info and "pid" not in info:  # (pid / host given: that's the writer)
                w = st.get(stage, {}).get("writer")
                if isinstance(w, dict) and _is_me(w) and st.get(stage, {}).get("state") == "running":
                    info["writer"] = {**w, "heartbeat_ns": time.time_ns(), **({"heartbeat_s": beats} if beats else {})}
                else:
                    info["writer"] = writer_info(beats)
            st[stage] = {"state": state, "updated_ns": time.time_ns(), **info}

        return self.update_meta(f)

    def status(self, stage: str) -> str:
        return str(effective_status(self._meta.get("status", {}).get(stage, {})).get("state", "absent"))

    def stage_status(self, stage: str, reload: bool = True) -> dict:
        """A stage's status dict as readers see it (re-read from disk unless ``reload=False``)."""
        if reload:
            self.reload()
        return dict(self.meta.get("status", {}).get(stage, {"state": "absent"}))

    def heartbeat(self, stage: str) -> bool:
        """Refresh this process's heartbeat on a ``running`` stage; False (and nothing written) when it
        is not the writer."""
        if not self._writing(self.stage_status(stage)):
            return False
        beat = []

        def f(meta):
            st = meta.get("status", {}).get(stage, {})
            if self._writing(st):
                st["writer"]["heartbeat_ns"] = time.time_ns()
                beat.append(True)

        self.update_meta(f)
        return bool(beat)

    @staticmethod
    def _writing(st: dict) -> bool:
        w = st.get("writer")
        return st.get("state") == "running" and isinstance(w, dict) and _is_me(w)

    @contextlib.contextmanager
    def beating(self, stage: str, heartbeat_s: float = 10.0) -> Iterator["MapDir"]:
        """For the ``with`` block, beat every ``heartbeat_s`` (a thread) whenever this process is the
        ``running`` writer of ``stage``, and record that interval with it, so that a reader on another
        host sees ``interrupted`` once the beats stop (a live node: the stage turns running, done and
        running again while it beats)."""
        self._beats[stage] = heartbeat_s
        stop = threading.Event()

        def beat():
            while not stop.wait(heartbeat_s):
                with contextlib.suppress(Exception):
                    self.heartbeat(stage)

        t = threading.Thread(target=beat, name=f"mapdir-heartbeat-{stage}", daemon=True)
        t.start()
        try:
            yield self
        finally:
            stop.set()
            t.join()
            self._beats.pop(stage, None)

    @contextlib.contextmanager
    def running(self, stage: str, heartbeat_s: float = 10.0, **info: Any) -> Iterator["MapDir"]:
        """Mark ``stage`` running by this process for the ``with`` block, beating as :meth:`beating`."""
        with self.beating(stage, heartbeat_s):
            self.set_status(stage, "running", **info)
            yield self

    # ---- the version store --------------------------------------------------------------------
    def _stage_version(self, version: int, files: dict[str, bytes]) -> dict:
        """Write one version's files into a staging folder and rename it to ``versions/<n>``; returns
        its manifest entry. Nothing names it yet (that is :meth:`_commit_meta`'s). Hold the lock."""
        vroot = self.path / self.VERSIONS
        vroot.mkdir(exist_ok=True)
        final = vroot / f"{version:06d}"
        if final.exists():  # staged by a writer that died before its commit (we hold the lock)
            shutil.rmtree(final)
        stage = vroot / f".{version:06d}.staging-{os.getpid()}-{secrets.token_hex(4)}"
        stage.mkdir()
        _step("version: staging folder made")
        try:
            entry = {"version": int(version), "dir": f"{self.VERSIONS}/{final.name}", "files": {},
                     "committed_ns": time.time_ns()}
            for name, data in files.items():
                _write_synced(stage / name, data)
                entry["files"][name] = {"size": len(data), "sha256": _sha256(data)}
                _step(f"version: {name} written")
            _fsync_dir(stage)
            _step("version: staging folder synced")
            os.replace(stage, final)
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
        _step("version: folder renamed")
        _fsync_dir(vroot)
        _step("version: store synced")
        return entry

    def _link_current(self) -> None:
        """Point the ``gaussians.ply`` symlink (for viewers) at the current version's PLY."""
        entry = self._meta.get("gaussians")
        link = self.path / self.PLY
        if not entry:
            return
        target = f"{entry['dir']}/{self.PLY}"
        with contextlib.suppress(OSError):
            if link.is_symlink() and os.readlink(link) == target:
                return
        tmp = self.path / _tmp_name(self.PLY)
        try:
            os.symlink(target, tmp)
            _step("link: made")
            os.replace(tmp, link)
            _step("link: renamed")
        except OSError:
            pass  # a file system without symlinks: the manifest is what counts
        finally:
            if tmp.is_symlink():
                tmp.unlink()

    def _named_dirs(self, meta: dict | None = None) -> set[str]:
        meta = self._meta if meta is None else meta
        return {e["dir"].split("/")[-1] for e in [meta.get("gaussians")] + list(meta.get("previous", [])) if e}

    def _store_leftovers(self) -> list[Path]:
        """What a crashed writer left in the version store (cheap: two folder listings)."""
        out = []
        if int(self._meta.get("format_version", 1)) < 2 and (self.path / self.PLY).is_file() \
                and not (self.path / self.PLY).is_symlink():
            out.append(self.path / self.PLY)  # a format-1 map: migrated by _recover_store
        with contextlib.suppress(OSError):
            out += [p for p in self.path.iterdir() if ".tmp-" in p.name and p.name.startswith(".")]
        vroot = self.path / self.VERSIONS
        if vroot.is_dir():
            named = self._named_dirs()
            out += [p for p in vroot.iterdir() if p.name not in named]
        if self._meta.get("gaussians"):
            link = self.path / self.PLY
            want = f"{self._meta['gaussians']['dir']}/{self.PLY}"
            if not (link.is_symlink() and os.readlink(link) == want):
                out.append(link)  # missing, stale, or a copy that followed the link
        return out

    def _recover_store(self) -> list[str]:
        """Clear :meth:`_store_leftovers` (hold the lock: no writer is mid-commit then)."""
        self._meta = self._read_meta(self.path / self.META)
        if int(self._meta.get("format_version", 1)) < 2:
            self._migrate_v1()
        removed = []
        for p in self._store_leftovers():
            if p.name == self.PLY and p.parent == self.path:
                continue
            removed.append(str(p.relative_to(self.path)))
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
            _step(f"recover: removed {p.name}")
        self._link_current()
        return removed

    def _migrate_v1(self) -> None:
        """A format-1 map (gaussians.ply + sidecar at the top): the same files as a committed version."""
        meta = self._meta
        files = {n: (self.path / n).read_bytes() for n in (self.PLY, self.ATTRS)
                 if (self.path / n).is_file() and not (self.path / n).is_symlink()}
        if self.PLY in files:
            v = max(int(meta.get("version", 0)), 1)
            entry = self._stage_version(v, files)
            entry["num_gaussians"] = int(meta.get("num_gaussians", -1))
            meta["version"], meta["gaussians"], meta["previous"] = v, entry, []
        else:
            meta.setdefault("gaussians", None)
            meta.setdefault("previous", [])
        meta["format_version"] = FORMAT_VERSION
        self._commit_meta(meta)
        with contextlib.suppress(FileNotFoundError):
            (self.path / self.ATTRS).unlink()
        if self.PLY in files:
            (self.path / self.PLY).unlink()
        (self.path / self.VERSIONS).mkdir(exist_ok=True)

    def recover(self, temp_age_s: float = ORPHAN_TEMP_AGE_S) -> list[str]:
        """The full start-up sweep of a writer (waits for the lock): the version store
        (:meth:`open`'s part), keyframe files without their json and keyframe temp files (keyframes
        are written under the lock), and artifact temp files older than ``temp_age_s`` (those are
        written without the lock, so only age tells a dead writer's). Returns the removed paths."""
        removed = []
        with self._locked():
            removed += self._recover_store()
            kdir = self.path / self.KEYFRAMES
            if kdir.is_dir():
                have = {p.name.split(".")[0] for p in kdir.glob("[0-9]*.json")}
                for p in kdir.iterdir():
                    orphan = ".tmp-" in p.name or (p.name.endswith(".png") and p.name.split(".")[0] not in have
                                                   and p.name.split(".")[0].isdigit())
                    if orphan and p.is_file():
                        p.unlink()
                        removed.append(str(p.relative_to(self.path)))
        adir = self.path / self.ARTIFACTS
        now = time.time()
        for p in adir.rglob(".*.tmp-*") if adir.is_dir() else []:
            with contextlib.suppress(OSError):
                if p.is_file() and now - p.stat().st_mtime > temp_age_s:
                    p.unlink()
                    removed.append(str(p.relative_to(self.path)))
        return removed

    # ---- Gaussians ----------------------------------------------------------------------------
    def save_gaussians(self, gmap, meta_update: dict | None = None, keep: int = KEEP_VERSIONS) -> int:
        """Commit the Gaussians (PLY + sidecar when ids/extra exist) as the next map version, one
        atomic step: the files go into ``versions/<n>/``, then meta.json is switched to a manifest
        naming them (sizes, sha256); versions beyond the newest ``keep`` are removed afterwards.
        Returns the new version. Later-stage statuses become ``stale`` if they were done."""
        from shared.gaussians import GaussianMap, attrs_bytes, ply_bytes

        if not isinstance(gmap, GaussianMap):
            raise MapDirError(f"save_gaussians expects a GaussianMap, got {type(gmap).__name__}")
        gmap.validate()
        files = {self.PLY: ply_bytes(gmap)}
        if gmap.ids is not None or gmap.extra:
            files[self.ATTRS] = attrs_bytes(gmap)
        with self._locked():
            meta = self._read_meta(self.path / self.META)
            if int(meta.get("format_version", 1)) < 2:
                self._meta = meta
                self._migrate_v1()
                meta = self._meta
            version = int(meta.get("version", 0)) + 1
            entry = self._stage_version(version, files)
            entry["num_gaussians"] = len(gmap)
            older = [meta["gaussians"]] if meta.get("gaussians") else []
            meta["previous"] = (older + list(meta.get("previous", [])))[: max(int(keep), 1) - 1]
            meta["gaussians"] = entry
            meta["version"] = version
            meta["num_gaussians"] = len(gmap)
            lo, hi = gmap.bounds()
            meta["bounds"] = None if len(gmap) == 0 else {"lo": lo.tolist(), "hi": hi.tolist()}
            for stage in ("lifting", "training"):
                st = meta.setdefault("status", {}).setdefault(stage, {"state": "absent"})
                if st.get("state") == "done":
                    st["state"] = "stale"
            if meta_update:
                _deep_update(meta, meta_update)
            self._commit_meta(meta)  # the version exists from here on
            self._link_current()
            named = self._named_dirs(meta)
            for p in sorted((self.path / self.VERSIONS).iterdir()):
                if p.name not in named and not p.name.startswith("."):
                    shutil.rmtree(p, ignore_errors=True)
                    _step(f"gc: removed {p.name}")
        return self.version

    def has_gaussians(self) -> bool:
        return bool(self._meta.get("gaussians"))

    def stored_versions(self) -> list[int]:
        """The committed versions still on disk, newest first (the handle's view)."""
        return [int(e["version"]) for e in [self._meta.get("gaussians")] + list(self._meta.get("previous", [])) if e]

    def _entry(self, version: int | None) -> dict:
        if not self.has_gaussians():
            raise MapDirError(f"map {self.path} has no Gaussians yet")
        v = self.version if version is None else int(version)
        for e in [self._meta.get("gaussians")] + list(self._meta.get("previous", [])):
            if e and int(e["version"]) == v:
                return e
        raise MapDirError(f"map {self.map_id!r}: version {v} is not stored (stored: {self.stored_versions()}); "
                          f"reopen the map for its current version")

    def gaussians_path(self, version: int | None = None) -> Path:
        """The PLY of ``version`` (default: the handle's); read it through :meth:`load_gaussians`."""
        return self.path / self._entry(version)["dir"] / self.PLY

    def verify(self, version: int | None = None) -> str | None:
        """Why ``version``'s files do not match their manifest (missing, size, sha256), or None."""
        try:
            self._read_version(self._entry(version))
        except MapDirError as exc:
            return str(exc)
        return None

    def _read_version(self, entry: dict) -> dict[str, bytes]:
        out = {}
        v = entry["version"]
        for name, want in entry["files"].items():
            p = self.path / entry["dir"] / name
            try:
                data = p.read_bytes()
            except FileNotFoundError:
                raise MapDirError(f"map {self.map_id!r} version {v}: {name} is missing") from None
            except OSError as exc:
                raise MapDirError(f"map {self.map_id!r} version {v}: cannot read {name}: {exc}") from None
            if len(data) != int(want["size"]):
                raise MapDirError(f"map {self.map_id!r} version {v}: {name} has {len(data)} bytes, "
                                  f"its manifest says {want['size']} (truncated or replaced)")
            if _sha256(data) != want["sha256"]:
                raise MapDirError(f"map {self.map_id!r} version {v}: {name} does not match its sha256 "
                                  f"(the file changed after its commit)")
            out[name] = data
        return out

    def load_gaussians(self, version: int | None = None, *, fallback: bool = False):
        """The GaussianMap of ``version`` (default: the handle's :attr:`version`), with ids / extra
        fields from the sidecar, after checking every file against the manifest. A mismatch is a
        :class:`MapDirError` saying why; with ``fallback`` the newest older stored version that
        verifies is returned instead (for readers that pair nothing with the version; see
        :meth:`load_verified`)."""
        return self.load_verified(version, fallback=fallback)[1]

    def load_verified(self, version: int | None = None, *, fallback: bool = True):
        """``(version, GaussianMap)``: ``version`` (default: the handle's) if its files verify, else
        (``fallback``) the newest older stored version that does."""
        from shared.gaussians import load_attrs, parse_ply

        first = self._entry(version)
        tries = [first] + ([e for e in self._meta.get("previous", []) if int(e["version"]) < int(first["version"])]
                           if fallback else [])
        problems = []
        for entry in tries:
            try:
                data = self._read_version(entry)
                if self.PLY not in data:
                    raise MapDirError(f"map {self.map_id!r} version {entry['version']}: the manifest names no {self.PLY}")
                g = parse_ply(data[self.PLY])
                if self.ATTRS in data:  # (the folder is immutable: the file is the bytes just checked)
                    g = load_attrs(self.path / entry["dir"] / self.ATTRS, g)
                n = int(entry.get("num_gaussians", -1))
                if n >= 0 and n != len(g):
                    raise MapDirError(f"map {self.map_id!r} version {entry['version']}: {len(g)} Gaussians, "
                                      f"its manifest says {n}")
                return int(entry["version"]), g
            except MapDirError as exc:
                problems.append(str(exc))
            except (ValueError, KeyError, OSError) as exc:  # PlyFormatError / GaussianMapError are ValueErrors
                problems.append(f"map {self.map_id!r} version {entry['version']}: unreadable: {exc}")
        raise MapDirError(problems[0] if len(problems) == 1 else
                          "no stored version of the map verifies: " + "; ".join(problems))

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
            self._commit_meta(meta)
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
            if p.is_file() and not p.is_symlink() and not any(part.startswith(".") for part in p.relative_to(self.path).parts):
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
            for sub in (cls.KEYFRAMES, cls.ARTIFACTS, cls.VERSIONS):
                (tmp / sub).mkdir(exist_ok=True)
            staged = cls.open(tmp)  # (also re-makes the viewers' symlink, which archives do not carry)
            for v in staged.stored_versions():
                problem = staged.verify(v)
                if problem:
                    raise MapDirError(f"archive {archive.name}: {problem}")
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
