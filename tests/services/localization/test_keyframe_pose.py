"""The keyframe-matching pose stage on an analytic scene: a textured box room ray-cast exactly (colour and
z-depth), keyframes at known poses, a goal camera between them."""

from __future__ import annotations

import cv2
import numpy as np

from services.localization.config import KeyframePoseConfig
from services.localization.keyframe_pose import (
    consistent, keyframe_features, lift_keypoints, pose_from_keyframes, solve_pose,
)
from services.localization.sift_matching import mutual_matches, sift
from shared.geometry import look_at, rotation_angle_deg

LO, HI = np.array([-2.0, -2.0, 0.0]), np.array([2.0, 2.0, 2.5])
PX_PER_M = 200.0
CELL = 800


def _atlas(seed: int = 3) -> np.ndarray:
    """Six 800x800 texture cells (3x2) of multi-scale noise: every wall has its own pattern."""
    rng = np.random.default_rng(seed)
    a = np.zeros((2 * CELL, 3 * CELL), np.float32)
    for sigma in (1.5, 3.0, 6.0, 12.0):
        n = cv2.GaussianBlur(rng.normal(size=a.shape).astype(np.float32), (0, 0), sigma)
        a += n / n.std()
    a = (a - a.min()) / (a.max() - a.min()) * 255.0
    return np.stack([a, np.roll(a, 37, 0), np.roll(a, 91, 1)], -1).astype(np.uint8)


ATLAS = _atlas()


