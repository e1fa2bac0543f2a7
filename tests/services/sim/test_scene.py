"""Scene rendering, persistence and mesh import."""

from __future__ import annotations

import numpy as np
import pytest

from services.sim.mesh import MeshBuilder
from services.sim.scene import Scene, SceneError, scene_from_arrays
from services.sim.textures import Material
from shared.geometry import camera_pose_from_base, intrinsics_from_hfov, look_at


def _quad(x0, x1, y0, y1, z):
    V = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], np.float32)
    return V, np.array([[0, 1, 2], [0, 2, 3]])


def test_depth_of_a_tilted_plane_matches_the_analytic_z_depth_to_1mm():
    # plane through p0 with normal n; a big square so that it fills the view
    n = np.array([-0.8, 0.1, 0.3])
    n /= np.linalg.norm(n)
    p0 = np.array([3.0, 0.2, 1.0])
    u = np.cross(n, [0, 0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    c = [p0 + 20 * (a * u + b * v) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    scene = scene_from_arrays(np.array(c), np.array([[0, 1, 2], [0, 2, 3]]))
    K = intrinsics_from_hfov(160, 120, 70.0)
    T = camera_pose_from_base(0.3, -0.1, 0.2, 1.2, -0.15)
    r = scene.render(K, 160, 120, T)
    # analytic: ray x_cam = z * K^-1 [u, v, 1]; plane n . (o + R x_cam - p0) = 0
    uu, vv = np.meshgrid(np.arange(160.0), np.arange(120.0))
    d_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
    d_w = d_cam @ T[:3, :3].T
    z = (n @ (p0 - T[:3, 3])) / (d_w @ n)
    assert r.hit.all()
    assert np.abs(r.depth - z).max() < 1e-3
    assert r.rgb.dtype == np.uint8 and r.rgb.shape == (120, 160, 3)


def test_ids_colours_and_depth_range():
    b = MeshBuilder()
    b.box((6, 6, 0.1), (0, 0, -0.05), Material("tiles", (0.8, 0.8, 0.8), (0.2, 0.2, 0.2), 0.3, p1=0.01), semantic=12)
    b.box((0.5, 0.5, 1.0), (2.0, 0.0, 0.5), Material("print", (0.9, 0.1, 0.1), (0.1, 0.1, 0.9), 0.2, seed=3),
          instance=7, semantic=3)
    a = b.arrays()
    scene = Scene(a["vertices"], a["triangles"], a["vertex_uv"], a["tri_material"], a["tri_instance"], a["tri_semantic"],
                  b.table.materials)
    K = intrinsics_from_hfov(128, 96, 60.0)
    T = look_at([0.0, 0.0, 1.0], [2.0, 0.0, 0.5])
    r = scene.render(K, 128, 96, T)
    box = r.instance == 7
    assert box[48, 64] and box.sum() > 200
    assert set(np.unique(r.semantic[box])) == {3}
    assert set(np.unique(r.semantic[~box & r.hit])) == {12}
    # the centre pixel sees the box's front face (plane x = 1.75): analytic z-depth
    d = np.linalg.inv(K) @ np.array([64.0, 48.0, 1.0])
    dw = T[:3, :3] @ d
    assert abs(float(r.depth[48, 64]) - (1.75 - T[0, 3]) / dw[0]) < 1e-3
    # textures make features: colour varies inside the box
    assert r.rgb[box].std(axis=0).max() > 10
    lim = scene.render(K, 128, 96, T, min_depth=0.5, max_depth=2.0)
    assert (lim.depth[lim.depth > 0] <= 2.0).all() and (lim.depth == 0).sum() > (r.depth == 0).sum()
    no_rgb = scene.render(K, 128, 96, T, rgb=False)
    assert no_rgb.rgb is None and np.array_equal(no_rgb.depth, r.depth)


def test_bad_inputs_raise_typed_errors(tmp_path):
    scene = scene_from_arrays(*_quad(-1, 1, -1, 1, 0.0))
    with pytest.raises(SceneError):
        scene.render(np.eye(2), 10, 10, np.eye(4))
    with pytest.raises(SceneError):
        scene.render(intrinsics_from_hfov(10, 10, 60), 10, 10, np.full((4, 4), np.nan))
    with pytest.raises(SceneError):
        Scene.load(tmp_path)
    with pytest.raises(SceneError):
        scene_from_arrays(np.zeros((3, 3)), np.array([[0, 1, 5]]))
    with pytest.raises(SceneError):
        Scene.from_mesh(tmp_path / "missing.ply")


def test_save_load_round_trip_renders_identically(small_home, tmp_path):
    d = small_home.save(tmp_path / "home")
    for f in ("scene.json", "objects.json", "geometry.npz", "mesh.ply", "topdown.png"):
        assert (d / f).is_file()
    back = Scene.load(d)
    assert [o.to_dict() for o in back.objects] == [o.to_dict() for o in small_home.objects]
    assert len(back.rooms) == len(small_home.rooms) and len(back.doors) == len(small_home.doors)
    fs = small_home.free_space()
    xy = fs.cells_xy(fs.largest_component())[0]
    K = intrinsics_from_hfov(96, 72, 79)
    T = camera_pose_from_base(xy[0], xy[1], 0.7, 1.31)
    a, b = small_home.render(K, 96, 72, T), back.render(K, 96, 72, T)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth) and np.array_equal(a.instance, b.instance)
    # the PLY is a standard mesh with baked colours
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(d / "mesh.ply"))
    assert len(m.triangles) == len(small_home.triangles) and m.has_vertex_colors()


def test_replica_mesh_scene_matches_the_real_depth(replica_dir):
    from shared.datasets import open_dataset

    scene = Scene.from_mesh(replica_dir / "office0_mesh.ply")
    W = np.asarray(scene.meta["world_from_source"])
    lo, _ = scene.bounds
    assert -0.1 < lo[2] < 0.05  # floor moved to z = 0
    ds = open_dataset(replica_dir / "office0", "replica")
    f = ds[0]
    s = 4  # a quarter-resolution render is enough for the comparison
    K = f.K.copy()
    K[:2] /= s
    K[0, 2] = (f.K[0, 2] + 0.5) / s - 0.5
    K[1, 2] = (f.K[1, 2] + 0.5) / s - 0.5
    r = scene.render(K, f.width // s, f.height // s, W @ f.world_from_camera, rgb=False)
    real = f.depth[s // 2::s, s // 2::s][: r.depth.shape[0], : r.depth.shape[1]]
    ok = (real > 0) & (r.depth > 0)
    assert ok.mean() > 0.9
    # a decimated mesh (median edge 5 cm) against the original renders
    assert np.median(np.abs(r.depth[ok] - real[ok])) < 0.05


def test_textured_obj_mesh_uses_its_image(tmp_path):
    import open3d as o3d

    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:, :4] = (250, 10, 10)
    tex[:, 4:] = (10, 10, 250)
    m = o3d.geometry.TriangleMesh()
    m.vertices = o3d.utility.Vector3dVector(np.array([[2, -1, 0], [2, 1, 0], [2, 1, 2], [2, -1, 2]], float))
    m.triangles = o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]]))
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 1], [1, 0], [0, 0]], float)
    m.triangle_uvs = o3d.utility.Vector2dVector(uv)
    m.triangle_material_ids = o3d.utility.IntVector([0, 0])
    m.textures = [o3d.geometry.Image(tex)]
    path = tmp_path / "quad.obj"
    assert o3d.io.write_triangle_mesh(str(path), m)
    scene = Scene.from_mesh(path, align_floor=False)
    assert scene.materials[0].kind == "image"
    K = intrinsics_from_hfov(64, 64, 40)
    r = scene.render(K, 64, 64, look_at([0, 0, 1.0], [2, 0, 1.0]))
    # camera looks along +x: image left is world +y (u = 1, blue), image right is -y (u = 0, red)
    left, right = r.rgb[32, 5].astype(int), r.rgb[32, 58].astype(int)
    assert left[2] > 200 and left[0] < 60
    assert right[0] > 200 and right[2] < 60


