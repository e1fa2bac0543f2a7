"""``gsm record`` (the bus as ROS 2 messages in MCAP) and ``gsm ros bench``."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("record", help="record the robot's frames, states and commands, the answered goals, "
                                             "planned paths, occupancy grids and the map as ROS 2 messages in one "
                                             "MCAP file (Foxglove, Rerun)")
    p.add_argument("--out", type=Path, required=True, help="the .mcap file to write (a folder: a rosbag2 folder)")
    p.add_argument("--for", dest="run_for", type=float, default=None, help="stop after this many seconds")
    p.set_defaults(func=lambda a: __import__("services.ros.node", fromlist=["record_main"]).record_main(a.out, a.run_for))

    ros = subparsers.add_parser("ros", help="the ROS 2 adapter's tools (the adapter itself: gsm node ros)")
    rsub = ros.add_subparsers(dest="ros_command", required=True, metavar="WHAT")
    p = rsub.add_parser("bench", help="adapter overhead per colour + depth pair beside the native path (printed)")
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--rate", type=float, default=30.0)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--json", type=Path, default=None)
    p.set_defaults(func=lambda a: __import__("services.ros.bench", fromlist=["main"]).main(a))
    p = rsub.add_parser("draw", help="a PNG of a recording (top-down map, paths, goal; last and goal images)")
    p.add_argument("mcap", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(func=lambda a: print(__import__("services.ros.record", fromlist=["draw"]).draw(a.mcap, a.out)))
