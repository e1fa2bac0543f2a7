"""What the planner answers is observable on the bus: a plan query publishes its path (``map.planned``)
and the grid it planned on (``map.occupancy``); the ROS 2 adapter turns the grid into a CDR
``nav_msgs/OccupancyGrid`` that rosbags decodes with the planner's metadata, and ``gsm record``'s
recorder writes both into its MCAP. Every node has its own Zenoh session on a loopback link."""

from __future__ import annotations

import math
import time

import numpy as np
import zenoh
from rosbags.rosbag2 import Reader

from services.planning.config import PlanningSettings
from tests.conftest import wait_until


def test_a_plan_publishes_its_path_and_grid_which_the_adapter_and_recorder_speak_as_ros(tmp_path, box_map_factory,
                                                                                         ports):
    from services.planning.node import PlanningNode
    from services.ros import layout
    from services.ros.config import RosConfig
    from services.ros.node import RosNode, attach_recorder
    from services.ros.record import McapRecorder
    from shared import keys
    from shared.messages import Empty, HealthStatus, OccupancyGrid, PathPlanned, PlannedPath, PlanRequest
    from shared.ros import msgs
    from shared.runtime import Service
    from shared.settings import CommonSettings, zenoh_config

    box_map_factory(tmp_path / "maps" / "home")
    ep_plan, ep_ros = (f"tcp/127.0.0.1:{p}" for p in ports(2))
    eps = [ep_plan, ep_ros]
    planning = PlanningNode(PlanningSettings(), CommonSettings(zenoh_listen=[ep_plan], maps_dir=tmp_path / "maps"))
    ros = RosNode(RosConfig(layout="rmw_zenoh", domain_id=5),
                  CommonSettings(zenoh_listen=[ep_ros], zenoh_connect=[ep_plan], map_id="home", robot_id="bot3"))
    planning.start()
    ros.start()
    robot = zenoh.open(zenoh_config(CommonSettings(zenoh_connect=eps)))
    cdr: list[bytes] = []
    sub = robot.declare_subscriber(layout.rmw_key(5, "/gsm/occupancy", msgs.OCCUPANCY_GRID, "*"),
                                   lambda s: cdr.append(s.payload.to_bytes()))
    rec = McapRecorder(tmp_path / "run.mcap")
    try:
        with Service("client", CommonSettings(zenoh_connect=eps)) as cli, \
                Service("record", CommonSettings(zenoh_connect=eps)) as rec_svc:
            grids: list[OccupancyGrid] = []
            paths: list[PathPlanned] = []
            cli.subscribe(keys.key("map.occupancy", map_id="home"), OccupancyGrid, grids.append, name="grid")
            cli.subscribe(keys.key("map.planned", map_id="home"), PathPlanned, paths.append, name="planned")
            attach_recorder(rec_svc, rec, "bot3", "home")
            assert wait_until(lambda: cli.alive("planning") and cli.alive("ros")), "planning and ros"

            def ready(svc, name):  # an answer travels behind its sender's earlier declarations
                h = svc.query(keys.key("service.health", service=name, instance="*"), Empty(), HealthStatus, timeout=5)
                return h.state == "ready"

            # the adapter's, the client's and the recorder's subscriptions have reached the planner
            assert wait_until(lambda: ready(planning.service, "ros") and ready(cli, "planning")
                              and ready(rec_svc, "planning"))
            time.sleep(0.2)

            key = keys.key("map.plan", map_id="home")
            p = cli.query(key, PlanRequest(request_id="r1", map_id="home", start=[-1.2, 0.0], goal=[0.77, 0.0, 0.3]),
                          PlannedPath, timeout=30)
            assert p.reachable
            assert wait_until(lambda: grids and paths and cdr), "the grid, the path and the CDR grid"
            ev = paths[0]
            assert ev.source == "plan" and ev.start == [-1.2, 0.0] and ev.goal == [0.77, 0.0, 0.3]
            assert ev.path.request_id == "r1" and ev.path.waypoints == p.waypoints

            g = grids[0]
            L = planning.occupancy("home").layers()
            assert (g.map_id, g.frame_id, g.version) == ("home", "world", L.version)
            assert g.resolution_m == L.grid.cell_size and g.origin_xy == list(L.grid.origin)
            assert g.cells.shape == L.grid.shape and math.isclose(g.floor_z, L.floor_z)
            res, (ox, oy) = g.resolution_m, g.origin_xy

            from services.planning.occupancy import FREE, OCCUPIED

            assert np.array_equal(g.cells, np.where(L.state == OCCUPIED, 100, np.where(L.state == FREE, 0, -1)))

            def cells(x0, y0, x1, y1):  # row-major from the origin: rows along world y, columns along world x
                return g.cells[int((y0 - oy) // res):int((y1 - oy) // res) + 1, int((x0 - ox) // res):int((x1 - ox) // res) + 1]

            assert (cells(0.52, -0.31, 1.03, 0.33) == 100).any()  # the box's faces
            assert (cells(-1.25, -0.05, -1.15, 0.05) == 0).all()  # where the robot starts
            assert set(np.unique(g.cells)) == {-1, 0, 100}

            m = msgs.deserialize(cdr[0], msgs.OCCUPANCY_GRID)  # what a ROS 2 node receives, read by rosbags
            assert m.header.frame_id == "map" and msgs.stamp_ns(m.header) == g.stamp_ns
            assert (m.info.height, m.info.width) == g.cells.shape and np.isclose(m.info.resolution, res)
            o = m.info.origin
            assert (o.position.x, o.position.y, o.position.z) == (ox, oy, g.floor_z)
            assert (o.orientation.x, o.orientation.y, o.orientation.z, o.orientation.w) == (0, 0, 0, 1)
            assert np.array_equal(np.asarray(m.data), g.cells.reshape(-1))

            # the same map again: a new path, no new grid (the grid is sent when it changed)
            cli.query(key, PlanRequest(request_id="r2", map_id="home", start=[-1.0, 1.3], goal=[0.77, 0.0, 0.3]),
                      PlannedPath, timeout=30)
            assert wait_until(lambda: len(paths) == 2), "the second path"
            time.sleep(0.3)
            assert len(grids) == 1 and paths[1].path.request_id == "r2"
            assert wait_until(lambda: rec.counts.get("/gsm/plan") == 2), "the recorder"
            assert ros.service.counters.get("occupancy.published") == 1
    finally:
        sub.undeclare()
        robot.close()
        ros.service.shutdown()
        planning.close()
    with Reader(rec.close()) as r:
        got = {c.topic: [msgs.deserialize(raw, c.msgtype) for _, _, raw in r.messages([c])] for c in r.connections}
    assert len(got["/gsm/plan"]) == 2 and got["/gsm/plan"][0].header.frame_id == "map"
    assert len(got["/gsm/occupancy"]) == 1 and np.array_equal(np.asarray(got["/gsm/occupancy"][0].data),
                                                               g.cells.reshape(-1))
