"""The ``iin`` preset of ``gsm eval iin`` (the HM3D v3 camera, counted budgets), scanned-mesh homes
in the run's plan, exploration coverage and the per-home table (no services are started)."""

from __future__ import annotations

import dataclasses
import numpy as np
import pytest

from services.eval.iin import (MESH_SEED0, EvalConfig, ResumeError, check_resume, exploration_coverage, home_plan,
                               make_home)
from services.eval.report import EpisodeResult, cpu_markdown, homes_markdown


def test_the_preset_is_the_v3_camera_with_counted_budgets_the_services_read(monkeypatch):
    from services.lifting.config import LiftingSettings
    from services.localization.config import LocalizationSettings
    from services.mapping.config import MappingConfig
    from services.planning.config import PlanningSettings
    from services.sim.config import SimSettings

    from services.configuration import unknown_variables

    cfg = EvalConfig.iin()
    assert unknown_variables(cfg.service_env()) == []  # every variable is a declared setting
    assert cfg.sim_size == (360, 640) and cfg.sim_hfov == 42.0 and cfg.rooms == (3, 5) and cfg.counted
    for k, v in cfg.service_env().items():
        monkeypatch.setenv(k, v)
    loc, mapping, plan, lift = LocalizationSettings(), MappingConfig(), PlanningSettings(), LiftingSettings()
    assert not lift.live  # only the final map is lifted (no goal is asked during exploration)
    assert SimSettings().idle_rate_hz == 0.5  # a standing robot's frames at a low rate
    assert loc.train.iterations == 600 and loc.train.time_budget_s >= 86400  # steps decide, time only guards
    assert mapping.optim.cpu_budget_per_keyframe_s >= 86400 and mapping.finalize_drain_s >= 86400
    assert mapping.optim.live_backlog_keyframes >= 10**9  # the live wall-clock cap never applies
    assert mapping.queue_size >= 10**6 and mapping.fusion_queue_size >= 10**6  # no frame dropped
    assert mapping.optim.max_opt_width == 180  # the lower internal resolution the docs state
    assert plan.frame_wait_s >= 10 and plan.step_timeout_s >= 10
    assert EvalConfig.fast().service_env().get("GSM_LOCALIZATION_TRAIN__TIME_BUDGET_S") == "60.0"  # fast stays timed


def test_runs_made_before_the_new_fields_resume_and_the_preset_is_a_new_run(tmp_path):
    import json

    old = dataclasses.asdict(EvalConfig())
    for k in ("homes", "sim_hfov", "train_steps", "counted", "map_opt_width", "stage_timeout_s", "mesh_homes"):
        old.pop(k)
    (tmp_path / "run.json").write_text(json.dumps(old))
    check_resume(tmp_path, EvalConfig())  # the same configuration as before
    with pytest.raises(ResumeError, match="counted"):
        check_resume(tmp_path, EvalConfig.iin())


def test_mesh_homes_follow_the_generated_ones_and_get_episodes(tmp_path, shelf):
    from services.sim.scanned import SCAN_CATEGORY

    mesh = shelf("replica-office0/office0_mesh.ply")
    cfg = dataclasses.replace(EvalConfig.iin(homes=2, episodes_per_home=2), mesh_homes=(str(mesh),))
    plan = home_plan(cfg)
    assert [s for s, _ in plan] == [100, 101, MESH_SEED0] and plan[2][1] == 0 and 3 <= plan[0][1] <= 5
    scene, eps = make_home(tmp_path, cfg, MESH_SEED0, 0)
    assert (tmp_path / "scene" / "objects.json").is_file() and (tmp_path / "episodes.json").is_file()
    assert len(eps.episodes) == 2 and {e.object_category for e in eps.episodes} == {SCAN_CATEGORY}
    assert scene.meta["kind"] == "mesh"


