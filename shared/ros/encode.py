"""Our data as ROS 2 messages (objects for :func:`shared.ros.msgs.serialize`): images, camera info,
TF, and what the system produces (velocity, paths, poses, occupancy, point clouds). Every message is
stamped; world data is in the ``map`` frame.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from shared.ros.msgs import header, pose_msg, transform_msg, types

MAP_FRAME = "map"


def image_msg(a: np.ndarray, stamp_ns: int, frame_id: str, encoding: str | None = None) -> Any:
    """``sensor_msgs/Image`` of uint8 ``[H, W, 3]`` (rgb8), uint8 ``[H, W]`` (mono8), uint16 ``[H, W]``
    (16UC1) or float32 ``[H, W]`` (32FC1) pixels; ``encoding`` overrides (e.g. ``bgr8`` of BGR data)."""
    a = np.ascontiguousarray(a)
    default = {("uint8", 3): "rgb8", ("uint8", 4): "rgba8", ("uint8", 2): "mono8", ("uint16", 2): "16UC1",
               ("float32", 2): "32FC1"}.get((a.dtype.name, a.shape[2] if a.ndim == 3 else a.ndim))
    enc = encoding or default
    if enc is None:
        raise ValueError(f"no ROS encoding for {a.dtype} {a.shape}")
    h, w = a.shape[:2]
    return types()["sensor_msgs/msg/Image"](
        header=header(stamp_ns, frame_id), height=h, width=w, encoding=enc, is_bigendian=0,
        step=a.strides[0], data=a.reshape(-1).view(np.uint8))


def compressed_msg(a: np.ndarray, stamp_ns: int, frame_id: str, fmt: str = "png") -> Any:
    """``sensor_msgs/CompressedImage`` (``jpeg`` / ``png``) of RGB uint8 ``[H, W, 3]``."""
    import cv2

    ok, buf = cv2.imencode(f".{'jpg' if fmt == 'jpeg' else fmt}", np.ascontiguousarray(a[:, :, ::-1]))
    if not ok:
        raise ValueError(f"cannot encode a {a.shape} image as {fmt}")
    return types()["sensor_msgs/msg/CompressedImage"](header=header(stamp_ns, frame_id), format=fmt,
                                                       data=buf.reshape(-1))


def camera_info_msg(K: np.ndarray, width: int, height: int, stamp_ns: int, frame_id: str,
                    distortion_model: str = "plumb_bob", D: Sequence[float] = (0.0,) * 5) -> Any:
    """``sensor_msgs/CameraInfo`` of a pinhole K (3x3); P = [K | 0], R = I."""
    ty = types()
    K = np.asarray(K, dtype=np.float64)
    P = np.zeros((3, 4))
    P[:, :3] = K
    return ty["sensor_msgs/msg/CameraInfo"](
        header=header(stamp_ns, frame_id), height=int(height), width=int(width), distortion_model=distortion_model,
        d=np.asarray(D, dtype=np.float64), k=K.reshape(-1).copy(), r=np.eye(3).reshape(-1), p=P.reshape(-1),
        binning_x=0, binning_y=0,
        roi=ty["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def tf_message(transforms: Sequence[tuple[str, str, int, np.ndarray]]) -> Any:
    """``tf2_msgs/TFMessage`` of ``(parent, child, stamp_ns, parent_from_child 4x4)`` entries."""
    ty = types()
    return ty["tf2_msgs/msg/TFMessage"](transforms=[
        ty["geometry_msgs/msg/TransformStamped"](header=header(t, p), child_frame_id=c, transform=transform_msg(T))
        for p, c, t, T in transforms])


def odometry_msg(T: np.ndarray, stamp_ns: int, frame_id: str = "odom", child: str = "base_link") -> Any:
    ty = types()
    return ty["nav_msgs/msg/Odometry"](
        header=header(stamp_ns, frame_id), child_frame_id=child,
        pose=ty["geometry_msgs/msg/PoseWithCovariance"](pose=pose_msg(T), covariance=np.zeros(36)),
        twist=ty["geometry_msgs/msg/TwistWithCovariance"](twist=twist_msg(0.0, 0.0), covariance=np.zeros(36)))


# ------------------------------------------------------------------------------------ outputs
def twist_msg(linear_mps: float, angular_radps: float) -> Any:
    """``geometry_msgs/Twist``: forward speed (x) and yaw rate (z) of the base (REP-103)."""
    ty = types()
    V = ty["geometry_msgs/msg/Vector3"]
    return ty["geometry_msgs/msg/Twist"](linear=V(x=float(linear_mps), y=0.0, z=0.0),
                                         angular=V(x=0.0, y=0.0, z=float(angular_radps)))


def pose_stamped_msg(T: np.ndarray, stamp_ns: int, frame_id: str = MAP_FRAME) -> Any:
    return types()["geometry_msgs/msg/PoseStamped"](header=header(stamp_ns, frame_id), pose=pose_msg(T))


def path_msg(poses: Sequence[np.ndarray], stamp_ns: int, frame_id: str = MAP_FRAME) -> Any:
    """``nav_msgs/Path`` of 4x4 poses (all stamped ``stamp_ns``)."""
    return types()["nav_msgs/msg/Path"](header=header(stamp_ns, frame_id),
                                        poses=[pose_stamped_msg(T, stamp_ns, frame_id) for T in poses])


def waypoint_poses(xy: np.ndarray, z: float = 0.0, final_yaw: float | None = None) -> list[np.ndarray]:
    """4x4 poses along floor waypoints ``[N, 2]`` (m), each facing the next (the last: ``final_yaw``)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    out = []
    for i, p in enumerate(xy):
        if i + 1 < len(xy):
            d = xy[i + 1] - p
            yaw = float(np.arctan2(d[1], d[0]))
        else:
            yaw = final_yaw if final_yaw is not None else (float(np.arctan2(*(p - xy[i - 1])[::-1])) if i else 0.0)
        T = np.eye(4)
        T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T[:3, 3] = [p[0], p[1], z]
        out.append(T)
    return out


