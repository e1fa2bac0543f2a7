"""The mapping node on loopback Zenoh: stream in, queries out, SIGTERM and restart."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from services.mapping.config import MappingConfig
from shared.mapdir import MapDir
from tests.conftest import wait_until


def _cfg(tmp_path):
    cfg = MappingConfig()
    cfg.optim.iters_new_submap = 4
    cfg.optim.iters_per_keyframe = 2
    cfg.optim.final_iters_per_keyframe = 0
    cfg.snapshot_every_keyframes = 2
    return cfg


def _msg(f, robot="robot0"):
    from shared.messages import CameraIntrinsics, Pose, RgbdFrame

    h, w = f.depth.shape
    return RgbdFrame(stamp_ns=f.stamp_ns, seq=max(f.seq, 0), robot_id=robot, rgb=f.rgb, depth=f.depth,
                     world_from_camera=Pose.from_matrix(f.world_from_camera), intrinsics=CameraIntrinsics.from_K(f.K, w, h))


def _lag_handler(node, delay_s: float = 0.3) -> None:
    """Make the node's frame handler lag the stream, so that frames queue up behind it."""
    real_submit = node.live.submit

    def slow_submit(f):
        time.sleep(delay_s)
        return real_submit(f)

    node.live.submit = slow_submit


def _wait_frozen(cli, timeout: float = 120.0) -> bool:
    """Whether the map "home" reports mapping ready (frozen) within ``timeout`` s."""
    from shared import keys
    from shared.messages import MapInfo, MapRequest, MapStage

    return wait_until(lambda: cli.query(keys.key("map.info", map_id="home"), MapRequest(map_id="home"), MapInfo,
                                   timeout=10).status.mapping == MapStage.ready, timeout)


def test_node_streams_answers_and_restarts_with_the_same_gaussians(tmp_path, small_frames, port):
    from services.mapping.node import MappingNode
    from shared import keys
    from shared.messages import (ErrorCode, GaussianSet, MapInfo, MapRequest, MapUpdated, Pose, RenderReply,
                                 RenderRequest, CameraIntrinsics)
    from shared.runtime import RemoteError, Service
    from shared.settings import CommonSettings

    ep = f"tcp/127.0.0.1:{port}"
    cfg = _cfg(tmp_path)
    common = CommonSettings(zenoh_listen=[ep], map_id="home", shutdown_grace_s=6.0, maps_dir=tmp_path / "maps")
    node = MappingNode(cfg, common).start()
    try:
        with Service("client", CommonSettings(zenoh_connect=[ep])) as cli:
            assert wait_until(lambda: cli.alive("mapping"), 10)
            updates = []
            cli.subscribe(keys.key("map.updated", map_id="home"), MapUpdated, updates.append)
            time.sleep(0.3)
            pub = cli.publisher(keys.key("robot.rgbd", robot_id="robot0"), RgbdFrame_cls())
            for f in small_frames[:6]:
                pub.put(_msg(f))
            pub.put(_msg(small_frames[2]))  # out of order: rejected and counted
            assert wait_until(lambda: node.live.stats()["keyframes"] >= 3 and node.live.stats()["fusion_queue"] == 0
                         and not node.live.stats()["fusing"], 60)
            assert wait_until(lambda: len(updates) >= 1, 30)
            info = cli.query(keys.key("map.info", map_id="home"), MapRequest(map_id="home"), MapInfo, timeout=10)
            assert info.n_gaussians > 500 and info.n_keyframes >= 3 and info.frames_received == 7
            assert info.frames_rejected == 1 and info.bounds_min is not None
            with pytest.raises(RemoteError) as ei:
                cli.query(keys.key("map.info", map_id="home"), MapRequest(map_id="other"), MapInfo, timeout=10)
            assert ei.value.reply.code == ErrorCode.not_found
            f = small_frames[1]
            rr = cli.query(keys.key("map.render", map_id="home"),
                           RenderRequest(map_id="home", world_from_camera=Pose.from_matrix(f.world_from_camera),
                                         intrinsics=CameraIntrinsics.from_K(f.K, 64, 48)), RenderReply, timeout=20)
            assert rr.rgb.shape == (48, 64, 3) and rr.alpha.mean() > 0.8
            assert np.mean(np.abs(rr.rgb.astype(float) - f.rgb)) < 40
            v = (f.depth > 0) & (rr.alpha > 0.5)
            assert np.median(np.abs(rr.depth - f.depth)[v]) < 0.1
            gs = cli.query(keys.key("map.gaussians", map_id="home"), MapRequest(map_id="home"), GaussianSet, timeout=20)
            assert len(gs.means) == info.n_gaussians
            box = cli.query(keys.key("map.gaussians", map_id="home"),
                            MapRequest(map_id="home", bounds_min=[0, -3, -1], bounds_max=[3, 3, 3], max_gaussians=100),
                            GaussianSet, timeout=20)
            assert 0 < len(box.means) <= 100 and np.all(box.means[:, 0] >= 0)
    finally:
        node.service.shutdown()
    # the stop hook wrote a snapshot: the PLY on disk is the served map
    md = MapDir.open(tmp_path / "maps" / "home")
    g_disk = md.load_gaussians()
    assert len(g_disk) == len(gs.means)
    np.testing.assert_array_equal(g_disk.means, gs.means)
    # a new process resumes with the same Gaussians
    node2 = MappingNode(cfg, CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{port}"], map_id="home",
                                                      maps_dir=tmp_path / "maps")).start()
    try:
        assert node2.live.view.allclose(g_disk) and np.array_equal(node2.live.view.ids, g_disk.ids)
        assert node2.live.stats()["keyframes"] == info.n_keyframes
        assert node2.live.stats()["rejected"]["total"] == 1
    finally:
        node2.service.shutdown()


