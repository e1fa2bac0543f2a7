"""A small synthetic Gaussian room for localization tests (test helper, not product code; the tests get
it as the ``sr`` fixture of conftest.py).

A 6 m x 4 m room (floor z = 0, walls 2.4 m) made of flat Gaussians with procedural textures, and two
boxes of the same "class" that differ in colour pattern, plus a table. Keyframes and goal views are
rendered from the map with the mapping renderer, so images, depth and poses agree exactly. Below the
room: a small map directory of it (keyframes rendered with the mapping renderer), a lifted field made
from the room's ground-truth labels in the oracle encoder's feature space (the lifting stage's output,
built directly: lifting has its own tests), and tiny training settings.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.gaussians import GaussianMap
from shared.geometry import intrinsics_from_hfov, look_at


def _quat_wxyz_from_R(R: np.ndarray) -> np.ndarray:
    from shared.geometry import quat_xyzw_to_wxyz, rotmat_to_quat_xyzw

    return quat_xyzw_to_wxyz(rotmat_to_quat_xyzw(R))


def _plane(origin, u, v, nu, nv, step, colour_fn, rng):
    """Flat Gaussians on the rectangle origin + a u + b v, a in [0, nu], b in [0, nv] (metres)."""
    u = np.asarray(u, float)
    v = np.asarray(v, float)
    a = np.arange(step / 2, nu, step)
    b = np.arange(step / 2, nv, step)
    A, B = np.meshgrid(a, b, indexing="ij")
    A = A.ravel() + rng.uniform(-0.15, 0.15, A.size) * step
    B = B.ravel() + rng.uniform(-0.15, 0.15, B.size) * step
    P = np.asarray(origin, float) + A[:, None] * u + B[:, None] * v
    n = np.cross(u, v)
    R = np.stack([u, v, n], axis=1)
    q = np.tile(_quat_wxyz_from_R(R), (len(P), 1))
    scales = np.tile([0.6 * step, 0.6 * step, 0.002], (len(P), 1))
    return P, colour_fn(A, B), scales, q


def _checker(c1, c2, size):
    def f(a, b):
        k = (np.floor(a / size) + np.floor(b / size)) % 2
        return np.where(k[:, None] > 0, np.asarray(c1, float), np.asarray(c2, float))
    return f


def _noise_tex(base, rng, amp=0.25, freq=3.0):
    ph = rng.uniform(0, 2 * np.pi, 4)
    fr = rng.uniform(0.5, 1.5, 4) * freq

    def f(a, b):
        t = (np.sin(fr[0] * a + ph[0]) * np.sin(fr[1] * b + ph[1]) + 0.5 * np.sin(fr[2] * (a + b) + ph[2])
             + 0.5 * np.sin(fr[3] * (a - 2 * b) + ph[3]))
        c = np.asarray(base, float)[None] * (1 + amp * t[:, None] / 2)
        return np.clip(c, 0, 1)
    return f


def _stripes(c1, c2, width):
    def f(a, b):
        k = np.floor(b / width) % 2
        return np.where(k[:, None] > 0, np.asarray(c1, float), np.asarray(c2, float))
    return f


def _box(lo, hi, step, tex, rng):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    d = hi - lo
    faces = [
        (lo, [1, 0, 0], [0, 0, 1], d[0], d[2]),  # y = lo (normal -y ... see orientation below)
        ([lo[0], hi[1], lo[2]], [0, 0, 1], [1, 0, 0], d[2], d[0]),
        (lo, [0, 0, 1], [0, 1, 0], d[2], d[1]),
        ([hi[0], lo[1], lo[2]], [0, 1, 0], [0, 0, 1], d[1], d[2]),
        ([lo[0], lo[1], hi[2]], [1, 0, 0], [0, 1, 0], d[0], d[1]),
    ]
    parts = [_plane(o, u, v, nu, nv, step, tex, rng) for o, u, v, nu, nv in faces]
    return [np.concatenate(x) for x in zip(*parts)]


@dataclass
class SynthRoom:
    gmap: GaussianMap
    labels: np.ndarray  # per Gaussian: 0 background, 1 object A, 2 object B, 3 table
    objects: dict  # label -> (lo, hi)


def make_room(seed: int = 0, step: float = 0.05) -> SynthRoom:
    rng = np.random.default_rng(seed)
    parts, labels = [], []

    def add(p, lab):
        parts.append(p)
        labels.append(np.full(len(p[0]), lab))

    L, W, H = 6.0, 4.0, 2.4
    add(_plane([0, 0, 0], [1, 0, 0], [0, 1, 0], L, W, step, _checker([0.75, 0.7, 0.6], [0.45, 0.4, 0.35], 0.5), rng), 0)
    add(_plane([0, 0, 0], [0, 0, 1], [1, 0, 0], H, L, step, _noise_tex([0.6, 0.65, 0.8], rng), rng), 0)  # y = 0
    add(_plane([0, W, 0], [1, 0, 0], [0, 0, 1], L, H, step, _noise_tex([0.8, 0.7, 0.5], rng), rng), 0)  # y = W
    add(_plane([0, 0, 0], [0, 1, 0], [0, 0, 1], W, H, step, _stripes([0.9, 0.9, 0.85], [0.5, 0.6, 0.5], 0.3), rng), 0)
    add(_plane([L, 0, 0], [0, 0, 1], [0, 1, 0], H, W, step, _noise_tex([0.7, 0.5, 0.5], rng, freq=5), rng), 0)
    # two same-class "chairs" (boxes) that differ in pattern, and a table
    A = ([1.2, 1.0, 0.0], [1.7, 1.5, 0.9])
    B = ([4.3, 2.6, 0.0], [4.8, 3.1, 0.9])
    T = ([2.6, 2.9, 0.0], [3.6, 3.6, 0.75])
    add(_box(*A, step * 0.6, _stripes([0.8, 0.1, 0.1], [0.95, 0.85, 0.2], 0.12), rng), 1)
    add(_box(*B, step * 0.6, _checker([0.1, 0.2, 0.8], [0.9, 0.9, 0.9], 0.15), rng), 2)
    add(_box(*T, step * 0.8, _noise_tex([0.4, 0.25, 0.1], rng, freq=8), rng), 3)
    P, C, S, Q = (np.concatenate(x) for x in zip(*parts))
    gm = GaussianMap.from_activated(P, C, S, opacities=0.95, quats_wxyz=Q.astype(np.float32))
    return SynthRoom(gm, np.concatenate(labels), {1: A, 2: B, 3: T})


def keyframe_poses(n: int = 48, seed: int = 0, height: float = 1.25) -> list[np.ndarray]:
    """Cameras on a loop through the room, looking outward / along the walls (a survey)."""
    rng = np.random.default_rng(seed)
    poses = []
    for i in range(n):
        t = 2 * np.pi * i / n
        c = np.array([3.0 + 1.6 * np.cos(t), 2.0 + 0.9 * np.sin(t), height])
        yaw = t + np.pi / 2 + rng.uniform(-0.9, 0.9) + (np.pi if i % 2 else 0.0)
        tgt = c + np.array([np.cos(yaw), np.sin(yaw), rng.uniform(-0.35, -0.1)])
        poses.append(look_at(c, tgt))
    return poses


def goal_poses(room: SynthRoom, label: int, n: int, seed: int = 1) -> list[np.ndarray]:
    """Cameras 0.8-1.8 m from an object at 0.8-1.5 m height, looking at it (IIN-like goal views)."""
    rng = np.random.default_rng(seed)
    lo, hi = (np.asarray(x) for x in room.objects[label])
    c = 0.5 * (lo + hi)
    out = []
    while len(out) < n:
        ang = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(0.9, 1.8)
        eye = np.array([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang), rng.uniform(0.8, 1.5)])
        if not (0.3 < eye[0] < 5.7 and 0.3 < eye[1] < 3.7):
            continue
        tgt = c + rng.uniform(-0.15, 0.15, 3)
        out.append(look_at(eye, tgt))
    return out


def render_view(gmap: GaussianMap, T: np.ndarray, width: int = 160, height: int = 120, hfov: float = 75.0):
    from shared.render.api import render_numpy

    K = intrinsics_from_hfov(width, height, hfov)
    rgb, depth, _ = render_numpy(gmap, T, K, width, height, background=(0.0, 0.0, 0.0))
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8), depth, K

def _classes():
    from shared.categories import SEMANTIC_CLASSES

    return SEMANTIC_CLASSES


CLASSES = _classes()
# synthroom labels: 0 background (a wall), 1 / 2 the two "chairs", 3 the table
LABEL_TO_CLASS = np.array([CLASSES.index("wall"), CLASSES.index("chair"), CLASSES.index("chair"), CLASSES.index("table")])
W, H, HFOV = 160, 120, 75.0


def lifted_field_from_labels(md, room, encoder, noise: float = 0.05, seed: int = 0, blur: float = 0.8):
    """One-hot class features of the room's labels, blurred toward "wall" away from each object's top
    centre (as a lifted field blends an object's edges with its surroundings), plus noise."""
    from shared.field import FeatureField, Projection, save_field

    labels = room.labels
    P = room.gmap.means.astype(np.float64)
    rng = np.random.default_rng(seed)
    C = encoder.feature_dim
    F = np.zeros((len(labels), C), np.float32)
    F[np.arange(len(labels)), LABEL_TO_CLASS[labels]] = 1.0
    for lab, (lo, hi) in room.objects.items():
        m = labels == lab
        core = (np.asarray(lo, float) + np.asarray(hi, float)) / 2
        core[2] = hi[2]
        d = np.linalg.norm(P[m] - core, axis=1)
        F[m, CLASSES.index("wall")] += blur * d / max(d.max(), 1e-9)
    F += rng.uniform(0, noise, F.shape).astype(np.float32)
    f = FeatureField(encoder.identity, Projection.identity(C), F.astype(np.float16), np.ones(len(labels), np.float32),
                     np.full(len(labels), -1, np.int64), np.arange(3), 0.05, md.version)
    save_field(md, f)
    md.set_status("lifting", "done", map_version=md.version, encoder=encoder.identity.describe())
    return f


def build_room_map(path, n_keyframes: int = 20, lifted: bool = True, encoder=None):
    from shared.mapdir import MapDir

    room = make_room(seed=0, step=0.07)
    md = MapDir.create(path, map_id=Path(path).name)
    md.save_gaussians(room.gmap)
    for i, T in enumerate(keyframe_poses(n_keyframes)):
        rgb, depth, K = render_view(room.gmap, T, W, H, HFOV)
        md.add_keyframe(rgb, depth, K, T, stamp_ns=1000 + i, kf_id=i)
    md.set_status("mapping", "done", version=md.version)
    if lifted:
        lifted_field_from_labels(md, room, encoder)
    return MapDir.open(path), room


def tiny_settings(**train):
    from services.localization.config import LocalizationSettings

    s = LocalizationSettings()
    s.train.iterations = train.get("iterations", 40)
    s.train.time_budget_s = train.get("time_budget_s", 20.0)
    s.train.rays_per_step = 2048
    s.train.images_per_step = 2
    s.train.pretrained = None
    s.rays.dense_rays = 4096
    s.rays.recast_rays = 2048
    s.rays.sparse_rays_per_region = 768
    s.gaussnav.views_per_instance = 4
    # a caller's category takes the paper's path here (its regions only, the sparse pass, the dense pass),
    # which these tests take apart; the default open selection with a category is tested in
    # test_selection.py and runs in the end-to-end test
    s.open_category.with_category = False
    # the keyframe-matching final stage replaces the ray stages' pose these tests take apart; it is
    # tested in test_keyframe_pose.py
    s.keyframe_pose.enabled = False
    return s


