"""``gsm lift bench``: encoder time per keyframe, lifting time, field memory, per-category AUROC.

* Encoder: ``dense_features`` on real 640x480 frames of the shelf data (SUN3D, 7-Scenes), after one
  warm-up call.
* Lifting: a synthetic box room of ``--gaussians`` Gaussians on its walls / floor, ``--keyframes``
  views from inside; per keyframe the real renderer's contributions (``shared.render``, 160x120) and
  the accumulation of a real 128-d projected EfficientNet feature grid. Printed per 100 keyframes.
* Field memory: bytes of the stored field of that run (fp16 coordinates in a 128-d PCA basis +
  per-Gaussian norm / weight / id), beside what fp16 and fp32 features of the full dimension take.
* AUROC: a generated home (``services.sim.home.generate_home``), RGB-D + semantic views of its
  goal objects, Gaussians seeded by back-projecting the views' depth (each Gaussian labelled with
  the semantic class of its pixel: the ground truth), lifted with the configured encoder through
  :func:`~services.lifting.pipeline.lift_map`; per IIN category the AUROC of the relevancy of that
  category separating its Gaussians from all others. The geometry is this benchmark's own simple
  seeding (no optimisation), so the number measures lifting + encoder, not mapping.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from services.lifting.config import LiftingSettings

__all__ = ["auroc", "encoder_timing", "lifting_timing", "home_auroc", "main"]

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` for the boolean labels ``positive`` (ties count half)."""
    from scipy.stats import rankdata

    s = np.asarray(scores, dtype=np.float64)
    p = np.asarray(positive, dtype=bool)
    n1, n0 = int(p.sum()), int((~p).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(s)
    return float((r[p].sum() - n1 * (n1 + 1) / 2.0) / (n1 * n0))


def _real_frames(n: int) -> list[np.ndarray]:
    import cv2

    paths = sorted((DATA / "sun3d-studyroom" / "seq-01").glob("*.color.png"))
    paths += sorted((DATA / "7scenes-redkitchen-50" / "rgbd-frames").glob("*.color.png"))[::10]
    out = []
    for p in paths[:n]:
        bgr = cv2.imread(str(p))
        if bgr is not None:
            out.append(np.ascontiguousarray(bgr[:, :, ::-1]))
    if not out:  # no shelf data: a synthetic frame of the same size
        rng = np.random.default_rng(0)
        out = [(rng.random((480, 640, 3)) * 255).astype(np.uint8) for _ in range(max(n, 1))]
    return out


def encoder_timing(encoder, n_frames: int = 5) -> dict:
    frames = _real_frames(n_frames)
    encoder.dense_features(frames[0])  # warm-up
    ts = []
    for f in frames:
        t0 = time.perf_counter()
        d = encoder.dense_features(f)
        ts.append(time.perf_counter() - t0)
    return {"encoder": encoder.describe(), "frames": len(frames), "image": f"{frames[0].shape[1]}x{frames[0].shape[0]}",
            "grid": list(d.grid_hw), "dim": d.dim, "ms_per_keyframe": 1000 * float(np.mean(ts)),
            "ms_min": 1000 * float(np.min(ts))}


def _box_room(n: int, rng: np.random.Generator):
    """``n`` Gaussians on the floor and walls of a 6 x 5 x 2.6 m room centred at the origin."""
    from shared.gaussians import GaussianMap

    L, Wd, Hh = 6.0, 5.0, 2.6
    areas = np.array([L * Wd, L * Hh, L * Hh, Wd * Hh, Wd * Hh])
    face = rng.choice(5, size=n, p=areas / areas.sum())
    a, b = rng.random(n), rng.random(n)
    x = np.where(face == 0, (a - 0.5) * L, np.where(face < 3, (a - 0.5) * L, np.where(face == 3, -L / 2, L / 2)))
    y = np.where(face == 0, (b - 0.5) * Wd, np.where(face == 1, -Wd / 2, np.where(face == 2, Wd / 2, (a - 0.5) * Wd)))
    z = np.where(face == 0, 0.0, b * Hh)
    means = np.stack([x, y, z], axis=1)
    return GaussianMap.from_activated(means, rng.random((n, 3)), 0.03, 0.8, ids=np.arange(n))


def lifting_timing(n_gaussians: int = 100_000, n_keyframes: int = 100, dim: int = 128,
                   render_long_side: int = 160, encoder=None) -> dict:
    from shared.field import Projection
    from services.lifting.lift import LiftAccumulator, PixelContributions, pixel_cell_weights
    from services.lifting.pipeline import default_contributions_fn, render_size
    from shared.encoders.base import DenseFeatures, EncoderIdentity
    from shared.geometry import camera_pose_from_base, intrinsics_from_hfov, scaled_K

    rng = np.random.default_rng(0)
    g = _box_room(n_gaussians, rng)
    if encoder is not None:
        d = encoder.dense_features(_real_frames(1)[0])
        proj = Projection.fit_pca(d.flat(), dim)
        ident = encoder.identity
    else:  # the 30x40 grid of a 640x480 frame at output stride 16
        xs, ys = 16 * np.arange(40) + 15.0, 16 * np.arange(30) + 15.0
        d = DenseFeatures(rng.normal(size=(30, 40, 1280)).astype(np.float32), xs, ys, (480, 640))
        proj = Projection.fit_pca(d.flat(), dim)
        ident = EncoderIdentity("synthetic", "1", 1280, {})
    z = proj.apply(d.flat())
    acc = LiftAccumulator(len(g), proj, ident, ids=g.ids)
    w, h = render_size(640, 480, render_long_side)
    K = scaled_K(intrinsics_from_hfov(640, 480, 79.0), 640, 480, w, h)
    fn = default_contributions_fn()
    cw = pixel_cell_weights(d, w, h)
    fn(g, camera_pose_from_base(0.0, 0.0, 0.0, 1.25), K, w, h)  # compile / warm the kernels
    t_r = t_a = 0.0
    n_c = 0
    for k in range(n_keyframes):
        yaw = 2 * np.pi * k / max(n_keyframes, 1)
        T = camera_pose_from_base(rng.uniform(-1.5, 1.5), rng.uniform(-1.2, 1.2), yaw, 1.25, -0.15)
        t0 = time.perf_counter()
        c = fn(g, T, K, w, h)
        t_r += time.perf_counter() - t0
        t0 = time.perf_counter()
        acc.add_projected(PixelContributions.from_render(c, w, h), z, d, k, cw)
        t_a += time.perf_counter() - t0
        n_c += len(c)
    field = acc.to_field(0.05)
    return {
        "gaussians": len(g), "keyframes": n_keyframes, "render": f"{w}x{h}", "dim": dim,
        "contributions_per_keyframe": n_c / max(n_keyframes, 1),
        "render_s_per_100_keyframes": 100 * t_r / max(n_keyframes, 1),
        "accumulate_s_per_100_keyframes": 100 * t_a / max(n_keyframes, 1),
        "lift_s_per_100_keyframes": 100 * (t_r + t_a) / max(n_keyframes, 1),
        "lift_s_per_100_keyframes_per_100k_gaussians": 100 * (t_r + t_a) / max(n_keyframes, 1) * 1e5 / len(g),
        "field_bytes": field.nbytes,
        "field_bytes_per_gaussian": field.nbytes / len(g),
        "fp16_full_dim_bytes": len(g) * proj.in_dim * 2,
        "fp32_full_dim_bytes": len(g) * proj.in_dim * 4,
        "valid_gaussians": int(field.valid.sum()),
    }


def _views_of_objects(scene, n_views: int, rng: np.random.Generator, min_coverage: float = 0.03):
    """Camera poses (1.25 m high, in free space, 1.2-2.6 m away) that see a goal object: its pixels
    cover at least ``min_coverage`` of a low-resolution instance render."""
    from shared.geometry import intrinsics_from_hfov, look_at

    fs = scene.free_space()
    goals = [o for o in scene.objects if o.is_goal_category]
    rng.shuffle(goals)
    Kc = intrinsics_from_hfov(80, 60, 79.0)
    poses = []
    per = max(1, int(np.ceil(n_views / max(len(goals), 1))))
    for o in goals:
        c = np.asarray(o.center, dtype=np.float64)
        got = 0
        for _ in range(60):
            if got >= per or len(poses) >= n_views:
                break
            r, a = rng.uniform(1.2, 2.6), rng.uniform(0, 2 * np.pi)
            xy = c[:2] + r * np.array([np.cos(a), np.sin(a)])
            if not fs.is_free(xy[None])[0]:
                continue
            eye = np.array([xy[0], xy[1], 1.25])
            T = look_at(eye, [c[0], c[1], max(0.3, min(c[2], 1.2))])
            inst = scene.render(Kc, 80, 60, T, rgb=False, ids=True).instance
            if (inst == o.id).mean() < min_coverage:
                continue
            poses.append((o.id, T))
            got += 1
    return poses


def _seed(views, K, stride: int, voxel: float):
    """Gaussians back-projected from the views' depth; label = semantic class of the pixel."""
    from shared.gaussians import GaussianMap
    from shared.geometry import backproject_depth, transform_points

    pts, cols, labs, sc = [], [], [], []
    for rgb, depth, sem, T in views:
        P = backproject_depth(depth, K)[::stride, ::stride]
        ok = np.isfinite(P[..., 2]) & (P[..., 2] > 0.1)
        pw = transform_points(T, P[ok])
        pts.append(pw)
        cols.append(rgb[::stride, ::stride][ok] / 255.0)
        labs.append(sem[::stride, ::stride][ok])
        sc.append(0.7 * stride * P[ok][:, 2] / K[0, 0])
    pts, cols, labs, sc = map(np.concatenate, (pts, cols, labs, sc))
    key = np.floor(pts / voxel).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    first = np.sort(first)
    g = GaussianMap.from_activated(pts[first], cols[first], np.clip(sc[first], 0.005, 0.2), 0.9,
                                   ids=np.arange(len(first)))
    return g, labs[first].astype(np.int64)


def home_auroc(encoder, seed: int = 0, n_keyframes: int = 12, workdir: str | Path | None = None,
               settings: LiftingSettings | None = None, log=print) -> dict:
    from shared.field import load_field, score_gaussians
    from services.lifting.pipeline import lift_map
    from shared.categories import GOAL_CATEGORIES, SEMANTIC_ID
    from services.sim.home import generate_home
    from shared.geometry import intrinsics_from_hfov
    from shared.mapdir import MapDir

    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    scene = generate_home(int(seed))
    W, H = 640, 480
    K = intrinsics_from_hfov(W, H, 79.0)
    poses = _views_of_objects(scene, n_keyframes, rng)
    if not poses:
        raise RuntimeError(f"home {seed}: no free viewpoint near a goal object")
    views = []
    for _, T in poses:
        r = scene.render(K, W, H, T, rgb=True, ids=True)
        views.append((r.rgb, r.depth, r.semantic, T))
    g, labels = _seed(views, K, stride=6, voxel=0.03)
    log(f"home {seed}: {len(poses)} views, {len(g)} Gaussians ({time.perf_counter() - t0:.1f} s to render + seed)")
    tmp = tempfile.TemporaryDirectory() if workdir is None else None
    root = Path(tmp.name if tmp else workdir)
    md = MapDir.create(root / f"home-{seed}", exist_ok=False)
    md.save_gaussians(g)
    import cv2

    for k, (rgb, depth, sem, T) in enumerate(views):
        name = f"{k:06d}.semantic.png"
        md.add_keyframe(rgb, depth, K, T, stamp_ns=k + 1, kf_id=k, extra={"semantic": name})
        cv2.imwrite(str(md.path / "keyframes" / name), sem.astype(np.uint16))
    rep = lift_map(md, encoder, settings or LiftingSettings())
    field = load_field(md)
    v = field.valid
    per = {}
    for cat in GOAL_CATEGORIES:
        pos = labels == SEMANTIC_ID[cat]
        if not (pos & v).any():
            continue
        try:
            q = encoder.text_query(cat)
        except Exception as exc:  # noqa: BLE001
            per[cat] = {"auroc": None, "error": str(exc)}
            continue
        s = score_gaussians(field, q, "relevancy")
        per[cat] = {"auroc": auroc(s[v], pos[v]), "gaussians": int((pos & v).sum())}
    if tmp:
        tmp.cleanup()
    vals = [p["auroc"] for p in per.values() if p.get("auroc") is not None]
    return {"seed": seed, "keyframes": len(poses), "gaussians": len(g), "valid": int(v.sum()),
            "lift_seconds": rep.seconds_total, "per_category": per,
            "mean_auroc": float(np.mean(vals)) if vals else None}


def main(args) -> int:
    import torch

    from shared.encoders import EncoderError, EncoderSettings, load_encoder

    torch.set_num_threads(2)
    kw = {"name": args.encoder} if args.encoder else {}
    if getattr(args, "allow_oracle", False):
        kw["oracle_allowed"] = True
    s = EncoderSettings(**kw)
    try:
        enc = load_encoder(s)
    except EncoderError as exc:
        print(f"gsm lift bench: {exc}", file=sys.stderr)
        return 2
    out: dict = {}
    if enc.name != "oracle":
        e = encoder_timing(enc, args.encoder_frames)
        out["encoder"] = e
        print(f"encoder {e['encoder']}: {e['ms_per_keyframe']:.0f} ms per {e['image']} keyframe "
              f"(min {e['ms_min']:.0f}; grid {e['grid'][0]}x{e['grid'][1]}x{e['dim']})")
    torch.set_num_threads(1)
    lt = lifting_timing(args.gaussians, args.keyframes, encoder=None if enc.name == "oracle" else enc)
    out["lifting"] = lt
    print(f"lifting {lt['keyframes']} keyframes onto {lt['gaussians']} Gaussians at {lt['render']} "
          f"({lt['contributions_per_keyframe']:.0f} contributions / keyframe): "
          f"{lt['lift_s_per_100_keyframes']:.1f} s per 100 keyframes (render {lt['render_s_per_100_keyframes']:.1f} s, "
          f"accumulate {lt['accumulate_s_per_100_keyframes']:.1f} s); "
          f"{lt['lift_s_per_100_keyframes_per_100k_gaussians']:.1f} s per 100 keyframes per 100k Gaussians")
    print(f"stored field: {lt['field_bytes'] / 1e6:.1f} MB for {lt['gaussians']} Gaussians "
          f"({lt['field_bytes_per_gaussian']:.0f} B each, {lt['dim']}-d fp16) vs "
          f"{lt['fp16_full_dim_bytes'] / 1e6:.0f} MB fp16 / {lt['fp32_full_dim_bytes'] / 1e6:.0f} MB fp32 full-dim")
    if not args.skip_auroc:
        torch.set_num_threads(2)
        seed = int(args.scene) if args.scene is not None else 0
        h = home_auroc(enc, seed, args.auroc_keyframes)
        out["auroc"] = h
        print(f"per-category AUROC of the lifted field in generated home {seed} ({h['keyframes']} keyframes, "
              f"{h['valid']}/{h['gaussians']} valid Gaussians, lifted in {h['lift_seconds']:.1f} s):")
        for cat, p in h["per_category"].items():
            if p.get("auroc") is None:
                print(f"  {cat:14s} n/a ({p.get('error')})")
            else:
                print(f"  {cat:14s} AUROC {p['auroc']:.3f}  ({p['gaussians']} Gaussians)")
        if h["mean_auroc"] is not None:
            print(f"  mean           AUROC {h['mean_auroc']:.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))
    return 0
