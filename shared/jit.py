"""numba, imported with the project's compile cache set first: ``from shared.jit import numba``.

``NUMBA_CACHE_DIR`` must be set before numba is imported; unless the user set it, compiled kernels go
to ``$XDG_CACHE_HOME/gauscoremap/numba`` (default ``~/.cache``), so that every process and service
reuses them instead of compiling at each start.
"""

from __future__ import annotations

import os
from pathlib import Path

if "NUMBA_CACHE_DIR" not in os.environ:
    _d = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "gauscoremap" / "numba"
    try:
        _d.mkdir(parents=True, exist_ok=True)
        os.environ["NUMBA_CACHE_DIR"] = str(_d)
    except OSError:  # read-only home: numba falls back to __pycache__ or no cache
        pass

import numba  # noqa: E402

__all__ = ["numba"]
