"""``gsm map build`` (offline map from a recording / dataset) and ``gsm map check`` (``gsm map bench``
lives in ``services/eval/mapping_bench.py``)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from shared.cli_util import SubParsers, map_subparsers


def config_from_args(args):
    """The :class:`MappingConfig` of the budget options (:func:`add_budget_args`) over the defaults."""
    from .config import MappingConfig

    cfg = MappingConfig()
    if args.iters_per_keyframe is not None:
        cfg.optim.iters_per_keyframe = args.iters_per_keyframe
    if args.iters_new_submap is not None:
        cfg.optim.iters_new_submap = args.iters_new_submap
    if args.max_opt_width is not None:
        cfg.optim.max_opt_width = args.max_opt_width
    if getattr(args, "device", None):
        cfg.optim.device = args.device
    return cfg


def _build(args) -> int:
    from shared.datasets import DatasetError, open_dataset
    from shared.mapdir import MapDirError

    from .build import build_map

    try:
        ds = open_dataset(args.input, args.format, topics=args.topics)
    except DatasetError as e:
        print(f"gsm map build: {e}", file=sys.stderr)
        return 2
    if len(ds) == 0:
        print(f"gsm map build: {args.input} has no frames", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.resume:
        print(f"gsm map build: {out} exists and is not empty (use --resume to continue a build)", file=sys.stderr)
        return 2
    try:
        rep = build_map(ds, out, config_from_args(args), holdout_every=args.holdout_every, frame_step=args.step,
                        max_frames=args.max_frames, map_id=args.map_id, resume=args.resume, progress=not args.quiet,
                        source=f"{args.format}:{args.input}")
    except MapDirError as e:
        print(f"gsm map build: {e}", file=sys.stderr)
        return 2
    for line in rep.lines():
        print(line)
    return 0


def _check(args) -> int:
    """``gsm map check``: each stored version against its manifest, each stage's status (a dead writer
    reads interrupted), and with ``--repair`` the writer's start-up sweep. Exit 1 when the current
    version does not verify."""
    from shared.mapdir import STAGES, MapDir, MapDirError

    try:
        md = MapDir.open(args.map)  # (clears what a crashed commit left when no writer holds the lock)
    except MapDirError as e:
        print(f"gsm map check: {e}", file=sys.stderr)
        return 2
    removed = md.recover() if args.repair else []
    versions = {v: md.verify(v) for v in md.stored_versions()}
    status = {s: md.meta["status"].get(s, {"state": "absent"}) for s in STAGES}
    if args.json:
        print(json.dumps({"map_id": md.map_id, "version": md.version, "versions": versions,
                          "status": {s: {"state": st.get("state"), "reason": st.get("reason")} for s, st in status.items()},
                          "removed": removed}, indent=2))
    else:
        print(f"map {md.map_id}: version {md.version}, {md.meta.get('num_gaussians', 0)} Gaussians, "
              f"{len(md.keyframe_ids())} keyframes")
        for v, problem in versions.items():
            print(f"  version {v}: {problem or 'verified'}")
        for s, st in status.items():
            print(f"  {s}: {st.get('state')}" + (f" ({st['reason']})" if st.get("reason") else ""))
        for r in removed:
            print(f"  removed {r}")
    return 1 if md.has_gaussians() and versions.get(md.version) else 0


def add_budget_args(q):
    """The optimisation budget's options (``gsm map build``, ``gsm map bench``)."""
    q.add_argument("--iters-per-keyframe", type=int, default=None, help="optimisation steps per keyframe")
    q.add_argument("--iters-new-submap", type=int, default=None, help="optimisation steps on a submap's first keyframe")
    q.add_argument("--max-opt-width", type=int, default=None, help="keyframes are optimised at most this wide")
    q.add_argument("--device", default=None, help="cpu (numba renderer, default) or cuda (gsplat's rasteriser)")


def register(subparsers: SubParsers) -> None:
    sub = map_subparsers(subparsers)
    q = sub.add_parser("build", help="build a Gaussian map directory from an RGB-D recording or dataset")
    q.add_argument("--input", type=Path, required=True, help="dataset / recording folder")
    q.add_argument("--format", default="auto", help="gsm, 7scenes, sun3d, tum, replica, nyu, rosbag2 or auto")
    q.add_argument("--topics", default=None, help="rosbag2: ROLE=/topic,... over the RealSense defaults (roles: "
                                                  "colour, depth, camera_info, tf, tf_static; docs/ros2.md)")
    q.add_argument("--out", type=Path, required=True, help="the map directory to write")
    q.add_argument("--map-id", default=None)
    q.add_argument("--holdout-every", type=int, default=10, help="keep every N-th frame out for evaluation (0: none)")
    q.add_argument("--step", type=int, default=1, help="use every N-th frame")
    q.add_argument("--max-frames", type=int, default=None)
    q.add_argument("--resume", action="store_true", help="continue an interrupted build from its last snapshot")
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    add_budget_args(q)
    q.set_defaults(func=_build)

    q = sub.add_parser("check", help="verify a map directory's versions, show its stages (interrupted writers), repair")
    q.add_argument("--map", type=Path, required=True, help="the map directory")
    q.add_argument("--repair", action="store_true", help="also remove what crashed writers left (orphan files)")
    q.add_argument("--json", action="store_true", help="print JSON")
    q.set_defaults(func=_check)
