"""Pure ray geometry of the local scoring stage (paper §3.4, 6DGS).

Everything here works on plain numpy arrays in the world frame (REP-103, metres) and optical cameras
(x right, y down, z forward; ``world_from_camera`` 4x4):

* :func:`estimate_normals` / :func:`orient_normals`: a normal per Gaussian by PCA over its nearest
  centres, turned toward the side the keyframe cameras observed.
* :func:`sample_rays`: rays cast from the normal-facing half of each Gaussian's 1-sigma ellipsoid
  surface: origin on the surface, direction radial (``R u`` for a unit local vector ``u``), colour of
  the Gaussian's spherical harmonics seen along the ray.
* :func:`triangulate` / :func:`triangulate_robust`: least-squares intersection of lines, with a
  guard that refuses sets that do not determine a point (:class:`DegenerateRaysError`).
* :func:`sixdgs_target`: the per-ray training target, limited to the camera's field of view (and,
  with a depth image, to what the camera actually sees).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from services.localization.errors import DegenerateRaysError, InvalidInputError

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def _points(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InvalidInputError(f"{name} must have shape [N, 3], got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{name} has non-finite values")
    return a


def _unit(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


# ------------------------------------------------------------------------------------------- cameras
@dataclass(frozen=True)
class CameraView:
    """A pinhole camera that observed the map: pose, intrinsics, size and optionally its depth image."""

    world_from_camera: np.ndarray  # 4x4 optical camera -> world
    K: np.ndarray  # 3x3
    width: int
    height: int
    depth: np.ndarray | None = None  # HxW float32 metres (0 / NaN invalid)

    @property
    def centre(self) -> np.ndarray:
        return np.asarray(self.world_from_camera, dtype=np.float64)[:3, 3]


def project_to_camera(points: np.ndarray, world_from_camera: np.ndarray, K: np.ndarray, width: int,
                      height: int, min_depth: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates ``uv[N,2]``, optical depths ``z[N]`` and an in-image mask ``[N]`` of world points."""
    T = np.asarray(world_from_camera, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    pc = (np.asarray(points, dtype=np.float64) - t) @ R  # camera_from_world applied: R^T (p - t)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[:, 0] / z + K[0, 2]
        v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    inside = (z > min_depth) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    return np.stack([u, v], axis=1), z, inside


def visible_mask(points: np.ndarray, cam: CameraView, *, max_depth: float = np.inf, depth_tol: float = 0.1,
                 depth_rel_tol: float = 0.03, min_depth: float = 0.05) -> np.ndarray:
    """Points inside the camera's image (and, when ``cam.depth`` is given, not hidden behind the surface
    the depth image saw: ``z <= depth + depth_tol + depth_rel_tol * depth``; pixels without valid depth
    count as visible)."""
    uv, z, inside = project_to_camera(points, cam.world_from_camera, cam.K, cam.width, cam.height, min_depth)
    inside &= z < max_depth
    if cam.depth is not None and np.any(inside):
        D = np.asarray(cam.depth, dtype=np.float64)
        if D.shape != (cam.height, cam.width):
            raise InvalidInputError(f"depth has shape {D.shape}, camera is {cam.height}x{cam.width}")
        idx = np.flatnonzero(inside)
        ui = np.clip(np.rint(uv[idx, 0]).astype(np.int64), 0, cam.width - 1)
        vi = np.clip(np.rint(uv[idx, 1]).astype(np.int64), 0, cam.height - 1)
        d = D[vi, ui]
        ok = ~(np.isfinite(d) & (d > 0)) | (z[idx] <= d + depth_tol + depth_rel_tol * d)
        inside[idx[~ok]] = False
    return inside


# ------------------------------------------------------------------------------------------- normals
def estimate_normals(centres: np.ndarray, k: int = 20, chunk: int = 65536) -> np.ndarray:
    """Unit normals ``[N,3]``: the least-variance axis of each centre's ``k`` nearest centres (PCA).

    The sign is arbitrary; see :func:`orient_normals`. Needs at least 3 centres.
    """
    X = _points(centres, "centres")
    n = X.shape[0]
    if n < 3:
        raise InvalidInputError(f"need at least 3 centres to estimate normals, got {n}")
    kk = int(min(max(k, 3), n))
    tree = cKDTree(X)
    out = np.empty((n, 3), dtype=np.float64)
    for s in range(0, n, chunk):
        _, idx = tree.query(X[s:s + chunk], k=kk)
        nb = X[idx]  # [c, k, 3]
        nb = nb - nb.mean(axis=1, keepdims=True)
        C = np.einsum("nki,nkj->nij", nb, nb)
        _, vecs = np.linalg.eigh(C)
        out[s:s + chunk] = vecs[:, :, 0]  # eigenvector of the smallest eigenvalue
    return _unit(out)


def orient_normals(normals: np.ndarray, centres: np.ndarray, cameras: Sequence[CameraView], *,
                   max_cameras: int = 64, max_depth: float = 10.0, depth_tol: float = 0.1) -> np.ndarray:
    """Flip normals so that they face the cameras that observed their Gaussian.

    Each camera that sees a centre (inside its image, within ``max_depth``, not behind its depth
    image) votes with the cosine between the normal and the direction to the camera, weighted by
    1/distance. Centres no camera sees face their nearest camera centre. At most ``max_cameras``
    evenly spaced cameras vote.
    """
    Nrm = _points(normals, "normals")
    X = _points(centres, "centres")
    if Nrm.shape != X.shape:
        raise InvalidInputError(f"normals {Nrm.shape} and centres {X.shape} differ")
    if len(cameras) == 0:
        raise InvalidInputError("orient_normals needs at least one camera")
    cams = list(cameras)
    if len(cams) > max_cameras:
        pick = np.linspace(0, len(cams) - 1, max_cameras).round().astype(int)
        cams = [cams[i] for i in pick]
    vote = np.zeros(len(X))
    seen = np.zeros(len(X), dtype=bool)
    for cam in cams:
        vis = visible_mask(X, cam, max_depth=max_depth, depth_tol=depth_tol)
        if not np.any(vis):
            continue
        to_cam = cam.centre[None, :] - X[vis]
        dist = np.linalg.norm(to_cam, axis=1)
        cos = np.einsum("ij,ij->i", Nrm[vis], to_cam) / np.maximum(dist, 1e-9)
        vote[vis] += cos / np.maximum(dist, 0.1)
        seen[vis] = True
    if not np.all(seen):
        centres_cam = np.stack([c.centre for c in cameras])
        _, j = cKDTree(centres_cam).query(X[~seen], k=1)
        vote[~seen] = np.einsum("ij,ij->i", Nrm[~seen], centres_cam[j] - X[~seen])
    out = Nrm.copy()
    out[vote < 0] *= -1.0
    return out


# ---------------------------------------------------------------------------------------------- rays
@dataclass
class RaySet:
    """Rays in the world frame: ``origins[R,3]``, unit ``directions[R,3]``, ``colours[R,3]`` in [0, 1]
    and the index of the Gaussian each ray comes from (``gaussian_ids[R]``, int64)."""

    origins: np.ndarray
    directions: np.ndarray
    colours: np.ndarray
    gaussian_ids: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.gaussian_ids)
        for name in ("origins", "directions", "colours"):
            a = getattr(self, name)
            if a.shape != (n, 3):
                raise InvalidInputError(f"RaySet.{name} has shape {a.shape}, expected ({n}, 3)")

    def __len__(self) -> int:
        return int(len(self.gaussian_ids))

    def subset(self, idx) -> "RaySet":
        return RaySet(self.origins[idx], self.directions[idx], self.colours[idx], self.gaussian_ids[idx])

    @staticmethod
    def concat(sets: Sequence["RaySet"]) -> "RaySet":
        if not sets:
            return RaySet.empty()
        return RaySet(*(np.concatenate([getattr(s, f) for s in sets]) for f in
                        ("origins", "directions", "colours", "gaussian_ids")))

    @staticmethod
    def empty() -> "RaySet":
        z = np.zeros((0, 3), np.float32)
        return RaySet(z, z.copy(), z.copy(), np.zeros(0, np.int64))


