import numpy as np
import pytest
from pydantic import ValidationError

from shared import geometry
from shared.messages import CameraIntrinsics, GoalQuery, Pose, RgbdFrame, VelocityCommand

K = [[500.0, 0, 31.5], [0, 500.0, 23.5], [0, 0, 1]]


def frame(**kw):
    base = dict(
        stamp_ns=1, seq=0, rgb=np.zeros((48, 64, 3), np.uint8), depth=np.ones((48, 64), np.float32),
        world_from_camera=Pose(position=[0, 0, 1]), intrinsics=CameraIntrinsics(width=64, height=48, K=K),
    )
    base.update(kw)
    return RgbdFrame(**base)


def test_valid_frame_and_depth_units():
    f = frame(depth=np.full((48, 64), 1500, np.uint16))
    assert f.depth_m().dtype == np.float32 and np.allclose(f.depth_m(), 1.5)


@pytest.mark.parametrize(
    "kw, why",
    [
        (dict(rgb=np.zeros((48, 64), np.uint8)), "shape"),
        (dict(rgb=np.zeros((48, 64, 3), np.float32)), "dtype"),
        (dict(depth=np.ones((48, 63), np.float32)), "differs"),
        (dict(depth=np.full((48, 64), np.nan, np.float32)), "NaN"),
        (dict(depth=-np.ones((48, 64), np.float32)), "negative"),
        (dict(depth=np.ones((48, 64), np.float64)), "dtype"),
        (dict(intrinsics=CameraIntrinsics(width=640, height=480, K=K)), "intrinsics size"),
        (dict(stamp_ns=-5), "greater than or equal"),
    ],
)
def test_bad_frames_rejected_with_a_reason(kw, why):
    with pytest.raises(ValidationError, match=why):
        frame(**kw)


def test_pose_validation():
    with pytest.raises(ValidationError, match="finite"):
        Pose(position=[0, float("nan"), 0])
    with pytest.raises(ValidationError, match="unit quaternion"):
        Pose(position=[0, 0, 0], orientation=[0, 0, 0, 0.5])
    p = Pose(position=[0, 0, 0], orientation=[0, 0, 0, 1.001])
    assert np.isclose(np.linalg.norm(p.orientation), 1.0)


def test_pose_from_matrix_rejects_non_rigid():
    T = geometry.camera_pose_from_base(1, 2, 0.3, 1.31)
    assert np.allclose(Pose.from_matrix(T).matrix(), T)
    bad = T.copy()
    bad[:3, :3] *= 1.1
    with pytest.raises(ValueError, match="orthonormal"):
        Pose.from_matrix(bad)
    refl = T.copy()
    refl[:3, 0] *= -1
    with pytest.raises(ValueError, match="orthonormal"):
        Pose.from_matrix(refl)
    nan = T.copy()
    nan[0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        Pose.from_matrix(nan)


def test_intrinsics_validation():
    with pytest.raises(ValidationError):
        CameraIntrinsics(width=64, height=48, K=[[0, 0, 1], [0, 1, 1], [0, 0, 1]])
    with pytest.raises(ValidationError):
        CameraIntrinsics(width=64, height=48, K=[[1, 0], [0, 1]])
    assert CameraIntrinsics.from_K(np.array(K), 64, 48).K_matrix().shape == (3, 3)


def test_goal_and_command_limits():
    with pytest.raises(ValidationError, match="outside"):
        GoalQuery(request_id="r", map_id="m", image=np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValidationError):
        VelocityCommand(stamp_ns=0, linear_mps=100.0)
    with pytest.raises(ValidationError, match="Extra inputs"):
        VelocityCommand(stamp_ns=0, speed=1.0)


def test_occupancy_grid_takes_only_ros_cell_values():
    from shared.messages import OccupancyGrid

    ok = OccupancyGrid(stamp_ns=1, map_id="m", resolution_m=0.05, origin_xy=[0, 0], cells=np.array([[-1, 0, 100]], np.int8))
    assert ok.frame_id == "world" and ok.cells.shape == (1, 3)
    with pytest.raises(ValidationError, match="1 cells are not -1"):
        OccupancyGrid(stamp_ns=1, map_id="m", resolution_m=0.05, origin_xy=[0, 0], cells=np.array([[50, 0]], np.int8))
    with pytest.raises(ValidationError):  # a grid of another dtype is refused, not converted
        OccupancyGrid(stamp_ns=1, map_id="m", resolution_m=0.05, origin_xy=[0, 0], cells=np.zeros((2, 2), np.uint8))