def test_coverage_grows_with_the_views_and_stays_a_share_of_the_reachable_floor():
    from services.sim import HomeConfig, generate_home

    scene = generate_home(11, HomeConfig(rooms=3, area_m2=45.0))
    fs = scene.free_space(0.05, 0.17)
    r, c = np.nonzero(fs.largest_component())
    start = np.asarray(fs.grid.cell_to_world(r[len(r) // 2], c[len(c) // 2]), float).reshape(-1)[:2]
    spin = np.array([[start[0], start[1], a, np.radians(-30)] for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)])
    one = exploration_coverage(scene, spin[:1], start, 42.0, (360, 640))
    full = exploration_coverage(scene, spin, start, 42.0, (360, 640))
    assert 0 < one["coverage"] < full["coverage"] <= 1.0
    assert full["reachable_floor_m2"] == one["reachable_floor_m2"] > full["seen_floor_m2"] > 0
    seen = [int(k) for k, v in full["object_views"].items() if v > 0]
    assert seen and all(full["object_views"][str(k)] >= one["object_views"][str(k)] for k in seen)
    assert set(full["object_views"]) == {str(o.id) for o in scene.objects}
    wide = exploration_coverage(scene, spin[:1], start, 90.0, (360, 640))
    assert wide["coverage"] > one["coverage"]  # a narrower camera sees less from the same pose


def test_the_per_home_table_has_a_row_per_home_with_its_coverage():
    def ep(scene, m, s):
        return EpisodeResult(method=m, episode_id="0", scene_id=scene, category="chair", success=s, spl=s / 2,
                             soft_spl=0.5, distance_to_goal_m=0.5, num_steps=5, path_length_m=2.0, geodesic_m=2.0,
                             correct_instance=s)

    homes = [{"scene_id": "home_000100", "kind": "generated", "rooms": 4, "coverage": 0.81, "seen_floor_m2": 30.0,
              "reachable_floor_m2": 37.0, "n_gaussians": 1000, "goal_views": {"0": 3, "1": 0},
              "exploration": {"steps": 812}, "n_keyframes": 90, "frames_received": 830, "frames_dropped": 0},
             {"scene_id": "office0_mesh", "kind": "mesh", "rooms": 0, "coverage": 0.9, "seen_floor_m2": 6.3,
              "reachable_floor_m2": 7.0, "n_gaussians": 500}]
    md = homes_markdown(homes, [ep("home_000100", "gauscoremap", 1.0), ep("office0_mesh", "gauscoremap", 0.0)],
                        ["gauscoremap"])
    rows = [l for l in md.splitlines() if l.startswith("| home_") or l.startswith("| office0")]
    assert len(rows) == 2
    assert "0.81 (30.0 / 37.0)" in rows[0] and "| 1/2 |" in rows[0] and "| 812 | 90 (830, 0) | 1000 |" in rows[0] and "1.00 / 0.50 / 1.00 (n=1)" in rows[0]
    assert "| mesh |" in rows[1] and "0.00 / 0.00 / 0.00 (n=1)" in rows[1]


def test_a_scan_without_goal_objects_is_a_failed_home_and_the_run_goes_on(tmp_path, box_room_ply):
    from services.eval.iin import run

    cfg = dataclasses.replace(EvalConfig.iin(homes=0, episodes_per_home=1), mesh_homes=(str(box_room_ply),))
    rep = run(tmp_path / "out", cfg, log=lambda m: None)
    assert [f["seed"] for f in rep["failed_homes"]] == [MESH_SEED0] and "no object" in rep["failed_homes"][0]["error"]


def test_the_cpu_table_sums_each_home_by_stage_and_by_process():
    homes = [{"scene_id": "home_000101", "cpu_s": {"explore": {"sim": 30.0, "mapping": 200.0, "eval": 5.0},
                                                   "map_lift_train": {"mapping": 60.0, "lifting": 90.0}}},
             {"scene_id": "home_000102"}]  # recorded before the CPU seconds: left out
    md = cpu_markdown(homes)
    rows = [l for l in md.splitlines() if l.startswith("| home_")]
    assert rows == ["| home_000101 | 235 | 150 | 30 | 260 | 90 | 0 | 0 | 0 | 5 | 385 |"]
    assert cpu_markdown([{"scene_id": "x"}]) == ""