def eval_sh_colour(sh_dc: np.ndarray, sh_rest: np.ndarray | None, view_dirs: np.ndarray) -> np.ndarray:
    """RGB in [0, 1] of real spherical harmonics (degree <= 3, the 3DGS convention) along unit
    ``view_dirs[N,3]`` (direction from the viewer to the Gaussian). ``sh_dc[N,3]``,
    ``sh_rest[N,K,3]`` coefficient-major or None (degree 0)."""
    c = SH_C0 * np.asarray(sh_dc, dtype=np.float64)
    if sh_rest is not None and sh_rest.shape[1] > 0:
        sh = np.asarray(sh_rest, dtype=np.float64)
        x, y, z = (view_dirs[:, i:i + 1] for i in range(3))
        K = sh.shape[1]
        c = c - SH_C1 * y * sh[:, 0] + SH_C1 * z * sh[:, 1] - SH_C1 * x * sh[:, 2]
        if K >= 8:
            xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
            c = (c + SH_C2[0] * xy * sh[:, 3] + SH_C2[1] * yz * sh[:, 4] + SH_C2[2] * (2 * zz - xx - yy) * sh[:, 5]
                 + SH_C2[3] * xz * sh[:, 6] + SH_C2[4] * (xx - yy) * sh[:, 7])
            if K >= 15:
                c = (c + SH_C3[0] * y * (3 * xx - yy) * sh[:, 8] + SH_C3[1] * xy * z * sh[:, 9]
                     + SH_C3[2] * y * (4 * zz - xx - yy) * sh[:, 10] + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[:, 11]
                     + SH_C3[4] * x * (4 * zz - xx - yy) * sh[:, 12] + SH_C3[5] * z * (xx - yy) * sh[:, 13]
                     + SH_C3[6] * x * (xx - 3 * yy) * sh[:, 14])
    return np.clip(c + 0.5, 0.0, 1.0)