def RgbdFrame_cls():
    from shared.messages import RgbdFrame

    return RgbdFrame


def test_sigterm_in_a_subprocess_then_restart(tmp_path, small_frames, port):
    """A real process: frames in, SIGTERM, exit 0, restart from the snapshot with the same Gaussians."""
    from shared import keys
    from shared.messages import GaussianSet, MapInfo, MapRequest
    from shared.runtime import Service
    from shared.settings import CommonSettings

    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "GSM_ZENOH_LISTEN": ep, "GSM_MAP_ID": "home", "GSM_DATA_DIR": str(tmp_path),
           "GSM_MAPPING_OPTIM__ITERS_NEW_SUBMAP": "3", "GSM_MAPPING_OPTIM__ITERS_PER_KEYFRAME": "1",
           "GSM_MAPPING_OPTIM__FINAL_ITERS_PER_KEYFRAME": "0", "GSM_LOG_LEVEL": "WARNING", "PYTHONUNBUFFERED": "1"}
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

    def start():
        return subprocess.Popen([sys.executable, "-m", "services.cli", "node", "mapping"], cwd=repo, env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    p = start()
    try:
        with Service("client", CommonSettings(zenoh_connect=[ep])) as cli:
            assert wait_until(lambda: cli.alive("mapping"), 60), p.stderr.read().decode() if p.poll() is not None else ""
            time.sleep(0.3)
            pub = cli.publisher(keys.key("robot.rgbd", robot_id="robot0"), RgbdFrame_cls())
            for f in small_frames[:4]:
                pub.put(_msg(f))
            q = lambda: cli.query(keys.key("map.info", map_id="home"), MapRequest(map_id="home"), MapInfo, timeout=10)
            # all four received, fused and drained (the status message counts the queued keyframes; a
            # keyframe being fused is no longer queued, so also wait for the count to stay put)
            seen = []

            def settled():
                i = q()
                seen.append(i.n_gaussians)
                return (i.frames_received >= 4 and i.n_keyframes >= 2 and " 0 keyframes queued" in i.status.message
                        and len(seen) >= 4 and len(set(seen[-4:])) == 1)

            assert wait_until(settled, 90)
            gs = cli.query(keys.key("map.gaussians", map_id="home"), MapRequest(map_id="home"), GaussianSet, timeout=20)
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=30) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    md = MapDir.open(tmp_path / "maps" / "home")
    g_disk = md.load_gaussians()
    np.testing.assert_array_equal(g_disk.means, gs.means)
    # a live map, not final: stored as running, and read as interrupted once its writer has exited
    assert json.loads((md.path / "meta.json").read_text())["status"]["mapping"]["state"] == "running"
    assert md.meta["status"]["mapping"]["state"] == "interrupted" and f"pid {p.pid}" in md.meta["status"]["mapping"]["reason"]
    p2 = start()
    try:
        with Service("client2", CommonSettings(zenoh_connect=[ep])) as cli:
            assert wait_until(lambda: cli.alive("mapping"), 60)
            gs2 = cli.query(keys.key("map.gaussians", map_id="home"), MapRequest(map_id="home"), GaussianSet, timeout=20)
            np.testing.assert_array_equal(gs2.means, gs.means)
            np.testing.assert_array_equal(gs2.ids, gs.ids)
            np.testing.assert_array_equal(gs2.sh_dc, gs.sh_dc)
    finally:
        p2.send_signal(signal.SIGTERM)
        try:
            p2.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p2.kill()
            p2.wait()


