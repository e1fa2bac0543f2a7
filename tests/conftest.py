"""Fixtures shared by the whole suite: free loopback ports, the shelf of real data, child processes."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHELF = REPO.parent / "shared"
DATA = SHELF / "data"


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
    if not DATA.exists():
        pytest.skip("../shared/data is not beside the repo")
    return DATA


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
