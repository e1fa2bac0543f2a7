"""Typed configuration of the localization service, with the reference defaults.

One model, :class:`LocalizationSettings`, with a section per stage. It is a pydantic-settings model:
every field can be set from the environment with the prefix ``GSM_LOCALIZATION_`` and ``__`` between
nested names, e.g. ``GSM_LOCALIZATION_GLOBAL_SCORING__THRESHOLD=fixed`` or
``GSM_LOCALIZATION_TRAIN__TIME_BUDGET_S=120``. The sections are plain pydantic models so that the pure
logic can take them without the settings machinery (``GlobalScoringConfig()`` etc.).

Reference values: 6DGS (Bortolon et al. 2024) for the rays, the scorer and its training target;
LUDVIG (Marrie et al.) for the diffusion; see ``../shared/notes/method-digest.md`` §1-2 and the
docstrings of each field for what was changed and why.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class GlobalScoringConfig(_Section):
    """Per-Gaussian semantic score, threshold, diffusion, connected components (paper §3.3)."""

    score: Literal["cosine", "relevancy"] = Field(
        "relevancy", description="relevancy against the encoder's negatives (LERF-style readout; for the offline "
                                 "ImageNet encoder: the category's probability against the other categories and "
                                 "the indoor negatives) or the cosine of the feature with the query (paper eq. "
                                 "S_g). Bench homes 0 / 1 / 3, 12 goals each, correct instance cosine -> "
                                 "relevancy: 0.92 / 0.58 / 0.42 -> 1.00 / 0.83 / 0.42 with the category, 0.92 / "
                                 "0.75 / 0.50 -> 1.00 / 0.92 / 0.50 without (home 3's median pose got worse: "
                                 "0.79 -> 2.16 m without the category)")
    threshold: Literal["otsu", "fixed", "quantile", "otsu+quantile"] = Field(
        "otsu+quantile", description="how the seed threshold tau is chosen: Otsu's, a fixed value, a quantile of "
                                     "the scores, or the larger of Otsu's and the quantile (default: an instance is a "
                                     "small part of a home, and on a weak feature field Otsu alone splits the home "
                                     "in halves; a probe on a lifted 354k-Gaussian home seeded 45 % of it). The "
                                     "quantile alone (with max_regions 24), 12 goals a home: correct instance with "
                                     "the category 1.00 / 0.92 / 0.58 -> 1.00 / 0.92 / 0.67 on bench homes 0 / 1 / 3, "
                                     "without it 1.00 / 0.83 / 0.67 / 0.50 / 0.42 -> 0.83 / 0.83 / 0.67 / 0.42 / 0.42 "
                                     "on bench homes 0 / 1 / 3 and eval homes 100 / 101")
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
    unary_power: float = Field(0.0, ge=0, description="exponent of the (min-max normalised) score prior u in "
                                                      "sqrt(u) A sqrt(u); 0 = off (a probe found any u < 1 drains "
                                                      "the mass the restart feeds, so gaps do not fill)")
    diffused_threshold: float = Field(0.35, gt=0, lt=1, description="diffused mass that selects a Gaussian")
    support_hops: int = Field(6, ge=0, description="diffusion runs on Gaussians within this many graph hops of a seed")
    link_factor: float = Field(3.0, gt=0, description="selected neighbours (kNN graph edges) closer than factor x "
                                                      "median nearest-neighbour distance are one region (3: ~3.8 cm "
                                                      "on the bench maps). 8 (~10 cm) keeps a couch in one region "
                                                      "(at 3 home 3's couch fell into many; correct on bench homes "
                                                      "3 / 0: 0.67 / 1.00 at 8 against 0.42 / 0.92 at 3) but joins "
                                                      "a weak field's wall fragments into strips metres long whose "
                                                      "dense pass is off: home 0's median position 0.25 -> 0.46 m, "
                                                      "and the end-to-end goal 0.21 -> 1.15 m")
    min_region_gaussians: int = Field(20, ge=1)
    min_top_above_floor_m: float | None = Field(
        None, gt=0, description="regions whose Gaussians (their 90th height percentile) stay within this of the map's "
                                "floor are floor, not a goal object, and are dropped (None: kept; no floor estimate: "
                                "kept). Off: at 0.1 it fixed a bench chair goal won by a floor patch and lost another "
                                "(144 bench goals), and on the maps of a full evaluation (10 homes, 240 goals) it lost "
                                "2 goals and moved the median pose from 0.52 to 0.62 m with the category, 0.45 to "
                                "0.50 m without (the selection among the remaining regions changes)")
    max_regions: int = Field(24, ge=0, description="keep the best regions (0: all). With a weak lifted field a small "
                                                   "goal object ranks low by mass (a potted plant: 12th of 15 regions "
                                                   "on a generated home); 16 instead of 8 candidates (1024 sparse rays "
                                                   "each instead of 1536) took the right-instance rate from 0.67 to "
                                                   "0.92 and 0.17 to 0.42 on two homes (12 goals each); 24 instead of "
                                                   "16 took bench home 1 from 0.83 to 0.92 (homes 0 and 3 the same)")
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
        "pnp", description="pnp: PnP-RANSAC on the patch -> attended-origin correspondences (beyond the paper); "
                           "rays: 6DGS least-squares intersection of the top rays plus orientation")
    pnp_threshold_cells: tuple[float, ...] = Field((1.5,), min_length=1,
                                                   description="RANSAC reprojection thresholds (patch cells), one "
                                                               "hypothesis each; the one with most inliers that sees "
                                                               "the winning region wins. (1.0, 1.5, 2.5) with 3000 "
                                                               "iterations was the default before the view pass; with "
                                                               "it, one threshold and 300 iterations were as good at a "
                                                               "third of the PnP's CPU (see view_passes)")
    pnp_retry_threshold_cells: tuple[float, ...] = Field(
        (1.0, 2.5), description="when PnP at pnp_threshold_cells finds no pose (too few inliers, or none that sees the "
                                "winning region), these thresholds are tried, one hypothesis each, before the ray "
                                "intersection takes over (not for verification poses); empty: no retry")
    pnp_min_inliers: int = Field(8, ge=4)
    pnp_ransac: Literal["usac", "classic"] = Field(
        "usac", description="the PnP-RANSAC (pose._ransac): OpenCV's USAC with PROSAC sampling over the patches "
                            "ordered by attention mass, MSAC scoring and local optimisation, or the classic "
                            "cv2.solvePnPRansac (uniform sampling, pnp_ransac_solver). Bench homes 0 / 1 / 3 (12 "
                            "distinct goal images each, category given, pnp_top_m 2), ray-stage median classic "
                            "1000 iterations -> usac 3000 at most: 0.24 m / 9.5 deg -> 0.23 m / 7.2 deg, 0.31 m / "
                            "13.0 deg -> 0.26 m / 8.4 deg, 2.55 m / 60 deg -> 2.25 m / 42 deg, at half the CPU (0.07 "
                            "s against 0.15 s per goal for the PnP stage; classic needed 5000 iterations, 0.4-0.5 s, "
                            "for the same on home 1: a one-off replay of the bench goals' PnP inputs; the usac "
                            "figures confirmed by gsm localize bench)")
    pnp_ransac_solver: Literal["epnp", "ap3p"] = Field("epnp", description="minimal solver inside the classic "
                                                                         "PnP-RANSAC (OpenCV): EPnP on 5 "
                                                                         "correspondences or AP3P on 4")
    pnp_ransac_iterations: int = Field(300, ge=10, description="RANSAC iterations per threshold hypothesis (at "
                                                               "most: usac stops at 99.9 % confidence; without the "
                                                               "view pass 3000 and 10000 gave the same poses on bench "
                                                               "homes 0 and 1)")
    pnp_upright: bool = Field(True, description="also solve each PnP hypothesis with zero roll (image goals are level "
                                                "photos) and keep the level pose by the two rules below "
                                                "(services.localization.upright). Bench home 0 (category given): "
                                                "0.31 m -> 0.25 m median, +0.34 CPU s per goal with a finite-difference "
                                                "Jacobian; the analytic one took the solver from 7.6 s to 1.8 s of "
                                                "process time for 12 goals (cProfile, home 0); 7-Scenes (handheld, "
                                                "rolls) kept 0.017 m")
    upright_min_support: float = Field(0.8, gt=0, description="the level pose wins if it keeps this share of the free "
                                                              "pose's inliers ...")
    upright_max_free_roll_deg: float = Field(25.0, ge=0, le=90, description="... or if the free pose rolls more than this")
    verify_regions: int = Field(0, ge=0, description="render-and-compare verification of region selection with a "
                                                      "category on the paper's path (open_category.with_category "
                                                      "off; beyond the paper; GauScoreMapLocalizer._verify): the "
                                                      "best this many regions by share are posed and rendered, share x "
                                                      "(1 + NCC) / 2 decides; 0 or 1: off (the share alone, the paper). "
                                                      "Bench homes 0 / 1 / 3 (12 goals each) at 3: correct instance "
                                                      "0.92 / 0.58 / 0.42 -> 0.92 / 0.58 / 0.67 (one goal image of "
                                                      "home 3), +0.2-0.6 s CPU per goal (4: home 0 lost 0.17); "
                                                      "without a category it changed nothing and is not applied")
    verify_margin: float = Field(1.5, ge=1, description="no verification when the best share is this many times the "
                                                       "second's")
    verify_dense_rays: int = Field(8192, ge=64, description="rays of each verification pose's dense pass")
    verify_long_side: int = Field(160, ge=32, description="size (px) of the verification renders")
    verify_pnp_iterations: int = Field(300, ge=10, description="RANSAC iterations of a verification pose (one "
                                                               "threshold, the middle of pnp_threshold_cells)")
    camera_height_range_m: tuple[float, float] | None = Field(
        (0.3, 2.2), description="plausible goal-camera heights above the map's floor (m; a person or a robot holds the "
                                "camera; Instance ImageNav v3: 0.78-1.56): a PnP hypothesis outside them brings its "
                                "mirror image in the attended points' plane, and hypotheses inside win (a bed or couch "
                                "top is nearly planar; the mirror, below the floor looking up, won 6 of 24 bench "
                                "goals); None: off")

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
    pnp_top_m: int = Field(2, ge=1, description="attended rays averaged into each patch's 3-D point (more blend "
                                                "the surfaces a patch attends to: bench homes 0 / 1, 12 distinct goal "
                                                "images each, classic RANSAC, ray-stage median 1 / 2 / 3 / 4 / 8: "
                                                "0.25 / 0.24 / 0.29 / 0.26 / 0.24 m on home 0, 0.38 / 0.31 / 0.47 / "
                                                "0.38 m on home 1 (1-4); rotation 9.8 / 9.5 / 14.8 / 11.9 / 11.7 deg "
                                                "and 12.0 / 13.0 / 16.4 / 15.5 deg; a one-off replay of the bench "
                                                "goals' PnP inputs, not the bench)")
    view_passes: int = Field(1, ge=0, description="after the PnP pose (not the verification poses), this many rounds "
                                                  "of re-posing on the Gaussians that pose sees (beyond the paper; "
                                                  "GauScoreMapLocalizer._view_passes): view_rays rays from them, PnP "
                                                  "again (the winning region must stay in view); the new pose replaces "
                                                  "the old unless its PnP fails. Why: the region's pool covers the "
                                                  "object and its surroundings only, so the patches that show the rest "
                                                  "of the room attend to wrong surfaces. Bench homes 0 / 1 / 3, two "
                                                  "training seeds, with and without the category: ray-stage medians "
                                                  "0.14-0.36 m -> 0.10-0.23 m, correct instance unchanged (142 of "
                                                  "144), CPU per goal no higher (with dense_rays 8192 and one PnP "
                                                  "threshold); 0: off")
    view_rays: int = Field(12288, ge=64, description="rays of each view pass")
    view_max_depth_m: float = Field(8.0, gt=0, description="a view pass casts from Gaussians nearer than this (m) ...")
    view_render_px: int = Field(64, ge=16, description="... and not hidden behind the surface of a depth render of this "
                                                       "long side (px)")
    view_depth_tol_m: float = Field(0.15, ge=0, description="... by more than this (m, + 3 % of the depth)")
    sparse_rays_per_region: int = Field(1024, ge=16, description="rays per candidate region in the selection pass")
    cache_gaussian_keys: bool = Field(True, description="keep each Gaussian's ray key per map version when the "
                                                        "scorer's keys depend on the ray's Gaussian only (the default "
                                                        "scorer on a degree-0 map, pose.GaussianKeys; filled for the "
                                                        "whole map when the regions are prepared; 184 MB at 240k "
                                                        "Gaussians, the lifted features beside the keys): the dense "
                                                        "and view passes gather their keys instead of encoding them "
                                                        "(measured with a 24576-ray dense pass: ~0.1 s less CPU per "
                                                        "goal)")
    cache_sparse_keys: bool = Field(True, description="keep the selection pass's rays and encoded keys per map "
                                                      "version and category (they do not depend on the goal image; "
                                                      "~13 MB each at 16 x 1024 rays): the same result, ~20 % less "
                                                      "CPU per goal; in the open selection the same for the attention "
                                                      "peaks' whole-map rays and the semantic candidates' rays (bench "
                                                      "homes 0 / 1, category given: 0.48 / 0.51 -> 0.46 / 0.44 CPU s "
                                                      "per goal, the same poses)")
    region_semantic_power: float = Field(0.5, ge=0, description="the winning region has the best sparse-ray share x "
                                                                "(its mean semantic score / the best candidate's) ^ "
                                                                "power (pose.semantic_weighted); 0 = the share alone "
                                                                "(the paper). With the relevancy score, 12 goals a "
                                                                "home, correct on bench homes 0 / 1 / 3: 1.00 / 0.83 "
                                                                "/ 0.42 at 0, 1.00 / 0.83 / 0.58 at 0.25-1, 0.42 on "
                                                                "home 3 at 2 (an object split into several regions "
                                                                "loses the shares to a lone region of a lower score)")
    region_centre_sigma: float | None = Field(0.25, gt=0, description="region selection weighs each patch's attention "
                                                                      "by exp(-|bearing|^2 / 2 sigma^2): image goals "
                                                                      "are taken of their object, which sits near the "
                                                                      "image centre (pose.centre_weights); None = plain "
                                                                      "sum over patches (the paper)")
    target_centre_min_inliers: int | None = Field(
        20, ge=4, description="when the goal camera's PnP pose has at least this many inliers, the target object is "
                              "the map's first surface at the centre of its image (an image goal is taken of its "
                              "object; refine.centre_surface_point), else the selected region's part in view "
                              "(pose.target_from_region). A well-supported camera is often right where the "
                              "selection picked a look-alike beside the goal (a neighbouring chair); a weakly "
                              "supported one is the selected region's pose, often off while the region is right. "
                              "A one-off replay (bench homes 0 / 1 / 3 with two training seeds, and the maps of two "
                              "full evaluations; with and without the category; 528 goals): 21 goals gained, 4 "
                              "lost; 20 was as good as or better than 15, 30 and 40 on each set (with the view "
                              "pass, which the inliers now count, 384 goals: 20 as good as 10-100 but for one "
                              "goal at 15). None: the "
                              "selected region always (the paper)")
    target_centre_window: float = Field(0.1, gt=0, le=1, description="side of the central window (share of the "
                                                                     "image) whose first surface is the image centre's")
    target_centre_snap_m: float = Field(0.15, gt=0, description="the region reported with an image-centre target: "
                                                                "the candidate of the goal's category with a Gaussian "
                                                                "this close to it (else the selected one)")
    dense_rays: int = Field(8192, ge=64, description="rays inside the winning region for the pose (24576 before the "
                                                     "view pass, which now refines that pose: see view_passes)")
    dense_margin: float = Field(0.75, ge=0, description="the dense pass also casts from Gaussians this close (m) "
                                                        "to the winning region's box (its surroundings in the goal image)")
    top_k: int = Field(100, ge=2, description="best rays that are triangulated (6DGS: ~100)")
    recast_rounds: int = Field(1, ge=0, description="rounds of re-casting rays at the current estimate "
                                                    "(beats the random-direction floor of the least squares)")
    recast_rays: int = Field(8192, ge=16)
    recast_spread: float = Field(0.35, gt=0, description="re-cast rays aim at points this spread (m) around the estimate")
    robust_iters: int = Field(3, ge=0, description="Cauchy re-weighting rounds of the line intersection")
    orientation: Literal["correspondence", "mean_direction"] = Field(
        "correspondence", description="rotation from patch->ray correspondences (Kabsch) or 6DGS's score-weighted "
                                      "mean direction plus the up vector")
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
    (the classifier's top-1 when a peak region wins).

    Measured (10-12 goals on each of 4 maps; correct = the candidate's centre on the goal object;
    session-3 probes of the selection pass alone): the classifier's top-1 regions 0.20 / 0.20 on two
    maps of the evaluation (homes 100 and 101 as the real pipeline built them, 50-63k Gaussians) and
    0.75 / 0.42 on the bench homes 0 and 3; every category's regions without prior or peaks 0.10 / 0.30
    / 0.58 / 0.25 (regions of categories the image does not show draw attention: a prior is needed);
    every category's regions with the prior (power 0.5) plus 4 peak regions (prior 0.2) 0.50 / 0.50 /
    0.75 / 0.50 (power 1 with peak prior 0.35 the same). Peak regions alone: 0.40 / 0.50 / 0.58 / 0.25.
    On the evaluation maps most goal objects are in no category's regions at all (the lifted field is
    weak there): the peak regions are what finds them. Through the whole localizer, category not
    given, correct instance on those 4 maps: the paper's path on the top-1 guess 0.20 / 0.10 / 0.83 /
    0.67, this selection 0.40 / 0.50 / 0.83 / 0.50 (``no_global`` 0.20 / 0.20 / 0.67 / 0.33); in
    ``gsm eval iin --preset fast`` on homes 100-103 (40 episodes) SR 0.68, correct 0.47 against
    ``no_global``'s 0.60 / 0.35 in the same run (the 2026-12-13 run on those homes: 0.38 / 0.17)."""

    enabled: bool = Field(True, description="with no category from the caller: every category's regions plus "
                                            "attention-peak regions, scored together (False: the paper's path "
                                            "on the classifier's top-1 category)")
    with_category: bool = Field(True, description="a caller's category goes this way too: its regions (all of "
                                                  "them, prior 1) and the attention-peak regions scored together. "
                                                  "Correct instance on bench homes 0 / 1 / 3 and eval homes 100 / "
                                                  "101 (12 distinct goal images each, USAC PnP) 1.00 / 0.83 / 0.42 "
                                                  "/ 0.17 / 0.25 -> 1.00 / 0.83 / 0.50 / 0.50 / 0.33, median pose "
                                                  "0.23 / 0.26 / 2.25 / 3.70 / 2.69 m -> 0.24 / 0.26 / 1.57 / 1.64 "
                                                  "/ 1.78 m, +0.1 s CPU per goal (the peaks' pass). With the "
                                                  "classic PnP and the repeated goals of the plain episode list it "
                                                  "had cost the bench homes pose accuracy (home 3 1.22 -> 2.54 m) "
                                                  "and was off")
    categories: tuple[str, ...] | None = Field(None, description="the categories whose regions are candidates "
                                                                 "(None: the encoder's goal vocabulary)")
    regions_per_category: int = Field(8, ge=1, description="best regions of each category that become candidates "
                                                           "(6 categories x 8 = 48 at most; 4 and 8 measured the "
                                                           "same, 2 lost a goal on bench home 3)")
    sparse_rays_total: int = Field(8192, ge=64, description="rays of the selection pass, split over the candidates "
                                                            "(~160 each for 52; the paper's path: 16 x 1024). With "
                                                            "peak_rays, halved from 16384: correct instance 0.40 / 0.50 "
                                                            "/ 0.83 / 0.50 -> 0.50 / 0.40 / 0.92 / 0.50 (eval homes 100, "
                                                            "101, bench homes 0, 3), ~0.3 s less per goal")
    min_rays_per_region: int = Field(64, ge=8, description="never fewer rays per candidate than this")
    fine_candidates: int = Field(0, ge=0, description="the best this many candidates of the coarse pass (~300 rays "
                                                      "each) are scored again in a fine pass with fine_rays_per_region "
                                                      "rays each, which decides (0: the coarse pass decides). Off: with "
                                                      "4, correct instance went 0.40 / 0.50 / 0.83 / 0.50 -> 0.40 / "
                                                      "0.40 / 0.83 / 0.42 on eval homes 100, 101 and bench homes 0, 3")
    fine_rays_per_region: int = Field(1024, ge=16, description="rays per candidate in the fine pass (the paper's "
                                                               "path: 1024)")
    prior_power: float = Field(0.5, ge=0, description="candidate score = share x prior^power (0: the classifier is "
                                                      "ignored, which lost a third of the goals on the bench homes; "
                                                      "0.5 tempers a poorly calibrated classifier and measured as 1)")
    semantic_power: float = Field(0.5, ge=0, description="a semantic candidate's score is also multiplied by (its "
                                                         "mean semantic score / the best of its category's "
                                                         "candidates) ^ power (localizer.relative_semantic; the "
                                                         "open-category form of RayConfig.region_semantic_power). "
                                                         "With the relevancy score, 0 -> 0.5: correct instance on eval "
                                                         "homes 100 / 101 and bench homes 3 / 1 / 0 (12 goals each, no "
                                                         "category) 0.50 / 0.33 / 0.50 / 0.83 / 1.00 -> 0.50 / 0.42 / "
                                                         "0.67 / 0.83 / 1.00")
    size_power: float = Field(0.15, ge=0, description="a semantic candidate's score is also multiplied by (its "
                                                      "Gaussians / its category's largest candidate's) ^ power "
                                                      "(localizer.relative_semantic): a 35- or 60-Gaussian fragment "
                                                      "no longer outranks its category's whole object on share alone. "
                                                      "0 -> 0.15, correct instance (12 distinct goal images a map, "
                                                      "with / without the category): bench homes 0 / 1 / 3 and eval "
                                                      "home 100 70 -> 73 of 96 goals (home 1 0.83 -> 0.92 both ways, "
                                                      "home 3 0.50 -> 0.58 with the category, no goal lost); held-out "
                                                      "eval homes 104-109 89 -> 90 of 144; 0.3 lost a home-0 goal")
    peaks: int = Field(4, ge=0, description="class-agnostic candidates around the goal image's attention peaks over "
                                            "the whole map (0: none; they took the evaluation maps from 0.2 to 0.5)")
    peak_rays: int = Field(8192, ge=64, description="rays of the whole-map pass that finds the peaks (see "
                                                    "sparse_rays_total for 16384 vs 8192)")
    peak_quantile: float = Field(0.95, ge=0, lt=1, description="only the whole-map rays' scores above this quantile "
                                                              "of them count towards a peak (open_category."
                                                              "excess_weights; 0: every score, which lets walls and big "
                                                              "furniture outweigh a small object). 0 -> 0.95, correct "
                                                              "instance (12 distinct goal images a map, with / without "
                                                              "the category): bench homes 0 / 1 / 3 and eval home 100 73 "
                                                              "-> 79 of 96 (home 3 0.58 -> 0.83 / 0.75), held-out eval "
                                                              "homes 104-109 90 -> 96 of 144; 0.98: 81 and 96, but home "
                                                              "0 1.00 -> 0.92 / 0.83. A one-off probe: the goal "
                                                              "object's cell among the 4 peaks 31 -> 45 of 48 goals "
                                                              "(bench homes 0, 1, 3, eval home 100)")
    peak_cell_m: float = Field(0.5, gt=0, description="floor cells (m) in which the rays' centre-weighted attention "
                                                      "above peak_quantile is summed (with their 8 neighbours)")
    peak_radius_m: float = Field(0.6, gt=0, description="a peak region: the Gaussians within this distance (m) of "
                                                        "the peak; peaks closer than twice this are one")
    peak_min_z_m: float = Field(0.05, description="Gaussians below this height (the floor) cast no peak rays and "
                                                  "join no peak region")
    peak_prior: float = Field(0.2, gt=0, le=1, description="prior of a peak region (in place of p(category)); with "
                                                           "power 0.5, 0.2 measured best of 0.1-0.5 (0.1 lost 2 goals "
                                                           "of 44, 0.35 and 0.5 traded bench-home goals for eval ones)")
    peak_min_gaussians: int = Field(20, ge=1, description="smaller peak regions are dropped")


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
    ray_features: bool = Field(True, description="rays carry their Gaussian's lifted token feature and the logits "
                                                 "get a token-cosine prior (beyond the reference)")
    prior_init: float = Field(8.0, gt=0, description="initial weight of the token-cosine prior in the logits")
    patch_pe_freqs: int = Field(4, ge=0, description="2-D positional encoding of the patch grid")
    patch_colour: bool = Field(True, description="add each patch's mean colour (encoded like the ray colours) to "
                                                 "its query: the same signal the rays carry, beyond the reference")
    keyframe_long_side: int = Field(320, ge=32, description="keyframes enter the backbone at this long side")
    goal_long_side: int = Field(256, ge=32, description="goal images enter the backbone at this long side (smaller "
                                                        "than the keyframes': goals are taken 0.5-2 m from the object, "
                                                        "closer than the survey, and a probe found 224-256 px matched "
                                                        "the keyframe features' scale best)")
    patch_blocks: tuple[int, ...] = Field((10,), description="EfficientNet-Lite blocks whose outputs are the patch "
                                                             "tokens (see backbone.EfficientNetMidLevel)")


