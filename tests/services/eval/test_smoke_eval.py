"""The smoke scale of ``gsm eval iin``: every service as a process, one small home, one episode, the
whole chain (explore -> map -> lift -> train -> localize -> plan -> drive -> stop), then the report."""

import json
import math

import pytest

from services.eval.iin import EvalConfig, run


@pytest.mark.slow
def test_smoke_evaluation_runs_end_to_end_and_its_metrics_are_consistent(tmp_path, monkeypatch):
    monkeypatch.setenv("GSM_LOCALIZATION_TRAIN__TIME_BUDGET_S", "20")
    cfg = EvalConfig(homes=1, episodes_per_home=1, rooms=(2, 2), explore_steps=300, sim_size=(160, 120),
                     nav_max_steps=200, methods=("retrieval", "gt_global"))
    report = run(tmp_path, cfg)
    episodes = [json.loads(l) for l in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert {e["method"] for e in episodes} == {"retrieval", "gt_global"}
    for e in episodes:
        assert e["spl"] <= e["success"] + 1e-9
        if e["success"]:
            assert e["distance_to_goal_m"] <= 1.0 + 1e-6
    ret = next(e for e in episodes if e["method"] == "retrieval")
    assert math.isfinite(ret["loc_position_error_m"]) and ret["localize_ms"] > 0  # it really localized
    for m, s in report["summary"].items():
        assert s["overall"]["spl"]["value"] <= s["overall"]["success"]["value"] + 1e-9
    home = report["homes"][0]
    assert home["n_gaussians"] > 1000 and home["exploration"]["steps"] > 0
    md = (tmp_path / "report.md").read_text()
    assert "| retrieval |" in md and "| gt_global |" in md
    assert (tmp_path / "sr_spl.png").read_bytes()[:4] == b"\x89PNG"
