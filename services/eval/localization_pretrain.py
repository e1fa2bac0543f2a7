"""``gsm localize pretrain``: one scorer pre-trained on generated homes (and/or existing maps), the start
of every map's fine-tuning (:func:`services.localization.pretrain.pretrain_on_maps`; the homes made by
:func:`services.eval.localization_bench.prepare_home`)."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from typing import Sequence

from services.eval.localization_bench import prepare_home
from shared.cli_util import add_encoder_args, encoder_settings, parse_floats

#: the measured pre-training recipe (docs/benchmarks.md, Localization), ``gsm localize pretrain`` without arguments:
#: generated homes (not the bench homes 0, 1, 3 nor the evaluation's 100-109) and survey frames per
#: home; the 4000 steps end it inside the time budget, so the weights do not depend on the machine's speed
DEFAULT_PRETRAIN_SEEDS = "11,12,13,14,15,16"
DEFAULT_PRETRAIN_MAX_FRAMES = 150


def main(args: argparse.Namespace) -> int:
    from services.localization import pretrain
    from services.localization.cli import print_training_report, settings_from_args
    from services.localization.errors import LocalizationError
    from services.localization.mapstate import load_backbone
    from shared.encoders import EncoderError
    from shared.mapdir import MapDirError

    text = args.seeds if args.seeds is not None else ("" if args.map else DEFAULT_PRETRAIN_SEEDS)
    try:
        seeds = [int(round(v)) for v in parse_floats(text, tuple(range(1, 65)), "--seeds")] if text.strip() else []
    except argparse.ArgumentTypeError as exc:
        print(f"gsm localize pretrain: {exc}", file=sys.stderr)
        return 2
    if not seeds and not args.map:
        print("gsm localize pretrain: give --seeds (generated homes) and/or --map DIR", file=sys.stderr)
        return 2
    s = settings_from_args(args)
    if args.max_keyframes is not None:
        s.train.max_keyframes = int(args.max_keyframes)
    try:
        work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="gsm-pretrain-"))
        maps = prepare_homes(seeds, work, rooms=args.rooms, area=args.area, width=args.width,
                             height=args.height, max_frames=args.max_frames,
                             iters_per_keyframe=args.iters_per_keyframe) if seeds else []
        maps += list(args.map)
        backbone = load_backbone(encoder_settings(args), s.scorer.patch_blocks)
        rep = pretrain.pretrain_on_maps(maps, args.out, s, backbone, seed=args.seed, progress=not args.quiet,
                                        extra={"home_seeds": seeds, "home": {"rooms": args.rooms, "area_m2": args.area,
                                                                            "width": args.width, "height": args.height}})
    except (LocalizationError, EncoderError, MapDirError) as exc:
        print(f"gsm localize pretrain: {exc}", file=sys.stderr)
        return 2
    return print_training_report(rep, args.json)


def prepare_homes(seeds: Sequence[int], work: str | os.PathLike, *, rooms: int = 2, area: float = 35.0,
                  width: int = 320, height: int = 240, max_frames: int | None = None,
                  iters_per_keyframe: int | None = None) -> list[Path]:
    """The map directories of the generated homes ``seeds`` under ``work/home<seed>`` (made -- home,
    survey, map, lifting -- by :func:`services.eval.localization_bench.prepare_home`, reused when there)."""
    out = []
    for s in seeds:
        _, mdir, _ = prepare_home(Path(work) / f"home{int(s)}", int(s), rooms, area, width, height, max_frames,
                                  iters_per_keyframe, 0.0)
        out.append(Path(mdir))
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``gsm localize pretrain``."""
    p.add_argument("--seeds", default=None, help=f"generated home seeds, comma-separated (default {DEFAULT_PRETRAIN_SEEDS} "
                                                  "without --map, none with it; not the bench homes 0, 1, 3 nor the evaluation's 100-109)")
    p.add_argument("--map", type=Path, action="append", default=[], metavar="DIR",
                    help="also train on this existing map directory (repeatable)")
    p.add_argument("--work", type=Path, default=None, help="keep the homes here (home<seed>/; reused when present)")
    p.add_argument("--out", type=Path, default=None,
                    help="checkpoint path (default: the builtin weights, services/localization/weights/scorer_pretrained.pt)")
    p.add_argument("--seed", type=int, default=0, help="training seed (init, rays, crops)")
    p.add_argument("--time-budget", type=float, default=1800.0,
                    help="training seconds (after encoding); the steps end the default run first")
    p.add_argument("--iterations", type=int, default=None, help="steps at most (default GSM_LOCALIZATION_TRAIN__ITERATIONS)")
    p.add_argument("--max-keyframes", type=int, default=None, help="keyframes per map (evenly spaced)")
    p.add_argument("--rooms", type=int, default=2)
    p.add_argument("--area", type=float, default=35.0, help="home footprint (m^2)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--max-frames", type=int, default=DEFAULT_PRETRAIN_MAX_FRAMES, help="survey frames at most per home")
    p.add_argument("--iters-per-keyframe", type=int, default=None, help="mapping optimisation steps per keyframe")
    add_encoder_args(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--json", type=Path, default=None, help="write the report here")
