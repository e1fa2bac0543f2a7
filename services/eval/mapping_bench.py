"""``gsm map bench``: renderer ms/iteration at the target sizes and build quality (printed).

Renderer: a 50k-Gaussian map seeded from the analytic room, one optimisation iteration =
forward + backward + Adam step (colour L1 + depth L1), median over repeated iterations, at
160x120 and 320x240; the pure-torch reference and the contribution lists for comparison.
Builds: the analytic room, any ``--input`` recordings (e.g. a simulator survey) and the small
real sets of ``../shared/data``, each with held-out frames.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from services.mapping.config import MappingConfig


def _bench_map(n: int, width: int, height: int):
    from shared.gaussians import GaussianMap
    from shared.geometry import intrinsics_from_hfov

    from services.mapping.config import SeedingConfig
    from services.mapping.seeding import seed_gaussians
    from services.mapping.synthetic import BoxRoom, render_room, room_trajectory

    room = BoxRoom()
    K = intrinsics_from_hfov(320, 240, 70)
    poses = room_trajectory(24, room, pitch=-0.2)
    parts, total = [], 0
    for i, T in enumerate(poses):
        rgb, depth = render_room(room, T, K, 320, 240)
        g = seed_gaussians(rgb, depth, K, T, SeedingConfig(), stride=2, rng=np.random.default_rng(i))
        parts.append(g)
        total += len(g)
        if total >= n:
            break
    g = GaussianMap.concat(parts).subset(np.arange(n))
    Kt = intrinsics_from_hfov(width, height, 70)
    return g, poses[0], Kt


def bench_render(n: int = 50_000, sizes=((160, 120), (320, 240)), iters: int = 10, backend: str = "numba",
                 device: str = "cpu"):
    from shared.render import rasterize

    out = {}
    for (w, h) in sizes:
        g, T, K = _bench_map(n, w, h)
        p = {"means": torch.tensor(g.means), "quats": torch.tensor(g.quats_wxyz), "ls": torch.tensor(g.log_scales),
             "op": torch.tensor(g.opacity_logits), "col": torch.tensor(g.colors())}
        p = {k: v.to(device) for k, v in p.items()}
        for v in p.values():
            v.requires_grad_(True)
        opt = torch.optim.Adam(list(p.values()), lr=1e-3)
        vm = torch.tensor(np.linalg.inv(T), dtype=torch.float32, device=device)
        Kt = torch.tensor(K, dtype=torch.float32, device=device)
        gt = torch.rand(h, w, 3, device=device)
        gd = torch.full((h, w), 2.0, device=device)
        times = []
        nvis = 0
        for it in range(iters + 1):
            t0 = time.perf_counter()
            r = rasterize(p["means"], p["quats"], torch.exp(p["ls"]), torch.sigmoid(p["op"]), p["col"], vm, Kt, w, h,
                          backend=backend)
            loss = (r.colors - gt).abs().mean() + (r.depth - gd).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            if device != "cpu":
                torch.cuda.synchronize()
            if it:  # the first call may compile / load the numba cache
                times.append(time.perf_counter() - t0)
            nvis = r.info.get("num_visible", -1)
        out[f"{w}x{h}"] = {"ms_per_iter": 1000 * float(np.median(times)), "ms_min": 1000 * float(np.min(times)),
                           "gaussians": n, "visible": nvis, "backend": r.backend, "device": device}
    return out


def bench_contrib(n: int = 50_000, w: int = 320, h: int = 240, reps: int = 3):
    from shared.render import contributions, render_numpy

    g, T, K = _bench_map(n, w, h)
    contributions(g, T, K, w, h)
    t0 = time.perf_counter()
    for _ in range(reps):
        c = contributions(g, T, K, w, h)
    tc = (time.perf_counter() - t0) / reps
    t0 = time.perf_counter()
    for _ in range(reps):
        render_numpy(g, T, K, w, h)
    tr = (time.perf_counter() - t0) / reps
    return {"contributions_ms": 1000 * tc, "entries": len(c), "render_numpy_ms": 1000 * tr, "size": f"{w}x{h}"}


def _real_sets(root: Path):
    sets = [("7scenes-redkitchen-50", "7scenes", "rgbd-frames"), ("sun3d-studyroom", "sun3d", "seq-01"),
            ("replica-office0", "replica", "office0"), ("nyu-dining-5", "nyu", "")]
    for name, fmt, sub in sets:
        p = root / name
        for cand in ([p / sub] if sub else []) + [p]:
            if cand.exists():
                yield name, fmt, cand
                break


def bench_builds(args, cfg: MappingConfig, work: Path) -> list[dict]:
    from shared.datasets import DatasetError, open_dataset

    from services.mapping.build import build_map
    from services.mapping.synthetic import room_frames

    rows = []
    quick = bool(getattr(args, "quick", False))
    # the analytic room
    n_room = 40 if quick else 150
    frames = room_frames(n_room, 160 if quick else 320, 120 if quick else 240, pitch=-0.2, turns=1.0)
    rep = build_map(frames, work / "room", cfg, holdout_every=10, progress=True, source="analytic room")
    rows.append({"name": f"analytic room ({len(frames)} frames {frames[0].width}x{frames[0].height})", **rep.__dict__})
    inputs = [(str(p), args.format, p) for p in getattr(args, "input", [])]
    real = getattr(args, "real_data", None)
    if real is None:
        cand = Path(__file__).resolve().parents[2].parent / "shared" / "data"
        real = cand if cand.exists() else None
    if real is not None:
        inputs += list(_real_sets(Path(real)))
    for name, fmt, path in inputs:
        try:
            ds = open_dataset(path, fmt)
        except DatasetError as e:
            print(f"[bench] skip {name}: {e}")
            continue
        hold = 10 if len(ds) >= 20 else 5
        mf = 30 if quick and len(ds) > 30 else None
        safe = "".join(c if c.isalnum() else "_" for c in name)[-40:]
        rep = build_map(ds, work / safe, cfg, holdout_every=hold, max_frames=mf, progress=True, source=f"{fmt}:{path}")
        rows.append({"name": f"{name} ({len(ds)} frames {ds.width}x{ds.height})", **rep.__dict__})
    return rows


def main(args) -> int:
    from services.mapping.cli import config_from_args

    torch.set_num_threads(1)
    cfg = config_from_args(args)
    res = {"machine": f"{platform.machine()} {os.cpu_count()} cpus, torch {torch.__version__}",
           "budget": cfg.optim.model_dump()}
    print(f"machine: {res['machine']}")
    if not args.skip_render:
        it = 4 if args.quick else 12
        r = bench_render(iters=it)
        res["render"] = r
        for k, v in r.items():
            print(f"renderer numba {k}: {v['ms_per_iter']:.0f} ms/iteration (min {v['ms_min']:.0f}; fwd+bwd+Adam, "
                  f"{v['gaussians']} Gaussians, {v['visible']} visible)")
        if cfg.optim.device != "cpu":
            rg = bench_render(iters=max(it, 20), backend="auto", device=cfg.optim.device)
            res["render_cuda"] = rg
            for k, v in rg.items():
                print(f"renderer {v['backend']} on {cfg.optim.device} {k}: {v['ms_per_iter']:.1f} ms/iteration")
        # the dense reference holds a (pixels x Gaussians) autograd graph (~1 GB per 1000 Gaussians
        # at 160x120): keep it small
        ref = bench_render(n=1_000, sizes=((160, 120),), iters=2, backend="torch")
        res["render_torch_reference"] = ref
        for k, v in ref.items():
            print(f"renderer torch reference {k}: {v['ms_per_iter']:.0f} ms/iteration ({v['gaussians']} Gaussians)")
        c = bench_contrib()
        res["contributions"] = c
        print(f"contributions {c['size']} (50k Gaussians): {c['contributions_ms']:.0f} ms, {c['entries']} entries; "
              f"render_numpy {c['render_numpy_ms']:.0f} ms")
    if not args.skip_build:
        work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="gsm-map-bench-"))
        work.mkdir(parents=True, exist_ok=True)
        rows = bench_builds(args, cfg, work)
        res["builds"] = rows
        print(f"optimisation budget: {cfg.optim.iters_new_submap} steps on a submap's first keyframe, "
              f"{cfg.optim.iters_per_keyframe} per later keyframe, {cfg.optim.final_iters_per_keyframe} per keyframe "
              f"when a submap closes (a safety cap of {cfg.optim.cpu_budget_per_keyframe_s} CPU s per keyframe), "
              f"scales clamped to {cfg.optim.max_scale_m} m, "
              f"keyframes optimised at <= {cfg.optim.max_opt_width} px wide; each step on the newest keyframe with "
              f"p = {cfg.optim.current_keyframe_prob}, else on a submap keyframe drawn "
              f"{'by its latest loss' if cfg.optim.loss_weighted else 'uniformly'}")
        hdr = (f"{'input':48s} {'PSNR dB':>8s} {'depthL1 cm':>10s} {'#Gauss':>8s} {'kf':>4s} {'build s':>8s} "
               f"{'CPU s':>7s} {'fps':>6s} {'RSS MB':>7s}  load")
        print(hdr)
        for r in rows:
            ps = f"{r['heldout_psnr_db']:.2f}" if r["heldout_psnr_db"] is not None else "-"
            dl = f"{100 * r['heldout_depth_l1_m']:.2f}" if r["heldout_depth_l1_m"] is not None else "-"
            print(f"{r['name'][:48]:48s} {ps:>8s} {dl:>10s} {r['gaussians']:>8d} {r['keyframes']:>4d} "
                  f"{r['build_s']:>8.1f} {r['cpu_s']:>7.1f} {r['frames_per_s']:>6.2f} {r['peak_rss_mb']:>7.0f}  "
                  f"{r['load_avg'][0]}->{r['load_avg'][1]}")
        for r in rows:
            print(f"time of {r['name'][:40]}: " + ", ".join(f"{k} {v:.1f} s" for k, v in r["phase_s"].items()))
        print(f"maps written under {work}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, default=str))
    return 0
