"""Pre-training across maps (``gsm localize pretrain``) and fine-tuning from its checkpoint.

Two tiny maps of the synthetic room (different textures), the real EfficientNet-Lite backbone, a few
steps: checks the checkpoint format (what ``mapstate.resolve_pretrained`` loads), that the token PCA
is shared, determinism given the seed, and that ``train_map`` starts from exactly these weights.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from services.cli import build_parser
from services.localization.config import LocalizationSettings
from services.localization.errors import InvalidInputError, NoMapError
from services.localization.mapstate import SCORER_ARTIFACT, TRAINING_ARTIFACT, resolve_pretrained, train_map
from services.localization.pretrain import pretrain_on_maps
from services.localization.scorer import build_scorer
from shared.mapdir import MapDir

TRAIN_ENV = {"RAYS_PER_STEP": "1024", "IMAGES_PER_STEP": "2", "MAX_KEYFRAMES": "5", "CROPS_PER_KEYFRAME": "1"}
PER_MAP = {"scene_centre", "scene_scale"}  # set by the fine-tuning for its own map


def _settings() -> LocalizationSettings:
    s = LocalizationSettings()
    s.train.rays_per_step = int(TRAIN_ENV["RAYS_PER_STEP"])
    s.train.images_per_step = int(TRAIN_ENV["IMAGES_PER_STEP"])
    s.train.max_keyframes = int(TRAIN_ENV["MAX_KEYFRAMES"])
    s.train.crops_per_keyframe = int(TRAIN_ENV["CROPS_PER_KEYFRAME"])
    return s


def _room_map(sr, path: Path, seed: int, n_keyframes: int) -> Path:
    room = sr.make_room(seed=seed, step=0.08)
    md = MapDir.create(path, map_id=path.name)
    md.save_gaussians(room.gmap)
    for i, T in enumerate(sr.keyframe_poses(n_keyframes, seed=seed)):
        rgb, depth, K = sr.render_view(room.gmap, T, sr.W, sr.H, sr.HFOV)
        md.add_keyframe(rgb, depth, K, T, stamp_ns=1000 + i, kf_id=i)
    md.set_status("mapping", "done", version=md.version)
    return path


@pytest.fixture(scope="module")
def two_maps(sr, tmp_path_factory):
    root = tmp_path_factory.mktemp("pretrain")
    return [_room_map(sr, root / "roomA", 0, 5), _room_map(sr, root / "roomB", 1, 5)]


@pytest.fixture(scope="module")
def pretrained(two_maps, backbone, tmp_path_factory):
    torch.set_num_threads(2)
    out = tmp_path_factory.mktemp("ckpt") / "scorer_pretrained.pt"
    rep = pretrain_on_maps(two_maps, out, _settings(), backbone, seed=5, iterations=4, progress=False)
    return out, rep


def test_pretrain_writes_a_checkpoint_that_fine_tuning_loads(pretrained, two_maps):
    out, rep = pretrained
    assert rep.steps == 4 and rep.stopped_by == "iterations" and len(rep.maps) == 2
    assert rep.views == 2 * 5 * 2  # 5 keyframes + 1 crop each, per map
    assert rep.bytes == out.stat().st_size > 0
    assert not list(out.parent.glob(".*tmp*"))  # the atomic write left no temporary file
    ck, desc = resolve_pretrained(str(out))
    assert desc == str(out) and ck["format"] == "gauscoremap-scorer" and ck["kind"] == "pretrained"
    assert [m["map_id"] for m in ck["maps"]] == ["roomA", "roomB"] and ck["seed"] == 5
    # the state loads into the configured architecture, and its token PCA is a fitted one
    net = build_scorer(LocalizationSettings().scorer.__class__(**ck["scorer_config"]), ck["token_dim"], ck["state"])
    P = net.token_proj.numpy()
    assert not np.allclose(P, np.eye(*P.shape)) and np.allclose(P @ P.T, np.eye(P.shape[0]), atol=1e-4)
    assert float(net.token_mean.abs().sum()) > 0


def test_pretrain_is_deterministic_given_the_seed_and_runs_from_the_cli(pretrained, two_maps, tmp_path, capsys,
                                                                       monkeypatch):
    out, _ = pretrained
    for k, v in TRAIN_ENV.items():
        monkeypatch.setenv(f"GSM_LOCALIZATION_TRAIN__{k}", v)
    out2 = tmp_path / "again.pt"
    rep = tmp_path / "rep.json"
    args = build_parser().parse_args(["localize", "pretrain", "--map", str(two_maps[0]), "--map", str(two_maps[1]),
                                      "--seed", "5", "--iterations", "4", "--out", str(out2), "--quiet",
                                      "--json", str(rep)])
    assert args.func(args) == 0
    assert "pre-trained the scorer on 2 maps" in capsys.readouterr().out
    assert json.loads(rep.read_text())["steps"] == 4
    a = torch.load(out, weights_only=False)["state"]
    b = torch.load(out2, weights_only=False)["state"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # bad input: a clear error and exit 2
    args = build_parser().parse_args(["localize", "pretrain", "--map", str(tmp_path / "nothing"), "--quiet",
                                      "--out", str(tmp_path / "x.pt")])
    assert args.func(args) == 2
    assert "nothing" in capsys.readouterr().err and not (tmp_path / "x.pt").exists()
    args = build_parser().parse_args(["localize", "pretrain", "--seeds", "1,x", "--quiet"])
    assert args.func(args) == 2


def test_fine_tuning_starts_from_the_pretrained_weights(pretrained, two_maps, backbone, tmp_path):
    out, _ = pretrained
    m = tmp_path / "m"
    shutil.copytree(two_maps[0], m)
    s = _settings()
    s.train.pretrained = str(out)
    s.train.iterations = 2
    s.train.seed = 5
    rep = train_map(m, s, backbone, progress=False)
    assert rep.pretrained == str(out) and rep.steps == 2
    md = MapDir.open(m)
    assert json.loads(md.artifact_path(TRAINING_ARTIFACT).read_text())["pretrained"] == str(out)
    ft = torch.load(md.artifact_path(SCORER_ARTIFACT), weights_only=False)
    pre, ck = ft["pretrained"], torch.load(out, weights_only=False)["state"]
    assert pre.keys() == ck.keys()
    assert all(torch.equal(pre[k], ck[k]) for k in ck if k not in PER_MAP)  # starts exactly from the checkpoint
    assert not torch.equal(pre["scene_centre"], torch.zeros(3))  # ... placed in its own map
    torch.manual_seed(5)
    rnd = build_scorer(s.scorer, ft["token_dim"]).state_dict()
    assert not torch.equal(pre["rays.l1.weight"], rnd["rays.l1.weight"])  # not a random init
    assert any(not torch.equal(ft["finetuned"][k], pre[k]) for k in pre if k not in PER_MAP)  # and it trained


def test_fine_tuning_refuses_weights_made_with_another_backbone(pretrained, two_maps, backbone, tmp_path):
    out, _ = pretrained
    ck = torch.load(out, weights_only=False)
    ck["backbone"] = {**dict(ck["backbone"]), "name": "some-other-encoder"}
    other = tmp_path / "other.pt"
    torch.save(ck, other)
    m = tmp_path / "m"
    shutil.copytree(two_maps[0], m)
    s = _settings()
    s.train.pretrained = str(other)
    s.train.iterations = 1
    with pytest.raises(InvalidInputError, match="backbone"):
        train_map(m, s, backbone, progress=False)


def test_builtin_weights_apply_only_where_they_fit(pretrained, two_maps, backbone, tmp_path, monkeypatch):
    import services.localization.mapstate as mapstate

    out, _ = pretrained
    ck = torch.load(out, weights_only=False)
    builtin = tmp_path / "weights" / "scorer_pretrained.pt"
    builtin.parent.mkdir()
    monkeypatch.setattr(mapstate, "BUILTIN_WEIGHTS", builtin)

    def train(checkpoint: dict, scorer_dim: int | None = None):
        torch.save(checkpoint, builtin)
        m = tmp_path / f"m{len(list(tmp_path.glob('m*')))}"
        shutil.copytree(two_maps[0], m)
        s = _settings()
        s.train.pretrained = "builtin"
        s.train.iterations = 1
        if scorer_dim is not None:
            s.scorer.dim = scorer_dim
        return train_map(m, s, backbone, progress=False).pretrained

    assert train(ck) == str(builtin)  # made for this backbone and scorer: the start
    other = {**ck, "backbone": {**dict(ck["backbone"]), "encoder": {"name": "dinov2-small"}}}
    assert train(other).startswith("random (the builtin weights are for the backbone dinov2-small")
    assert train(ck, scorer_dim=64).startswith("random (the builtin weights are for another scorer")


def test_pretrain_refuses_bad_input(tmp_path, backbone):
    with pytest.raises(InvalidInputError):
        pretrain_on_maps([], tmp_path / "x.pt", _settings(), backbone, progress=False)
    with pytest.raises(NoMapError):
        pretrain_on_maps([tmp_path / "none"], tmp_path / "x.pt", _settings(), backbone, progress=False)
    assert not (tmp_path / "x.pt").exists()
