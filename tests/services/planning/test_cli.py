"""``gsm plan`` on a real map directory (Gaussians + keyframes of a known box scene)."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from services.planning import cli as plan_cli
from services.planning.maps import OCCUPANCY_ARTIFACT, load_occupancy

def _run(argv):
    parser = argparse.ArgumentParser(prog="gsm")
    sub = parser.add_subparsers(dest="command", required=True)
    plan_cli.register(sub)
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.fixture
def mapdir(tmp_path, box_map_factory):
    return box_map_factory(tmp_path / "home")


def test_plan_json_path_png_and_cache(mapdir, tmp_path, capsys):
    png = tmp_path / "plan.png"
    rc = _run(["plan", "--map", str(mapdir.path), "--start", "-1.2,0.0", "--goal", "0.77,0.0,0.3", "--json",
               "--png", str(png)])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["reachable"] and out["frame"] == "world"
    wp = np.array(out["waypoints"])
    assert np.allclose(wp[0], [-1.2, 0.0])
    assert np.linalg.norm(wp[-1] - [0.77, 0.0]) <= 1.0 + 1e-9 and out["sees_target"]
    assert abs(out["floor_z"]) < 0.02
    yaw_to = math.atan2(0.0 - wp[-1][1], 0.77 - wp[-1][0])
    assert abs(math.remainder(out["final_yaw_rad"] - yaw_to, 2 * math.pi)) < 0.1
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert mapdir.has_artifact(OCCUPANCY_ARTIFACT)
    # the cache is reused and equals a fresh build
    cached = load_occupancy(mapdir).layers()
    fresh = load_occupancy(mapdir, use_cache=False, write_cache=False).layers()
    assert np.array_equal(cached.state, fresh.state)
    # a new keyframe is integrated on top of the cache
    n_before = load_occupancy(mapdir).num_frames
    kf = mapdir.keyframe(mapdir.keyframe_ids()[0])
    mapdir.add_keyframe(kf.rgb, kf.depth, kf.K, kf.world_from_camera, stamp_ns=99)
    assert load_occupancy(mapdir).num_frames == n_before + 1


def test_plan_unreachable_and_point_goal(mapdir, capsys):
    rc = _run(["plan", "--map", str(mapdir.path), "--start", "-1.2,0.0", "--goal", "9,9,0.5", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 2 and out["reachable"] is False and out["code"] == "no_viewpoint" and out["reason"]
    rc = _run(["plan", "--map", str(mapdir.path), "--start", "-1.2,0.0", "--goal", "1.5,1.5", "--point"])
    text = capsys.readouterr().out
    assert rc == 0 and text.startswith("path:")
    assert _run(["plan", "--map", str(mapdir.path / "nope"), "--start", "0,0", "--goal", "1,1"]) == 1
    with pytest.raises(SystemExit):
        _run(["plan", "--map", str(mapdir.path), "--start", "0", "--goal", "1,1"])


def test_occupancy_command(mapdir, tmp_path, capsys):
    rc = _run(["plan", "occupancy", "--map", str(mapdir.path), "--json", "--png", str(tmp_path / "o.png")])
    info = json.loads(capsys.readouterr().out)
    assert rc == 0 and info["gaussians"] > 0 and info["frames"] == 18 and info["occupied_m2"] > 0.3
    assert (tmp_path / "o.png").exists()
