import json
import math

import numpy as np
import pytest

from services.eval.report import EpisodeResult, bootstrap_ci, summarize, write_report


def ep(method, i, success, spl, cat="chair", err=0.2):
    return EpisodeResult(method=method, episode_id=str(i), scene_id="s", category=cat, success=success, spl=spl,
                         soft_spl=spl, distance_to_goal_m=0.5 if success else 3.0, num_steps=100, path_length_m=5,
                         geodesic_m=4, loc_position_error_m=err, loc_rotation_error_deg=5.0, correct_instance=success,
                         localize_ms=800.0, timings_ms={"localize": 800.0})


def test_bootstrap_ci_brackets_the_mean():
    v = np.random.default_rng(1).normal(3.0, 1.0, 200)
    est, lo, hi = bootstrap_ci(v)
    assert lo < est < hi and abs(est - 3.0) < 0.2 and hi - lo < 0.5
    assert math.isnan(bootstrap_ci([math.nan])[0])
    assert bootstrap_ci([2.0]) == (2.0, 2.0, 2.0)


def test_summary_by_method_and_category():
    rs = [ep("a", i, 1.0, 0.8, "chair" if i % 2 else "bed") for i in range(10)] + [ep("b", i, 0.0, 0.0) for i in range(5)]
    s = summarize(rs)
    assert s["a"]["overall"]["success"]["value"] == 1.0 and s["a"]["overall"]["spl"]["value"] == pytest.approx(0.8)
    assert set(s["a"]["per_category"]) == {"bed", "chair"} and s["b"]["n"] == 5
    assert s["a"]["overall"]["localize_ms"]["value"] == 800.0


def test_inconsistent_episodes_rejected():
    with pytest.raises(ValueError, match="SPL"):
        summarize([ep("a", 0, 0.0, 0.5)])
    with pytest.raises(ValueError, match="success"):
        summarize([ep("a", 0, 0.5, 0.1)])


def test_report_files(tmp_path):
    rs = [ep("ours", i, float(i % 3 != 0), 0.6 * float(i % 3 != 0)) for i in range(9)] + [ep("peer", i, 0.0, 0.0) for i in range(9)]
    write_report(rs, tmp_path, order=["ours", "peer"])
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["summary"]["ours"]["overall"]["success"]["value"] == pytest.approx(6 / 9)
    md = (tmp_path / "report.md").read_text()
    assert md.index("| ours |") < md.index("| peer |")
    for png in ("sr_spl.png", "errors.png"):
        assert (tmp_path / png).read_bytes()[:4] == b"\x89PNG"
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 18


def test_real_recordings_table_beside_the_simulator_results(tmp_path):
    """What ``run_real_bench`` returns per recording, rendered next to the episode tables."""
    rs = [ep("gauscoremap", i, 1.0, 0.7) for i in range(3)]
    real = [
        {"dataset": "7scenes-redkitchen", "frames": 500, "held_out": 50,
         "methods": {"gauscoremap": {"position_error_m_median": 0.412, "rotation_error_deg_median": 12.34,
                                     "localize_ms_median": 950.0, "n": 50},
                     "retrieval": {"position_error_m_median": 1.5, "rotation_error_deg_median": float("nan"),
                                   "localize_ms_median": 20.0, "n": 50}}},
        {"dataset": "broken", "error": "DatasetError: no frames"},
    ]
    rep = write_report(rs, tmp_path, order=["gauscoremap", "retrieval"], real=real)
    md = (tmp_path / "report.md").read_text()
    sim_at = md.index("| gauscoremap | 1.000")
    real_at = md.index("### Goal-image localization on real RGB-D recordings")
    assert sim_at < real_at
    rows = md[real_at:].splitlines()
    assert "| 7scenes-redkitchen | 500 | gauscoremap | 0.41 | 12.3 | 950 | 50 |" in rows
    assert "| 7scenes-redkitchen | 500 | retrieval | 1.50 | - | 20 | 50 |" in rows  # NaN shows as '-'
    assert any(r.startswith("- broken: not evaluated (DatasetError") for r in rows)
    back = json.loads((tmp_path / "report.json").read_text())
    assert back["real"][0]["methods"]["gauscoremap"]["n"] == 50 and back["real"][1]["error"].startswith("Dataset")
    assert rep["real"][1] == back["real"][1]


def test_cost_table_and_an_empty_run(tmp_path):
    from services.eval.report import cost_markdown

    md = cost_markdown({"homes": 2, "explore_s": 60.0, "map_lift_train_s": 200.0, "episodes_s": 300.0,
                        "per_method_episode_s": 7.5, "total_s": 580.0, "sum_total_s": 1160.0})
    assert "| 2 | 60 | 200 | 300 | 7.5 | 580 | 19.3 |" in md
    assert cost_markdown({"homes": 0}) == ""
    write_report([], tmp_path)
    assert "No episodes" in (tmp_path / "report.md").read_text()


def test_targets_say_which_are_met_and_by_how_much(tmp_path):
    from services.eval.report import targets

    rs = ([ep("gauscoremap", i, float(i < 7), 0.5 if i < 7 else 0.0) for i in range(10)]
          + [ep("gaussnav", i, float(i < 8), 0.6 if i < 8 else 0.0) for i in range(10)]
          + [ep("no_local", i, float(i < 3), 0.3 if i < 3 else 0.0) for i in range(10)])
    rows = {r["target"]: r for r in targets(summarize(rs))}
    sr = rows["gauscoremap SR >= 0.80"]
    assert not sr["met"] and sr["short_by"] == "0.100" and sr["measured"] == "0.700"
    assert not rows["gauscoremap SPL >= 0.60"]["met"]
    assert not rows["gauscoremap SR > gaussnav SR"]["met"]
    assert rows["no_local SR < gauscoremap SR (the removed part costs success)"]["met"]
    assert not any("no_global" in t for t in rows)  # only the methods that ran
    md = (tmp_path / "report.md")
    write_report(rs, tmp_path)
    text = md.read_text()
    assert "### Targets" in text and "| gauscoremap SR >= 0.80 | 0.700 | **no** | 0.100 |" in text
    assert json.loads((tmp_path / "report.json").read_text())["targets"][0]["met"] is False
