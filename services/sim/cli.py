"""``gsm sim ...`` and ``gsm replay``: the simulator's command line.

::

    gsm sim scene --seed N --out DIR [--rooms 2-6] [--area M2] [--clutter X] [--no-decor]
    gsm sim scene --mesh FILE.ply --out DIR [--up z|y]        # a scanned mesh as a scene
    gsm sim record --scene DIR --out REC [--width 320 --height 240 --hfov 79] [--spacing 1.4]
                   [--max-frames N] [--pitches 0,-30] [--depth-noise] [--pose-noise] [--no-ids]
    gsm sim episodes --scene DIR --count N --out FILE.json[.gz] [--seed S] [--images DIR]
    gsm sim render --scene DIR --pose X,Y,YAW[,PITCH] --out view.png [--width --height --hfov]
    gsm sim bench [--homes 3] [--frames 30] [--episodes 5] [--json out.json]
    gsm sim run [--scene DIR | --seed N] [--width ...]         # the simulated robot on the bus
    gsm replay --format {7scenes,sun3d,tum,replica,nyu,gsm,auto} DIR [--rate HZ] [--loop]

``--scene`` takes a scene folder (``gsm sim scene``) or a mesh file. Exit status 0 on success, 1 for
bad input (the reason is printed).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shared.cli_util import SubParsers, parse_floats


def register(subparsers: SubParsers) -> None:
    p = subparsers.add_parser("sim", help="simulator: generate homes, record surveys, make IIN episodes, run the robot",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="sim_command", required=True, metavar="COMMAND")

    q = sub.add_parser("scene", help="generate a procedural home (or import a mesh) into a scene folder")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--rooms", type=int, default=None, help="2-6 (default: from the seed)")
    q.add_argument("--area", type=float, default=None, help="footprint m^2, 30-150 (default: from the seed)")
    q.add_argument("--clutter", type=float, default=1.0, help="optional furniture multiplier")
    q.add_argument("--no-decor", action="store_true", help="no windows, pictures, rugs, lights")
    q.add_argument("--mesh", type=Path, default=None, help="import this mesh file instead of generating a home")
    q.add_argument("--up", choices=["z", "y"], default="z", help="the mesh file's up axis")
    q.set_defaults(func=_cmd_scene)

    q = sub.add_parser("record", help="record a coverage survey of a scene (gsm RGB-D format)")
    q.add_argument("--scene", type=Path, required=True)
    q.add_argument("--out", type=Path, required=True)
    _camera_args(q, 320, 240, 79.0)
    q.add_argument("--spacing", type=float, default=1.4, help="coverage waypoint spacing (m)")
    q.add_argument("--max-frames", type=int, default=None)
    q.add_argument("--pitches", type=str, default="0", help="camera pitches (deg) of the turn at every waypoint, e.g. 0,-30")
    q.add_argument("--depth-noise", action="store_true")
    q.add_argument("--pose-noise", action="store_true", help="record odometry-drifted poses (truth in poses_true.jsonl)")
    q.add_argument("--no-ids", action="store_true", help="do not record instance / semantic id images")
    q.add_argument("--overwrite", action="store_true")
    q.set_defaults(func=_cmd_record)

    q = sub.add_parser("episodes", help="sample Instance ImageNav episodes (Habitat JSON schema)")
    q.add_argument("--scene", type=Path, required=True)
    q.add_argument("--count", type=int, required=True)
    q.add_argument("--out", type=Path, required=True, help="episode file (.json or .json.gz)")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--images", type=Path, default=None, help="also write every goal image as PNG here")
    q.add_argument("--min-distance", type=float, default=3.0, help="smallest geodesic start distance (m)")
    q.add_argument("--max-distance", type=float, default=30.0)
    q.add_argument("--images-per-goal", type=int, default=3)
    q.set_defaults(func=_cmd_episodes)

    q = sub.add_parser("render", help="render one view of a scene to PNG (+ depth as 16-bit mm PNG)")
    q.add_argument("--scene", type=Path, required=True)
    q.add_argument("--pose", type=str, required=True, help="X,Y,YAW[,PITCH] (m, rad) of the robot base")
    q.add_argument("--camera-height", type=float, default=1.31)
    q.add_argument("--out", type=Path, required=True)
    _camera_args(q, 640, 480, 79.0)
    q.set_defaults(func=_cmd_render)

    q = sub.add_parser("bench", help="simulator speed: scene generation, rendering, episodes (printed)")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--homes", type=int, default=3)
    q.add_argument("--frames", type=int, default=30)
    q.add_argument("--episodes", type=int, default=5)
    q.add_argument("--json", type=Path, default=None)
    q.set_defaults(func=lambda a: __import__("services.sim.bench", fromlist=["main"]).main(a))

    q = sub.add_parser("run", help="run the simulated robot as a Zenoh service (settings from GSM_* env, overridable)")
    q.add_argument("--scene", type=Path, default=None)
    q.add_argument("--seed", type=int, default=None)
    q.add_argument("--width", type=int, default=None)
    q.add_argument("--height", type=int, default=None)
    q.add_argument("--hfov", type=float, default=None)
    q.set_defaults(func=_cmd_run)

    r = subparsers.add_parser("replay", help="publish a recorded RGB-D sequence as a robot stream over Zenoh")
    r.add_argument("path", type=Path)
    r.add_argument("--format", default="auto", help="7scenes, sun3d, tum, replica, nyu, gsm, rosbag2 or auto")
    r.add_argument("--topics", default=None, help="rosbag2: ROLE=/topic,... (docs/ros2.md)")
    r.add_argument("--rate", type=float, default=10.0, help="frames per second (0: as fast as possible)")
    r.add_argument("--loop", action="store_true")
    r.add_argument("--no-restamp", action="store_true", help="keep the source's timestamps")
    r.add_argument("--max-frames", type=int, default=None)
    r.set_defaults(func=_cmd_replay)


def _camera_args(q: argparse.ArgumentParser, w: int, h: int, hfov: float) -> None:
    q.add_argument("--width", type=int, default=w)
    q.add_argument("--height", type=int, default=h)
    q.add_argument("--hfov", type=float, default=hfov, help="horizontal field of view (deg)")


def _fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 1


def _load(path: Path):
    from services.sim import load_scene

    return load_scene(path)


def _errors():
    from services.sim.episodes import EpisodeError
    from services.sim.home import HomeError
    from services.sim.navigation import NavigationError
    from services.sim.robot import RobotError
    from services.sim.scene import SceneError
    from shared.datasets import DatasetError

    return (SceneError, HomeError, EpisodeError, RobotError, NavigationError, DatasetError, ValueError, OSError)


def _cmd_scene(a) -> int:
    from collections import Counter

    from services.sim.home import HomeConfig, generate_home
    from services.sim.scene import Scene

    try:
        if a.mesh is not None:
            scene = Scene.from_mesh(a.mesh, up=a.up)
        else:
            scene = generate_home(a.seed, HomeConfig(rooms=a.rooms, area_m2=a.area, clutter=a.clutter, decor=not a.no_decor))
        scene.save(a.out)
        fs = scene.free_space()
    except _errors() as exc:
        return _fail(str(exc))
    cats = Counter(o.category for o in scene.objects)
    print(f"scene {scene.name}: {len(scene.rooms)} rooms, {scene.meta.get('area_m2', '?')} m^2, {len(scene.triangles)} triangles, "
          f"{len(scene.objects)} objects {dict(cats)}, free space {fs.free.sum() * fs.cell_size**2:.1f} m^2")
    print(f"wrote {a.out}/ (scene.json, objects.json, geometry.npz, mesh.ply, topdown.png)")
    return 0


def _robot_config(a):
    from services.sim.robot import DepthNoise, PoseNoise, RobotConfig

    return RobotConfig(image_width=a.width, image_height=a.height, hfov_deg=a.hfov,
                       depth_noise=DepthNoise() if getattr(a, "depth_noise", False) else None,
                       pose_noise=PoseNoise() if getattr(a, "pose_noise", False) else None)


def _cmd_record(a) -> int:
    from services.sim.survey import SurveyConfig, record_survey
    from shared.datasets import open_dataset

    try:
        pitches = tuple(parse_floats(a.pitches, tuple(range(1, 9)), "pitches"))
        scene = _load(a.scene)
        out = record_survey(scene, a.out, _robot_config(a), SurveyConfig(spacing=a.spacing, max_frames=a.max_frames,
                            pitches_deg=pitches, ids=not a.no_ids), overwrite=a.overwrite, scene_dir=str(a.scene))
        ds = open_dataset(out, "gsm")
    except (argparse.ArgumentTypeError, *_errors()) as exc:
        return _fail(str(exc))
    print(f"recorded {len(ds)} frames ({ds.width}x{ds.height}) of {scene.name} to {out}/ "
          f"(path {ds.meta.get('path_length_m')} m, {ds.meta.get('collisions')} collisions)")
    return 0


def _cmd_episodes(a) -> int:
    import numpy as np

    from services.sim.episodes import EpisodeConfig, sample_episodes, write_goal_images

    try:
        scene = _load(a.scene)
        cfg = EpisodeConfig(start_distance_range=(a.min_distance, a.max_distance), images_per_goal=a.images_per_goal)
        eps = sample_episodes(scene, a.count, seed=a.seed, config=cfg, progress=True)
        eps.save(a.out)
        if a.images is not None:
            write_goal_images(scene, eps, a.images)
    except _errors() as exc:
        return _fail(str(exc))
    geo = np.array([e.geodesic_distance for e in eps.episodes])
    cats = sorted({str(e.object_category) for e in eps.episodes})
    print(f"{len(eps.episodes)} episodes, {len(eps.goals)} goals ({', '.join(cats)}) in {scene.name}; geodesic start distance "
          f"{geo.min():.1f}-{geo.max():.1f} m (mean {geo.mean():.1f}); wrote {a.out}" + (f" and goal images to {a.images}/" if a.images else ""))
    return 0


def _cmd_render(a) -> int:
    import cv2
    import numpy as np

    from shared.geometry import camera_pose_from_base, intrinsics_from_hfov

    try:
        v = parse_floats(a.pose, (3, 4), "pose")
        scene = _load(a.scene)
        T = camera_pose_from_base(v[0], v[1], v[2], scene.floor_z + a.camera_height, v[3] if len(v) > 3 else 0.0)
        r = scene.render(intrinsics_from_hfov(a.width, a.height, a.hfov), a.width, a.height, T)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(a.out), r.rgb[:, :, ::-1]):
            return _fail(f"could not write {a.out}")
        dpath = a.out.with_name(a.out.stem + "_depth.png")
        cv2.imwrite(str(dpath), np.clip(np.round(r.depth * 1000), 0, 65535).astype(np.uint16))
    except (argparse.ArgumentTypeError, *_errors()) as exc:
        return _fail(str(exc))
    print(f"wrote {a.out} and {dpath} (16-bit mm); hit {r.hit.mean() * 100:.0f} % of pixels")
    return 0


def _cmd_run(a) -> int:
    from services.sim import node
    from services.sim.config import SimSettings

    over = {k: v for k, v in (("scene", a.scene), ("seed", a.seed), ("width", a.width), ("height", a.height),
                                ("hfov_deg", a.hfov)) if v is not None}
    return node.main(SimSettings(**over))


def _cmd_replay(a) -> int:
    from services.sim import node
    from services.sim.config import ReplaySettings

    try:
        s = ReplaySettings(path=a.path, format=a.format, rate_hz=a.rate, loop=a.loop, restamp=not a.no_restamp,
                           max_frames=a.max_frames, topics=a.topics)
    except ValueError as exc:
        return _fail(str(exc))
    return node.replay_main(s)
