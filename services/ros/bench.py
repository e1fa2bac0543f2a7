"""``gsm ros bench``: what the ROS 2 adapter adds per 640x480 colour + depth pair at 30 Hz.

One run, three numbers side by side (printed, never asserted):

* native: our :class:`~shared.messages.RgbdFrame` from a robot session straight to an observer session
  (loopback TCP), latency from stamping to the observer's decoded frame;
* ros: the same images as ROS 2 CDR (rgb8 + 16UC1 mm, camera info, ``/tf``) on rmw_zenoh keys to the
  adapter process (``gsm node ros``), which decodes, pairs, looks TF up and publishes the RgbdFrame
  to the observer; latency from the colour image's stamp to the observer's decoded frame;
* in-process: the adapter's own work per pair (CDR decode of both images, pairing, TF lookup, frame
  validation, our encoding), timed in this process without the bus.

Frames lost = published - received by the observer.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from shared.geometry import BODY_FROM_OPTICAL, make_se3

CAM = "camera_color_optical_frame"


def _images(w: int, h: int, i: int):
    rng = np.random.default_rng(i)
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8), rng.integers(300, 6000, (h, w), dtype=np.uint16)


def _K(w: int, h: int) -> np.ndarray:
    return np.array([[600.0, 0, w / 2 - 0.5], [0, 600.0, h / 2 - 0.5], [0, 0, 1]])


def _pct(a: list[float]) -> dict:
    if not a:
        return {"p50_ms": None, "p99_ms": None, "n": 0}
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "n": len(a)}


def _ros_msgs(w: int, h: int, i: int, t: int):
    from shared.ros import encode

    rgb, dep = _images(w, h, i)
    base = make_se3(np.eye(3), [0.01 * i, 0.0, 0.0])
    return [("tf", encode.tf_message([("map", "base_link", t, base)])),
            ("camera_info", encode.camera_info_msg(_K(w, h), w, h, t, CAM)),
            ("colour", encode.image_msg(rgb, t, CAM)), ("depth", encode.image_msg(dep, t, CAM))]


def in_process(frames: int, w: int, h: int) -> dict:
    """The adapter's work per pair without the bus (decode, pairing, TF, validation, our encoding)."""
    from services.ros.adapter import RosAdapter
    from services.ros.config import RosConfig
    from shared import codec
    from shared.ros import encode, msgs

    ad = RosAdapter(RosConfig())
    ad.on_sample("tf_static", msgs.serialize(encode.tf_message([("base_link", CAM, 0, make_se3(BODY_FROM_OPTICAL, [0, 0, 1]))])))
    cost, cpu = [], []
    for i in range(frames):
        t = 1_000_000_000 + i * 33_333_333
        raw = [(r, msgs.serialize(m)) for r, m in _ros_msgs(w, h, i, t)]
        t0, c0 = time.perf_counter(), time.thread_time()
        out = []
        for role, b in raw:
            out += ad.on_sample(role, b)
        for p in out:
            codec.encode(p.frame)
        cost.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
        assert len(out) == 1, ad.stats()
    return {**_pct(cost[5:]), "cpu_p50_ms": float(np.percentile(cpu[5:], 50))}


