import json

import cv2
import numpy as np
from fastapi.testclient import TestClient

from services.gateway.app import create_app, schema_files
from services.gateway.config import GatewaySettings
from services.schemas import ROOT



def png(h=64, w=80):
    ok, buf = cv2.imencode(".png", np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8))
    return buf.tobytes()


def goal(client, data=None, files=None, map_id="home"):
    files = files or {"image": ("g.png", png(), "image/png")}
    return client.post(f"/v1/maps/{map_id}/goals", files=files, data=data or {})


def test_health_needs_no_key(client):
    assert TestClient(client.app).get("/healthz").json() == {"status": "ok"}
    r = TestClient(client.app).get("/readyz")
    assert r.status_code == 200 and r.json()["ready"] and r.json()["missing"] == []


def test_every_other_route_needs_a_key(client, api_key):
    anon = TestClient(client.app)
    for method, url in [("get", "/v1/maps"), ("get", "/v1/maps/home"), ("get", "/v1/maps/home/gaussians.ply"),
                        ("get", "/v1/maps/home/images/topdown.png"), ("post", "/v1/maps/home/goals"),
                        ("get", "/v1/robots/robot0/state"), ("post", "/v1/robots/robot0/explore"),
                        ("post", "/v1/maps/home/finalize"), ("post", "/v1/robots/robot0/navigate")]:
        r = getattr(anon, method)(url)
        assert r.status_code == 401, url
        assert r.json()["error"]["code"] == "unauthorized"
    assert anon.get("/v1/maps", headers={"X-API-Key": "wrong"}).status_code == 401
    assert anon.get("/v1/maps", headers={"Authorization": f"Bearer {api_key}"}).status_code == 200


def test_generated_key_when_none_configured(bus, tmp_path):
    app = create_app(GatewaySettings(api_keys=[]), bus, tmp_path)
    key_file = tmp_path / "gateway" / "api_key"
    assert key_file.stat().st_mode & 0o777 == 0o600
    c = TestClient(app)
    assert c.get("/v1/maps").status_code == 401
    assert c.get("/v1/maps", headers={"X-API-Key": key_file.read_text()}).status_code == 200


def test_maps_routes(client):
    assert client.get("/v1/maps").json()["maps"][0]["map_id"] == "home"
    assert client.get("/v1/maps/home").json()["n_gaussians"] == 10
    r = client.get("/v1/maps/attic")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    assert client.get("/v1/maps/Bad%20Id").status_code == 422
    ply = client.get("/v1/maps/home/gaussians.ply")
    assert ply.status_code == 200 and ply.content.startswith(b"ply\nformat binary_little_endian 1.0")
    assert client.get("/v1/maps/home/images/topdown.png").headers["content-type"] == "image/png"
    assert client.get("/v1/maps/home/images/selfie.png").status_code == 422


