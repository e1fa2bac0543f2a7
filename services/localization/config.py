"""Typed configuration of the localization service, with the reference defaults.

One model, :class:`LocalizationSettings`, with a section per stage. It is a pydantic-settings model:
every field can be set from the environment with the prefix ``GSM_LOCALIZATION_`` and ``__`` between
nested names, e.g. ``GSM_LOCALIZATION_GLOBAL_SCORING__THRESHOLD=fixed`` or
``GSM_LOCALIZATION_TRAIN__TIME_BUDGET_S=120``. The sections are plain pydantic models so that the pure
logic can take them without the settings machinery (``GlobalScoringConfig()`` etc.).

Reference values: 6DGS (Bortolon et al. 2024) for the rays, the scorer and its training target;
LUDVIG (Marrie et al.) for the diffusion. What goes beyond the paper, and why each default is what
it is (with the measurements), is in ``docs/localization.md``; the descriptions here stay short.
"""

from __future__ import annotations

from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_settings import BaseSettings

from shared.settings import settings_config


#: the user-facing localization method names; each is one stage composition of
#: ``services.localization.methods.METHODS`` (which checks that it holds exactly these)
MethodName = Literal["gauscoremap", "no_global", "no_local", "no_finetune", "gt_region", "gaussnav", "retrieval"]
METHOD_NAMES: tuple[str, ...] = get_args(MethodName)
#: ``<method>+refine``: that method's estimate refined by render-and-match
REFINE_SUFFIX = "+refine"


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class GlobalScoringConfig(_Section):
    """Per-Gaussian semantic score, threshold, diffusion, connected components (paper §3.3)."""

    score: Literal["cosine", "relevancy"] = Field(
        "relevancy",
        description="per-Gaussian score: relevancy against the encoder's negatives (LERF) or cosine (paper S_g)")
    threshold: Literal["otsu", "fixed", "quantile", "otsu+quantile"] = Field(
        "otsu+quantile",
        description="seed threshold tau: Otsu's, a fixed value, a quantile, or the larger of Otsu's and the quantile")
    fixed_threshold: float = Field(0.5, description="tau when threshold='fixed'")
    seed_quantile: float = Field(0.97, gt=0, lt=1, description="tau when threshold='quantile' (the top 3 %)")
    min_score: float | None = Field(None, description="never threshold below this score (None: no floor)")
    diffusion: bool = Field(True, description="LUDVIG-style diffusion of the thresholded seeds")
    knn: int = Field(16, ge=2, le=256, description="neighbours per Gaussian in the graph (LUDVIG: 100-200; "
                                                   "16 keeps 200k-Gaussian maps fast on 2 cores)")
    bandwidth: float = Field(1.0, gt=0, description="appearance bandwidth bw: exp(-|e_i-e_j|^2/(bw*median^2))")
    geo_sigma_factor: float = Field(1.0, gt=0, description="geometric sigma = factor x median k-th neighbour distance")
    appearance_pca_dims: int = Field(16, ge=1, description="PCA dims of the lifted features in the edge weights")
    colour_weight: float = Field(1.0, ge=0, description="weight of the RGB colour in the appearance vector")
    diffusion_iters: int = Field(60, ge=0)
    diffusion_alpha: float = Field(0.97, gt=0, lt=1, description="propagation vs restart toward the seeds")
    unary_power: float = Field(
        0.0, ge=0, description="exponent of the normalised score prior u in sqrt(u) A sqrt(u); 0: off")
    diffused_threshold: float = Field(0.35, gt=0, lt=1, description="diffused mass that selects a Gaussian")
    support_hops: int = Field(6, ge=0, description="diffusion runs on Gaussians within this many graph hops of a seed")
    link_factor: float = Field(
        3.0, gt=0,
        description="selected kNN neighbours closer than this x the median neighbour distance are one region")
    min_region_gaussians: int = Field(20, ge=1)
    min_top_above_floor_m: float | None = Field(
        None, gt=0, description="drop regions whose 90th height percentile stays this close to the floor (None: keep)")
    max_regions: int = Field(24, ge=0, description="keep the best this many regions (0: all)")
    rank_regions_by: Literal["mass", "mean"] = Field("mass", description="order of the candidates: summed score "
                                                                        "(size x mean; big coherent regions first) "
                                                                        "or mean score")


