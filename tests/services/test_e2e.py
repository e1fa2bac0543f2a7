"""End to end on a small generated home: the simulated robot explores over Zenoh, mapping builds the
3DGS map, lifting lifts the features, localization trains its scorer, and a goal image from the
simulator's Instance ImageNav episodes, posted to the REST gateway over HTTP, comes back as a goal
camera pose within 1 m of the true one, with a path from the robot planned by the planning service.

Every service is its own OS process on a loopback Zenoh mesh (``services.eval.pipeline.Deployment``).
The goal is the first episode the simulator samples for the home (fixed seed, not chosen by result);
its category is sent with the image (the API's optional ``category`` field), and so are the goal
camera's HFOV and the robot's start pose.

History of the 1 m bound (2-core VM, loaded by other work): before level goal cameras
(services/localization/upright.py) four runs gave 0.97, 1.68, 0.30 and 1.06 m; with them 0.31, 0.75,
0.64, 0.36 and 0.46 m here, then 3.21 m on CI and 1.56 m here: the route, the map, the lifted field
and the scorer depended on timing (a state paired with the previous step's frame, frames lost while a
cold mapper lagged, resting frames counted, live lifting passes, a training time budget). With counted
budgets, the planner waiting for the state's frame, finalize keeping the queued frames, static frames
skipped and a final full lift, two runs from fresh checkouts (cold numba cache) gave the same 110
keyframes and 43,517 Gaussians and 0.20 m both times.
"""

import json

import numpy as np
import pytest

from services.eval.pipeline import Deployment
from services.eval.gateway_bench import HomeSpec, prepare_home

# gsm demo --quick's home: seed 7, 2 rooms, 32 m², 300 exploration steps, 160x120 camera; every budget
# a count (350 training steps, about 40 s here; no wall-clock cap in the live mapper), so that the map
# and the scorer are the same on a slower or busier machine
SPEC = HomeSpec(goals=1, train_steps=350, machine_independent=True)
MAP_ID = "e2e"


@pytest.mark.slow
@pytest.mark.timeout(1500)  # a guard against hangs (5 min measured at load average ~10)
def test_goal_image_through_the_gateway_lands_within_a_metre(tmp_path, record_property):
    _, _, goals = prepare_home(tmp_path, SPEC)
    goal = goals[0]
    with Deployment(tmp_path, tmp_path / "scene", MAP_ID, goal.start_xyyaw, sim_size=SPEC.sim_size,
                    extra_env=SPEC.env()) as dep:
        dep.wait_ready()
        ex = dep.explore(SPEC.explore_steps, timeout_s=300)
        assert ex["steps"] > 0 and ex["coverage_m2"] > 5.0, ex
        info = dep.finalize_and_wait(timeout_s=900)
        assert info["n_gaussians"] > 1000 and info["n_keyframes"] > 5, info

        r = dep.http.post(f"/v1/maps/{MAP_ID}/goals",
                          files={"image": ("goal.png", goal.png, "image/png")}, data=goal.form(with_category=True))
        assert r.status_code == 200, r.text
        body = r.json()
    est = body["estimate"]
    cam_err = float(np.linalg.norm(np.subtract(est["goal_camera"]["position"], goal.camera_position)))
    tgt_err = float(np.linalg.norm(np.subtract(est["target_position"], goal.target_position)))
    report = {"episode": goal.episode_id, "category": goal.category, "estimated_category": est["category"],
              "camera_position_error_m": cam_err, "target_position_error_m": tgt_err,
              "confidence": est["confidence"], "timings_ms": body["timings_ms"],
              "n_gaussians": info["n_gaussians"], "n_keyframes": info["n_keyframes"]}
    (tmp_path / "e2e_result.json").write_text(json.dumps(report, indent=2))
    print("e2e:", json.dumps(report))
    for k in ("camera_position_error_m", "target_position_error_m"):
        record_property(k, report[k])

    assert est["map_id"] == MAP_ID and est["category"] == goal.category
    path = body["path"]
    assert body["path_error"] is None and path is not None and path["reachable"], body.get("path_error")
    assert np.allclose(path["waypoints"][0], goal.start_xyyaw[:2], atol=0.1)  # planned from the robot
    assert cam_err <= 1.0, f"goal camera {cam_err:.2f} m from the truth (target {tgt_err:.2f} m): {report}"
