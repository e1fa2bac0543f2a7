"""``gsm sim ...`` end to end on a small home (in-process)."""

from __future__ import annotations

import numpy as np

from services.cli import main
from services.sim.episodes import EpisodeSet
from shared.datasets import open_dataset


def test_scene_episodes_record_render(tmp_path, capsys):
    s = tmp_path / "home"
    assert main(["sim", "scene", "--seed", "11", "--rooms", "3", "--area", "45", "--out", str(s)]) == 0
    assert (s / "topdown.png").is_file() and (s / "objects.json").is_file()
    e = tmp_path / "eps.json.gz"
    assert main(["sim", "episodes", "--scene", str(s), "--count", "2", "--out", str(e), "--images", str(tmp_path / "goals"),
                 "--images-per-goal", "1"]) == 0
    eps = EpisodeSet.load(e)
    assert len(eps.episodes) == 2 and len(list((tmp_path / "goals").glob("*.png"))) == len(eps.goals)
    r = tmp_path / "rec"
    assert main(["sim", "record", "--scene", str(s), "--out", str(r), "--width", "32", "--height", "24", "--max-frames", "5"]) == 0
    assert len(open_dataset(r, "gsm")) == 5
    x, y = eps.episodes[0].start_xy
    assert main(["sim", "render", "--scene", str(s), "--pose", f"{x},{y},0.5", "--out", str(tmp_path / "v.png"),
                 "--width", "64", "--height", "48"]) == 0
    import cv2

    im = cv2.imread(str(tmp_path / "v.png"))
    d = cv2.imread(str(tmp_path / "v_depth.png"), cv2.IMREAD_UNCHANGED)
    assert im.shape == (48, 64, 3) and d.dtype == np.uint16 and (d > 0).mean() > 0.9
    out = capsys.readouterr().out
    assert "episodes" in out and "recorded 5 frames" in out


def test_bad_input_exits_1_with_a_reason(tmp_path, capsys):
    assert main(["sim", "scene", "--rooms", "9", "--out", str(tmp_path / "x")]) == 1
    assert main(["sim", "episodes", "--scene", str(tmp_path / "missing"), "--count", "1", "--out", str(tmp_path / "e.json")]) == 1
    assert main(["sim", "render", "--scene", str(tmp_path / "missing"), "--pose", "1,2", "--out", str(tmp_path / "v.png")]) == 1
    err = capsys.readouterr().err
    assert err.count("error:") == 3