class RayConfig(_Section):
    """Normals, ray sampling and pose from rays (paper §3.4, 6DGS)."""

    normal_k: int = Field(20, ge=3, description="centres in each normal's PCA (6DGS: ~20)")
    min_opacity: float = Field(0.1, ge=0, le=1, description="Gaussians below this opacity cast no rays")
    max_scale: float = Field(0.5, gt=0, description="Gaussians with a larger sigma (m) cast no rays")
    max_offset: float = Field(0.1, gt=0, description="origins at most this far from the centre (m)")
    rays_per_gaussian: int = Field(2, ge=1, description="rays per sampled Gaussian in training")
    infer_rays_per_gaussian: int | None = Field(None, ge=1, description="rays per Gaussian at inference (None: 1 for "
                                                                       "the pnp solver, 4 for the rays solver)")
    pose_solver: Literal["pnp", "rays"] = Field(
        "pnp",
        description="pnp: PnP-RANSAC on patch -> attended-origin pairs; rays: 6DGS line intersection (paper)")
    pnp_threshold_cells: tuple[float, ...] = Field(
        (1.5,), min_length=1, description="RANSAC reprojection thresholds (patch cells), one hypothesis each")
    pnp_retry_threshold_cells: tuple[float, ...] = Field(
        (1.0, 2.5),
        description="thresholds tried when those find no pose, before the ray intersection (empty: no retry)")
    pnp_min_inliers: int = Field(8, ge=4)
    pnp_ransac: Literal["usac", "classic"] = Field(
        "usac",
        description="OpenCV's USAC (PROSAC by attention mass, MSAC, local optimisation) or classic solvePnPRansac")
    pnp_ransac_solver: Literal["epnp", "ap3p"] = Field("epnp", description="minimal solver inside the classic "
                                                                         "PnP-RANSAC (OpenCV): EPnP on 5 "
                                                                         "correspondences or AP3P on 4")
    pnp_ransac_iterations: int = Field(300, ge=10, description="RANSAC iterations per threshold hypothesis (at most)")
    pnp_upright: bool = Field(
        True, description="also solve each PnP hypothesis with zero roll and keep the level pose by the rules below")
    upright_min_support: float = Field(0.8, gt=0, description="the level pose wins if it keeps this share of the free "
                                                              "pose's inliers ...")
    upright_max_free_roll_deg: float = Field(
        25.0, ge=0, le=90, description="... or if the free pose rolls more than this")
    verify_regions: int = Field(
        0, ge=0, description="render-and-compare the best this many regions on the paper's selection; 0 or 1: off")
    verify_margin: float = Field(1.5, ge=1, description="no verification when the best share is this many times the "
                                                       "second's")
    verify_dense_rays: int = Field(8192, ge=64, description="rays of each verification pose's dense pass")
    verify_long_side: int = Field(160, ge=32, description="size (px) of the verification renders")
    verify_pnp_iterations: int = Field(300, ge=10, description="RANSAC iterations of a verification pose (one "
                                                               "threshold, the middle of pnp_threshold_cells)")
    camera_height_range_m: tuple[float, float] | None = Field(
        (0.3, 2.2), description="plausible goal-camera heights above the map's floor (m); None: off")

    @field_validator("pnp_threshold_cells", "pnp_retry_threshold_cells", mode="before")
    @classmethod
    def _thresholds_tuple(cls, v):
        # one number (e.g. GSM_LOCALIZATION_RAYS__PNP_THRESHOLD_CELLS=1.5) is a one-hypothesis tuple
        return (v,) if isinstance(v, (int, float, str)) and not isinstance(v, bool) else v

    @field_validator("camera_height_range_m")
    @classmethod
    def _height_range_ordered(cls, v):
        if v is not None and not v[0] < v[1]:
            raise ValueError(f"camera_height_range_m must be (low, high) with low < high, got {v}")
        return v
    pnp_min_conf_quantile: float = Field(0.2, ge=0, lt=1, description="leave out this share of the least confident "
                                                                      "patches")
    pnp_top_m: int = Field(2, ge=1, description="attended rays averaged into each patch's 3-D point (more blend the "
                                                "surfaces a patch attends to)")
    view_passes: int = Field(1, ge=0, description="rounds of re-posing on the Gaussians the PnP pose sees; 0: off")
    view_rays: int = Field(12288, ge=64, description="rays of each view pass")
    view_max_depth_m: float = Field(8.0, gt=0, description="a view pass casts from Gaussians nearer than this (m) ...")
    view_render_px: int = Field(64, ge=16, description="... and not hidden behind the surface of a depth render of this "
                                                       "long side (px)")
    view_depth_tol_m: float = Field(0.15, ge=0, description="... by more than this (m, + 3 % of the depth)")
    sparse_rays_per_region: int = Field(1024, ge=16, description="rays per candidate region in the selection pass")
    cache_gaussian_keys: bool = Field(
        True, description="keep each Gaussian's ray key per map version where keys depend on the Gaussian only")
    cache_sparse_keys: bool = Field(
        True, description="keep the selection pass's rays and keys per map version and category")
    region_semantic_power: float = Field(
        0.5, ge=0,
        description="winner: best share x (mean semantic score / the best candidate's) ^ power; 0: the share alone")
    region_centre_sigma: float | None = Field(
        0.25, gt=0,
        description="selection weighs patches by exp(-|bearing|^2 / 2 sigma^2); None: plain sum (the paper)")
    target_centre_min_inliers: int | None = Field(
        20, ge=4, description="with this many PnP inliers the target is the surface at the image centre; None: off")
    target_centre_window: float = Field(0.1, gt=0, le=1, description="side of the central window (share of the "
                                                                     "image) whose first surface is the image centre's")
    target_centre_snap_m: float = Field(
        0.15, gt=0, description="an image-centre target reports the goal category's candidate this close to it")
    dense_rays: int = Field(8192, ge=64, description="rays of the pose's dense pass in and around the winning region")
    dense_margin: float = Field(
        0.75, ge=0, description="the dense pass also casts from Gaussians this close (m) to the winning region's box")
    top_k: int = Field(100, ge=2, description="best rays that are triangulated (6DGS: ~100)")
    recast_rounds: int = Field(
        1, ge=0, description="rounds of re-casting rays at the current centre estimate (rays solver)")
    recast_rays: int = Field(8192, ge=16)
    recast_spread: float = Field(
        0.35, gt=0, description="re-cast rays aim at points this spread (m) around the estimate")
    robust_iters: int = Field(3, ge=0, description="Cauchy re-weighting rounds of the line intersection")
    orientation: Literal["correspondence", "mean_direction"] = Field(
        "correspondence",
        description="rotation from patch -> ray correspondences (Kabsch) or 6DGS's mean direction + up vector")
    up_source: Literal["network", "gravity"] = Field(
        "network", description="camera up from the scorer's up head, or assume no roll (world z is up)")


