"""The lifting worker and its node on a loopback Zenoh peer pair."""

import threading
import time

import numpy as np
import pytest

from services.lifting.config import LiftingSettings
from services.lifting.errors import FieldNotFoundError
from services.lifting.worker import LiftingWorker

CFG = LiftingSettings(render_long_side=32, min_weight=0.02)


def test_worker_lifts_scores_and_coalesces(tmp_path, oracle, map_kit):
    md, g, label = map_kit.make_map(tmp_path / "maps" / "home1", n_keyframes=2)
    seen = []
    w = LiftingWorker(tmp_path / "maps", encoder=oracle, settings=CFG, progress=lambda m, f, s: seen.append((m, f)))
    with pytest.raises(FieldNotFoundError):
        w.score("home1", "chair")
    rep = w.map_updated("home1")
    assert rep.keyframes_lifted == 2 and seen[-1] == ("home1", 1.0)
    s, enc = w.score("home1", "chair")
    assert s.shape == (len(g),) and "oracle" in enc
    ids = g.ids[[0, 5]]
    s2, _ = w.score("home1", "chair", ids)
    assert np.allclose(s2, s[[0, 5]])
    # a concurrent update while lifting: coalesced into one more pass by the running thread
    lock = w.map_lock("home1")
    lock.acquire()
    assert w.map_updated("home1") is None and w.lift_pending("home1")
    lock.release()
    with pytest.raises(Exception):
        w.map_path("../etc")


def test_node_answers_score_and_lifts_on_update(tmp_path, oracle, map_kit, port):
    import zenoh

    from services.lifting.node import LiftingNode
    from shared import keys
    from shared.messages import ErrorCode, MapUpdated, Progress, ScoreReply, ScoreRequest
    from shared.runtime import RemoteError, Service
    from shared.settings import CommonSettings

    ep = f"tcp/127.0.0.1:{port}"
    node = LiftingNode(LiftingSettings(render_long_side=32, min_weight=0.02),
                       CommonSettings(zenoh_listen=[ep], maps_dir=tmp_path / "maps"), encoder=oracle)
    node.start()
    node.catch_up.join(30)  # a map made after the start-up catch-up waits for its map.updated event
    md, g, _ = map_kit.make_map(tmp_path / "maps" / "home2", n_keyframes=2)
    try:
        with Service("client", CommonSettings(zenoh_connect=[ep])) as cli:
            deadline = time.monotonic() + 10
            while not cli.alive("lifting") and time.monotonic() < deadline:
                time.sleep(0.1)
            key = keys.key("map.score", map_id="home2")
            with pytest.raises(RemoteError) as ei:
                cli.query(key, ScoreRequest(map_id="home2", query="chair"), ScoreReply, timeout=10)
            assert ei.value.reply.code == ErrorCode.not_ready
            progress = []
            done = threading.Event()

            def on_prog(p: Progress) -> None:
                progress.append(p)
                if p.fraction >= 1.0:
                    done.set()

            cli.subscribe(keys.key("map.progress", map_id="home2"), Progress, on_prog)
            time.sleep(0.5)
            pub = cli.publisher(keys.key("map.updated", map_id="home2"), MapUpdated)
            pub.put(MapUpdated(map_id="home2", stamp_ns=1, n_gaussians=len(g), n_keyframes=2, new_keyframes=[0, 1]))
            assert done.wait(60), "no final progress message"
            assert all(p.service == "lifting" and p.stage == "lifting" for p in progress)
            reply = cli.query(key, ScoreRequest(map_id="home2", query="couch"), ScoreReply, timeout=10)
            assert reply.scores.shape == (len(g),) and reply.scores.dtype == np.float32
            with pytest.raises(RemoteError) as ei:
                cli.query(key, ScoreRequest(map_id="home2", query="giraffe"), ScoreReply, timeout=10)
            assert ei.value.reply.code == ErrorCode.unknown_category
            with pytest.raises(RemoteError) as ei:
                cli.query(key, ScoreRequest(map_id="home2", query="chair", gaussian_ids=np.array([-5])),
                          ScoreReply, timeout=10)
            assert ei.value.reply.code == ErrorCode.bad_request
    finally:
        node.service.shutdown()


