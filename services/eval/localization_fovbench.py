"""``gsm localize fovbench``: goal frames of a real recording localized in its map with their true field of
view and without any (the focal length estimated with the pose), side by side (printed, never asserted).

Every ``--every``-th frame (mapped or held out of the map) is a goal, sent as the PNG bytes a user would
upload (no EXIF: the field of view is unknown); the error is the goal camera's distance to the
recording's pose of the frame; CPU = process seconds per goal.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np


def run_fovbench(map_dir: Path, recording: Path, every: int = 5, method: str = "gauscoremap") -> dict:
    """Rows ``{"frame", "given", "position_error_m", "hfov_deg", "source", "cpu_s"}`` and the medians."""
    import cv2
    import torch

    from services.eval.localization_bench import hfov_of, resolve_recording
    from services.localization.service import LocalizationService
    from shared.datasets import open_dataset

    torch.set_num_threads(2)
    fmt, root = resolve_recording(Path(recording))
    ds = open_dataset(root, fmt)
    svc, mid = LocalizationService.for_map_dir(Path(map_dir).resolve(), auto_train=False)
    rows = []
    frames = list(range(0, len(ds), max(1, int(every))))
    for k, i in enumerate(frames):
        fr = ds[i]
        _, enc = cv2.imencode(".png", np.ascontiguousarray(fr.rgb[:, :, ::-1]))
        true_hfov = hfov_of(fr.K, fr.width)
        if k == 0:  # one untimed goal fills the per-map caches
            svc.localize(mid, enc.tobytes(), None, None, true_hfov, method)
        for hf in (true_hfov, None):
            c0 = time.process_time()
            est = svc.localize(mid, enc.tobytes(), None, None, hf, method)
            cpu = time.process_time() - c0
            foc = est.details["focal"]
            rows.append({"frame": i, "given": hf is not None, "true_hfov_deg": true_hfov, "hfov_deg": foc["hfov_deg"],
                         "source": foc["source"], "cpu_s": cpu, "confidence": float(est.confidence),
                         "position_error_m": float(np.linalg.norm(est.world_from_camera[:3, 3] -
                                                                  np.asarray(fr.world_from_camera)[:3, 3]))})
            print(f"[fovbench] frame {i} {'given' if hf else 'unknown'}: {rows[-1]['position_error_m']:.3f} m, "
                  f"hfov {foc['hfov_deg']:.2f} ({foc['source']}), {cpu:.2f} s", file=sys.stderr, flush=True)
    out = {"recording": str(recording), "map": str(map_dir), "method": method, "frames": frames,
           "machine": f"{platform.machine()} {os.cpu_count()} cpus, torch {torch.__version__}", "rows": rows}
    for g, name in ((True, "given"), (False, "unknown")):
        rs = [r for r in rows if r["given"] == g]
        out[name] = {"position_error_m_median": float(np.median([r["position_error_m"] for r in rs])),
                     "position_error_m_mean": float(np.mean([r["position_error_m"] for r in rs])),
                     "hfov_error_deg_median": float(np.median([abs(r["hfov_deg"] - r["true_hfov_deg"]) for r in rs])),
                     "hfov_error_deg_max": float(np.max([abs(r["hfov_deg"] - r["true_hfov_deg"]) for r in rs])),
                     "cpu_s_median": float(np.median([r["cpu_s"] for r in rs]))}
    return out


def add_arguments(p) -> None:
    """The arguments of ``gsm localize fovbench``."""
    p.add_argument("--map", type=Path, required=True, help="the recording's map (lifted and trained)")
    p.add_argument("--recording", type=Path, required=True, help="the recording (goal frames)")
    p.add_argument("--every", type=int, default=5, help="every N-th frame is a goal")
    p.add_argument("--method", default="gauscoremap")
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")


def main(args) -> int:
    res = run_fovbench(args.map, args.recording, args.every, args.method)
    print(f"fovbench: {res['recording']} in {res['map']}, {len(res['frames'])} goals ({res['method']}, {res['machine']})")
    print(f"  {'field of view':<14} {'pos err median m':>17} {'mean m':>8} {'hfov err median':>16} {'max':>6} {'cpu s':>7}")
    for name in ("given", "unknown"):
        s = res[name]
        print(f"  {name:<14} {s['position_error_m_median']:>17.3f} {s['position_error_m_mean']:>8.3f} "
              f"{s['hfov_error_deg_median']:>16.2f} {s['hfov_error_deg_max']:>6.2f} {s['cpu_s_median']:>7.2f}")
    ratio = res["unknown"]["position_error_m_median"] / max(res["given"]["position_error_m_median"], 1e-9)
    print(f"  unknown / given median error: {ratio:.2f}x (target <= 1.5x)")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=float) + "\n")
    return 0
