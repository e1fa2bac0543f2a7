"""``gsm bench bus``: RGB-D frames between two processes, our codec + runtime vs raw zenoh puts.

Both runs move the same bytes per frame (a 640x480 RGB + float32 depth frame is 2.15 MB) between this
process and a receiver subprocess over loopback TCP. "raw" puts the concatenated buffers with zenoh and
the receiver takes ``payload.to_bytes()``; "gsm" publishes an :class:`RgbdFrame` through
:class:`shared.runtime.TypedPublisher` and the receiver gets it decoded and validated through
:meth:`shared.runtime.Service.subscribe`. Latency is one-way (same machine clock), from just before
encoding to the handler. Printed, never asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

KEY_RAW = "gsm/v1/bench/raw"
KEY_GSM = "gsm/v1/robot/bench/rgbd"


def _frame(width: int, height: int, seq: int):
    from shared.messages import CameraIntrinsics, Pose, RgbdFrame

    rng = np.random.default_rng(seq)
    return RgbdFrame(
        stamp_ns=time.time_ns(), seq=seq, robot_id="bench",
        rgb=rng.integers(0, 255, (height, width, 3), dtype=np.uint8),
        depth=rng.uniform(0.5, 5.0, (height, width)).astype(np.float32),
        world_from_camera=Pose(position=[0.1 * seq, 0.0, 1.31]),
        intrinsics=CameraIntrinsics(width=width, height=height, K=[[500, 0, width / 2], [0, 500, height / 2], [0, 0, 1]]),
    )


def _receiver(mode: str, frames: int, endpoint: str, timeout: float) -> None:
    """Subprocess side: receive ``frames`` frames, print one JSON line of latencies and order."""
    import zenoh

    from shared.messages import RgbdFrame
    from shared.runtime import Service
    from shared.settings import CommonSettings, zenoh_config

    settings = CommonSettings(zenoh_connect=[endpoint], zenoh_multicast=False)
    lat: list[int] = []
    seqs: list[int] = []
    t_first = t_last = 0

    def note(sent_ns: int, seq: int) -> None:
        nonlocal t_first, t_last
        now = time.time_ns()
        t_first = t_first or now
        t_last = now
        lat.append(now - sent_ns)
        seqs.append(seq)

    if mode == "raw":
        session = zenoh.open(zenoh_config(settings))

        def on_raw(sample) -> None:
            b = sample.payload.to_bytes()
            sent, seq = struct.unpack_from("<qq", b, 0)
            note(sent, seq)

        sub = session.declare_subscriber(KEY_RAW, on_raw)
        closer = session.close
    else:
        svc = Service("busbench", settings).open()
        svc.subscribe(KEY_GSM, RgbdFrame, lambda m: note(m.stamp_ns, m.seq), queue_size=frames)
        svc.ready()
        closer = svc.shutdown
    print("READY", flush=True)
    end = time.monotonic() + timeout
    while len(lat) < frames and time.monotonic() < end:
        time.sleep(0.01)
    print(json.dumps({"lat_ns": lat, "seqs": seqs, "span_ns": t_last - t_first}), flush=True)
    closer()
    if mode == "raw":
        del sub


def _run(mode: str, frames: int, rate: float, width: int, height: int, port: int) -> dict:
    import zenoh

    from shared import codec
    from shared.runtime import Service
    from shared.messages import RgbdFrame
    from shared.settings import CommonSettings, zenoh_config

    endpoint = f"tcp/127.0.0.1:{port}"
    settings = CommonSettings(zenoh_listen=[endpoint], zenoh_multicast=False)
    proc = subprocess.Popen(
        [sys.executable, "-m", "shared.busbench", "--receiver", mode, str(frames), endpoint],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    template = _frame(width, height, 0)
    raw_body = template.rgb.tobytes() + template.depth.tobytes()
    if mode == "raw":
        session = zenoh.open(zenoh_config(settings))
        pub = session.declare_publisher(KEY_RAW, congestion_control=zenoh.CongestionControl.BLOCK)
    else:
        svc = Service("busbench-tx", settings).open()
        tpub = svc.publisher(KEY_GSM, RgbdFrame)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "READY"
    time.sleep(1.0)  # let the subscription propagate to this peer
    period = 1.0 / rate if rate > 0 else 0.0
    t0 = time.monotonic()
    for i in range(frames):
        if period:
            delay = t0 + i * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        if mode == "raw":
            pub.put(struct.pack("<qq", time.time_ns(), i) + raw_body)
        else:
            template.seq, template.stamp_ns = i, time.time_ns()
            tpub.put(template)
    out, _ = proc.communicate(timeout=120)
    res = json.loads(out.strip().splitlines()[-1])
    if mode == "raw":
        session.close()
    else:
        svc.shutdown()
    lat_ms = np.asarray(res["lat_ns"], dtype=np.float64) / 1e6
    n = len(lat_ms)
    nbytes = len(codec.encode(template)) if mode == "gsm" else len(raw_body) + 16
    span_s = max(res["span_ns"] / 1e9, 1e-9)
    return {
        "mode": mode, "frames_sent": frames, "frames_received": n,
        "in_order": res["seqs"] == sorted(res["seqs"]), "bytes_per_frame": nbytes,
        "latency_p50_ms": float(np.percentile(lat_ms, 50)) if n else None,
        "latency_p99_ms": float(np.percentile(lat_ms, 99)) if n else None,
        "throughput_fps": (n - 1) / span_s if n > 1 else None,
        "throughput_MBps": (n - 1) * nbytes / span_s / 1e6 if n > 1 else None,
    }


def main(args: argparse.Namespace) -> int:
    results = []
    for rate in ([args.rate, 0.0] if args.rate > 0 else [0.0]):
        for j, mode in enumerate(("raw", "gsm")):
            r = _run(mode, args.frames, rate, args.width, args.height, 17900 + j + (10 if rate == 0 else 0))
            r["rate_hz"] = rate or "max"
            results.append(r)
    print(f"{'rate':>6} {'mode':>4} {'recv':>9} {'order':>5} {'MB/frame':>8} {'p50 ms':>7} {'p99 ms':>7} {'fps':>7} {'MB/s':>7}")
    for r in results:
        print(
            f"{str(r['rate_hz']):>6} {r['mode']:>4} {r['frames_received']:>4}/{r['frames_sent']:<4} {str(r['in_order']):>5} "
            f"{r['bytes_per_frame'] / 1e6:>8.2f} {r['latency_p50_ms']:>7.2f} {r['latency_p99_ms']:>7.2f} "
            f"{r['throughput_fps']:>7.1f} {r['throughput_MBps']:>7.0f}"
        )
    for rate in sorted({str(r["rate_hz"]) for r in results}):
        raw = next(r for r in results if str(r["rate_hz"]) == rate and r["mode"] == "raw")
        gsm = next(r for r in results if str(r["rate_hz"]) == rate and r["mode"] == "gsm")
        print(
            f"rate {rate}: gsm/raw latency p50 x{gsm['latency_p50_ms'] / raw['latency_p50_ms']:.2f}, "
            f"p99 x{gsm['latency_p99_ms'] / raw['latency_p99_ms']:.2f}, "
            f"throughput x{raw['throughput_fps'] / gsm['throughput_fps']:.2f} (target: overhead <= 1.2x)"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "--receiver":
        _receiver(sys.argv[2], int(sys.argv[3]), sys.argv[4], timeout=60.0)
    else:
        ap = argparse.ArgumentParser()
        ap.add_argument("--frames", type=int, default=300)
        ap.add_argument("--rate", type=float, default=30.0)
        ap.add_argument("--width", type=int, default=640)
        ap.add_argument("--height", type=int, default=480)
        ap.add_argument("--json", type=Path, default=None)
        sys.exit(main(ap.parse_args()))