class OpenCategoryConfig(_Section):
    """Region selection when the caller names no goal category (Instance ImageNav gives none).

    The paper's path bets on one category: the closed-vocabulary classifier's top-1 guess, whose
    regions are the only candidates. On rendered goal images that guess is often wrong (a potted plant
    read as toilet .29 / bed .29 / couch .16 / chair .13 / potted plant .07), and on the weak lifted
    fields of the evaluation's maps even the right category's regions often miss the object. So with
    ``enabled`` the candidates are (a) the global regions of *every* category in ``categories``, at
    most ``regions_per_category`` each (cached per map version and category: cheap after the first
    goal), and (b) class-agnostic regions around the peaks of the goal image's attention over the
    whole map (one sparse pass of ``peak_rays`` rays from every Gaussian); all of them are scored
    together in one sparse-ray pass (``pose.region_scores``) and a candidate's score is its share
    times a prior to the power ``prior_power``: the classifier's probability of its category for a
    semantic region, ``peak_prior`` for a peak region. The winner's category is the goal's category
    (the classifier's top-1 when a peak region wins). Measured: docs/localization.md."""

    enabled: bool = Field(
        True, description="with no category from the caller: every category's regions plus attention-peak regions")
    with_category: bool = Field(
        True, description="a caller's category takes the open selection too (its regions and the peaks)")
    categories: tuple[str, ...] | None = Field(None, description="the categories whose regions are candidates "
                                                                 "(None: the encoder's goal vocabulary)")
    regions_per_category: int = Field(8, ge=1, description="best regions of each category that become candidates")
    sparse_rays_total: int = Field(8192, ge=64, description="rays of the selection pass, split over the candidates "
                                                            "(the paper's path: 16 x 1024)")
    min_rays_per_region: int = Field(64, ge=8, description="never fewer rays per candidate than this")
    fine_candidates: int = Field(
        0, ge=0, description="re-score the best this many candidates in a fine pass (0: the coarse pass decides)")
    fine_rays_per_region: int = Field(1024, ge=16, description="rays per candidate in the fine pass (the paper's "
                                                               "path: 1024)")
    prior_power: float = Field(
        0.5, ge=0, description="candidate score = share x prior ^ power (0: the classifier is ignored)")
    semantic_power: float = Field(
        0.5, ge=0, description="semantic candidate x (mean score / its category's best) ^ power")
    size_power: float = Field(
        0.15, ge=0, description="semantic candidate x (its size / its category's largest) ^ power")
    peaks: int = Field(4, ge=0, description="class-agnostic candidates at the goal image's attention peaks (0: none)")
    peak_rays: int = Field(8192, ge=64, description="rays of the whole-map pass that finds the peaks (see "
                                                    "sparse_rays_total for 16384 vs 8192)")
    peak_quantile: float = Field(
        0.95, ge=0, lt=1, description="only whole-map ray scores above this quantile count towards a peak")
    peak_cell_m: float = Field(
        0.5, gt=0, description="floor cells (m) in which the peak pass's attention is summed (with 8 neighbours)")
    peak_radius_m: float = Field(
        0.6, gt=0, description="a peak region: the Gaussians within this distance (m); closer peaks merge")
    peak_min_z_m: float = Field(0.05, description="Gaussians below this height (the floor) cast no peak rays and "
                                                  "join no peak region")
    peak_prior: float = Field(0.2, gt=0, le=1, description="prior of a peak region (in place of p(category))")
    peak_min_gaussians: int = Field(20, ge=1, description="smaller peak regions are dropped")
    # docs/eval-iin.md, "The ranking": exploration home 102 0.70 -> 0.90, bench home 0 without a category 0.67 -> 0.83
    support_min_inliers: int | None = Field(
        30, ge=1, description="the sparse pass's winner needs this many PnP inliers in a quick pose, else the best "
                                "candidates are posed and score x inliers decides among the winner and those "
                                "that reach it (None: the sparse pass decides)")
    support_candidates: int = Field(
        6, ge=2, description="candidates posed by the support check when the winner falls short")


