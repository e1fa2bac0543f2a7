"""Command line of the lifting service.

``gsm map lift --map MAPDIR``          lift (incrementally) a map's keyframe features onto its Gaussians
``gsm lift score --map MAPDIR --query couch``   score the lifted Gaussians against a category
``gsm lift relevancy --image F --category C``   save relevancy images of frames (PNG + JSON)
(``gsm lift bench`` generates homes with the simulator, so it lives with the evaluation:
``services/eval/lifting_bench.py``.)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from shared.cli_util import SubParsers, add_encoder_args, command_subparsers, encoder_settings, map_subparsers


def _lift(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.lifting.config import LiftingSettings
    from services.lifting.errors import LiftingError
    from services.lifting.pipeline import lift_map
    from shared.encoders import EncoderError, load_encoder
    from shared.mapdir import MapDirError

    over = {}
    if args.projection_dim is not None:
        over["projection_dim"] = args.projection_dim
    if args.render_long_side is not None:
        over["render_long_side"] = args.render_long_side
    cfg = LiftingSettings(**over)
    bar = None

    def progress(done: int, total: int, msg: str) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=total, unit="kf", desc="lifting", file=sys.stderr)
        bar.n = done
        bar.set_postfix_str(msg[-40:], refresh=True)

    try:
        enc = load_encoder(encoder_settings(args))
        report = lift_map(args.map, enc, cfg, rebuild=args.rebuild, progress=progress)
    except (LiftingError, EncoderError, MapDirError) as exc:
        print(f"gsm map lift: {exc}", file=sys.stderr)
        return 2
    finally:
        if bar is not None:
            bar.close()
    print(report.summary())
    if args.json:
        Path(args.json).write_text(json.dumps(report.to_dict(), indent=2))
    return 0


def _score(args: argparse.Namespace) -> int:
    import numpy as np

    from services.lifting.errors import LiftingError
    from shared.field import load_field, score_gaussians
    from shared.encoders import EncoderError, load_encoder
    from shared.mapdir import MapDir, MapDirError

    try:
        md = MapDir.open(args.map)
        field = load_field(md)
        enc = load_encoder(encoder_settings(args))
        q = enc.text_query(args.query)
        s = score_gaussians(field, q, args.method)
    except (LiftingError, EncoderError, MapDirError) as exc:
        print(f"gsm lift score: {exc}", file=sys.stderr)
        return 2
    valid = field.valid
    order = np.argsort(-s)[: args.top]
    print(f"{q.category} ({args.method}, {enc.describe()}): {int(valid.sum())}/{len(field)} valid Gaussians, "
          f"score mean {float(s[valid].mean()) if valid.any() else 0:.3f}, max {float(s.max()):.3f}, "
          f"> 0.5: {int((s > 0.5).sum())}")
    g = md.load_gaussians()
    for r in order:
        gid = int(field.ids[r])
        print(f"  row {int(r):7d} id {gid:8d} score {float(s[r]):.3f} at {np.round(g.means[r], 2).tolist()}")
    if args.out:
        np.save(args.out, s)
    return 0


def _relevancy(args: argparse.Namespace) -> int:
    from services.lifting.relevancy import save_relevancy_images
    from shared.encoders import EncoderError, load_encoder

    try:
        enc = load_encoder(encoder_settings(args))
        peaks = save_relevancy_images(enc, args.image, args.category, args.out, out_scale=args.scale)
    except (EncoderError, FileNotFoundError) as exc:
        print(f"gsm lift relevancy: {exc}", file=sys.stderr)
        return 2
    for p in peaks:
        print(f"{Path(p.image).name:28s} {p.category:14s} peak {p.peak:.2f} at {p.peak_uv} "
              f"(frame reads: {p.predicted_category}) -> {p.png}")
    return 0


def register(subparsers: SubParsers) -> None:
    msub = map_subparsers(subparsers)
    p = msub.add_parser("lift", help="lift keyframe features onto the map's Gaussians (incremental)")
    p.add_argument("--map", required=True, type=Path, help="map directory")
    p.add_argument("--rebuild", action="store_true", help="re-lift every keyframe from scratch (e.g. new encoder)")
    add_encoder_args(p, "permit the ground-truth oracle encoder")
    p.add_argument("--projection-dim", type=int, default=None, help="PCA dimension (0 = none)")
    p.add_argument("--render-long-side", type=int, default=None, help="contribution render size")
    p.add_argument("--json", type=Path, default=None, help="write the report here")
    p.set_defaults(func=_lift)

    lsub = command_subparsers(subparsers, "lift", "feature lifting: scores, relevancy images, benchmark")
    p = lsub.add_parser("score", help="score a lifted map's Gaussians against a category")
    p.add_argument("--map", required=True, type=Path)
    p.add_argument("--query", required=True, help="category, e.g. couch")
    p.add_argument("--method", choices=("relevancy", "cosine"), default="relevancy")
    p.add_argument("--top", type=int, default=5)
    add_encoder_args(p)
    p.add_argument("--out", type=Path, default=None, help="save all scores (.npy)")
    p.set_defaults(func=_score)

    p = lsub.add_parser("relevancy", help="relevancy heat maps of categories on images (PNG + JSON)")
    p.add_argument("--image", action="append", required=True, help="an image file (repeat)")
    p.add_argument("--category", action="append", required=True, help="a category (repeat)")
    p.add_argument("--out", type=Path, default=Path("out/relevancy"))
    p.add_argument("--scale", type=float, default=0.25, help="relevancy computed at this fraction of the size")
    add_encoder_args(p)
    p.set_defaults(func=_relevancy)