class TrainConfig(_Section):
    """Per-map fine-tuning (and pre-training) with the 6DGS loss."""

    target_scale: float = Field(0.5, gt=0, description="t = 1 - tanh(d_perp / scale); 6DGS uses 1.0 m, a probe found "
                                                       "0.5 m makes the network follow the image")
    fov_limited: bool = Field(True, description="only rays whose origin the camera sees get a target")
    occlusion_from_depth: bool = Field(True, description="use the keyframe depth to drop origins hidden from the camera")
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
        "origin", description="per-patch target: rays from the patch's cell weighted by their 6DGS target, or by "
                              "visibility of the origin alone (direction free)")
    up_loss_weight: float = Field(0.2, ge=0)
    novel_views: int = Field(0, ge=0, description="extra training views rendered from the map at poses away from "
                                                  "the keyframes (needs the mapping renderer)")
    max_keyframes: int = Field(400, ge=1, description="keyframes used for training (evenly spaced)")
    crops_per_keyframe: int = Field(1, ge=0, description="extra training views per keyframe: random zoomed crops "
                                                         "(goal images are taken closer to objects than the survey)")
    crop_scale: tuple[float, float] = Field((0.45, 0.8), description="crop side as a fraction of the keyframe's")
    lift_crops: bool = Field(True, description="the crops also feed the lifted token features (multi-scale)")
    holdout_lifting: bool = Field(True, description="train each view against token features lifted from the other "
                                                    "half of the keyframes (no view matches its own features)")
    seed: int = 0
    pretrained: str | None = Field("builtin", description="initial weights: 'builtin' (services/localization/weights/"
                                                          "scorer_pretrained.pt where present and made for this "
                                                          "backbone and scorer, else random; none ship), a path (an "
                                                          "error when it does not fit), or None for random")
    torch_threads: int = Field(2, ge=1)


