"""Typed configuration of the mapping service (environment prefix ``GSM_MAPPING_``, ``__`` between
nested names, e.g. ``GSM_MAPPING_OPTIM__ITERS_PER_KEYFRAME=20``).

Our seeding differs from the references in two places that measured better on generated homes:
splat sizes come from the pixel footprint of the seed spacing (elongated along oblique surfaces)
instead of nearest-neighbour distances, which made isolated seeds at edges 10 cm smears, and
grid seeds off colour edges take their block's mean colour. Free-space carving removes
Gaussians a keyframe sees through.

Reference values: Gaussian-SLAM / MAGiC-SLAM (``../shared/notes/method-digest.md`` §5): a new
submap every ~50 frames or on > 0.5 m / 50 deg of motion; seeding by back-projection, densified
where the map renders alpha < 0.6 or much deeper than the sensor; initial scale from the
nearest-neighbour distance, opacity 0.5; loss 0.8 L1 + 0.2 (1 - SSIM) colour + L1 depth + a scale
regulariser; low-opacity pruning; merge with ~2 cm voxels at the seams. The references run ~100
iterations per mapped frame on a GPU; on 2 CPU cores the budget below is far smaller, and dense,
edge-aware seeding carries most of the quality.

The optimisation budget is a number of steps (``OptimConfig.iters_*``), so a map does not depend
on how busy the machine is; ``cpu_budget_per_keyframe_s`` is a safety cap on process CPU time
(not wall clock), and only the live node adds a wall-clock cap, while fusion lags the stream.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field
from pydantic_settings import BaseSettings

from shared.settings import settings_config


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class InputConfig(_Section):
    """Validation of incoming frames."""

    min_depth_m: float = Field(0.1, ge=0, description="depth below this is treated as invalid")
    max_depth_m: float = Field(8.0, gt=0, description="depth above this is treated as invalid")
    min_valid_depth_fraction: float = Field(0.02, ge=0, le=1, description="frames with less valid depth are rejected")
    rotation_atol: float = Field(2e-3, gt=0, description="|R R^T - I| tolerance of a rigid pose (re-orthonormalised)")
    max_image_pixels: int = Field(4096 * 4096, gt=0)


class KeyframeConfig(_Section):
    """Which frames become keyframes (motion or overlap)."""

    min_translation_m: float = Field(0.15, ge=0, description="keyframe after this much translation")
    min_rotation_deg: float = Field(12.0, ge=0, description="keyframe after this much rotation")
    min_overlap: float = Field(0.8, ge=0, le=1, description="keyframe when less of the frame reprojects "
                                                          "into the last keyframe than this")
    max_gap_frames: int = Field(30, ge=1, description="keyframe at least every this many accepted frames")
    static_translation_m: float = Field(0.002, ge=0, description="a frame this close to the last accepted one ...")
    static_rotation_deg: float = Field(0.2, ge=0, description="... and turned less than this is a static view: "
                                                              "skipped, not counted (a robot at rest streams the "
                                                              "same view; counting it would make keyframes and "
                                                              "submaps depend on how long it rested)")


class SubmapConfig(_Section):
    """When to start a new submap (digest §5)."""

    max_frames: int = Field(50, ge=1, description="new submap after this many accepted frames")
    max_translation_m: float = Field(1.0, gt=0, description="... or this far from the submap's first keyframe "
                                                            "(digest: 0.5 m handheld; a robot steps 0.25 m)")
    max_rotation_deg: float = Field(180.0, gt=0, description="... or rotated this much from it (digest: 50 deg; a "
                                                             "robot turning on the spot would open a submap every "
                                                             "second frame)")


class SeedingConfig(_Section):
    """Back-projection of keyframe pixels into new Gaussians."""

    stride: int = Field(2, ge=1, description="uniform seeding grid stride (pixels) on a new submap")
    densify_stride: int = Field(2, ge=1, description="grid stride where an existing submap is densified")
    edge_quantile: float = Field(0.85, ge=0, le=1, description="pixels whose colour gradient is above this "
                                                              "quantile are seeded at stride 1")
    densify_alpha: float = Field(0.6, ge=0, le=1, description="densify where the submap's alpha is below")
    densify_depth_rel: float = Field(0.1, ge=0, description="... or its depth exceeds the sensor's by this fraction")
    densify_depth_abs_m: float = Field(0.05, ge=0, description="... plus this many metres")
    own_render_max_width: int = Field(160, ge=8, description="the closed submaps are rendered at most this wide "
                                                             "to find what they explain (upsampled per pixel); "
                                                             "160 on 320x240 frames: -40% CPU in that phase, "
                                                             "-0.1 dB on the first 200 home frames (1280: full "
                                                             "size)")
    takeover_color_error: float = Field(0.0, ge=0, description="a new submap also seeds where the closed submaps "
                                                                "render the view with a mean colour error above "
                                                                "this (0: off)")
    color_blur: float = Field(1.0, ge=0, description="grid seeds take the Gaussian-weighted mean colour of "
                                                     "their pixels (sigma = this x stride / 2 px; 0: the pixel)")
    init_opacity: float = Field(0.7, gt=0, lt=1, description="digest: 0.5; denser seeding with smaller splats covers better at 0.7")
    scale_from: Literal["footprint", "knn"] = Field("footprint", description="initial size from the pixel "
                                                    "footprint of the seed spacing (oriented along the slope) "
                                                    "or from the nearest seeds")
    footprint_factor: float = Field(0.9, gt=0, description="footprint: scale = factor x seed spacing on the "
                                                          "surface")
    max_stretch: float = Field(4.0, ge=1, description="footprint: at most this elongation on oblique surfaces")
    knn: int = Field(3, ge=1, le=16, description="knn: neighbours for the initial scale")
    scale_factor: float = Field(0.8, gt=0, description="knn: initial scale = factor x mean NN distance")
    min_scale_m: float = Field(0.002, gt=0)
    max_scale_m: float = Field(0.1, gt=0)
    flatten: float = Field(0.2, gt=0, le=1, description="scale along the surface normal relative to the "
                                                        "others (1 = isotropic)")


class OptimConfig(_Section):
    """Optimisation budget and loss (per submap, against its own keyframes)."""

    iters_per_keyframe: int = Field(8, ge=0, description="Adam steps after each new keyframe (5 -> 8: +0.26 dB "
                                                          "on 200 frames of a generated home for +30 % CPU)")
    iters_new_submap: int = Field(10, ge=0, description="Adam steps after a submap's first keyframe")
    final_iters_per_keyframe: int = Field(2, ge=0, description="extra steps per keyframe when a submap closes")
    cpu_budget_per_keyframe_s: float | None = Field(4.0, gt=0, description="safety cap: stop a keyframe's steps "
                                                     "after this many CPU seconds of the process (all threads; "
                                                     "not wall clock, so a busy machine does not cut steps; "
                                                     "None: off). The step counts are the budget: this cap is "
                                                     "~10x what 10 steps cost on a generated home (~0.35 s) "
                                                     "and only binds on unusual input")
    live_wall_budget_per_keyframe_s: float = Field(1.5, gt=0, description="live node only: when fusion lags "
                                                   "(live_backlog_keyframes or more keyframes waiting), a "
                                                   "keyframe's steps also stop after this many wall seconds "
                                                   "(at least one step), so fusion catches up with the stream")
    live_backlog_keyframes: int = Field(2, ge=1, description="live node: keyframes waiting for fusion from which "
                                                             "the wall-clock cap applies")
    max_opt_width: int = Field(320, ge=16, description="keyframes are downscaled to at most this width")
    current_keyframe_prob: float = Field(0.4, ge=0, le=1, description="chance a step uses the newest keyframe")
    loss_weighted: bool = Field(True, description="other steps draw a keyframe in proportion to its latest "
                                                  "loss (False: uniformly)")
    lambda_color: float = 1.0
    lambda_ssim: float = Field(0.2, ge=0, le=1, description="colour loss = (1-l) L1 + l (1 - SSIM)")
    ssim_full_res_max_width: int = Field(200, ge=0, description="wider targets compute SSIM at half resolution")
    lambda_depth: float = Field(1.0, ge=0)
    lambda_scale: float = Field(10.0, ge=0, description="penalty on scales above seeding.max_scale_m")
    lr_means: float = 2e-4
    lr_quats: float = 1e-3
    lr_log_scales: float = 5e-3
    lr_opacity: float = 5e-2
    lr_colors: float = 5e-3
    max_scale_m: float | None = Field(0.15, gt=0, description="hard cap on a Gaussian's scale after every step "
                                                              "(None: off; seeds start at <= seeding.max_scale_m)")
    prune_opacity: float = Field(0.05, ge=0, lt=1, description="prune Gaussians less opaque than this")
    prune_scale_m: float = Field(0.5, gt=0, description="prune Gaussians larger than this")
    torch_threads: int = Field(1, ge=1, description="torch threads beside numba's (2-core machines: 1)")
    device: str = Field("cpu", pattern=r"^(cpu|cuda(:\d+)?)$", description="where the optimiser runs: cpu (numba "
                                                                        "renderer) or cuda (gsplat when installed)")
    seed: int = 0


class CarveConfig(_Section):
    """Free-space carving: a Gaussian whose centre a keyframe sees through (its pixel's depth,
    the nearest within ``window`` pixels, lies clearly behind it) is a floater and is removed."""

    enabled: bool = True
    margin_abs_m: float = Field(0.1, ge=0, description="behind by more than this ...")
    margin_rel: float = Field(0.05, ge=0, description="... plus this fraction of the sensor depth")
    window: int = Field(5, ge=1, description="odd pixel window of the nearest sensor depth (edges, thin parts); "
                                             "an invalid pixel in it protects the Gaussian")


class MergeConfig(_Section):
    voxel_m: float = Field(0.02, gt=0, description="a closed submap's Gaussian is dropped as a seam duplicate "
                                                   "when its voxel is already occupied by the global map")


class MappingConfig(BaseSettings):
    """Everything the mapper needs; ``MappingConfig()`` gives the reference defaults."""

    model_config = settings_config("GSM_MAPPING_")

    input: InputConfig = Field(default_factory=InputConfig)
    keyframes: KeyframeConfig = Field(default_factory=KeyframeConfig)
    submaps: SubmapConfig = Field(default_factory=SubmapConfig)
    seeding: SeedingConfig = Field(default_factory=SeedingConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)
    merge: MergeConfig = Field(default_factory=MergeConfig)
    carve: CarveConfig = Field(default_factory=CarveConfig)
    queue_size: int = Field(16, ge=1, description="node: incoming frames buffered (oldest dropped and counted)")
    fusion_queue_size: int = Field(32, ge=1, description="node: keyframes waiting for fusion; when full, new "
                                                         "frames are dropped and counted")
    finalize_drain_s: float = Field(60.0, gt=0, description="node: finalize freezes the map once the frames "
                                                           "received before the request are handled, or after "
                                                           "this many seconds")
    snapshot_every_keyframes: int = Field(10, ge=1, description="node: persist a snapshot this often")
    heartbeat_s: float = Field(10.0, gt=0, description="node and build: the map's writer refreshes its heartbeat "
                                                      "this often (s); a reader on another host sees a map "
                                                      "whose beats stopped for 4 intervals (30 s at least) "
                                                      "as interrupted")
    progress_every_frames: int = Field(10, ge=1, description="node: publish progress this often")
