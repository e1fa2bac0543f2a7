"""``gsm localize`` and ``gsm map train`` in-process through the real ``gsm`` parser."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from services.cli import build_parser
from shared.mapdir import MapDir


def _run(argv):
    args = build_parser().parse_args(argv)
    return args.func(args)


def test_localize_prints_the_estimate_as_json(room_map, goal_views, tmp_path, capsys):
    rgb, T = goal_views[2][0]
    goal = tmp_path / "goal.png"
    cv2.imwrite(str(goal), rgb[:, :, ::-1])
    base = ["localize", "--map", str(room_map.path), "--goal", str(goal), "--category", "chair", "--hfov", "75",
            "--encoder", "oracle", "--allow-oracle", "--json"]
    assert _run(base + ["--method", "gaussnav", "--scores-out", str(tmp_path / "s")]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["method"] == "gaussnav" and d["category"] == "chair"
    cam = d["goal_camera"]
    assert len(cam["position"]) == 3 and abs(np.linalg.norm(cam["orientation_xyzw"]) - 1) < 1e-9
    assert np.allclose(np.asarray(cam["world_from_camera"])[:3, 3], cam["position"])
    assert len(d["target_position"]) == 3 and d["region_id"] is not None
    assert (tmp_path / "s" / "scores.png").is_file() and (tmp_path / "s" / "scores_semantic.ply").is_file()
    # typed errors: exit 2 with the code
    assert _run(base + ["--method", "gt_region"]) == 2
    out = capsys.readouterr()
    assert json.loads(out.out)["error"]["code"] == "bad_request" and "oracle" in out.err
    assert _run(["localize", "--map", str(room_map.path), "--goal", str(tmp_path / "missing.png"), "--encoder", "oracle",
                 "--allow-oracle", "--json"]) == 2
    assert json.loads(capsys.readouterr().out)["error"]["code"] == "unreadable_image"
    assert _run(["localize"]) == 2
    with pytest.raises(SystemExit):
        _run(base + ["--method", "nope"])


def test_map_train_writes_the_scorer_and_the_status(room_map, tmp_path, capsys, monkeypatch):
    # the command reads its settings from the environment: keep the run tiny
    for k, v in {"MAX_KEYFRAMES": "6", "RAYS_PER_STEP": "1024", "IMAGES_PER_STEP": "2"}.items():
        monkeypatch.setenv(f"GSM_LOCALIZATION_TRAIN__{k}", v)
    shutil.copytree(room_map.path, tmp_path / "m")
    md = MapDir.open(tmp_path / "m")
    md.artifact_path("localization/scorer.pt").unlink()
    md.set_status("training", "absent")
    rep = tmp_path / "train.json"
    assert _run(["map", "train", "--map", str(tmp_path / "m"), "--iterations", "2", "--pretrained", "none", "--quiet",
                 "--encoder", "oracle", "--allow-oracle", "--json", str(rep)]) == 0
    assert "2 steps" in capsys.readouterr().out
    assert json.loads(rep.read_text())["steps"] == 2
    md = MapDir.open(tmp_path / "m")
    assert md.has_artifact("localization/scorer.pt") and md.meta["status"]["training"]["state"] == "done"
    assert _run(["map", "train", "--map", str(tmp_path / "nothing")]) == 2
