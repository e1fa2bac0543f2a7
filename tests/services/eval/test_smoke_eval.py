"""The smoke scale of ``gsm eval iin``: every service as a process, one small home, one episode, the
whole chain (explore -> map -> lift -> localize -> plan -> drive -> stop), then the report, and a
rerun into the same folder that skips the finished home."""

import json
import math

import pytest

from services.eval.iin import EvalConfig, run


@pytest.mark.slow
@pytest.mark.timeout(900)  # a guard against hangs: the whole chain with two lifts of the map (past 5 min in a fresh clone, numba cold; 171 s warm)
def test_smoke_evaluation_runs_end_to_end_and_its_metrics_are_consistent(tmp_path, monkeypatch):
    monkeypatch.setenv("GSM_LOCALIZATION_TRAIN__TIME_BUDGET_S", "20")
    cfg = EvalConfig(homes=1, episodes_per_home=1, rooms=(2, 2), explore_steps=150, sim_size=(160, 120),
                     nav_max_steps=200, methods=("retrieval", "gt_global"))
    report = run(tmp_path, cfg)
    episodes = [json.loads(l) for l in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert {e["method"] for e in episodes} == {"retrieval", "gt_global"}
    for e in episodes:
        assert 0.0 <= e["spl"] <= e["success"] + 1e-9 and e["success"] in (0.0, 1.0)
        assert 0.0 <= e["soft_spl"] <= 1.0 + 1e-9
        if e["success"]:
            assert e["distance_to_goal_m"] <= 1.0 + 1e-6
    ret = next(e for e in episodes if e["method"] == "retrieval")
    assert math.isfinite(ret["loc_position_error_m"]) and ret["localize_ms"] > 0  # it really localized
    gt = next(e for e in episodes if e["method"] == "gt_global")
    # driving to the true object: the robot moves and ends nearer the goal than it started
    assert gt["num_steps"] > 0 and gt["path_length_m"] > 0.5
    assert gt["distance_to_goal_m"] < gt["geodesic_m"]
    for m, s in report["summary"].items():
        assert s["overall"]["spl"]["value"] <= s["overall"]["success"]["value"] + 1e-9
    home = report["homes"][0]
    assert home["n_gaussians"] > 1000 and home["exploration"]["steps"] > 0
    assert home["explore_s"] > 0 and home["map_lift_train_s"] > 0 and report["cost"]["homes"] == 1
    # the exploration's coverage from its recorded poses, and how often it saw the goal
    assert 0.0 < home["coverage"] <= 1.0 and home["poses"] >= home["exploration"]["steps"] > 0
    assert (tmp_path / "home100" / "exploration_poses.npy").is_file() and set(home["goal_views"]) == {"0"}
    md = (tmp_path / "report.md").read_text()
    assert "| retrieval |" in md and "| gt_global |" in md and "### Cost" in md and "### Per home" in md
    assert (tmp_path / "sr_spl.png").read_bytes()[:4] == b"\x89PNG"
    # resumable: the same folder again skips the finished home (no services start) and keeps its results
    marker = tmp_path / f"home{cfg.first_seed}" / "kept"
    marker.write_text("a redone home would start from an empty folder")
    again = run(tmp_path, cfg, log=lambda m: None)
    assert marker.is_file()
    assert again["summary"]["gt_global"]["n"] == 1 and again["homes"] == report["homes"]