class RefineConfig(_Section):
    """Optional pose refinement by rendering the map at the estimate and 2D-3D matching (PnP)."""

    enabled: bool = False
    features: Literal["flow", "sift", "orb", "sift+flow", "orb+flow"] = Field(
        "flow", description="correspondences goal -> render: dense optical flow (DIS, forward-backward checked; "
                            "refine.flow_matches), local features (ratio-tested matches), or features and, when "
                            "they give no correction, the flow. Bench home 0 (12 goals, 4 iterations): sift 0.21 m "
                            "/ 10.5 deg median (no correction on any potted plant), flow 0.07 m / 2.4 deg")
    flow_step_px: int = Field(6, ge=1, description="grid spacing (render pixels) of the flow correspondences")
    flow_blur_sigma_px: float = Field(2.0, ge=0, description="the goal image is blurred by this (render pixels) "
                                                            "toward the render's softness before the flow (0 / 2 / 3: "
                                                            "3.5 / 2.4 / 3.0 deg on bench home 0)")
    ratio: float = Field(0.8, gt=0, lt=1)
    ransac_px: float = Field(5.0, gt=0)
    min_inliers: int = Field(8, ge=4)
    render_long_side: int = Field(320, ge=32)
    iterations: int = Field(4, ge=1)
    max_correction_m: float = Field(1.0, gt=0, description="corrections larger than this are rejected")
    min_improvement: float = Field(0.7, gt=0, le=1, description="a correction must bring the inliers' median "
                                                                "reprojection error below this fraction of the "
                                                                "current pose's (else the pose already agrees with "
                                                                "the image: on 7-Scenes frames located to 3 cm, "
                                                                "unguarded corrections moved them 0.25 m)")