class ScorerConfig(_Section):
    """The ray/image cross-attention network (6DGS architecture, sized for 2 CPU cores)."""

    origin_freqs: int = Field(8, ge=0, description="6DGS: 8")
    direction_freqs: int = Field(8, ge=0, description="6DGS: 8")
    colour_freqs: int = Field(6, ge=0, description="6DGS: 6")
    hidden: int = Field(128, ge=8, description="ray MLP width (6DGS: 512)")
    dim: int = Field(128, ge=8, description="attention dimension (6DGS: 384)")
    feature_dim: int = Field(64, ge=4, description="PCA dimension of the backbone's patch tokens")
    # The 6DGS inputs (origin, direction, patch bearing) let the learned term memorise "at this bearing of
    # this keyframe I see that place": on a generated home (24 IIN goal views no keyframe took, 300 steps)
    # fine-tuning with them moved the PnP pose from 0.25 m (untrained prior) to 0.87 m median, without
    # them to 0.31 m (and fewer gross failures). They stay available (the reference architecture, and
    # the "rays" pose solver needs direction-aware scores) but are off by default.
    ray_origin: bool = Field(False, description="the ray encoder reads the origin's positional encoding (6DGS)")
    ray_direction: bool = Field(False, description="the ray encoder reads the direction's positional encoding (6DGS)")
    query_bearing: bool = Field(False, description="the patch queries read the 2-D positional encoding of their "
                                                   "bearing (6DGS)")
    ray_features: bool = Field(
        True, description="rays carry their Gaussian's lifted token feature, logits a token-cosine prior")
    prior_init: float = Field(8.0, gt=0, description="initial weight of the token-cosine prior in the logits")
    patch_pe_freqs: int = Field(4, ge=0, description="2-D positional encoding of the patch grid")
    patch_colour: bool = Field(True, description="add each patch's mean colour (encoded like the rays') to its query")
    keyframe_long_side: int = Field(320, ge=32, description="keyframes enter the backbone at this long side")
    goal_long_side: int = Field(256, ge=32, description="goal images enter the backbone at this long side (px)")
    patch_blocks: tuple[int, ...] = Field((10,), description="EfficientNet-Lite blocks whose outputs are the patch "
                                                             "tokens (see backbone.EfficientNetMidLevel)")


