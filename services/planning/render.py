"""Top-down pictures of an occupancy map with a path, the robot and the target.

The picture shows the world from above with +x to the right and +y up (REP-103 seen from above):
grey = unknown, white = observed free, pink = free but within the robot's inflated clearance of an
obstacle, black = occupied, yellow = frontier cells, blue = path, green disc + line = robot and its
heading, red cross = target, orange ring = end of the path (the viewpoint), with a 1 m scale bar.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from shared.grid import Grid2D

__all__ = ["topdown_image", "encode_png", "COLOURS"]

COLOURS = {
    "unknown": (128, 128, 128),
    "free": (248, 248, 248),
    "inflated": (246, 196, 196),
    "occupied": (25, 25, 25),
    "frontier": (250, 210, 40),
    "path": (30, 90, 230),
    "robot": (20, 160, 60),
    "target": (220, 30, 30),
    "goal": (245, 140, 20),
    "trail": (120, 180, 240),
}


def topdown_image(
    grid: Grid2D,
    state: np.ndarray,
    inflated: np.ndarray | None = None,
    path_xy: np.ndarray | None = None,
    robot: Sequence[float] | None = None,
    target_xyz: Sequence[float] | None = None,
    goal_xy: Sequence[float] | None = None,
    frontier: np.ndarray | None = None,
    trail_xy: np.ndarray | None = None,
    max_px: int = 1200,
) -> np.ndarray:
    """RGB uint8 ``[h, w, 3]`` picture (see the module docstring).

    Args:
        grid: the grid of ``state``.
        state: uint8 ``[rows, cols]`` with 0 unknown, 1 free, 2 occupied.
        inflated: optional bool ``[rows, cols]``.
        path_xy: optional ``[N, 2]`` world path.
        robot: optional ``(x, y)`` or ``(x, y, yaw)``.
        target_xyz: optional target.
        goal_xy: optional end of the path.
        frontier: optional bool ``[rows, cols]``.
        trail_xy: optional ``[M, 2]`` where the robot has been.
        max_px: the longest side of the picture is at most this (cells are scaled by an integer).
    """
    import cv2

    grid.check_array(state, "state")
    H, W = grid.shape
    s = max(1, min(10, int(max_px) // max(H, W)))
    img = np.empty((H, W, 3), np.uint8)
    img[:] = COLOURS["unknown"]
    img[state == 1] = COLOURS["free"]
    if inflated is not None:
        img[(state == 1) & inflated] = COLOURS["inflated"]
    img[state == 2] = COLOURS["occupied"]
    if frontier is not None:
        img[frontier] = COLOURS["frontier"]
    img = np.ascontiguousarray(np.repeat(np.repeat(img[::-1], s, axis=0), s, axis=1))

    def px(xy: Any) -> tuple[int, int]:
        c = (float(xy[0]) - grid.origin[0]) / grid.cell_size * s
        r = (H - (float(xy[1]) - grid.origin[1]) / grid.cell_size) * s
        return int(round(c)), int(round(r))

    cell_px = s / grid.cell_size  # pixels per metre
    lw = max(1, int(round(s * 0.6)))
    if trail_xy is not None and len(trail_xy) > 1:
        pts = np.array([px(p) for p in trail_xy], np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], False, COLOURS["trail"], lw, cv2.LINE_AA)
    if path_xy is not None and len(path_xy) > 1:
        pts = np.array([px(p) for p in path_xy], np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], False, COLOURS["path"], max(lw, 2), cv2.LINE_AA)
    if goal_xy is not None:
        cv2.circle(img, px(goal_xy), max(3, int(0.12 * cell_px)), COLOURS["goal"], max(lw, 2), cv2.LINE_AA)
    if target_xyz is not None:
        c = px(target_xyz)
        k = max(4, int(0.15 * cell_px))
        cv2.line(img, (c[0] - k, c[1] - k), (c[0] + k, c[1] + k), COLOURS["target"], max(lw, 2), cv2.LINE_AA)
        cv2.line(img, (c[0] - k, c[1] + k), (c[0] + k, c[1] - k), COLOURS["target"], max(lw, 2), cv2.LINE_AA)
    if robot is not None:
        c = px(robot)
        rr = max(3, int(0.17 * cell_px))
        cv2.circle(img, c, rr, COLOURS["robot"], -1, cv2.LINE_AA)
        if len(robot) >= 3:
            yaw = float(robot[2])
            tip = (int(round(c[0] + 2 * rr * math.cos(yaw))), int(round(c[1] - 2 * rr * math.sin(yaw))))
            cv2.line(img, c, tip, COLOURS["robot"], max(lw, 2), cv2.LINE_AA)
    # 1 m scale bar, bottom left
    h = img.shape[0]
    m = int(round(cell_px))
    if m < img.shape[1] - 20:
        cv2.line(img, (10, h - 10), (10 + m, h - 10), (0, 0, 0), 2)
        cv2.putText(img, "1 m", (10, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def encode_png(rgb: np.ndarray) -> bytes:
    """PNG bytes of an RGB uint8 image."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:  # pragma: no cover - cv2 always encodes uint8 RGB
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()
