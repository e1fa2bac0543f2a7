"""The optimisation budget: step counts, a CPU-time safety cap (not wall clock), the live node's
wall-clock catch-up cap, and keyframe writes off the fusion path."""

import threading
import time

import numpy as np
import pytest

from services.mapping.config import MappingConfig, OptimConfig, SeedingConfig
from services.mapping.live import LiveMapper
from services.mapping.mapper import Mapper
from services.mapping.optimize import SubmapModel, prepare_target
from services.mapping.seeding import seed_gaussians
from shared.mapdir import MapDir


def _model(small_frames):
    f = small_frames[0]
    m = SubmapModel(OptimConfig(), SeedingConfig())
    m.add(seed_gaussians(f.rgb, f.depth, f.K, f.world_from_camera, SeedingConfig()).subset(slice(0, 50)))
    m.targets.append(prepare_target(0, f.rgb, f.depth, f.K, f.world_from_camera, 320))
    return m


def _burn_on_a_worker(cpu_s: float) -> None:
    """Spend ``cpu_s`` CPU seconds on another thread (as numba's rasteriser workers do)."""
    def burn():
        t0 = time.thread_time()
        x = 0
        while time.thread_time() - t0 < cpu_s:
            x += 1

    th = threading.Thread(target=burn)
    th.start()
    th.join()


def test_cpu_cap_counts_cpu_time_of_all_threads_not_waiting(small_frames):
    m = _model(small_frames)
    # steps that wait (a busy machine: the process is off the cores) do not use up the CPU cap
    m.step = lambda t: time.sleep(0.02)
    assert m.optimise(8, cpu_budget_s=0.03) == 8 and m.last_capped is None
    # ... but a wall-clock cap cuts them (after two, unless a sleep overran on a loaded machine)
    assert 1 <= m.optimise(8, wall_budget_s=0.03) <= 2 and m.last_capped == "wall"
    # CPU spent on worker threads counts: 20 ms per step, 30 ms cap -> two steps
    m.step = lambda t: _burn_on_a_worker(0.02)
    assert 2 <= m.optimise(8, cpu_budget_s=0.03) <= 3 and m.last_capped == "cpu"
    # a cap always leaves one step
    assert m.optimise(8, cpu_budget_s=1e-9) == 1 and m.optimise(8, wall_budget_s=1e-9) == 1


def test_offline_fusion_gets_exactly_its_steps_and_repeats_exactly(small_frames, fast_cfg):
    def run():
        m = Mapper(fast_cfg)
        steps = []
        for f in small_frames[:8]:
            r = m.add_frame(f)
            if r.keyframe:
                steps.append((r.new_submap, r.steps))
        return m, steps

    m1, s1 = run()
    m2, s2 = run()
    o = fast_cfg.optim
    assert s1 and all(n == (o.iters_new_submap if new else o.iters_per_keyframe) for new, n in s1)
    assert s1 == s2 and m1.capped == {"cpu": 0, "wall": 0}
    g1, g2 = m1.finish(), m2.finish()
    assert m1.total_steps == m2.total_steps
    np.testing.assert_array_equal(g1.means, g2.means)
    np.testing.assert_array_equal(g1.sh_dc, g2.sh_dc)


def test_live_wall_cap_only_while_fusion_lags(tmp_path, small_frames, fast_cfg):
    fast_cfg.optim.live_backlog_keyframes = 3
    live = LiveMapper(tmp_path / "m", "m", fast_cfg)
    try:
        assert live.wall_budget(0) is None and live.wall_budget(2) is None
        assert live.wall_budget(3) == fast_cfg.optim.live_wall_budget_per_keyframe_s
    finally:
        live.stop()
    # under the cap a keyframe still gets one step, and the cut is counted
    m = Mapper(fast_cfg)
    m.wall_budget_s = 1e-9
    res = [m.add_frame(f) for f in small_frames[:4]]
    kf = [r for r in res if r.keyframe]
    assert kf and all(r.steps == 1 for r in kf) and m.capped["wall"] == len(kf)


def test_async_keyframe_writes_are_on_disk_before_a_snapshot(tmp_path, small_frames, fast_cfg):
    md = MapDir.create(tmp_path / "m", map_id="m")
    m = Mapper(fast_cfg, md)
    m.set_async_io(True)
    n = sum(m.add_frame(f).keyframe for f in small_frames[:6])
    m.snapshot()
    assert m.io_pending == 0 and md.keyframe_ids() == list(range(n))
    r = Mapper.restore(md, fast_cfg)
    assert r.num_keyframes == n and len(r.global_map()) == len(m.global_map())
    # a failed write is not lost: it surfaces at the next snapshot
    def fail(*a, **k):
        raise OSError("disk full")

    md.add_keyframe = fail
    for f in small_frames[6:]:
        m.add_frame(f, force_keyframe=True)
    with pytest.raises(OSError, match="disk full"):
        m.snapshot()
    m.set_async_io(False)