class GaussNavConfig(_Section):
    """The GaussNav-style peer: match the goal image against views of every candidate instance."""

    views_per_instance: int = Field(8, ge=1)
    view_source: Literal["keyframes", "render"] = "keyframes"
    features: Literal["orb", "sift"] = "sift"
    ratio: float = Field(0.8, gt=0, lt=1)
    ransac_px: float = Field(4.0, gt=0)
    pnp: bool = Field(True, description="pose of the goal camera by PnP on the best view's matches (its depth)")
    long_side: int = Field(320, ge=32)
    region_link_factor: float | None = Field(3.0, gt=0, description="the peer's candidate instances: global scoring "
                                                                     "with this GlobalScoringConfig.link_factor "
                                                                     "(None: the scorer's). 3 = the peer as measured; "
                                                                     "with 8 its correct instance fell 0.67 -> 0.42 "
                                                                     "on bench home 0 (fewer, larger candidates)")


class LocalizerConfig(_Section):
    method: Literal["gauscoremap", "gaussnav", "retrieval"] = "gauscoremap"
    use_global_scoring: bool = Field(True, description="ablation 'w.o. global semantic scoring' when False")
    use_local_scoring: bool = Field(True, description="ablation 'w.o. local geometric scoring' when False")
    use_finetuning: bool = Field(True, description="ablation 'w.o. fine-tuning' when False (pre-trained weights)")
    seed: int = 0
    prepare_regions: bool = Field(True, description="once a map is trained (and for trained maps the service finds), "
                                                    "compute every goal category's global regions in the background "
                                                    "(localizer.prepare_regions), so that no goal pays for them")


