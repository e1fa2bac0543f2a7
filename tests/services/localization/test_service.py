"""LocalizationService: readiness and typed errors, the once-per-map background training, score pictures."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from services.localization.errors import (
    InvalidInputError, NoMapError, NotLiftedError, NotTrainedError, UnknownCategoryError, UnreadableImageError,
)
from services.localization.interface import UnknownMethodError
from services.localization.raypass import RayScoring
from services.localization.service import LocalizationService, error_code
from shared.mapdir import MapDir

HFOV = 75.0


@pytest.fixture(scope="module")
def svc(room_map, oracle, backbone):
    return LocalizationService(room_map.root, room_map.settings, text_encoder=oracle, backbone=backbone,
                               auto_train=False)


def test_typed_errors_name_their_wire_codes(svc, room_map, goal_views, tmp_path):
    rgb, _ = goal_views[1][0]
    cases = [
        (NoMapError, "not_found", lambda: svc.localize("nowhere", rgb, "chair")),
        (InvalidInputError, "bad_request", lambda: svc.localize("Bad/Id", rgb, "chair")),
        (UnknownMethodError, "bad_request", lambda: svc.localize("room", rgb, "chair", method="magic")),
        (UnknownCategoryError, "unknown_category", lambda: svc.localize("room", rgb, "spaceship", hfov_deg=HFOV)),
        (UnreadableImageError, "unreadable_image", lambda: svc.localize("room", b"not an image", "chair")),
        (UnreadableImageError, "unreadable_image", lambda: svc.localize("room", b"", "chair")),
    ]
    for cls, code, fn in cases:
        with pytest.raises(cls) as ei:
            fn()
        assert error_code(ei.value) == code, (cls, ei.value)
    # encoded PNG bytes are accepted like an array
    ok, png = cv2.imencode(".png", rgb[:, :, ::-1])
    e = svc.localize("room", png.tobytes(), "chair", hfov_deg=HFOV)
    assert e.method == "gauscoremap" and np.all(np.isfinite(e.world_from_camera))


def test_readiness_gates_each_method(sr, room_map, oracle, backbone, goal_views, tmp_path):
    """Not lifted -> not_ready for every method that needs the field; lifted but not trained ->
    not_ready for the scorer methods while the peers already answer."""
    root = tmp_path / "maps"
    md, room = sr.build_room_map(root / "fresh", n_keyframes=8, lifted=False)
    s = LocalizationService(root, sr.tiny_settings(), text_encoder=oracle, backbone=backbone, auto_train=False)
    rgb, _ = goal_views[2][0]
    with pytest.raises(NotLiftedError) as ei:
        s.localize("fresh", rgb, "chair", hfov_deg=HFOV)
    assert error_code(ei.value) == "not_ready" and "lifting is absent" in str(ei.value)
    with pytest.raises(NotLiftedError):
        s.localize("fresh", rgb, "chair", hfov_deg=HFOV, method="gaussnav")
    e = s.localize("fresh", rgb, "chair", hfov_deg=HFOV, method="retrieval")  # needs neither
    assert e.details["target_rule"] == "keyframe_centre_depth"
    sr.lifted_field_from_labels(md, room, oracle)
    with pytest.raises(NotTrainedError) as ei:
        s.localize("fresh", rgb, "chair", hfov_deg=HFOV)
    assert error_code(ei.value) == "not_ready"
    for m in ("no_local", "gaussnav"):
        assert s.localize("fresh", rgb, "chair", hfov_deg=HFOV, method=m).region_id is not None
    # a map whose Gaussians changed after lifting is not lifted any more
    md.save_gaussians(md.load_gaussians())
    with pytest.raises(NotLiftedError) as ei:
        s.localize("fresh", rgb, "chair", hfov_deg=HFOV, method="no_local")
    assert "stale" in str(ei.value) and "version 1" in str(ei.value)


def test_training_runs_once_in_the_background_when_mapping_and_lifting_are_done(sr, room_map, oracle, backbone,
                                                                               goal_views, tmp_path):
    root = tmp_path / "maps"
    shutil.copytree(room_map.path, root / "copy")
    md = MapDir.open(root / "copy")
    # forget the trained scorer: the copy is mapped and lifted, not trained
    for a in ("localization/scorer.pt", "localization/rays.npz"):
        md.artifact_path(a).unlink()
    md.set_status("training", "absent")
    events = []
    s = LocalizationService(root, sr.tiny_settings(iterations=3), text_encoder=oracle, backbone=backbone,
                            progress=lambda m, f, msg: events.append((m, f, msg)))
    md.set_status("mapping", "running")
    assert s.on_map_event("copy") is False  # mapping still running: not yet
    md.set_status("mapping", "done")
    assert s.on_map_event("copy") is True
    assert s.on_map_event("copy") is False  # already training
    assert s.wait_training(120)
    assert s.trainings == 1 and not s.train_errors
    st = MapDir.open(root / "copy").meta["status"]["training"]
    assert st["state"] == "done" and st["map_version"] == md.version and st["steps"] == 3
    assert s.on_map_event("copy") is False and s.scan() == []  # once per map version
    assert events and events[-1][0] == "copy" and events[-1][1] == 1.0
    assert [f for _, f, _ in events] == sorted(f for _, f, _ in events)
    rgb, _ = goal_views[1][0]
    e = s.localize("copy", rgb, "chair", hfov_deg=HFOV)
    assert e.region_id is not None
    # the training thread went on to prepare every category's regions: no goal computes them
    assert "global_cached" in e.timings_ms and "semantic_scores" not in e.timings_ms


def test_a_restarted_service_prepares_a_trained_maps_regions_in_the_background(sr, room_map, oracle, backbone,
                                                                              goal_views, tmp_path):
    root = tmp_path / "maps"
    shutil.copytree(room_map.path, root / "copy")
    md, _ = sr.build_room_map(root / "raw", n_keyframes=8, lifted=False)
    s = LocalizationService(root, room_map.settings, text_encoder=oracle, backbone=backbone)
    with pytest.raises(NotLiftedError):
        s.prepare("raw")
    assert s.on_map_event("copy") is False  # trained already: nothing to train ...
    s.wait_background(120)  # ... but its regions were prepared
    e = s.localize("copy", goal_views[1][0][0], "chair", hfov_deg=HFOV)
    assert "global_cached" in e.timings_ms and "semantic_scores" not in e.timings_ms
    secs = s.prepare("copy")  # cached now: every category of the vocabulary and the keys, at no cost
    assert set(secs) == set(oracle.vocabulary) | {"gaussian_keys"} and "chair" in secs and max(secs.values()) < 0.05
    gk = RayScoring(s.context("copy"), backbone, room_map.settings).gaussian_keys()
    assert gk.filled == int(s.context("copy").ray_source().valid.sum())  # every Gaussian's key, kept per map version
    assert s.on_map_event("copy") is False and not s.preparing("copy")
    # switched off: the first goal of a category computes its regions
    off = room_map.settings.model_copy(deep=True)
    off.localizer.prepare_regions = False
    s2 = LocalizationService(root, off, text_encoder=oracle, backbone=backbone)
    s2.on_map_event("copy")
    assert not s2.preparing("copy")
    assert "semantic_scores" in s2.localize("copy", goal_views[1][0][0], "chair", hfov_deg=HFOV).timings_ms


def test_score_pictures_and_plys(svc, goal_views, tmp_path):
    from shared.gaussians import load_ply

    fresh = LocalizationService(svc.maps_dir, svc.settings, text_encoder=svc.text_encoder, backbone=svc.backbone,
                                auto_train=False)
    with pytest.raises(NotTrainedError):  # nothing localized yet on this service
        fresh.scores_png("room")
    rgb, _ = goal_views[2][1]
    e = fresh.localize("room", rgb, "chair", hfov_deg=HFOV)
    png = fresh.scores_png("room")
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[1] > img.shape[0] and img.std() > 10
    files = fresh.write_score_files("room", tmp_path / "scores")
    sem = load_ply(files["semantic"])
    geo = load_ply(files["geometric"])
    assert len(sem) == len(e.semantic_scores) == len(geo)
    # the chairs' Gaussians are coloured differently from the walls' in the semantic PLY
    hi = e.semantic_scores > np.percentile(e.semantic_scores, 95)
    assert np.abs(sem.colors()[hi].mean(0) - sem.colors()[~hi].mean(0)).sum() > 0.3
    assert (tmp_path / "scores" / "scores.png").is_file()


def test_a_training_left_running_by_a_dead_process_is_retried(room_map, tmp_path):
    import socket
    import subprocess
    import sys

    from services.localization.mapstate import readiness

    shutil.copytree(room_map.path, tmp_path / "m", ignore=shutil.ignore_patterns("keyframes"))
    md = MapDir.open(tmp_path / "m")
    md.set_status("training", "absent")
    assert readiness(md.path).should_train
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:  # another live process on this host is training it: leave it alone
        md.set_status("training", "running", map_version=md.version, pid=p.pid, host=socket.gethostname())
        r = readiness(md.path)
        assert r.training_elsewhere and not r.should_train
    finally:
        p.kill()
        p.wait()
    r = readiness(md.path)  # that process died mid-training: the map is due again
    assert not r.training_elsewhere and r.should_train
    md.set_status("training", "failed", map_version=md.version, reason="boom")
    assert not readiness(md.path).should_train  # a failure is not retried automatically for the same version
    md.set_status("training", "done", map_version=md.version)
    assert readiness(md.path).trained and not readiness(md.path).should_train
    md.save_gaussians(md.load_gaussians())  # a new map version: stale until lifted and trained again
    r = readiness(md.path)
    assert not r.trained and not r.lifted and not r.should_train


def test_a_goal_query_from_the_bus_with_robot_pose_and_hfov_localizes(svc, goal_views, room_map):
    """The query ``gsm eval iin`` sends (services/eval/iin.py run_episode): robot pose as a Pose with a
    yaw quaternion, the goal's hfov, through the wire codec; every method answers it (it once failed
    with "TypeError: can't multiply sequence by non-int of type 'float'": the PnP threshold tuple
    multiplied by the patch size), and so does a one-number PnP threshold from the environment."""
    from shared import codec
    from shared.geometry import quat_xyzw_from_yaw
    from shared.messages import GoalQuery, Pose

    rgb, T_true = goal_views[1][0]
    lo, hi = (np.asarray(v) for v in room_map.room.objects[1])
    for method in ("gauscoremap", "no_local", "gaussnav", "retrieval", "gt_region", "no_finetune"):
        q = GoalQuery(request_id="q1", map_id="room", image=rgb, method=method, category="chair",
                      robot_pose=Pose(position=[3.0, 2.0, 0.0], orientation=quat_xyzw_from_yaw(2.5).tolist()),
                      hfov_deg=float(np.float32(HFOV)), oracle_position=((lo + hi) / 2).tolist())
        req = codec.decode(codec.encode(q), GoalQuery)
        e = svc.localize_query(req)
        assert e.method == method and np.all(np.isfinite(e.world_from_camera)), method
        if method not in ("gaussnav", "retrieval"):  # the scorer's methods report the goal camera's hfov
            assert abs(e.details["hfov_deg"] - HFOV) < 1e-3, (method, e.details)
    # the robot pose as a Pose object (not a matrix) and numpy scalars are accepted too
    e = svc.localize("room", rgb, "chair", Pose(position=[3.0, 2.0, 0.0]), np.float64(HFOV), "no_local")
    assert np.linalg.norm(e.world_from_camera[:2, 3] - e.target_position[:2]) > 0.5
    with pytest.raises(InvalidInputError):
        svc.localize("room", rgb, "chair", hfov_deg=[75.0, 80.0])
    from services.localization.config import LocalizationSettings

    s = svc.settings.model_copy(deep=True)
    s.rays = s.rays.model_validate({**s.rays.model_dump(), "pnp_threshold_cells": 1.5})
    assert s.rays.pnp_threshold_cells == (1.5,) and isinstance(LocalizationSettings().rays.pnp_threshold_cells, tuple)
    one = LocalizationService(svc.maps_dir, s, text_encoder=svc.text_encoder, backbone=svc.backbone, auto_train=False)
    e = one.localize_query(req.model_copy(update={"method": "gauscoremap"}))
    assert np.all(np.isfinite(e.world_from_camera))


def test_a_goal_runs_with_one_blas_thread_and_the_pools_are_restored_after():
    from threadpoolctl import threadpool_info

    from services.localization.service import inference_threads

    before = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
    with inference_threads():
        inside = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
    assert inside and set(inside.values()) == {1}
    assert {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == before
