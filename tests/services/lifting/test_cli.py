"""``gsm map lift`` / ``gsm lift score`` / ``gsm lift relevancy`` through the real argument parser."""

import json

import numpy as np
import pytest


@pytest.fixture
def gsm():
    from services.cli import build_parser

    def run(*argv):
        args = build_parser().parse_args([str(a) for a in argv])
        return args.func(args)

    return run


def test_map_lift_and_score(tmp_path, map_kit, gsm, capsys, monkeypatch):
    monkeypatch.setenv("GSM_LIFTING_RENDER_LONG_SIDE", "32")
    monkeypatch.setenv("GSM_LIFTING_MIN_WEIGHT", "0.02")
    md, g, _ = map_kit.make_map(tmp_path / "m", n_keyframes=2)
    # the oracle needs the explicit permission
    assert gsm("map", "lift", "--map", md.path, "--encoder", "oracle") == 2
    assert "GSM_ENCODER_ORACLE_ALLOWED" in capsys.readouterr().err
    rc = gsm("map", "lift", "--map", md.path, "--encoder", "oracle", "--allow-oracle", "--json", tmp_path / "r.json")
    assert rc == 0
    out = capsys.readouterr()
    assert "lifted 2/2 keyframes" in out.out and "lifting" in out.err  # tqdm bar on stderr
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["keyframes_lifted"] == 2 and rep["gaussians"] == len(g)
    rc = gsm("lift", "score", "--map", md.path, "--query", "chair", "--encoder", "oracle", "--allow-oracle",
             "--out", tmp_path / "s.npy")
    assert rc == 0 and "chair (relevancy" in capsys.readouterr().out
    assert np.load(tmp_path / "s.npy").shape == (len(g),)
    # querying with another encoder than the one the map was lifted with: a clear error
    assert gsm("lift", "score", "--map", md.path, "--query", "chair") == 2
    assert "were made by oracle" in capsys.readouterr().err
    assert gsm("map", "lift", "--map", tmp_path / "nope") == 2


def test_relevancy_images(tmp_path, gsm, capsys):
    import cv2

    rng = np.random.default_rng(0)
    img = (rng.random((96, 128, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    rc = gsm("lift", "relevancy", "--image", tmp_path / "a.png", "--category", "couch", "--category", "chair",
             "--out", tmp_path / "rel")
    assert rc == 0
    peaks = json.loads((tmp_path / "rel" / "relevancy.json").read_text())
    assert [p["category"] for p in peaks] == ["couch", "chair"]
    png = cv2.imread(peaks[0]["png"])
    assert png.shape == (96, 128, 3)
    assert gsm("lift", "relevancy", "--image", tmp_path / "missing.png", "--category", "couch",
               "--out", tmp_path / "rel2") == 2
