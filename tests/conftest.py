"""Fixtures shared by the whole suite: free loopback ports, the shelf of real data, child processes."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHELF = REPO.parent / "shared"
DATA = SHELF / "data"


def wait_until(pred, timeout_s: float = 15.0, every_s: float = 0.05) -> bool:
    """Poll ``pred()`` until it is true (True) or ``timeout_s`` passed (False)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(every_s)
    return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def ports():
    return lambda n: [free_port() for _ in range(n)]


@pytest.fixture(scope="session")
def shelf_data() -> Path:
    """The real recordings beside the repository (``../shared/data``).

    Fails, never skips, when they are absent: a checkout without the data must not pass the suite by
    leaving the real-data tests out."""
    if not DATA.is_dir():
        pytest.fail(f"the real test data is missing: {DATA} (../shared/data beside the repository; "
                    "see docs/testing.md)", pytrace=False)
    return DATA


@pytest.fixture(scope="session")
def shelf(shelf_data):
    """``shelf("nyu-dining-5")`` -> that path under ``../shared/data``; fails when it is missing."""

    def _get(rel: str) -> Path:
        p = shelf_data / rel
        if not p.exists():
            pytest.fail(f"the real test data is missing: ../shared/data/{rel} (see docs/testing.md)", pytrace=False)
        return p

    return _get


@pytest.fixture
def spawn():
    """Start ``python -m module args...`` children in the repo; all are killed at teardown."""
    procs: list[subprocess.Popen] = []

    def _spawn(*args: str, env: dict[str, str] | None = None, **kw) -> subprocess.Popen:
        full = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        p = subprocess.Popen([sys.executable, *args], cwd=REPO, env=full, **kw)
        procs.append(p)
        return p

    yield _spawn
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()


def seeded_gaussians(seed: int):
    """The Gaussians of test map version ``seed``: 20 + 10 seed of them (a sidecar of another version
    cannot pass), ids from 1000 seed, an extra field."""
    import numpy as np

    from shared.gaussians import GaussianMap

    n = 20 + 10 * seed
    rng = np.random.default_rng(seed)
    return GaussianMap(rng.normal(size=(n, 3)), rng.normal(size=(n, 4)), rng.normal(-3, 1, (n, 3)),
                       rng.normal(size=n), rng.normal(size=(n, 3)), ids=np.arange(n) + 1000 * seed,
                       extra={"source": np.arange(n, dtype=np.int32) % 3})


# a fresh interpreter commits seeded_gmap(seed) to the map, then an artifact naming the version, and
# os._exit(86)s right after file operation k of that (shared.mapdir.STEP_HOOK; k = 0: no crash, the
# step names are printed one a line)
_COMMIT = """
import os, sys
import numpy as np
import shared.mapdir as m
from tests.conftest import seeded_gaussians as seeded_gmap
path, k, seed = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
steps = []
def hook(name):
    steps.append(name)
    if len(steps) == k:
        os._exit(86)
m.STEP_HOOK = hook
md = m.MapDir.open(path)
g = seeded_gmap(seed)
md.save_gaussians(g)
md.write_artifact_npz("test/derived.npz", n=np.array(len(g)), map_version=np.array(md.version))
print("\\n".join(steps))
"""


@pytest.fixture(scope="session")
def seeded_gmap():
    """``seeded_gmap(seed)``: the Gaussians of test map version ``seed`` (see :func:`seeded_gaussians`)."""
    return seeded_gaussians


@pytest.fixture(scope="session")
def crashing_commit():
    """``run(map_path, k, seed)``: commit seeded_gmap(seed) in a subprocess that dies after step k."""
    def run(path: Path, k: int, seed: int) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", _COMMIT, str(path), str(k), str(seed)],
                              env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True, timeout=120)

    return run


@pytest.fixture
def box_room_ply(tmp_path) -> Path:
    """A PLY of a closed 4 x 4 x 2.5 m box room: floor, walls and ceiling, nothing standing in it."""
    import numpy as np

    from services.sim.scene import write_ply

    V = np.array([[x, y, z] for x in (0, 4) for y in (0, 4) for z in (0, 2.5)], float)
    T = np.array([[0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3], [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],
                  [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6]])
    write_ply(tmp_path / "box.ply", V, T, np.full((len(V), 3), 0.5, np.float32))
    return tmp_path / "box.ply"
