import numpy as np
import pytest

from shared.gaussians import (
    SH_C0, GaussianMap, GaussianMapError, PlyFormatError, load_ply, parse_ply, ply_bytes, save_ply,
    quat_wxyz_to_rotmat,
)


def random_map(n=50, degree=0, seed=0, ids=False):
    rng = np.random.default_rng(seed)
    k = (degree + 1) ** 2 - 1
    return GaussianMap(
        means=rng.normal(size=(n, 3)),
        quats_wxyz=rng.normal(size=(n, 4)),
        log_scales=rng.normal(-3, 0.5, size=(n, 3)),
        opacity_logits=rng.normal(size=n),
        sh_dc=rng.normal(size=(n, 3)),
        sh_rest=rng.normal(size=(n, k, 3)) if k else None,
        ids=np.arange(n) + 100 if ids else None,
        extra={"features": rng.normal(size=(n, 4)).astype(np.float32)} if ids else {},
    )


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_ply_round_trip_exact(tmp_path, degree):
    g = random_map(37, degree)
    p = save_ply(tmp_path / "g.ply", g)
    h = load_ply(p)
    assert h.allclose(g, exact=True)
    assert h.sh_degree == degree
    assert ply_bytes(h) == p.read_bytes()


def test_ply_header_is_standard(tmp_path):
    g = random_map(3, 1)
    buf = ply_bytes(g)
    head = buf[: buf.index(b"end_header")].decode().splitlines()
    props = [l.split()[2] for l in head if l.startswith("property")]
    assert head[1] == "format binary_little_endian 1.0"
    assert "element vertex 3" in head
    assert props[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert props[9:18] == [f"f_rest_{i}" for i in range(9)]
    assert props[18:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert all(l.startswith("property float ") for l in head if l.startswith("property"))
    # channel-major f_rest: f_rest_0..2 are red's 3 coefficients
    data = np.frombuffer(buf[buf.index(b"end_header\n") + 11:], dtype="<f4").reshape(3, -1)
    np.testing.assert_array_equal(data[:, 9:12], g.sh_rest[:, :, 0])
    np.testing.assert_array_equal(data[:, 22:26], g.quats_wxyz)
    np.testing.assert_array_equal(data[:, 3:6], 0)


def test_ply_foreign_order_big_endian_and_extra_props():
    # a PLY written by another tool: different property order, doubles, big endian, extra fields
    n = 4
    rng = np.random.default_rng(1)
    names = ["rot_0", "rot_1", "rot_2", "rot_3", "x", "y", "z", "scale_0", "scale_1", "scale_2",
             "opacity", "f_dc_0", "f_dc_1", "f_dc_2", "red"]
    vals = rng.normal(size=(n, len(names)))
    head = "ply\nformat binary_big_endian 1.0\nelement vertex 4\n" + "".join(
        f"property double {p}\n" for p in names) + "end_header\n"
    g = parse_ply(head.encode() + vals.astype(">f8").tobytes())
    np.testing.assert_allclose(g.means, vals[:, 4:7], rtol=1e-6)
    np.testing.assert_allclose(g.quats_wxyz, vals[:, 0:4], rtol=1e-6)
    np.testing.assert_allclose(g.opacity_logits, vals[:, 10], rtol=1e-6)


def test_ply_bad_inputs():
    with pytest.raises(PlyFormatError, match="magic"):
        parse_ply(b"hello")
    with pytest.raises(PlyFormatError, match="missing properties"):
        parse_ply(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n" + b"\0" * 4)
    g = random_map(5)
    with pytest.raises(PlyFormatError, match="truncated"):
        parse_ply(ply_bytes(g)[:-10])


def test_helpers():
    g = random_map(20, 1, ids=True)
    rgb = g.colors()
    assert rgb.min() >= 0 and rgb.max() <= 1
    h = GaussianMap.from_activated(g.means, np.full((20, 3), 0.25), 0.01, 0.7)
    np.testing.assert_allclose(h.colors(), 0.25, atol=1e-6)
    np.testing.assert_allclose(h.opacities(), 0.7, atol=1e-6)
    np.testing.assert_allclose(h.scales(), 0.01, rtol=1e-6)
    np.testing.assert_allclose(h.sh_dc, (0.25 - 0.5) / SH_C0, rtol=1e-6)
    sub = g.subset(np.arange(20) % 2 == 0)
    assert len(sub) == 10 and np.array_equal(sub.ids, g.ids[::2]) and sub.extra["features"].shape == (10, 4)
    both = GaussianMap.concat([g, sub, GaussianMap.empty()])
    assert len(both) == 30 and both.ids is None and both.sh_rest.shape == (30, 3, 3)
    both2 = GaussianMap.concat([g, sub])
    assert np.array_equal(both2.ids, np.concatenate([g.ids, sub.ids]))
    crop = g.crop_box([-0.5] * 3, [0.5] * 3)
    assert np.all(np.abs(crop.means) <= 0.5)
    assert len(crop) == int(np.all(np.abs(g.means) <= 0.5, axis=1).sum())
    R = g.rotations()
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    C = g.covariances()
    assert np.all(np.linalg.eigvalsh(C) > 0)
    q = g.quats_xyzw
    np.testing.assert_allclose(quat_wxyz_to_rotmat(q[:, [3, 0, 1, 2]]), R, atol=1e-6)
    # rotation by 90 deg about z: w=cos45, z=sin45
    Rz = quat_wxyz_to_rotmat(np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]))
    np.testing.assert_allclose(Rz @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_validation():
    with pytest.raises(GaussianMapError, match="means"):
        GaussianMap(np.zeros((3, 2)), np.zeros((3, 4)), np.zeros((3, 3)), np.zeros(3), np.zeros((3, 3)))
    with pytest.raises(GaussianMapError, match="rows"):
        GaussianMap(np.zeros((3, 3)), np.zeros((2, 4)), np.zeros((3, 3)), np.zeros(3), np.zeros((3, 3)))
    g = random_map(4)
    g.means[1, 0] = np.nan
    with pytest.raises(GaussianMapError, match="non-finite"):
        g.validate()
    with pytest.raises(GaussianMapError, match="extra"):
        GaussianMap(np.zeros((3, 3)), np.ones((3, 4)), np.zeros((3, 3)), np.zeros(3), np.zeros((3, 3)),
                    extra={"f": np.zeros((2, 5))})
