"""``gsm sim bench``: how fast the simulator is (printed, never asserted).

Measures, on generated homes: scene generation time (layout, furniture, meshes and the free-space
check), rendering rate at 320x240 and 640x480 (RGB + depth + instance + semantic, and depth/ids
only), free-space computation time, and episode generation time per episode.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np


def _machine() -> str:
    try:
        import psutil

        mem = f"{psutil.virtual_memory().total / 2**30:.0f} GiB"
    except Exception:  # noqa: BLE001
        mem = "?"
    return f"{platform.machine()}, {os.cpu_count()} cores, {mem}, {platform.python_implementation()} {platform.python_version()}"


def run(seeds: list[int], frames: int = 30, episodes: int = 5, quiet: bool = False) -> dict[str, Any]:
    from services.sim.episodes import sample_episodes
    from services.sim.home import generate_home
    from shared.geometry import camera_pose_from_base, intrinsics_from_hfov

    out: dict[str, Any] = {"machine": _machine(), "seeds": seeds}
    gen, tris, areas = [], [], []
    scenes = []
    for s in seeds:
        t = time.perf_counter()
        sc = generate_home(s)
        gen.append(time.perf_counter() - t)
        tris.append(len(sc.triangles))
        areas.append(sc.meta["area_m2"])
        scenes.append(sc)
    out["scene_generation_s"] = {"mean": float(np.mean(gen)), "min": float(np.min(gen)), "max": float(np.max(gen))}
    out["triangles_mean"] = float(np.mean(tris))
    out["area_m2_mean"] = float(np.mean(areas))
    sc = scenes[0]
    # free space from scratch (Scene.free_space would return the one generation cached)
    from services.sim.navigation import compute_free_space

    t = time.perf_counter()
    fs = compute_free_space(sc)
    out["free_space_s"] = time.perf_counter() - t
    rng = np.random.default_rng(0)
    pts = fs.cells_xy(fs.largest_component())
    poses = [camera_pose_from_base(*pts[rng.integers(len(pts))], float(rng.uniform(-np.pi, np.pi)), 1.31,
                                   float(rng.uniform(-0.3, 0.1))) for _ in range(frames)]
    for w, h in ((320, 240), (640, 480)):
        K = intrinsics_from_hfov(w, h, 79.0)
        sc.render(K, w, h, poses[0])  # warm caches
        t = time.perf_counter()
        for T in poses:
            sc.render(K, w, h, T)
        full = (time.perf_counter() - t) / frames
        t = time.perf_counter()
        for T in poses:
            sc.render(K, w, h, T, rgb=False)
        geo = (time.perf_counter() - t) / frames
        out[f"render_{w}x{h}"] = {"ms_per_frame": full * 1e3, "fps": 1.0 / full, "depth_ids_ms": geo * 1e3, "depth_ids_fps": 1.0 / geo}
    t = time.perf_counter()
    eps = sample_episodes(sc, episodes, seed=0)
    dt = time.perf_counter() - t
    out["episodes"] = {"count": len(eps.episodes), "s_per_episode": dt / max(1, len(eps.episodes)),
                       "goals": len(eps.goals)}
    if not quiet:
        print(f"gsm sim bench on {out['machine']}")
        print(f"  scene generation ({len(seeds)} homes, mean {out['area_m2_mean']:.0f} m^2, {out['triangles_mean']:.0f} triangles): "
              f"mean {out['scene_generation_s']['mean']:.2f} s (min {out['scene_generation_s']['min']:.2f}, max {out['scene_generation_s']['max']:.2f})")
        print(f"  free space (5 cm cells, r 0.17 m): {out['free_space_s']:.2f} s")
        for w, h in ((320, 240), (640, 480)):
            r = out[f"render_{w}x{h}"]
            print(f"  render {w}x{h}: RGB-D+ids {r['fps']:.1f} frames/s ({r['ms_per_frame']:.1f} ms), "
                  f"depth+ids only {r['depth_ids_fps']:.1f} frames/s ({r['depth_ids_ms']:.1f} ms)")
        e = out["episodes"]
        print(f"  episodes: {e['count']} episodes over {e['goals']} goals, {e['s_per_episode']:.2f} s per episode")
    return out


def main(args) -> int:
    res = run(list(range(args.seed, args.seed + args.homes)), frames=args.frames, episodes=args.episodes)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0