def test_y_up_mesh_is_turned_z_up_with_its_floor_at_zero(tmp_path):
    import open3d as o3d

    # a y-up file: floor quad at y = -1.2 (x/z plane), a box standing on it
    floor = [[-3, -1.2, -3], [3, -1.2, -3], [3, -1.2, 3], [-3, -1.2, 3]]
    box = [[x, y, z] for x in (0.5, 1.0) for y in (-1.2, 0.0) for z in (-0.5, 0.5)]
    m = o3d.geometry.TriangleMesh()
    m.vertices = o3d.utility.Vector3dVector(np.array(floor + box, float))
    tris = [[0, 2, 1], [0, 3, 2]] + [[4 + a, 4 + b, 4 + c] for a, b, c in ((0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
                                                                       (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3))]
    m.triangles = o3d.utility.Vector3iVector(np.array(tris))
    m.vertex_colors = o3d.utility.Vector3dVector(np.full((12, 3), 0.5))
    p = tmp_path / "yup.ply"
    o3d.io.write_triangle_mesh(str(p), m)
    s = Scene.from_mesh(p, up="y")
    lo, hi = s.bounds
    assert lo[2] == pytest.approx(0.0, abs=1e-6) and hi[2] == pytest.approx(1.2, abs=1e-6)
    W = np.asarray(s.meta["world_from_source"])
    assert np.allclose(W[:3, :3] @ [0, 1, 0], [0, 0, 1]) and W[2, 3] == pytest.approx(1.2)
    fs = s.free_space()
    assert fs.free.sum() > 0 and not fs.is_free(W[:3, :3] @ [0.75, 0.0, 0.0])  # the box is an obstacle