def test_goal_with_explicit_and_remembered_robot_pose(client, bus):
    r = goal(client, data={"category": "chair", "robot_x": "0.5", "robot_y": "-1", "robot_yaw": "0.3"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["estimate"]["target_position"] == [4, 1, 0.5]
    assert body["path"]["waypoints"][0] == [0.5, -1.0]
    assert set(body["timings_ms"]) == {"decode_ms", "localize_ms", "plan_ms", "total_ms"}
    r = goal(client)  # no pose: the robot's last state is used
    assert r.json()["path"]["waypoints"][0] == [1.0, 2.0]
    bus.states.clear()
    r = goal(client)
    assert r.status_code == 200 and r.json()["path"] is None and r.json()["path_error"]["code"] == "no_robot_pose"


def test_goal_bad_inputs(client):
    r = goal(client, files={"image": ("g.txt", b"hello", "text/plain")})
    assert r.status_code == 415
    r = goal(client, files={"image": ("g.png", b"\x89PNG\r\n\x1a\n" + b"\0" * 100, "image/png")})
    assert r.status_code == 422 and r.json()["error"]["code"] == "unreadable_image"
    r = goal(client, files={"image": ("g.png", b"GIF89a....", "image/png")})
    assert r.status_code == 422
    r = goal(client, files={"image": ("g.png", png(600, 600), "image/png")})
    assert r.status_code == 413
    r = goal(client, files={"image": ("g.png", png(8, 8), "image/png")})
    assert r.status_code == 422 and "too small" in r.json()["error"]["reason"]
    r = goal(client, data={"robot_x": "1"})
    assert r.status_code == 422 and "together" in r.json()["error"]["reason"]
    r = goal(client, data={"category": "unicorn"})
    assert r.status_code == 422 and r.json()["error"]["code"] == "unknown_category"
    r = goal(client, map_id="attic")
    assert r.status_code == 404
    r = client.post("/v1/maps/home/goals")
    assert r.status_code == 422 and r.json()["error"]["code"] == "bad_request"


def test_robot_routes(client):
    assert client.get("/v1/robots/robot0/state").json()["world_from_base"]["position"] == [1.0, 2.0, 0.0]
    assert client.get("/v1/robots/robot9/state").status_code == 404
    r = client.post("/v1/robots/robot0/explore", json={"robot_id": "robot0", "action": "start"})
    assert r.status_code == 200 and r.json()["running"] is True
    assert client.post("/v1/robots/robot0/explore", json={"robot_id": "robot1", "action": "start"}).status_code == 422
    assert client.post("/v1/robots/robot0/explore", json={"action": "fly"}).status_code == 422
    r = client.post("/v1/robots/robot0/navigate", json={"map_id": "home", "action": "go", "goal": [4, 1, 0.5]})
    assert r.status_code == 200 and r.json()["state"] == "driving"
    r = client.post("/v1/robots/robot0/navigate", json={"map_id": "home", "action": "go"})
    assert r.status_code == 422 and "needs a goal" in r.json()["error"]["reason"]
    assert client.post("/v1/robots/robot0/navigate", json={"map_id": "attic", "action": "status"}).status_code == 404
    assert client.post("/v1/maps/home/finalize").json()["map_id"] == "home"
    assert client.post("/v1/maps/attic/finalize").status_code == 404


def test_openapi_is_committed_with_stable_operation_ids():
    committed = json.loads((ROOT / "openapi.json").read_text())
    assert committed == json.loads(json.dumps(schema_files()["openapi.json"]))
    ids = sorted(o["operationId"] for p in committed["paths"].values() for o in p.values())
    assert ids == sorted(["healthz", "readyz", "list_maps", "get_map", "download_ply", "post_goal", "map_image",
                          "robot_state", "explore", "navigate", "finalize_map"])


def test_goal_method_reaches_localization_and_bad_names_are_refused(client, bus):
    r = goal(client, data={"method": "gauscoremap+refine"})
    assert r.status_code == 200, r.text
    assert r.json()["estimate"]["method"] == "gauscoremap+refine"
    assert bus.calls[-2][1].method == "gauscoremap+refine"  # the localize query (the plan query follows)
    for bad in ("GausScoreMap", "gauscoremap+", "gauscoremap+refine+refine", "a b"):
        r = goal(client, data={"method": bad})
        assert r.status_code == 422, (bad, r.text)


def test_goal_field_of_view_from_the_caller_the_exif_or_unknown(client, bus):
    import io

    from PIL import Image

    def localize_query():
        return next(req for key, req in reversed(bus.calls) if key.endswith("localize"))

    im = Image.fromarray(np.random.default_rng(1).integers(0, 255, (48, 64, 3), dtype=np.uint8))
    ex = Image.Exif()
    ex.get_ifd(0x8769)[0xA405] = 28  # 35 mm equivalent focal length
    buf = io.BytesIO()
    im.save(buf, "JPEG", exif=ex)
    jpg = {"image": ("g.jpg", buf.getvalue(), "image/jpeg")}
    assert goal(client, files=jpg).status_code == 200
    q = localize_query()
    assert q.hfov_source == "exif" and 50 < q.hfov_deg < 70
    assert goal(client, files=jpg, data={"hfov_deg": "42"}).status_code == 200  # the caller's wins
    q = localize_query()
    assert q.hfov_source == "caller" and q.hfov_deg == 42.0
    assert goal(client).status_code == 200  # a PNG without EXIF: unknown, the localizer estimates it
    q = localize_query()
    assert q.hfov_deg is None and q.hfov_source is None


def test_hfov_outside_10_to_170_degrees_is_422_with_the_reason(client):
    for bad in ("1e-9", "5", "175", "nan"):
        r = goal(client, data={"hfov_deg": bad})
        assert r.status_code == 422 and "hfov_deg" in r.json()["error"]["reason"], (bad, r.text)
    r = goal(client, data={"hfov_deg": "75"})
    assert r.status_code == 200, r.text


def test_generated_key_file_is_never_readable_by_others(bus, tmp_path, monkeypatch):
    """The key is written to a temporary file that is renamed into place: that file must be 0600 already
    (a chmod after the rename leaves a window in which anyone may read the key)."""
    import os

    seen = []
    real_replace = os.replace

    def spy(src, dst, *a, **k):
        if str(dst).endswith("api_key"):
            seen.append(os.stat(src).st_mode & 0o777)
        return real_replace(src, dst, *a, **k)

    monkeypatch.setattr(os, "replace", spy)
    old = os.umask(0o022)
    try:
        create_app(GatewaySettings(api_keys=[]), bus, tmp_path)
    finally:
        os.umask(old)
    assert seen == [0o600]
    assert (tmp_path / "gateway" / "api_key").stat().st_mode & 0o777 == 0o600
