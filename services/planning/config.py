"""Typed configuration of the planning service.

One settings model, :class:`PlanningSettings` (pydantic-settings, environment prefix
``GSM_PLANNING_`` with ``__`` between nested names, e.g. ``GSM_PLANNING_OCCUPANCY__CELL_SIZE=0.1``
or ``GSM_PLANNING_CONTROLLER__DISCRETE=true``), with one plain pydantic section per part. The pure
logic takes the sections directly (``OccupancyConfig()`` etc.), so it never needs the settings
machinery.

Embodiment defaults follow the Habitat Instance ImageNav benchmark (HM3D v2): a cylinder of radius
0.17 m and height 1.41 m, camera at 1.31 m, 0.35 m and 60 deg per step at most, success within 1.0 m
(``../shared/notes/method-digest.md`` §4).
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field
from pydantic_settings import BaseSettings

from shared.settings import settings_config


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


class OccupancyConfig(_Section):
    """Bird's-eye occupancy from Gaussians (obstacles) and observations (free space)."""

    cell_size: float = Field(0.05, gt=0, le=1.0, description="grid cell side (m)")
    robot_radius: float = Field(0.17, gt=0, description="robot cylinder radius (m)")
    inflation_margin: float = Field(0.05, ge=0, description="extra clearance added to the robot radius (m)")
    robot_height: float = Field(1.41, gt=0, description="top of the robot's height band above the floor (m)")
    obstacle_min_height: float = Field(0.10, ge=0, description="things lower than this above the floor can be "
                                                               "driven over (bottom of the height band)")
    floor_tolerance: float = Field(0.05, gt=0, description="a depth hit within this of the floor is floor")
    cliff_depth: float = Field(0.15, gt=0, description="hits this far below the floor mark a drop (obstacle)")
    free_ray_max_height: float = Field(
        0.30, gt=0, description="a ray that crosses a cell lower than this above the floor without stopping "
                                "there is evidence that the cell's column is empty (the camera sits near the "
                                "top of the band, so the rays above crossed it too)")
    max_range: float = Field(5.0, gt=0, description="depth beyond this is ignored (m)")
    max_rays_per_frame: int = Field(20000, ge=100, description="pixels are subsampled on a regular grid "
                                                               "to at most this many rays per frame")
    depth_hit_threshold: int = Field(2, ge=1, description="depth hits in the band that make a cell occupied")
    depth_obstacles: Literal["auto", "always", "never"] = Field(
        "auto", description="depth hits in the band mark obstacles: 'auto' only while there are no Gaussians "
                            "(exploration), 'always' also beside a Gaussian map")
    gaussian_alpha_threshold: float = Field(0.5, gt=0, lt=1, description="accumulated band opacity of a "
                                                                          "cell's column that makes it occupied")
    gaussian_min_opacity: float = Field(0.05, ge=0, lt=1, description="Gaussians below this opacity are ignored")
    gaussian_max_sigma: float = Field(1.0, gt=0, description="Gaussians with a larger std (m) are ignored "
                                                             "(floaters)")
    gaussian_extent_sigmas: float = Field(3.0, gt=0, description="footprint of a Gaussian in sigmas")
    height_bin: float = Field(0.05, gt=0, description="height resolution of the per-cell hit histogram (m)")
    pad: float = Field(1.0, ge=0, description="margin added around the data when the grid grows (m)")
    path_max_gap: float = Field(0.75, gt=0, description="driven corridor: consecutive robot positions at most "
                                                        "this far apart are joined (m)")
    path_radius: float = Field(0.075, ge=0, description="driven corridor: cells this close to the robot's path "
                                                        "are traversable unless occupied (m)")

    @property
    def inflation_radius(self) -> float:
        return self.robot_radius + self.inflation_margin


class PlannerConfig(_Section):
    """Fast Marching paths and goal selection."""

    travel_time: bool = Field(True, description="plan on travel time (slower near obstacles) instead of distance")
    slow_zone: float = Field(0.30, ge=0, description="beyond the inflation, speed ramps up over this width (m)")
    min_speed: float = Field(0.7, gt=0, le=1, description="relative speed right at the inflated boundary")
    success_radius: float = Field(1.0, gt=0, description="object goals: stop within this of the target (m)")
    goal_snap_radius: float = Field(0.5, ge=0, description="point goals in an obstacle move to a free cell "
                                                           "within this (m)")
    object_extent: float = Field(1.0, gt=0, description="occupied cells within this of an object target "
                                                        "count as the object itself for line of sight (m)")
    unknown_is_traversable: bool = Field(False, description="plan through unknown cells (optimistic)")
    camera_height: float = Field(1.31, gt=0, description="camera above the floor, for 3-D line of sight (m)")
    object_radius: float = Field(0.5, gt=0, description="without a known extent, the target object is taken "
                                                         "as a ball of this radius around the target (m)")
    step_cells: float = Field(0.5, gt=0, le=0.5, description="gradient-descent step (cells)")
    goal_from_extent: bool = Field(True, description="object goals with a known extent: stop within the success "
                                                     "radius of the object's footprint box, not of its centre")
    fallback_radius: float = Field(0.0, ge=0, description="object goals without a reachable cell within the success "
                                                          "radius: stop at the nearest reachable cells within this "
                                                          "(m); 0: no fallback (the navigation loop sets it)")
    max_goal_half_extent: float = Field(1.5, ge=0, description="the footprint box's half sizes are capped at "
                                                               "this (m): a huge region is not an object")