def occupancy_msg(cells: np.ndarray, origin_xy: Sequence[float], cell_m: float, stamp_ns: int,
                  frame_id: str = MAP_FRAME, origin_z: float = 0.0) -> Any:
    """``nav_msgs/OccupancyGrid`` of int8 cells ``[rows, cols]`` (100 occupied, 0 free, -1 unknown)
    indexed ``[iy, ix]``, row-major from the origin: ``origin_xy`` (m) is the outer corner of cell
    ``(0, 0)``, rows run along +y and columns along +x (the origin pose has no rotation)."""
    ty = types()
    data = np.ascontiguousarray(cells, dtype=np.int8)
    h, w = data.shape
    origin = np.eye(4)
    origin[:3, 3] = [origin_xy[0], origin_xy[1], origin_z]
    info = ty["nav_msgs/msg/MapMetaData"](map_load_time=header(stamp_ns, frame_id).stamp, resolution=float(cell_m),
                                          width=w, height=h, origin=pose_msg(origin))
    return ty["nav_msgs/msg/OccupancyGrid"](header=header(stamp_ns, frame_id), info=info, data=data.reshape(-1))


def point_cloud_msg(xyz: np.ndarray, rgb: np.ndarray | None, stamp_ns: int, frame_id: str = MAP_FRAME) -> Any:
    """``sensor_msgs/PointCloud2`` of float32 ``[N, 3]`` points and uint8 ``[N, 3]`` colours (the
    packed ``rgb`` float32 field that RViz, Foxglove and Rerun read)."""
    ty = types()
    F = ty["sensor_msgs/msg/PointField"]
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    n = len(xyz)
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    fields = [F(name=c, offset=4 * i, datatype=F.FLOAT32, count=1) for i, c in enumerate("xyz")]
    if rgb is not None:
        c = np.asarray(rgb, dtype=np.uint32).reshape(-1, 3)
        rec["rgb"] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
        fields.append(F(name="rgb", offset=12, datatype=F.FLOAT32, count=1))
    return ty["sensor_msgs/msg/PointCloud2"](
        header=header(stamp_ns, frame_id), height=1, width=n, fields=fields, is_bigendian=False, point_step=16,
        row_step=16 * n, data=rec.view(np.uint8).reshape(-1), is_dense=True)