class TrainConfig(_Section):
    """Per-map fine-tuning (and pre-training) with the 6DGS loss."""

    target_scale: float = Field(0.5, gt=0, description="t = 1 - tanh(d_perp / scale) (m; 6DGS: 1.0)")
    fov_limited: bool = Field(True, description="only rays whose origin the camera sees get a target")
    occlusion_from_depth: bool = Field(
        True, description="use the keyframe depth to drop origins hidden from the camera")
    iterations: int = Field(4000, ge=1)
    time_budget_s: float = Field(180.0, gt=0, description="stop fine-tuning after this many seconds")
    lr: float = Field(1e-3, gt=0)
    lr_final_factor: float = Field(0.1, gt=0, le=1, description="cosine decay of the learning rate to lr x factor")
    images_per_step: int = Field(4, ge=1, description="images scored against one shared ray set per step")
    rays_per_step: int = Field(4096, ge=64)
    patches_per_view: int | None = Field(96, ge=1, description="patches of each view used per step (None: all)")
    frustum_fraction: float = Field(0.75, ge=0, le=1, description="share of a step's rays cast from Gaussians the "
                                                                  "step's cameras see (the rest from anywhere)")
    resample_every: int = Field(1, ge=1, description="draw a new ray set every this many steps (6DGS: 10)")
    mse_weight: float = Field(0.1, ge=0, description="weight of the 6DGS MSE(score, target) term")
    patch_loss_weight: float = Field(1.0, ge=0, description="auxiliary per-patch attention target (each patch "
                                                             "attends to the rays whose origin it sees)")
    patch_target: Literal["sixdgs", "origin"] = Field(
        "origin", description="per-patch target: the patch cell's rays by 6DGS target, or by origin visibility alone")
    up_loss_weight: float = Field(0.2, ge=0)
    max_keyframes: int = Field(400, ge=1, description="keyframes used for training (evenly spaced)")
    crops_per_keyframe: int = Field(1, ge=0, description="extra training views per keyframe: random zoomed crops")
    crop_scale: tuple[float, float] = Field((0.45, 0.8), description="crop side as a fraction of the keyframe's")
    lift_crops: bool = Field(True, description="the crops also feed the lifted token features (multi-scale)")
    holdout_lifting: bool = Field(
        True, description="train each view against features lifted from the other half of the keyframes")
    seed: int = 0
    pretrained: str | None = Field(
        "builtin", description="initial weights: 'builtin' (when present and matching), a path, or None (random)")
    torch_threads: int = Field(2, ge=1)


