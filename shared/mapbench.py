"""``python -m shared.mapbench``: what a map version costs (shared.mapdir): a commit (staging files,
fsyncs, the pointer switch, garbage collection), a verified load (size + sha256 of every file, then
parsing) and an open (meta.json + the version-store check). Printed, never asserted."""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np


def run(n: int, repeats: int = 5, opens: int = 50) -> dict:
    from shared.gaussians import GaussianMap
    from shared.mapdir import MapDir

    rng = np.random.default_rng(0)
    g = GaussianMap(rng.normal(size=(n, 3)), rng.normal(size=(n, 4)), rng.normal(-3, 1, (n, 3)), rng.normal(size=n),
                    rng.normal(size=(n, 3)), ids=np.arange(n))
    with tempfile.TemporaryDirectory() as d:
        md = MapDir.create(d + "/m")
        save, load = [], []
        for _ in range(repeats):
            t = time.perf_counter()
            md.save_gaussians(g)
            save.append(time.perf_counter() - t)
            t = time.perf_counter()
            md.load_gaussians()
            load.append(time.perf_counter() - t)
        t = time.perf_counter()
        for _ in range(opens):
            MapDir.open(md.path)
        open_s = (time.perf_counter() - t) / opens
        size = sum(f.stat().st_size for f in md.gaussians_path().parent.iterdir())
    return {"gaussians": n, "version_mb": size / 1e6, "save_ms": 1e3 * float(np.median(save)),
            "load_ms": 1e3 * float(np.median(load)), "open_ms": 1e3 * open_s}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m shared.mapbench", description=__doc__)
    ap.add_argument("--gaussians", type=int, default=300_000)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)
    r = run(a.gaussians, a.repeats)
    print(f"{r['gaussians']} Gaussians ({r['version_mb']:.1f} MB a version): commit {r['save_ms']:.0f} ms, "
          f"verified load {r['load_ms']:.0f} ms, open {r['open_ms']:.2f} ms (medians of {a.repeats}; open: mean of 50)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
