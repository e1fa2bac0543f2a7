import time

from services.mapping.live import LiveMapper
from shared.mapdir import MapDir, writer_gone


def test_the_live_map_beats_as_its_writer_and_stops_beating_when_stopped(tmp_path, fast_cfg):
    fast_cfg.heartbeat_s = 0.05
    live = LiveMapper(tmp_path / "m", "m", fast_cfg)
    try:
        live.snapshot()  # (an empty map: the record is what counts here)
        w0 = live.mapdir.stage_status("mapping")["writer"]
        assert w0["heartbeat_s"] == 0.05
        time.sleep(0.4)
        w = live.mapdir.stage_status("mapping")["writer"]
        assert w["heartbeat_ns"] > w0["heartbeat_ns"] and w["started_ns"] == w0["started_ns"]
        # seen from another host, a beating writer is alive
        assert writer_gone({**w, "host": "elsewhere"}) is None
    finally:
        live.stop()
    st = MapDir.open(tmp_path / "m").stage_status("mapping")
    hb = st["writer"]["heartbeat_ns"]
    time.sleep(0.3)
    assert MapDir.open(tmp_path / "m").stage_status("mapping")["writer"]["heartbeat_ns"] == hb  # no beats after stop
    # seen from another host once the beats have stopped for long enough: gone
    assert "no heartbeat" in writer_gone({**st["writer"], "host": "elsewhere"}, now_ns=hb + 31 * 10**9)