class RefineConfig(_Section):
    """Optional pose refinement by rendering the map at the estimate and 2D-3D matching (PnP)."""

    enabled: bool = False
    features: Literal["flow", "sift", "orb", "sift+flow", "orb+flow"] = Field(
        "flow", description="goal -> render correspondences: dense optical flow, SIFT / ORB, or those then the flow")
    flow_step_px: int = Field(6, ge=1, description="grid spacing (render pixels) of the flow correspondences")
    flow_blur_sigma_px: float = Field(2.0, ge=0, description="blur of the goal image (render px) before the flow")
    ratio: float = Field(0.8, gt=0, lt=1)
    ransac_px: float = Field(5.0, gt=0)
    min_inliers: int = Field(8, ge=4)
    render_long_side: int = Field(320, ge=32)
    iterations: int = Field(4, ge=1)
    max_correction_m: float = Field(1.0, gt=0, description="corrections larger than this are rejected")
    min_improvement: float = Field(
        0.7, gt=0, le=1, description="a correction must bring the median reprojection error below this x the current")


class GaussNavConfig(_Section):
    """The GaussNav-style peer: match the goal image against views of every candidate instance."""

    views_per_instance: int = Field(8, ge=1)
    view_source: Literal["keyframes", "render"] = "keyframes"
    features: Literal["orb", "sift"] = "sift"
    ratio: float = Field(0.8, gt=0, lt=1)
    ransac_px: float = Field(4.0, gt=0)
    pnp: bool = Field(True, description="pose of the goal camera by PnP on the best view's matches (its depth)")
    long_side: int = Field(320, ge=32)
    region_link_factor: float | None = Field(
        3.0, gt=0, description="the peer's candidates use this GlobalScoringConfig.link_factor (None: the scorer's)")


class LocalizerConfig(_Section):
    preset: Literal["default", "paper"] = Field("default", description="settings preset under the other values "
                                                                       "(PRESETS; docs/localization.md)")
    method: Literal["gauscoremap", "gaussnav", "retrieval"] = "gauscoremap"
    seed: int = 0
    prepare_regions: bool = Field(
        True, description="compute every category's regions in the background once a map is trained")


#: the named presets (``GSM_LOCALIZATION_LOCALIZER__PRESET``): per section the values a preset sets.
#: ``default``: ours, the options beyond the paper on; ``paper``: the paper's choices where ours differ
#: (the scorer's architecture and training stay ours: a map's trained weights fit either).
PRESETS: dict[str, dict[str, dict]] = {
    "default": {},
    "paper": {
        "global_scoring": {"score": "cosine", "threshold": "otsu", "max_regions": 0},
        "open_category": {"enabled": False, "with_category": False},
        "rays": {"pose_solver": "rays", "orientation": "mean_direction", "recast_rounds": 0, "view_passes": 0,
                 "region_semantic_power": 0.0, "region_centre_sigma": None, "target_centre_min_inliers": None,
                 "verify_regions": 0},
        "refine": {"enabled": False},
        "keyframe_pose": {"enabled": False},
        "focal": {"enabled": False},
        "confidence": {"enabled": False},
    },
}