def render(T: np.ndarray, K: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8 [h, w, 3], z-depth m [h, w]) of the box room seen by world_from_camera ``T``."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    dc = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d = dc @ T[:3, :3].T  # not normalised: the hit's t is its z-depth
    c = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ax = np.where(d > 0, (HI - c) / d, (LO - c) / d)
    t_ax = np.where(np.isfinite(t_ax) & (t_ax > 0), t_ax, np.inf)
    axis = np.argmin(t_ax, -1)
    t = np.take_along_axis(t_ax, axis[..., None], -1)[..., 0]
    p = c + t[..., None] * d
    side = np.take_along_axis(d, axis[..., None], -1)[..., 0] > 0
    face = axis * 2 + side  # 6 faces, each its own atlas cell
    other = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    s0 = np.take_along_axis(p - LO, other[..., :1], -1)[..., 0] * PX_PER_M
    s1 = np.take_along_axis(p - LO, other[..., 1:], -1)[..., 0] * PX_PER_M
    mx = (s0 + (face % 3) * CELL).astype(np.float32)
    my = (s1 + (face // 3) * CELL).astype(np.float32)
    rgb = cv2.remap(ATLAS, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return rgb, t.astype(np.float32)


class _KF:
    def __init__(self, i, T, K, w, h):
        self.id, self.world_from_camera, self.K = i, T, K
        self.rgb, self.depth = render(T, K, w, h)


W_, H_ = 640, 480
K_ = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def _scene():
    kfs = [_KF(i, look_at(np.array(e), np.array(tgt)), K_, W_, H_) for i, (e, tgt) in enumerate([
        ((0.0, 0.5, 1.2), (-2.0, -1.0, 1.0)), ((0.6, 0.0, 1.3), (-2.0, -1.6, 1.2)), ((0.2, 1.0, 1.1), (-2.0, 0.2, 0.9))])]
    T_goal = look_at(np.array([0.35, 0.45, 1.25]), np.array([-2.0, -0.9, 1.05]))
    goal, _ = render(T_goal, K_, W_, H_)
    return kfs, T_goal, goal


def test_recovers_a_known_pose_to_a_millimetre():
    cfg = KeyframePoseConfig()
    kfs, T_goal, goal = _scene()
    feats = [keyframe_features(k, cfg) for k in kfs]
    assert all(len(f.uv) > 500 for f in feats)
    # lifted keypoints lie on the walls (the depth is exact here)
    f = feats[0]
    assert (np.minimum(np.abs(f.X - LO), np.abs(f.X - HI)).min(1) < 2e-3).all()
    g = sift(goal, cfg.max_features, cfg.long_side)
    T, info = pose_from_keyframes(g, feats, K_, (W_, H_), cfg)
    assert T is not None, info
    assert info["result"] == "verified" and info["inliers"] >= cfg.min_inliers
    # the restarted RANSACs keep the fit with most inliers: never fewer than one RANSAC's
    T1, one = pose_from_keyframes(g, feats, K_, (W_, H_), cfg.model_copy(update={"ransac_restarts": 1}))
    assert cfg.ransac_restarts > 1 and T1 is not None and info["inliers"] >= one["inliers"]
    assert len([k for k, n in info["matches_per_keyframe"].items() if n > 20]) == 3  # all keyframes at once
    assert np.linalg.norm(T[:3, 3] - T_goal[:3, 3]) < 1e-3
    assert rotation_angle_deg(T[:3, :3], T_goal[:3, :3]) < 0.05
    assert consistent(T, T_goal, cfg) is None


def test_a_wrong_correspondence_set_is_refused():
    cfg = KeyframePoseConfig()
    kfs, T_goal, goal = _scene()
    feats = [keyframe_features(k, cfg) for k in kfs]
    uv, desc = sift(goal, cfg.max_features, cfg.long_side)
    ia, ib = mutual_matches(desc, feats[0].desc, cfg.ratio)
    X = feats[0].X[ib]
    ok_T, _ = solve_pose(uv[ia], X, K_, (W_, H_), cfg)
    assert ok_T is not None  # the true set is accepted ...
    rng = np.random.default_rng(0)
    T, info = solve_pose(uv[ia], X[rng.permutation(len(X))], K_, (W_, H_), cfg)  # ... shuffled, refused
    assert T is None and ("refused" in info["result"] or "no pose" in info["result"]), info
    # the true matches of a small corner of the image only: too little spread
    corner = np.flatnonzero((uv[ia, 0] < 80) & (uv[ia, 1] < 60))
    T, info = solve_pose(uv[ia][corner], X[corner], K_, (W_, H_), cfg.model_copy(update={"min_inliers": 6}))
    assert T is None, info
    # a pose far from its candidate place is inconsistent
    far = T_goal.copy()
    far[:3, 3] += [1.5, 0, 0]
    assert "moved" in consistent(ok_T, far, cfg)


def test_lifting_skips_depth_edges_and_holes():
    K = np.array([[100.0, 0, 9.5], [0, 100.0, 9.5], [0, 0, 1]])
    depth = np.full((20, 20), 2.0, np.float32)
    depth[:, 10:] = 3.0  # an edge between columns 9 and 10
    depth[0:3, 0:3] = 0.0  # a hole
    uv = np.array([[5.0, 10.0], [9.5, 10.0], [1.0, 1.0], [15.25, 4.5]])
    X, ok = lift_keypoints(uv, depth, K, np.eye(4), 0.03)
    assert ok.tolist() == [True, False, False, True]
    assert np.allclose(X[1], [(15.25 - 9.5) / 100 * 3.0, (4.5 - 9.5) / 100 * 3.0, 3.0])


def test_a_real_goal_between_two_real_keyframes(shelf):
    """7-Scenes frames (colour not registered to depth): keyframes 100 and 112, the goal 106 posed to
    a few centimetres against its recorded pose."""
    from shared.datasets import open_dataset

    ds = open_dataset(shelf("7scenes-redkitchen-400"), "7scenes")
    cfg = KeyframePoseConfig()
    feats = []
    for i in (100, 112):
        fr = ds[i]
        kf = type("KF", (), {"id": i, "rgb": fr.rgb, "depth": fr.depth, "K": fr.K, "world_from_camera": fr.world_from_camera})
        feats.append(keyframe_features(kf, cfg))
    g = ds[106]
    T, info = pose_from_keyframes(sift(g.rgb, cfg.max_features, cfg.long_side), feats, g.K, (g.width, g.height), cfg)
    assert T is not None, info
    assert np.linalg.norm(T[:3, 3] - g.world_from_camera[:3, 3]) < 0.03, info
    assert rotation_angle_deg(T[:3, :3], g.world_from_camera[:3, :3]) < 1.5


def test_the_stage_follows_the_scorer_methods_and_confirms_refinements(room_map, oracle, backbone, goal_views):
    """On the synthetic room's map: the stage wraps the scorer methods (not the peers), stops at once
    on this map (its keyframes do not match each other), and ungated keeps the method's name, reports per place, never leaves a pose worse than the ray stage's by more than
    noise, and after ``+refine`` the ray stage's pose stands unless a place verifies."""
    from services.localization.keyframe_pose import KeyframePosedLocalizer
    from services.localization.methods import make_localizer
    from services.localization.mapstate import MapContext

    ctx = MapContext(room_map.path, room_map.settings)
    s = room_map.settings.model_copy(deep=True)
    s.keyframe_pose.enabled = True
    loc = make_localizer("gauscoremap", ctx, oracle, backbone, s)
    assert isinstance(loc, KeyframePosedLocalizer) and loc.method == "gauscoremap"
    assert not isinstance(make_localizer("gaussnav", ctx, oracle, backbone, s), KeyframePosedLocalizer)
    assert not isinstance(make_localizer("gauscoremap", ctx, oracle, backbone, room_map.settings), KeyframePosedLocalizer)
    rgb, T = goal_views[1][0]
    base = make_localizer("gauscoremap", ctx, oracle, backbone, room_map.settings).localize(rgb, "chair", hfov_deg=75.0)
    # the simulator's keyframes do not match each other: the stage stops before the goal's SIFT
    e = loc.localize(rgb, "chair", hfov_deg=75.0)
    assert e.details["keyframe_pose"]["result"].startswith("skipped") and "goal_sift" not in e.compute
    assert np.array_equal(e.world_from_camera, base.world_from_camera)
    s.keyframe_pose.min_matching_pairs = 0.0  # the stage's wiring, ungated
    loc = make_localizer("gauscoremap", ctx, oracle, backbone, s)
    e = loc.localize(rgb, "chair", hfov_deg=75.0)
    kp = e.details["keyframe_pose"]
    assert "keyframe_pose" in e.timings_ms and "ray" in kp["places"] and e.method == "gauscoremap"
    err = lambda M: float(np.linalg.norm(M[:3, 3] - T[:3, 3]))  # noqa: E731
    if kp["result"] == "accepted":
        assert err(e.world_from_camera) < err(base.world_from_camera) + 0.02
        assert np.allclose(kp["previous_world_from_camera"], base.world_from_camera, atol=1e-5)
    else:
        assert np.array_equal(e.world_from_camera, base.world_from_camera)
    r = make_localizer("gauscoremap+refine", ctx, oracle, backbone, s).localize(rgb, "chair", hfov_deg=75.0)
    assert r.method == "gauscoremap+refine" and "refined" in r.details["keyframe_pose"]["places"]
    if r.details["keyframe_pose"]["result"] != "accepted":
        assert np.allclose(r.world_from_camera, base.world_from_camera)


class _Info:
    def __init__(self, kf):
        self.kf, self.id, self.world_from_camera, self.K = kf, kf.id, kf.world_from_camera, kf.K
        self.width, self.height = kf.rgb.shape[1], kf.rgb.shape[0]

    def load(self):
        return self.kf


class _Ctx:
    """What the stage reads of a map: its Gaussians (points on the box's walls), keyframes, a cache."""

    def __init__(self, kfs):
        from shared.gaussians import GaussianMap

        g = np.mgrid[-2:2.001:0.05, -2:2.001:0.05, 0:2.501:0.05].reshape(3, -1).T
        g = g[(np.minimum(np.abs(g - LO), np.abs(g - HI)).min(1) < 1e-6)]
        n = len(g)
        self.gmap = GaussianMap(g.astype(np.float32), np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                                np.full((n, 3), np.log(0.03), np.float32), np.full(n, 5.0, np.float32),
                                np.zeros((n, 3), np.float32))
        self.means = self.gmap.means
        self.keyframe_infos = [_Info(k) for k in kfs]
        self.md = type("MD", (), {"keyframe": staticmethod(lambda i: {k.id: k for k in kfs}[i])})
        self._cache = {}

    def cached(self, key, make):
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]


def test_a_wrong_ray_place_is_rescued_by_a_retrieval_place():
    """The ray stage put the camera at the other end of the room (looking at another wall): its
    keyframes do not match the goal, the place of the keyframe nearest by the global descriptor does,
    and the verified pose there wins; without retrieval places the ray pose stands."""
    from services.localization.keyframe_pose import KeyframePoser

    kfs, T_goal, goal = _scene()
    other = [(3, (-0.5, 0.0, 1.2), (2.0, 0.8, 1.0)), (4, (-0.8, -0.4, 1.3), (2.0, 0.0, 1.2))]
    kfs += [_KF(i, look_at(np.array(e), np.array(t)), K_, W_, H_) for i, e, t in other]
    for k in kfs:
        k.width, k.height = W_, H_
    ctx = _Ctx(kfs)
    T_wrong = look_at(np.array([-0.6, -0.2, 1.25]), np.array([2.0, 0.4, 1.1]))
    D = np.eye(5, dtype=np.float32)
    desc = np.float32([0.9, 0.1, 0.0, 0.3, 0.0])  # nearest: keyframe 0, then keyframe 3
    cfg = KeyframePoseConfig(retrieval_seeds=2)
    T, place, info = KeyframePoser(ctx, cfg).run(goal, K_, T_wrong, desc, (np.arange(5), D))
    assert T is not None and place == "retrieval:0", info
    assert info["places"]["ray"]["inliers"] == 0  # the other wall's keyframes did not verify
    assert np.linalg.norm(T[:3, 3] - T_goal[:3, 3]) < 2e-3
    T, place, info = KeyframePoser(ctx, cfg.model_copy(update={"retrieval_seeds": 0})).run(
        goal, K_, T_wrong, desc, (np.arange(5), D))
    assert T is None and list(info["places"]) == ["ray"] and info["result"].startswith("kept")


def _colour_keyframes(K_colour, rotvec):
    """Keyframes of the box room whose colour camera is not the posed one: rendered with ``K_colour``
    and rotated by ``rotvec`` from the recorded pose; returns (features, recorded poses)."""
    from services.localization.keyframe_pose import KeyframeFeatures

    R = cv2.Rodrigues(np.asarray(rotvec, np.float64).reshape(3, 1))[0]
    feats, poses = [], {}
    for i, (e, t) in enumerate([((0.0, 0.5, 1.2), (-2.0, -1.0, 1.0)), ((0.25, 0.3, 1.25), (-2.0, -1.3, 1.1)),
                                ((0.5, 0.1, 1.3), (-2.0, -1.6, 1.2)), ((0.15, 0.8, 1.15), (-2.0, -0.4, 0.95))]):
        T = look_at(np.array(e), np.array(t))
        colour = T.copy()
        colour[:3, :3] = T[:3, :3] @ R
        rgb, _ = render(colour, K_colour, W_, H_)
        uv, desc = sift(rgb, 1000, 640)
        feats.append(KeyframeFeatures(i, uv, np.clip(desc, 0, 255).astype(np.uint8), np.zeros((len(uv), 3))))
        poses[i] = T
    return feats, poses


def test_the_colour_camera_model_is_recovered_from_the_keyframes_alone():
    """Keyframes recorded with K 585 whose colour camera has focal 530, its principal point 12 px
    off and a 2 deg rotation (a depth-tracked sensor with a second colour camera): the recorded model
    leaves pixels of epipolar residual, the self-calibration recovers the colour camera; a consistent
    sensor calibrates to its recorded model."""
    from services.localization.colour_model import calibrate_colour_camera, keyframe_pair_matches

    K_rec = np.array([[585.0, 0, 319.5], [0, 585.0, 239.5], [0, 0, 1]])
    K_col = np.array([[530.0, 0, 319.5], [0, 530.0, 227.5], [0, 0, 1]])
    rv = np.radians(2.0) * np.array([0.8, 0.6, 0.0])
    feats, poses = _colour_keyframes(K_col, rv)
    pairs = keyframe_pair_matches(feats, poses)
    assert len(pairs) >= 3
    c = calibrate_colour_camera(pairs, K_rec)
    assert c.recorded_px > 1.0 and c.calibrated_px < 0.3, c.as_dict()
    assert abs(c.focal_px - 530.0) < 5.0 and c.rotation_deg > 1.0, c.as_dict()
    # a rotation about an image axis and a principal point shift nearly trade off: the rays tell
    ray = lambda Kc, r, uv: (cv2.Rodrigues(r.reshape(3, 1))[0] @ np.linalg.inv(Kc) @ uv.T).T  # noqa: E731
    uv = np.c_[np.mgrid[0:640:80, 0:480:80].reshape(2, -1).T, np.ones(48)]
    K_est = np.array([[c.focal_px, 0, c.cx], [0, c.focal_px, c.cy], [0, 0, 1]])
    ang = lambda a, b: np.degrees(np.arccos(np.clip((a * b).sum(1) / np.linalg.norm(a, axis=1)  # noqa: E731
                                                    / np.linalg.norm(b, axis=1), -1, 1))).max()
    truth = ray(K_col, rv, uv)
    off = ang(ray(K_rec, np.zeros(3), uv), truth)  # the recorded model: degrees off at the corners
    assert off > 3.0 and ang(ray(K_est, c.rotvec, uv), truth) < 0.1 * off, c.as_dict()
    feats, poses = _colour_keyframes(K_rec, np.zeros(3))
    c = calibrate_colour_camera(keyframe_pair_matches(feats, poses), K_rec)
    # nearly parallel keyframes leave a small rotation / principal point trade-off: the residual tells
    assert c.recorded_px < 0.3 and c.calibrated_px > 0.5 * c.recorded_px, c.as_dict()
    assert abs(c.focal_px - 585.0) < 5.0 and c.rotation_deg < 0.5, c.as_dict()


def test_the_stage_stops_on_a_map_whose_keyframes_do_not_match_each_other():
    """The box room's textured keyframes match their neighbours (the stage runs); the same room with
    flat walls gives SIFT nothing: the stage stops before the goal's SIFT, the ray pose stands."""
    from services.localization.keyframe_pose import KeyframePoser

    kfs, T_goal, goal = _scene()
    for k in kfs:
        k.width, k.height = W_, H_
    poser = KeyframePoser(_Ctx(kfs), KeyframePoseConfig(retrieval_seeds=0))
    ok, share = poser.matchable()
    assert ok and share == 1.0
    T, _, info = poser.run(goal, K_, T_goal)
    assert T is not None and info["result"] == "accepted"
    for k in kfs:
        k.rgb = np.full_like(k.rgb, 128)
    poser = KeyframePoser(_Ctx(kfs), KeyframePoseConfig(retrieval_seeds=0))
    compute: dict = {}
    T, _, info = poser.run(goal, K_, T_goal, compute=compute)
    assert T is None and info["result"].startswith("skipped") and "goal_sift" not in compute, info