@dataclass
class RaySource:
    """What ray sampling needs of a Gaussian map (world frame): centres, world-from-local rotations,
    1-sigma scales, oriented normals, SH coefficients. Build it once per map with
    :func:`services.localization.mapdata.ray_source_from_map`."""

    means: np.ndarray  # [N,3] float64
    rotations: np.ndarray  # [N,3,3]
    scales: np.ndarray  # [N,3] metres
    normals: np.ndarray  # [N,3] unit, facing the observed side
    sh_dc: np.ndarray  # [N,3]
    sh_rest: np.ndarray | None = None  # [N,K,3]
    valid: np.ndarray | None = None  # [N] bool: Gaussians rays may start from

    def __post_init__(self) -> None:
        n = len(self.means)
        if self.rotations.shape != (n, 3, 3) or self.scales.shape != (n, 3) or self.normals.shape != (n, 3) \
                or self.sh_dc.shape != (n, 3):
            raise InvalidInputError("RaySource arrays disagree in length or shape")
        if self.valid is None:
            self.valid = np.ones(n, dtype=bool)

    def __len__(self) -> int:
        return int(len(self.means))


def sample_hemisphere(normals: np.ndarray, n_per: int, rng: np.random.Generator) -> np.ndarray:
    """``[M, n_per, 3]`` unit directions uniform on the half-sphere around each normal."""
    v = rng.standard_normal((normals.shape[0], n_per, 3))
    v = _unit(v)
    s = np.einsum("mkj,mj->mk", v, normals)
    v[s < 0] *= -1.0
    return v