def test_node_catches_up_on_maps_left_unlifted_or_stale_while_it_was_down(tmp_path, oracle, map_kit, port):
    from services.lifting.node import LiftingNode
    from shared.mapdir import MapDir
    from shared.settings import CommonSettings

    md, g, _ = map_kit.make_map(tmp_path / "maps" / "never", n_keyframes=2)
    md2, g2, _ = map_kit.make_map(tmp_path / "maps" / "stale", n_keyframes=2)
    (tmp_path / "maps" / "not-a-map").mkdir()
    w = LiftingWorker(tmp_path / "maps", encoder=oracle, settings=CFG)
    w.map_updated("stale")
    assert w.maps_needing_lift() == ["never"]
    md2.save_gaussians(g2)  # the map changed after its lift: the field is stale
    assert MapDir.open(md2.path).status("lifting") == "stale"
    assert w.maps_needing_lift() == ["never", "stale"]

    node = LiftingNode(LiftingSettings(render_long_side=32, min_weight=0.02),
                       CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{port}"], maps_dir=tmp_path / "maps"),
                       encoder=oracle)
    node.start()
    try:
        deadline = time.monotonic() + 60
        while node.worker.maps_needing_lift() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert node.worker.maps_needing_lift() == []
        assert {MapDir.open(tmp_path / "maps" / m).status("lifting") for m in ("never", "stale")} == {"done"}
    finally:
        node.service.shutdown()


def _node_and_client(tmp_path, oracle, port, settings):
    from services.lifting.node import LiftingNode
    from shared.runtime import Service
    from shared.settings import CommonSettings

    ep = f"tcp/127.0.0.1:{port}"
    node = LiftingNode(settings, CommonSettings(zenoh_listen=[ep], maps_dir=tmp_path / "maps"), encoder=oracle)
    node.start()
    node.catch_up.join(30)
    cli = Service("client", CommonSettings(zenoh_connect=[ep])).open()
    deadline = time.monotonic() + 10
    while not cli.alive("lifting") and time.monotonic() < deadline:
        time.sleep(0.1)
    return node, cli


def _updates(cli, map_id, g, n):
    from shared import keys
    from shared.messages import MapUpdated

    pub = cli.publisher(keys.key("map.updated", map_id=map_id), MapUpdated)
    for i in range(n):
        pub.put(MapUpdated(map_id=map_id, stamp_ns=i + 1, n_gaussians=len(g), n_keyframes=2))


def test_node_lifts_a_live_map_once_per_interval_and_the_final_map_at_once(tmp_path, oracle, map_kit, port):
    from shared.mapdir import MapDir
    from tests.conftest import wait_until

    node, cli = _node_and_client(tmp_path, oracle, port, CFG.model_copy(update={"live_interval_s": 3600.0}))
    md, g, _ = map_kit.make_map(tmp_path / "maps" / "live", n_keyframes=2)
    try:
        _updates(cli, "live", g, 6)  # snapshots of a map still being mapped, faster than a lift
        assert wait_until(lambda: node.worker.lifts == 1 and node.schedule.pending() == {"live": False}, timeout_s=30)
        time.sleep(1.0)
        assert node.worker.lifts == 1  # the rest coalesced into one lift that waits for the interval
        assert node.service.counters.get("sub.updated.dropped") == 0
        md.set_status("mapping", "done")
        _updates(cli, "live", g, 1)  # the final snapshot: lifted now, in full
        assert wait_until(lambda: node.worker.lifts == 2 and not node.schedule.pending(), timeout_s=30)
        assert node.worker.last_reports["live"].full_lift
        assert MapDir.open(md.path).status("lifting") == "done"
    finally:
        cli.shutdown()
        node.service.shutdown()


def test_node_with_live_lifting_off_encodes_a_live_map_ahead_and_lifts_it_when_final(tmp_path, oracle, map_kit, port):
    from tests.conftest import wait_until

    node, cli = _node_and_client(tmp_path, oracle, port, CFG.model_copy(update={"live": False}))
    md, g, _ = map_kit.make_map(tmp_path / "maps" / "live", n_keyframes=2)
    try:
        _updates(cli, "live", g, 3)
        assert wait_until(lambda: node.worker.feature_cache.nbytes > 0 and not node.schedule.pending(), timeout_s=30)
        cached = node.worker.feature_cache.nbytes
        with pytest.raises(FieldNotFoundError):
            node.worker.field("live")  # a live map is not lifted
        assert node.worker.lifts == 0
        md.set_status("mapping", "done")
        _updates(cli, "live", g, 1)
        assert wait_until(lambda: node.worker.lifts == 1, timeout_s=30)
        rep = node.worker.last_reports["live"]
        assert rep.keyframes_lifted == 2 and cached > 0
        assert node.worker.feature_cache.nbytes == 0  # the final lift took the features and forgot the map
    finally:
        cli.shutdown()
        node.service.shutdown()
