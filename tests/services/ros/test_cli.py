"""rosbag2 through the command line: ``gsm map build --format rosbag2`` and ``gsm replay --format
rosbag2`` (its own process, frames on the bus) read a bag written from real 7-Scenes frames."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np
import zenoh

from shared import codec, keys
from shared.datasets import open_dataset
from shared.messages import RgbdFrame
from shared.ros.bag import write_frames
from shared.settings import CommonSettings, zenoh_config

DATA = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "7scenes-redkitchen-50"


def bag(tmp_path, n=3):
    assert DATA.is_dir(), f"{DATA} is missing: the real-data tests need ../shared/data"
    frames = open_dataset(DATA, "7scenes")[:n]
    return frames, write_frames(frames, tmp_path / "run.mcap", depth="16UC1")


def test_map_build_reads_a_bag(tmp_path, spawn):
    _, b = bag(tmp_path)
    p = spawn("-m", "services.cli", "map", "build", "--input", str(b), "--format", "rosbag2", "--out",
              str(tmp_path / "map"), "--quiet", "--holdout-every", "0", "--iters-per-keyframe", "0",
              "--iters-new-submap", "0", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err.decode()[-2000:]
    meta = json.loads((tmp_path / "map" / "meta.json").read_text())
    assert "rosbag2:" in json.dumps(meta) and (tmp_path / "map" / "gaussians.ply").stat().st_size > 10_000
    p = spawn("-m", "services.cli", "map", "build", "--input", str(b), "--topics", "colour=/nope", "--out",
              str(tmp_path / "map2"), stderr=subprocess.PIPE)
    assert p.wait(timeout=120) == 2 and b"no colour topic '/nope'" in p.stderr.read()


def test_replay_publishes_a_bag(tmp_path, port, spawn):
    frames, b = bag(tmp_path)
    ep = f"tcp/127.0.0.1:{port}"
    got = []
    with zenoh.open(zenoh_config(CommonSettings(zenoh_listen=[ep]))) as s:
        sub = s.declare_subscriber(keys.key("robot.rgbd", robot_id="bagbot"),
                                   lambda smp: got.append(codec.decode(smp.payload.to_bytes(), RgbdFrame)))
        p = spawn("-m", "services.cli", "replay", "--format", "rosbag2", str(b), "--rate", "5", "--no-restamp",
                  env={"GSM_ZENOH_CONNECT": ep, "GSM_ROBOT_ID": "bagbot", "GSM_LOG_FORMAT": "text"})
        deadline = time.monotonic() + 60
        while len(got) < len(frames) and time.monotonic() < deadline:
            time.sleep(0.1)
        p.wait(timeout=60)
        sub.undeclare()
    assert [f.stamp_ns for f in got] == [f.stamp_ns for f in frames]
    for a, f in zip(frames, got):
        assert np.array_equal(a.rgb, f.rgb)
        assert np.abs(a.world_from_camera - f.world_from_camera.matrix()).max() < 1e-6