class ControllerConfig(_Section):
    """Turning a path into per-step velocity commands."""

    step_s: float = Field(1.0, gt=0, description="duration of one command (s); limits are per step")
    max_linear: float = Field(0.35, gt=0, description="metres per step at most")
    max_angular: float = Field(math.radians(60.0), gt=0, description="radians per step at most")
    lookahead: float = Field(0.5, gt=0, description="pure-pursuit lookahead along the path (m)")
    goal_tolerance: float = Field(0.15, gt=0, description="position reached within this (m)")
    yaw_tolerance: float = Field(math.radians(10.0), gt=0, description="final heading reached within this (rad)")
    turn_in_place: float = Field(math.radians(35.0), gt=0, description="heading errors above this turn first")
    discrete: bool = Field(False, description="Habitat discrete actions instead of continuous commands")
    discrete_forward: float = Field(0.25, gt=0, description="discrete MOVE_FORWARD length (m)")
    discrete_turn: float = Field(math.radians(30.0), gt=0, description="discrete TURN angle (rad)")


class NavigationConfig(_Section):
    """The driving loop: when to replan."""

    replan_every: int = Field(10, ge=1, description="replan at least every n steps")
    max_deviation: float = Field(0.4, gt=0, description="replan when the robot is this far from the path (m)")
    max_steps: int = Field(1000, ge=1, description="give up after this many steps")
    max_failed_replans: int = Field(5, ge=1, description="consecutive unreachable answers before giving up")
    optimistic_fallback: bool = Field(True, description="when observed free space does not connect the robot "
                                                        "to the goal, plan through unknown cells as well")
    fallback_radius: float = Field(2.0, ge=0, description="object goals that cannot be reached within the success "
                                                          "radius, even through unknown cells: drive to the nearest "
                                                          "reachable cells within this of the target (m); 0: give up")
    bump_radius: float = Field(0.08, ge=0, description="a collision marks an obstacle of this radius just ahead of "
                                                       "the robot for this drive's plans (m); 0: off")
    max_bumps: int = Field(200, ge=0, description="collisions remembered per drive")


class ExplorationConfig(_Section):
    """Frontier-based exploration."""

    budget_steps: int = Field(1500, ge=1)
    min_frontier_cells: int = Field(4, ge=1, description="smaller frontier clusters are ignored")
    gain_radius: float = Field(1.5, gt=0, description="unknown cells within this of a frontier count as its gain (m)")
    distance_weight: float = Field(1.0, ge=0, description="utility = gain_m2 - distance_weight * path_m")
    reach_radius: float = Field(0.6, gt=0, description="a frontier is reached when the robot is this close (m)")
    initial_spin: bool = Field(True, description="look around once at the start")
    camera_pitch: float = Field(math.radians(-30.0), description="camera pitch held while exploring (rad)")
    blacklist_radius: float = Field(0.5, gt=0, description="frontiers near a failed goal are skipped (m)")
    stuck_steps: int = Field(8, ge=1, description="no progress for this many steps: blacklist the goal")
    blind_radius: float | None = Field(
        None, ge=0, description="the camera cannot see the floor right around the robot: unknown cells this "
                                "close to it are drivable unless inflated (m); None: from the camera (where its "
                                "lowest ray comes down to free_ray_max_height) + 0.2 m")
    min_gain_m2: float = Field(0.05, ge=0, description="frontiers that can reveal less unknown area are ignored")
    look_around_m: float | None = Field(
        None, gt=0, description="turn a full circle again after driving this far (m) since the last one, as a "
                                "survey does at its waypoints: a narrow camera that only looks along its path "
                                "sees the objects beside it from few keyframes; None: only the initial turn")
    look_around_pitch: float = Field(0.0, description="camera pitch held during those turns (rad): level, as a "
                                                      "survey turns, to see objects as a person photographs them")


class PlanningSettings(BaseSettings):
    """Everything the planning node reads (``GSM_PLANNING_*``)."""

    model_config = settings_config("GSM_PLANNING_")

    occupancy: OccupancyConfig = Field(default_factory=OccupancyConfig)
    planner: PlannerConfig = Field(default_factory=PlannerConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    navigation: NavigationConfig = Field(default_factory=NavigationConfig)
    exploration: ExplorationConfig = Field(default_factory=ExplorationConfig)
    image_max_px: int = Field(1200, ge=64, description="longest side of a top-down PNG")
    step_timeout_s: float = Field(3.0, gt=0, description="driving loops wait this long for the robot's next "
                                                         "state after a command, then go on with the latest one "
                                                         "(a robot that does not count steps)")
    frame_wait_s: float = Field(0.5, ge=0, description="after a new state, wait this long for an RGB-D frame at "
                                                       "least as new (frame and state come on two keys) before "
                                                       "going on with the newest frame")
    grid_period_s: float = Field(1.0, ge=0, description="the occupancy grid planned on is published "
                                                        "(map.occupancy) when it changed, at most this often (s)")
