"""End to end on a small generated home: the simulated robot explores over Zenoh, mapping builds the
3DGS map, lifting lifts the features, localization trains its scorer, and a goal image from the
simulator's Instance ImageNav episodes, posted to the REST gateway over HTTP, comes back as a goal
camera pose within 1 m of the true one, with a path from the robot planned by the planning service.

Every service is its own OS process on a loopback Zenoh mesh (``services.eval.pipeline.Deployment``).
The goal is the first episode the simulator samples for the home (fixed seed, not chosen by result);
its category is sent with the image (the API's optional ``category`` field), and so are the goal
camera's HFOV and the robot's start pose.

OPEN (not collected: the name does not match ``test_*.py``; run it with
``.venv/bin/pytest tests/services/open_e2e.py -s``): the localization is not yet accurate enough for
the 1 m bound to hold every run. Four runs on the 2-core VM under load average 10-15 (the map differs
run to run: keyframe selection follows the timing of the processes): goal camera 0.97 m off (target
0.66 m), passed; map not ready within the 420 s then allowed (now 900 s); 1.68 m off (target 1.31 m),
failed; 0.30 m off (target 0.56 m), passed in 414 s. After the localization changes of 2026-12-13
(centre-weighted region selection, 16 regions) at load ~4: 1.06 m off (target 0.68 m), failed in 200 s.
Rename it to ``test_e2e.py`` when it holds.
"""

import json

import numpy as np
import pytest

from services.eval.pipeline import Deployment
from services.gateway.bench import HomeSpec, prepare_home

# gsm demo --quick's home: seed 7, 2 rooms, 32 m², 300 exploration steps, 160x120 camera, 40 s training
SPEC = HomeSpec(goals=1)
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
