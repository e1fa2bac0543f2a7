"""Command line of the localization service.

``gsm map train --map MAPDIR``                                  fine-tune the map's scorer (time budget, progress bar)
``gsm localize --map MAPDIR --goal IMAGE [--category C] [--method M] --json``   localize a goal image

``gsm localize bench``, ``fovbench``, ``pretrain`` and ``calibrate`` (on generated homes) are the evaluation's
(``services.eval.cli``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from shared.cli_util import SubParsers, add_encoder_args, command_subparsers, encoder_settings, map_subparsers, parse_floats

def settings_from_args(args):
    from services.localization.config import LocalizationSettings

    s = LocalizationSettings()
    if getattr(args, "time_budget", None) is not None:
        s.train.time_budget_s = float(args.time_budget)
    if getattr(args, "iterations", None) is not None:
        s.train.iterations = int(args.iterations)
    if getattr(args, "pretrained", None) is not None:
        s.train.pretrained = None if args.pretrained == "none" else args.pretrained
    return s


def print_training_report(rep, json_path: str | None) -> int:
    """Print a training report's summary (and write it as JSON to ``json_path``); exit code 0."""
    print(rep.summary())
    if json_path:
        Path(json_path).write_text(json.dumps(rep.to_dict(), indent=2, default=float) + "\n")
    return 0


def _train(args: argparse.Namespace) -> int:
    from services.localization.errors import LocalizationError
    from services.localization.service import LocalizationService
    from shared.encoders import EncoderError
    from shared.mapdir import MapDirError

    svc, mid = LocalizationService.for_map_dir(args.map, settings_from_args(args), encoder_settings=encoder_settings(args),
                                               auto_train=False)
    try:
        if not (Path(args.map) / "meta.json").is_file():
            print(f"gsm map train: no map at {args.map}", file=sys.stderr)
            return 2
        rep = svc.train(mid, progress_bar=not args.quiet)
    except (LocalizationError, EncoderError, MapDirError) as exc:
        print(f"gsm map train: {exc}", file=sys.stderr)
        return 2
    return print_training_report(rep, args.json)


def _localize(args: argparse.Namespace) -> int:
    import numpy as np

    from services.localization.errors import LocalizationError, UnreadableImageError
    from services.localization.service import LocalizationService, error_code
    from shared.encoders import EncoderError
    from shared.mapdir import MapDirError

    if args.map is None or args.goal is None:
        print("gsm localize: --map and --goal are required (or: gsm localize bench)", file=sys.stderr)
        return 2
    svc, mid = LocalizationService.for_map_dir(args.map, settings_from_args(args), encoder_settings=encoder_settings(args),
                                               auto_train=False)
    try:
        try:  # the encoded bytes: the service reads the EXIF focal length when --hfov is not given
            rgb = Path(args.goal).read_bytes()
        except OSError as exc:
            raise UnreadableImageError(f"cannot read an image from {args.goal}: {exc.strerror}") from None
        robot = None if args.robot_pose is None else np.asarray(parse_floats(args.robot_pose, (2, 3), "--robot-pose"))
        oracle = None if args.oracle_position is None else parse_floats(args.oracle_position, 3, "--oracle-position")
        est = svc.localize(mid, rgb, args.category, robot, args.hfov, args.method, oracle_position=oracle)
        files = svc.write_score_files(mid, args.scores_out) if args.scores_out else {}
    except (LocalizationError, EncoderError, MapDirError, argparse.ArgumentTypeError) as exc:
        code = error_code(exc) if isinstance(exc, LocalizationError) else \
            "map_unreadable" if isinstance(exc, MapDirError) else "bad_request"
        if args.json:
            print(json.dumps({"error": {"code": code, "reason": str(exc)}}))
        print(f"gsm localize: {code}: {exc}", file=sys.stderr)
        return 2
    d = est.to_dict()
    if files:
        d["files"] = files
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        cam = d["goal_camera"]
        print(f"{est.method}: {est.category}, goal camera at {np.round(cam['position'], 3).tolist()} "
              f"(xyzw {np.round(cam['orientation_xyzw'], 3).tolist()}), target {np.round(est.target_position, 3).tolist()}, "
              f"region {est.region_id}, confidence {est.confidence:.2f}, {est.timings_ms.get('total', 0):.0f} ms")
        for k, v in files.items():
            print(f"  {k}: {v}")
    return 0


def register(subparsers: SubParsers) -> None:
    from services.localization.config import METHOD_NAMES as METHODS
    from services.localization.config import REFINE_SUFFIX

    msub = map_subparsers(subparsers)
    p = msub.add_parser("train", help="fine-tune the map's ray/image scorer on its keyframes (once per map version)")
    p.add_argument("--map", required=True, type=Path, help="map directory (lifted)")
    p.add_argument("--time-budget", type=float, default=None, help="seconds (default GSM_LOCALIZATION_TRAIN__TIME_BUDGET_S)")
    p.add_argument("--iterations", type=int, default=None)
    p.add_argument("--pretrained", default=None, help="'builtin', a checkpoint path, or 'none' (random init)")
    add_encoder_args(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", type=Path, default=None, help="write the training report here")
    p.set_defaults(func=_train)

    lp = subparsers.add_parser("localize", help="localize a goal image in a map (or: gsm localize bench)")
    lp.add_argument("--map", type=Path, default=None, help="map directory (lifted and trained)")
    lp.add_argument("--goal", type=Path, default=None, help="goal image (PNG / JPEG)")
    lp.add_argument("--category", default=None, help="goal category (default: the encoder classifies the image)")
    lp.add_argument("--method", choices=list(METHODS) + [m + REFINE_SUFFIX for m in METHODS], default="gauscoremap",
                    help=f"one of {', '.join(METHODS)}; '<method>{REFINE_SUFFIX}' adds the render-and-match refinement")
    lp.add_argument("--hfov", type=float, default=None, help="goal image horizontal field of view (deg); without it: "
                                                             "the photo's EXIF focal length, else estimated with the pose")
    lp.add_argument("--robot-pose", default=None, help="x,y[,yaw] of the robot (the no_local camera faces it)")
    lp.add_argument("--oracle-position", default=None, help="x,y,z of the goal object (gt_region only)")
    lp.add_argument("--scores-out", type=Path, default=None, help="write score PLYs and the top-down PNG here")
    add_encoder_args(lp)
    lp.add_argument("--json", action="store_true", help="print the estimate as JSON")
    lp.set_defaults(func=_localize)
    command_subparsers(subparsers, "localize", parser=lp, required=False)  # calibrate, bench, ...: services.eval.cli