def sample_rays(src: RaySource, gaussian_ids: np.ndarray, rays_per_gaussian: int, rng: np.random.Generator,
                *, max_offset: float = 0.1, directions: np.ndarray | None = None) -> RaySet:
    """Rays from the normal-facing side of the 1-sigma ellipsoids of ``gaussian_ids``.

    Directions ``d`` are uniform on the hemisphere of the Gaussian's normal (or given as
    ``directions[M, n, 3]``); the origin is the ellipsoid surface point along the radial direction,
    ``mu + R diag(s) R^T d`` (scales clipped to ``max_offset`` metres); the colour is the Gaussian's SH
    evaluated for a viewer looking along ``-d``.
    """
    gid = np.asarray(gaussian_ids, dtype=np.int64).reshape(-1)
    if gid.size == 0:
        return RaySet.empty()
    if gid.min() < 0 or gid.max() >= len(src):
        raise InvalidInputError("gaussian_ids out of range")
    n = int(rays_per_gaussian) if directions is None else directions.shape[1]
    if n < 1:
        raise InvalidInputError("rays_per_gaussian must be >= 1")
    d = sample_hemisphere(src.normals[gid], n, rng) if directions is None else _unit(np.asarray(directions, float))
    R = src.rotations[gid]  # [M,3,3]
    s = np.minimum(src.scales[gid], max_offset)  # [M,3]
    local = np.einsum("mji,mkj->mki", R, d)  # R^T d
    origins = src.means[gid][:, None, :] + np.einsum("mij,mkj->mki", R, local * s[:, None, :])
    gid_r = np.repeat(gid, n)
    d_flat = d.reshape(-1, 3)
    rest = None if src.sh_rest is None else src.sh_rest[gid_r]
    col = eval_sh_colour(src.sh_dc[gid_r], rest, -d_flat)
    return RaySet(origins.reshape(-1, 3).astype(np.float32), d_flat.astype(np.float32),
                  col.astype(np.float32), gid_r)


def rays_toward(src: RaySource, gaussian_ids: np.ndarray, targets: np.ndarray, *, max_offset: float = 0.1) -> RaySet:
    """One ray per Gaussian pointing at a per-ray world point ``targets[M,3]`` (used to re-cast rays at a
    first pose estimate); rays whose direction would leave the normal-facing side are dropped."""
    gid = np.asarray(gaussian_ids, dtype=np.int64).reshape(-1)
    d = _unit(np.asarray(targets, dtype=np.float64).reshape(-1, 3) - src.means[gid])
    keep = np.einsum("ij,ij->i", d, src.normals[gid]) > 0
    if not np.any(keep):
        return RaySet.empty()
    return sample_rays(src, gid[keep], 1, np.random.default_rng(0), max_offset=max_offset,
                       directions=d[keep][:, None, :])


# ------------------------------------------------------------------------------------- triangulation
def ray_point_distance(point: np.ndarray, origins: np.ndarray, dirs: np.ndarray, half_line: bool = False) -> np.ndarray:
    """Distance ``[R]`` from ``point`` to each line (or half-line ``o + s d, s >= 0``)."""
    p = np.asarray(point, dtype=np.float64).reshape(1, 3)
    o = np.asarray(origins, dtype=np.float64)
    d = _unit(np.asarray(dirs, dtype=np.float64))
    v = p - o
    s = np.einsum("ij,ij->i", v, d)
    if half_line:
        s = np.maximum(s, 0.0)
    return np.linalg.norm(v - s[:, None] * d, axis=1)