class LocalizationSettings(BaseSettings):
    """All settings of the localization service (env prefix ``GSM_LOCALIZATION_``)."""

    model_config = SettingsConfigDict(env_prefix="GSM_LOCALIZATION_", env_nested_delimiter="__", extra="forbid",
                                      env_parse_none_str="null")

    localizer: LocalizerConfig = Field(default_factory=LocalizerConfig)
    global_scoring: GlobalScoringConfig = Field(default_factory=GlobalScoringConfig)
    rays: RayConfig = Field(default_factory=RayConfig)
    open_category: OpenCategoryConfig = Field(default_factory=OpenCategoryConfig)
    scorer: ScorerConfig = Field(default_factory=ScorerConfig)
    train: TrainConfig = Field(default_factory=TrainConfig)
    refine: RefineConfig = Field(default_factory=RefineConfig)
    gaussnav: GaussNavConfig = Field(default_factory=GaussNavConfig)
    keyframe_pose: "KeyframePoseConfig" = Field(default_factory=lambda: KeyframePoseConfig())
    maps_root: str = Field("maps", description="where the node looks for map directories")
    # sections defined at the end of this module (LocalizationSettings.model_rebuild() there)
    focal: FocalConfig = Field(default_factory=lambda: FocalConfig())
    confidence: ConfidenceConfig = Field(default_factory=lambda: ConfidenceConfig())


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