def test_finalize_closes_freezes_and_survives_restart(tmp_path, small_frames, port):
    from services.mapping.node import MappingNode
    from shared import keys
    from shared.messages import ErrorCode, MapInfo, MapRequest, MapStage, RgbdFrame
    from shared.runtime import RemoteError, Service
    from shared.settings import CommonSettings

    ep = f"tcp/127.0.0.1:{port}"
    cfg = _cfg(tmp_path)
    node = MappingNode(cfg, CommonSettings(zenoh_listen=[ep], map_id="home", maps_dir=tmp_path / "maps")).start()
    try:
        with Service("client", CommonSettings(zenoh_connect=[ep])) as cli:
            assert wait_until(lambda: cli.alive("mapping"), 10)
            fin = keys.key("map.finalize", map_id="home")
            with pytest.raises(RemoteError) as ei:  # nothing to finalize yet
                cli.query(fin, MapRequest(map_id="home"), MapInfo, timeout=10)
            assert ei.value.reply.code == ErrorCode.not_ready
            pub = cli.publisher(keys.key("robot.rgbd", robot_id="robot0"), RgbdFrame)
            time.sleep(0.3)
            for f in small_frames[:4]:
                pub.put(_msg(f))
            assert wait_until(lambda: node.live.stats()["keyframes"] >= 2, 60)
            info = cli.query(keys.key("map.info", map_id="home"), MapRequest(map_id="home"), MapInfo, timeout=10)
            assert info.status.mapping == MapStage.running
            info = cli.query(fin, MapRequest(map_id="home"), MapInfo, timeout=30)
            assert info.status.mapping in (MapStage.running, MapStage.ready)  # answered at once
            assert _wait_frozen(cli)
            assert MapDir.open(tmp_path / "maps" / "home").status("mapping") == "done"
            n_kf = node.live.stats()["keyframes"]
            for f in small_frames[4:6]:  # frozen: counted, not fused
                pub.put(_msg(f))
            assert wait_until(lambda: node.service.counters.get("frames.not_fused") >= 2, 30)
            assert node.live.stats()["keyframes"] == n_kf
            assert cli.query(fin, MapRequest(map_id="home"), MapInfo, timeout=30).status.mapping == MapStage.ready
    finally:
        node.service.shutdown()
    from services.mapping.live import LiveMapper

    version = MapDir.open(tmp_path / "maps" / "home").version
    for _ in range(2):  # restarts of a finalized map leave it as it is (lifting and training stay valid)
        live = LiveMapper(tmp_path / "maps" / "home", "home", cfg)
        try:
            assert live.finalized
        finally:
            live.stop()
        assert MapDir.open(tmp_path / "maps" / "home").version == version


def test_finalize_keeps_the_frames_received_before_it(tmp_path, small_frames, port):
    """Frames still waiting in the subscription's queue when finalize arrives are fused (a busy mapper,
    e.g. compiling its kernels on a fresh machine, had lost the end of the exploration)."""
    from services.mapping.mapper import Mapper
    from services.mapping.node import MappingNode
    from shared import keys
    from shared.messages import MapInfo, MapRequest, RgbdFrame
    from shared.runtime import Service
    from shared.settings import CommonSettings

    frames = small_frames[:6]
    offline = Mapper(_cfg(tmp_path))
    expected = sum(offline.select(f)[1] is not None for f in frames)
    ep = f"tcp/127.0.0.1:{port}"
    node = MappingNode(_cfg(tmp_path),
                       CommonSettings(zenoh_listen=[ep], map_id="home", maps_dir=tmp_path / "maps")).start()
    _lag_handler(node)
    try:
        with Service("client", CommonSettings(zenoh_connect=[ep])) as cli:
            assert wait_until(lambda: cli.alive("mapping"), 10)
            pub = cli.publisher(keys.key("robot.rgbd", robot_id="robot0"), RgbdFrame)
            time.sleep(0.3)
            for f in frames:
                pub.put(_msg(f))
            assert wait_until(lambda: node.service.counters.get("sub.rgbd.received") == len(frames), 10)
            assert node.service.counters.get("frames.accepted") < len(frames)  # still queued
            cli.query(keys.key("map.finalize", map_id="home"), MapRequest(map_id="home"), MapInfo, timeout=10)
            assert _wait_frozen(cli)
            assert node.service.counters.get("frames.not_fused") == 0
            assert node.live.stats()["keyframes"] == expected
    finally:
        node.service.shutdown()


def test_finalize_does_not_wait_forever_for_a_malformed_sample(tmp_path, small_frames, port):
    """A malformed sample queued before finalize never reaches the frame handler: the map still freezes,
    after ``finalize_drain_s``, with the good frames fused."""
    from services.mapping.node import MappingNode
    from shared import keys
    from shared.messages import MapInfo, MapRequest, RgbdFrame
    from shared.runtime import Service
    from shared.settings import CommonSettings

    ep = f"tcp/127.0.0.1:{port}"
    cfg = _cfg(tmp_path)
    cfg.finalize_drain_s = 2.0
    node = MappingNode(cfg, CommonSettings(zenoh_listen=[ep], map_id="home", maps_dir=tmp_path / "maps")).start()
    _lag_handler(node)  # the malformed sample is still queued at finalize
    try:
        with Service("client", CommonSettings(zenoh_connect=[ep])) as cli:
            assert wait_until(lambda: cli.alive("mapping"), 10)
            key = keys.key("robot.rgbd", robot_id="robot0")
            pub = cli.publisher(key, RgbdFrame)
            time.sleep(0.3)
            for f in small_frames[:3]:
                pub.put(_msg(f))
            cli.session.put(key, b"not a frame")
            assert wait_until(lambda: node.service.counters.get("sub.rgbd.received") == 4, 10)
            cli.query(keys.key("map.finalize", map_id="home"), MapRequest(map_id="home"), MapInfo, timeout=10)
            assert _wait_frozen(cli)
            assert node.service.counters.get("sub.rgbd.malformed") == 1
            assert node.live.stats()["keyframes"] >= 1 and node.service.counters.get("frames.not_fused") == 0
    finally:
        node.service.shutdown()