class LocalizationSettings(BaseSettings):
    """All settings of the localization service (env prefix ``GSM_LOCALIZATION_``)."""

    model_config = settings_config("GSM_LOCALIZATION_")

    localizer: LocalizerConfig = Field(default_factory=LocalizerConfig)
    global_scoring: GlobalScoringConfig = Field(default_factory=GlobalScoringConfig)
    rays: RayConfig = Field(default_factory=RayConfig)
    open_category: OpenCategoryConfig = Field(default_factory=OpenCategoryConfig)
    scorer: ScorerConfig = Field(default_factory=ScorerConfig)
    train: TrainConfig = Field(default_factory=TrainConfig)
    refine: RefineConfig = Field(default_factory=RefineConfig)
    gaussnav: GaussNavConfig = Field(default_factory=GaussNavConfig)
    keyframe_pose: "KeyframePoseConfig" = Field(default_factory=lambda: KeyframePoseConfig())
    # sections defined at the end of this module (LocalizationSettings.model_rebuild() there)
    focal: FocalConfig = Field(default_factory=lambda: FocalConfig())
    confidence: ConfidenceConfig = Field(default_factory=lambda: ConfidenceConfig())

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data):
        # the preset's values go under what the environment or the caller set (a section given as a
        # model is taken as it is)
        if not isinstance(data, dict):
            return data
        loc = data.get("localizer") or {}
        name = loc.preset if isinstance(loc, BaseModel) else loc.get("preset", "default")
        if name not in PRESETS:
            return data  # the field's own validation names the choices
        out = dict(data)
        for section, values in PRESETS[name].items():
            given = out.get(section)
            if given is None:
                out[section] = dict(values)
            elif isinstance(given, dict):
                out[section] = {**values, **given}
        return out


# ------------------------------------------------------------------ sections beyond the paper (appended)
class FocalConfig(_Section):
    """Goal images of unknown field of view (``services.localization.focal``): with no ``hfov_deg`` from
    the caller and none in the photo's EXIF, the scorer methods localize at ``prior_hfov_deg``, estimate
    the focal length from that pose's correspondences and localize again with it."""

    enabled: bool = Field(True, description="estimate the focal length with the pose; False: localize at "
                                            "prior_hfov_deg")
    prior_hfov_deg: float = Field(60.0, gt=0, lt=180, description="the first pass's field of view (deg)")
    hfov_range_deg: tuple[float, float] = Field((30.0, 120.0), description="the focal search's range (deg)")
    steps: int = Field(16, ge=2, description="fields of view tried, evenly in log focal")
    threshold_cells: float = Field(1.0, gt=0, description="PnP inlier threshold (goal patch cells)")
    min_inliers: int = Field(12, ge=6, description="fewer inliers: the prior stands")
    min_conf_quantile: float = Field(0.2, ge=0, lt=1, description="leave out the least confident patches")
    max_passes: int = Field(2, ge=1, le=4, description="localizations at most after the first one: another "
                                                       "when the estimate moved by more than rerun_change")
    rerun_change: float = Field(0.05, gt=0, description="relative focal change that asks for another pass")
    render_refine: bool = Field(True, description="sharpen each estimate on the map rendered at it (dense flow "
                                                  "goal -> render, focal.focal_by_render)")
    render_long_side: int = Field(320, ge=32, description="that render's size (px)")
    render_range: float = Field(1.25, gt=1, description="its focal search: within this factor of the estimate")
    render_threshold_px: float = Field(2.0, gt=0, description="its PnP inlier threshold (render px)")
    render_min_inliers: int = Field(30, ge=6, description="fewer flow inliers: the ray stage's estimate stands")
    render_min_share: float = Field(0.5, ge=0, le=1, description="a smaller inlier share of the flow's "
                                                                 "correspondences: the ray stage's estimate stands "
                                                                 "(7-Scenes frame 40: 38 %, 13 % off; the accepted "
                                                                 "ones 57-97 %)")


class ConfidenceConfig(_Section):
    """The estimate's ``confidence`` (``services.localization.confidence``): the calibrated probability
    that the goal camera is within 0.5 m and the target on the goal instance."""

    enabled: bool = Field(True, description="False: the selection's heuristic (share x semantic score) stands")
    model_path: str | None = Field(None, description="a fitted model (gsm localize calibrate --out); None: the "
                                                     "one shipped with the package")
    render_long_side: int = Field(160, ge=32, description="the render_ncc feature's render size (px)")


