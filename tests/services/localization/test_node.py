"""The localization node on a loopback Zenoh peer pair: localize, typed errors, score picture, training on events."""

from __future__ import annotations

import shutil
import threading
import time

import numpy as np
import pytest


HFOV = 75.0


def _wait_alive(cli, name, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not cli.alive(name) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert cli.alive(name), f"{name} did not come up"


def test_node_localizes_draws_and_trains_over_zenoh(sr, room_map, oracle, backbone, goal_views, tmp_path, port):
    from services.localization.node import LocalizationNode
    from shared import keys
    from shared.mapdir import MapDir
    from shared.messages import (
        ErrorCode, GoalQuery, ImageReply, ImageRequest, MapUpdated, Pose, Progress, TargetEstimate,
    )
    from shared.runtime import RemoteError, Service
    from shared.settings import CommonSettings

    maps = tmp_path / "maps"
    shutil.copytree(room_map.path, maps / "room")
    # a second map, mapped and lifted but not trained: a map.updated event must get it trained
    shutil.copytree(room_map.path, maps / "other")
    md = MapDir.open(maps / "other")
    for a in ("localization/scorer.pt", "localization/rays.npz"):
        md.artifact_path(a).unlink()
    md.set_status("training", "absent")
    md.set_status("mapping", "running")  # not done yet: the start-up scan leaves it alone
    ep = f"tcp/127.0.0.1:{port}"
    node = LocalizationNode(sr.tiny_settings(iterations=3), CommonSettings(zenoh_listen=[ep], evaluation=True),
                            text_encoder=oracle, backbone=backbone, maps_dir=maps)
    node.start()
    try:
        with Service("client", CommonSettings(zenoh_connect=[ep])) as cli:
            _wait_alive(cli, "localization")
            progress: list[Progress] = []
            got = threading.Event()

            def on_progress(p: Progress) -> None:
                progress.append(p)
                if p.fraction >= 1.0:
                    got.set()

            cli.subscribe(keys.key("map.progress", map_id="other"), Progress, on_progress, name="prog")
            rgb, _ = goal_views[1][0]
            key = keys.key("map.localize", map_id="room")
            est = cli.query(key, GoalQuery(request_id="g1", map_id="room", image=rgb, category="chair", hfov_deg=HFOV,
                                           robot_pose=Pose(position=[3.0, 2.0, 0.0])), TargetEstimate, timeout=60)
            assert est.request_id == "g1" and est.method == "gauscoremap" and est.category == "chair"
            assert len(est.candidates) == 2 and est.region_id in {c.region_id for c in est.candidates}
            assert abs(np.linalg.norm(est.goal_camera.orientation) - 1) < 1e-6
            assert est.timings_ms["total"] > 0 and 0 <= est.confidence <= 1
            est2 = cli.query(key, GoalQuery(request_id="g2", map_id="room", image=rgb, category="chair",
                                            method="gaussnav", hfov_deg=HFOV), TargetEstimate, timeout=60)
            assert est2.method == "gaussnav"
            errors = {
                "not_found": GoalQuery(request_id="e1", map_id="nowhere", image=rgb, category="chair"),
                "unknown_category": GoalQuery(request_id="e2", map_id="room", image=rgb, category="spaceship"),
                "bad_request": GoalQuery(request_id="e3", map_id="room", image=rgb, category="chair", method="magic"),
                "not_ready": GoalQuery(request_id="e4", map_id="other", image=rgb, category="chair"),
            }
            for code, q in errors.items():
                with pytest.raises(RemoteError) as ei:
                    cli.query(keys.key("map.localize", map_id=q.map_id), q, TargetEstimate, timeout=60)
                assert ei.value.reply.code == ErrorCode(code), (code, ei.value.reply)
                assert ei.value.reply.request_id == q.request_id
            with pytest.raises(RemoteError) as ei:  # gt_region needs the oracle position
                cli.query(key, GoalQuery(request_id="e5", map_id="room", image=rgb, category="chair",
                                         method="gt_region"), TargetEstimate, timeout=60)
            assert ei.value.reply.code == ErrorCode.bad_request
            lo, hi = (np.asarray(v) for v in room_map.room.objects[2])
            gt = cli.query(key, GoalQuery(request_id="g4", map_id="room", image=rgb, category="chair", method="gt_region",
                                          hfov_deg=HFOV, oracle_position=((lo + hi) / 2).tolist()), TargetEstimate,
                           timeout=60)
            win = next(c for c in gt.candidates if c.region_id == gt.region_id)
            assert np.all(np.abs(np.asarray(win.centroid)[:2] - (lo + hi)[:2] / 2) < 0.4)
            node.common.evaluation = False  # a robot's deployment refuses ground truth in a query
            with pytest.raises(RemoteError) as ei:
                cli.query(key, GoalQuery(request_id="g5", map_id="room", image=rgb, category="chair",
                                         method="gt_region", hfov_deg=HFOV, oracle_position=((lo + hi) / 2).tolist()),
                          TargetEstimate, timeout=60)
            assert ei.value.reply.code == ErrorCode.bad_request and "evaluation" in ei.value.reply.reason
            node.common.evaluation = True
            img = cli.query(keys.key("map.image", map_id="room", kind="scores"), ImageRequest(map_id="room", kind="scores"),
                            ImageReply, timeout=30)
            assert img.png[:8] == b"\x89PNG\r\n\x1a\n" and img.width > img.height > 20
            with pytest.raises(RemoteError) as ei:  # nothing localized on "other" yet
                cli.query(keys.key("map.image", map_id="other", kind="scores"),
                          ImageRequest(map_id="other", kind="scores"), ImageReply, timeout=30)
            assert ei.value.reply.code == ErrorCode.not_ready
            # mapping finishes; the update makes the node train "other" once, with progress on the bus
            md.set_status("mapping", "done")
            cli.publisher(keys.key("map.updated", map_id="other"), MapUpdated).put(
                MapUpdated(map_id="other", stamp_ns=1, n_gaussians=1, n_keyframes=1))
            assert got.wait(120), [p.message for p in progress]
            assert all(p.stage == "training" and p.service == "localization" for p in progress)
            deadline = time.monotonic() + 30
            while node.core.training_active() and time.monotonic() < deadline:
                time.sleep(0.1)
            assert MapDir.open(maps / "other").meta["status"]["training"]["state"] == "done"
            est3 = cli.query(keys.key("map.localize", map_id="other"),
                             GoalQuery(request_id="g3", map_id="other", image=rgb, category="chair", hfov_deg=HFOV),
                             TargetEstimate, timeout=60)
            assert est3.map_id == "other"
            assert node.core.trainings == 1
    finally:
        node.close()