def triangulate(origins: np.ndarray, dirs: np.ndarray, weights: np.ndarray | None = None, *,
                min_rays: int = 2, min_eig_ratio: float = 1e-5) -> np.ndarray:
    """Least-squares intersection of lines ``o_i + s d_i``: the point minimising
    ``sum_i w_i |(I - d_i d_i^T)(p - o_i)|^2``, i.e. ``p = (sum w (I - d d^T))^-1 sum w (I - d d^T) o``.

    Raises :class:`DegenerateRaysError` for fewer than ``min_rays`` rays of positive weight, or when the
    normal matrix is near singular (smallest / largest eigenvalue < ``min_eig_ratio``: parallel rays);
    no ridge is added (a ridge pulls the answer toward the origins).
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3 or d.shape != o.shape:
        raise InvalidInputError(f"origins {o.shape} and dirs {d.shape} must both be [R, 3]")
    w = np.ones(len(o)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape[0] != len(o):
        raise InvalidInputError(f"{w.shape[0]} weights for {len(o)} rays")
    finite = np.all(np.isfinite(o), axis=1) & np.all(np.isfinite(d), axis=1) & np.isfinite(w)
    nd = np.linalg.norm(d, axis=1)
    use = finite & (w > 0) & (nd > 1e-12)
    if int(use.sum()) < max(2, min_rays):
        raise DegenerateRaysError(f"{int(use.sum())} usable rays (finite, positive weight); need {max(2, min_rays)}")
    o, d, w = o[use], d[use] / nd[use, None], w[use]
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # [R,3,3]
    A = np.einsum("r,rij->ij", w, P)
    b = np.einsum("r,rij,rj->i", w, P, o)
    ev = np.linalg.eigvalsh(A)
    if not ev[-1] > 0 or ev[0] < min_eig_ratio * ev[-1]:
        raise DegenerateRaysError(
            f"rays do not determine a point (eigenvalues of the normal matrix {ev.tolist()}; "
            f"ratio {ev[0] / max(ev[-1], 1e-300):.2e} < {min_eig_ratio:g}: rays (near) parallel)")
    return np.linalg.solve(A, b)


def triangulate_robust(origins: np.ndarray, dirs: np.ndarray, weights: np.ndarray | None = None, *,
                       iters: int = 3, min_scale: float = 0.05, min_eig_ratio: float = 1e-5) -> np.ndarray:
    """:func:`triangulate`, then ``iters`` re-weighted solves with Cauchy weights
    ``1 / (1 + (r / c)^2)`` on each ray's distance ``r`` to the current point, ``c = max(1.5 median r,
    min_scale)``; outlier rays (those from the wrong place) lose their pull."""
    w0 = np.ones(len(origins)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    p = triangulate(origins, dirs, w0, min_eig_ratio=min_eig_ratio)
    for _ in range(max(0, iters)):
        r = ray_point_distance(p, origins, dirs)
        c = max(1.5 * float(np.median(r[w0 > 0])) if np.any(w0 > 0) else min_scale, min_scale)
        w = w0 / (1.0 + (r / c) ** 2)
        try:
            p = triangulate(origins, dirs, w, min_eig_ratio=min_eig_ratio)
        except DegenerateRaysError:
            break
    return p


# ------------------------------------------------------------------------------------- training target
def sixdgs_target(origins: np.ndarray, dirs: np.ndarray, world_from_camera: np.ndarray, K: np.ndarray,
                  width: int, height: int, *, scale: float = 0.5, fov_limited: bool = True,
                  depth: np.ndarray | None = None, depth_tol: float = 0.1, n_patches: int | None = None,
                  min_depth: float = 0.05) -> np.ndarray:
    """The 6DGS training target of each ray for one posed image: ``1 - tanh(d / scale)`` where ``d`` is
    the distance from the camera centre to the ray (as a half-line from its origin, so a ray pointing
    away from the camera scores by its origin's distance), and 0 for rays whose origin the camera does
    not see.

    ``fov_limited`` (default) counts an origin as seen when it projects inside the image in front of
    the camera; with ``depth`` (HxW metres) also when it is not hidden behind the observed surface.
    Without ``fov_limited`` the reference 6DGS rule applies: any origin in front of the camera.
    With ``n_patches`` the targets are rescaled to sum to it (the scores' sum under softmax-over-rays
    attention); an all-zero target stays zero.
    """
    if scale <= 0:
        raise InvalidInputError(f"target scale must be > 0, got {scale}")
    o = np.asarray(origins, dtype=np.float64)
    c = np.asarray(world_from_camera, dtype=np.float64)[:3, 3]
    dist = ray_point_distance(c, o, dirs, half_line=True)
    t = 1.0 - np.tanh(dist / scale)
    if fov_limited:
        cam = CameraView(np.asarray(world_from_camera, dtype=np.float64), np.asarray(K, dtype=np.float64),
                         int(width), int(height), depth)
        seen = visible_mask(o, cam, depth_tol=depth_tol, min_depth=min_depth)
    else:
        _, z, _ = project_to_camera(o, world_from_camera, K, width, height, min_depth)
        seen = z > min_depth
    t = np.where(seen, t, 0.0)
    if n_patches is not None:
        s = t.sum()
        if s > 0:
            t = t * (float(n_patches) / s)
    return t