def over_the_bus(frames: int, rate: float, w: int, h: int) -> dict:
    import zenoh
    import zenoh.ext

    from services.ros import layout
    from services.up import free_base_port
    from shared import codec, keys
    from shared.messages import CameraIntrinsics, Pose, RgbdFrame
    from shared.ros import encode, msgs
    from shared.runtime import encoding_of
    from shared.settings import CommonSettings, zenoh_config

    base = free_base_port(2)
    p_robot, p_adapter = base + 1, base + 2
    robot = zenoh.open(zenoh_config(CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{p_robot}"], zenoh_timestamping=True)))
    obs = zenoh.open(zenoh_config(CommonSettings(zenoh_connect=[f"tcp/127.0.0.1:{p_robot}",
                                                                f"tcp/127.0.0.1:{p_adapter}"])))
    env = {**os.environ, "GSM_ZENOH_CONNECT": f"tcp/127.0.0.1:{p_robot}", "GSM_ZENOH_LISTEN": f"tcp/127.0.0.1:{p_adapter}",
           "GSM_ROBOT_ID": "bench-ros", "GSM_ROS_LAYOUT": "rmw_zenoh", "GSM_LOG_LEVEL": "WARNING", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "node", "ros"], env=env)
    lat: dict[str, list[float]] = {"native": [], "ros": []}

    def on(kind):
        def cb(s):
            f = codec.decode(s.payload.to_bytes(), RgbdFrame)
            lat[kind].append((time.time_ns() - f.stamp_ns) / 1e6)
        return cb

    subs = [obs.declare_subscriber(keys.key("robot.rgbd", robot_id="bench-native"), on("native")),
            obs.declare_subscriber(keys.key("robot.rgbd", robot_id="bench-ros"), on("ros"))]
    pub_native = robot.declare_publisher(keys.key("robot.rgbd", robot_id="bench-native"),
                                         encoding=encoding_of(RgbdFrame), congestion_control=zenoh.CongestionControl.BLOCK)
    topics = {"colour": "/camera/color/image_raw", "depth": "/camera/aligned_depth_to_color/image_raw",
              "camera_info": "/camera/color/camera_info", "tf": "/tf", "tf_static": "/tf_static"}
    types = {"colour": msgs.IMAGE, "depth": msgs.IMAGE, "camera_info": msgs.CAMERA_INFO, "tf": msgs.TF_MESSAGE,
             "tf_static": msgs.TF_MESSAGE}
    pubs = {r: robot.declare_publisher(layout.rmw_key(0, topics[r], types[r]),
                                       congestion_control=zenoh.CongestionControl.BLOCK) for r in topics if r != "tf_static"}
    # latched, as rmw_zenoh serves TRANSIENT_LOCAL topics: from an advanced publisher's cache
    pubs["tf_static"] = zenoh.ext.declare_advanced_publisher(robot, layout.rmw_key(0, "/tf_static", msgs.TF_MESSAGE),
                                                             cache=zenoh.ext.CacheConfig(max_samples=1))
    gid, seq = {r: os.urandom(16) for r in topics}, {r: 0 for r in topics}

    def put(role, msg):
        seq[role] += 1
        pubs[role].put(msgs.serialize(msg), attachment=layout.Attachment(seq[role], time.time_ns(), gid[role]).encode())

    try:
        deadline = time.monotonic() + 60
        while not any("ros" in str(r.ok.key_expr) for r in robot.liveliness().get("gsm/v1/alive/ros/*", timeout=1.0)
                      if r.ok) and time.monotonic() < deadline:
            time.sleep(0.2)
        put("tf_static", encode.tf_message([("base_link", CAM, 0, make_se3(BODY_FROM_OPTICAL, [0, 0, 1]))]))
        time.sleep(1.0)
        period = 1.0 / rate
        for kind in ("native", "ros"):
            t_next = time.perf_counter()
            for i in range(frames):
                t_next += period
                t = time.time_ns()
                if kind == "native":
                    rgb, dep = _images(w, h, i)
                    f = RgbdFrame(stamp_ns=t, seq=i, robot_id="bench-native", rgb=rgb,
                                  depth=dep.astype(np.float32) * np.float32(0.001),
                                  world_from_camera=Pose(position=[0.01 * i, 0, 1.0]),
                                  intrinsics=CameraIntrinsics.from_K(_K(w, h), w, h))
                    pub_native.put(codec.encode(f))
                else:
                    for role, m in _ros_msgs(w, h, i, t):
                        put(role, m)
                time.sleep(max(0.0, t_next - time.perf_counter()))
            time.sleep(2.0)
        from shared.messages import Empty, HealthStatus
        from shared.runtime import query

        h = query(obs, keys.key("service.health", service="ros", instance="*"), Empty(), HealthStatus, timeout=10)
        inside = {"p50_ms": h.detail["ros"].get("pair_ms_p50"), "p99_ms": h.detail["ros"].get("pair_ms_p99"),
                  "dropped": h.counters.get("in.dropped", 0), "rejected": h.detail["ros"]["rejected"]}
    finally:
        for s in subs:
            s.undeclare()
        proc.terminate()
        proc.wait(timeout=20)
        robot.close()
        obs.close()
    out = {k: {**_pct(v[5:]), "received": len(v), "lost": frames - len(v)} for k, v in lat.items()}
    out["adapter"] = inside
    return out


def main(args: argparse.Namespace) -> int:
    w, h = args.width, args.height
    print(f"ROS 2 adapter bench: {args.frames} pairs of {w}x{h} rgb8 + 16UC1 at {args.rate:g} Hz", file=sys.stderr)
    res = {"frames": args.frames, "rate_hz": args.rate, "size": [w, h], "in_process": in_process(min(args.frames, 100), w, h)}
    res.update(over_the_bus(args.frames, args.rate, w, h))
    print(f"{'path':<12} {'p50 ms':>8} {'p99 ms':>8} {'lost':>6}")
    for k in ("native", "ros"):
        r = res[k]
        print(f"{k:<12} {r['p50_ms'] or float('nan'):8.2f} {r['p99_ms'] or float('nan'):8.2f} {r['lost']:6d}")
    ad, ip = res["adapter"], res["in_process"]
    print(f"{'adapter':<12} {ad['p50_ms'] or float('nan'):8.2f} {ad['p99_ms'] or float('nan'):8.2f} {ad['dropped']:6d}"
          "   (inside the adapter: last sample of a pair in -> RgbdFrame out)")
    print(f"{'work':<12} {ip['p50_ms']:8.2f} {ip['p99_ms']:8.2f}      -   (in this process, no bus: decode, pair, TF, "
          f"validate, encode; {ip['cpu_p50_ms']:.2f} ms CPU)")
    if res["native"]["p50_ms"] is not None and res["ros"]["p50_ms"] is not None:
        print(f"overhead of the ROS path: p50 {res['ros']['p50_ms'] - res['native']['p50_ms']:+.2f} ms, "
              f"p99 {res['ros']['p99_ms'] - res['native']['p99_ms']:+.2f} ms (target <= 5 ms, none lost)")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0