class KeyframePoseConfig(_Section):
    """The keyframe-matching final pose stage (beyond the paper; ``services.localization.keyframe_pose``):
    the goal image matched (SIFT, mutual + ratio) against the real images of the keyframes that see what
    the estimated camera sees, the matches lifted with the keyframes' depth, one PnP-RANSAC + LM over
    all of them; kept only when well supported, else the previous pose stands."""

    enabled: bool = Field(True, description="run the stage after the scorer methods' pose (and the refinement)")
    keyframes: int = Field(4, ge=1, le=32, description="keyframes matched per candidate place (most co-visible)")
    min_covisible: float = Field(0.1, ge=0, le=1, description="a keyframe must see this share of the points the "
                                                             "candidate camera sees")
    min_matching_pairs: float = Field(0.2, ge=0, le=1, description="the stage runs on a map where at least this "
                                      "share of neighbouring keyframe pairs share min_inliers matches consistent "
                                      "with their poses (7-Scenes 0.78; a generated home 0.04, where it verified "
                                      "no goal); computed once per map version")
    rounds: int = Field(2, ge=1, le=4, description="keyframe selections: the first from the candidate's pose, "
                                                   "each further one from the last solved pose")
    retrieval_seeds: int = Field(2, ge=0, le=8, description="candidate places besides the ray stage's pose: the "
                                                            "poses of this many nearest keyframes by the backbone's "
                                                            "global descriptor (0: the ray stage's place only)")
    max_features: int = Field(2000, ge=100, description="SIFT keypoints per image (640x480 7-Scenes frames give "
                                                          "1700-2000 at most)")
    long_side: int = Field(640, ge=64, description="images are matched at this many pixels on the longer side")
    ratio: float = Field(0.8, gt=0, lt=1, description="Lowe's ratio test")
    ransac_px: float = Field(4.0, gt=0, description="PnP-RANSAC threshold (pixels at long_side; 3 -> 4 on the 7-Scenes stretch protocol: far goals 0.97 -> 0.88 cm median, recall at 5 cm / 5 deg 0.93 -> 1.0)")
    ransac_iterations: int = Field(2000, ge=10)
    ransac_restarts: int = Field(3, ge=1, le=8, description="PnP-RANSACs over differently ordered matches, each "
                                                            "refined; the verified pose with most inliers wins (7-Scenes "
                                                            "stretch: near goals 0.83 -> 0.67 cm, recall at 2 cm 0.81 -> 0.94)")
    final_px: float = Field(1.5, gt=0, description="the last Levenberg-Marquardt fit uses the matches within this "
                                                   "(pixels at long_side): the RANSAC threshold narrows to it")
    min_inliers: int = Field(40, ge=6, description="a pose needs this many inlier matches ...")
    min_inlier_ratio: float = Field(0.05, ge=0, le=1, description="... this share of the lifted matches (a goal "
                                                                 "point matched in several keyframes counts once "
                                                                 "per keyframe; real depth misregistered with colour "
                                                                 "makes some outliers: 0.08-0.6 on 7-Scenes goals "
                                                                 "posed to 2 cm; random sets give none) ...")
    max_median_px: float = Field(1.5, gt=0, description="... a median inlier reprojection error below this "
                                                        "(pixels at long_side) ...")
    min_spread: float = Field(0.05, ge=0, le=1, description="... and inliers spread over this share of the image "
                                                            "(their bounding box's area)")
    max_move_m: float = Field(1.0, gt=0, description="consistency: the pose moves at most this far from its "
                                                     "candidate place's pose ...")
    max_turn_deg: float = Field(45.0, gt=0, le=180, description="... and turns at most this much")
    max_depth_step: float = Field(0.03, gt=0, description="a keyframe keypoint is lifted only where its depth "
                                                          "neighbourhood varies less than this share of the depth "
                                                          "(no edges: colour and depth of real sensors are offset)")
    edge_px: int = Field(0, ge=0, description="... and where no depth edge lies within this many pixels (of a "
                                              "640-wide keyframe; 0: the four neighbours only)")


LocalizationSettings.model_rebuild()
