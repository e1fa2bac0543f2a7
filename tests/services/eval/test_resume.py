"""Resumability of ``gsm eval iin``: finished homes are read back from ``progress/``, a changed
configuration is refused, the report is rebuilt from what is on disk (no services are started)."""

import dataclasses
import json

import pytest

from services.eval.iin import (DONE_EPISODES, DONE_HOMES, EvalConfig, ResumeError, append_lines, check_resume,
                               real_methods, run, write_final_report)
from services.eval.report import EpisodeResult


def _ep(scene, i, method, success):
    return dataclasses.asdict(EpisodeResult(method=method, episode_id=str(i), scene_id=scene, category="chair",
                                            success=success, spl=0.5 * success, soft_spl=0.5, distance_to_goal_m=0.4,
                                            num_steps=10, path_length_m=3.0, geodesic_m=2.5))


def _cfg(**kw):
    return EvalConfig(homes=2, episodes_per_home=2, methods=("retrieval", "gt_global"), **kw)


def _finished_run(out, cfg):
    check_resume(out, cfg)
    for seed, scene in ((100, "home_000100"), (101, "home_000101")):
        append_lines(out / DONE_EPISODES, [_ep(scene, i, m, float(i == 0)) for i in range(2) for m in cfg.methods])
        append_lines(out / DONE_HOMES, [{"seed": seed, "scene_id": scene, "rooms": 3, "explore_s": 60.0,
                                          "map_lift_train_s": 100.0, "episodes_s": 40.0,
                                          "per_method_episode_s": 10.0, "total_s": 210.0}])


def test_a_rerun_skips_finished_homes_and_rebuilds_the_report(tmp_path):
    cfg = _cfg()
    _finished_run(tmp_path, cfg)
    rep = run(tmp_path, cfg, log=lambda m: None)  # every home is done: nothing is started
    assert rep["summary"]["gt_global"]["n"] == 4 and rep["summary"]["retrieval"]["overall"]["success"]["value"] == 0.5
    assert rep["cost"]["homes"] == 2 and rep["cost"]["sum_total_s"] == 420.0
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 8 and {json.loads(l)["scene_id"] for l in lines} == {"home_000100", "home_000101"}
    md = (tmp_path / "report.md").read_text()
    assert "| gt_global |" in md and "### Cost" in md


def test_episodes_of_an_unfinished_home_and_a_cut_line_are_ignored(tmp_path):
    cfg = _cfg()
    _finished_run(tmp_path, cfg)
    append_lines(tmp_path / DONE_EPISODES, [_ep("home_000102", 0, "gt_global", 1.0)])  # home 102 never finished
    with open(tmp_path / DONE_EPISODES, "a") as f:
        f.write('{"method": "gt_glo')  # a crash in the middle of a line
    rep = write_final_report(tmp_path, cfg, [100, 101])
    assert rep["summary"]["gt_global"]["n"] == 4
    run(tmp_path, cfg, log=lambda m: None)  # a rerun repairs the cut line before appending
    assert (tmp_path / DONE_EPISODES).read_text().endswith("}\n")


def test_another_configuration_in_the_same_folder_is_refused(tmp_path):
    check_resume(tmp_path, _cfg())
    check_resume(tmp_path, dataclasses.replace(_cfg(), homes=10))  # more homes extend the run
    with pytest.raises(ResumeError, match="explore_steps"):
        check_resume(tmp_path, _cfg(explore_steps=300))


def test_real_recordings_get_the_localization_methods_only():
    assert real_methods(("gauscoremap", "gt_global", "gt_region", "retrieval", "gaussnav")) == [
        "gauscoremap", "retrieval", "gaussnav"]
