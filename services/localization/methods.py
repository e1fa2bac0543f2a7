"""The one table of localization method names (:data:`METHODS`): which stages each name runs
(docs/localization.md, "Presets and stages").

* ``gauscoremap``: :class:`~.selection.GoalRegions` (the open selection or the category's regions),
  :class:`~.pose_stages.RayPose`, :class:`~.target.VisibleTarget`, the fine-tuned scorer;
* ``no_finetune``: the same with the scorer's weights before the fine-tuning;
* ``no_global``: :class:`~.selection.WholeMap` (no regions), ``RayPose``, ``VisibleTarget``;
* ``gt_region``: :class:`~.selection.OracleRegion` (evaluation only), ``RayPose``, ``VisibleTarget``;
* ``no_local``: :class:`~.selection.FirstRegion`, :class:`~.pose_stages.SideViewPose`,
  :class:`~.target.RegionCentroid`, no network;
* ``gaussnav``, ``retrieval``: the GaussNav-style peer (:mod:`.peers`), the retrieval floor (:mod:`.retrieval`).

After the stages of a scorer method: the render-and-match refinement (``<name>+refine``, or
``RefineConfig.enabled``; :class:`~.localizer.RefinedLocalizer`) and the keyframe-matching pose
(``KeyframePoseConfig.enabled``; :mod:`.keyframe_pose`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from services.localization.config import REFINE_SUFFIX, LocalizationSettings
from services.localization.interface import Localizer, UnknownMethodError
from services.localization.keyframe_pose import KeyframePosedLocalizer
from services.localization.localizer import RefinedLocalizer, StagedLocalizer
from services.localization.peers import GaussNavLocalizer
from services.localization.retrieval import RetrievalLocalizer
from services.localization.pose_stages import RayPose, SideViewPose
from services.localization.raypass import RayScoring
from services.localization.selection import FirstRegion, GoalRegions, OracleRegion, WholeMap
from services.localization.target import RegionCentroid, VisibleTarget


@dataclass(frozen=True)
class Method:
    """A method name's composition: its stages (or a ``peer`` localizer's factory
    ``(ctx, encoder, backbone, settings) -> Localizer``) and what it needs of a map."""

    needs: frozenset[str]
    selection: type | None = None
    pose: type | None = None
    target: type | None = None
    scorer: str | None = "finetuned"  # "finetuned" | "initial" | None (no network)
    peer: Callable | None = None
    backbone: bool = True  # reads the goal image with the backbone


_SCORER = frozenset({"lifted", "trained"})

#: method name (``config.MethodName``, the same names in the same order) -> composition
METHODS: dict[str, Method] = {
    "gauscoremap": Method(_SCORER, GoalRegions, RayPose, VisibleTarget),
    "no_global": Method(_SCORER, WholeMap, RayPose, VisibleTarget),
    "no_local": Method(frozenset({"lifted"}), FirstRegion, SideViewPose, RegionCentroid, scorer=None,
                       backbone=False),
    "no_finetune": Method(_SCORER, GoalRegions, RayPose, VisibleTarget, scorer="initial"),
    "gt_region": Method(_SCORER, OracleRegion, RayPose, VisibleTarget),
    "gaussnav": Method(frozenset({"lifted"}), scorer=None, peer=lambda ctx, enc, bb, s: GaussNavLocalizer(ctx, enc, s)),
    "retrieval": Method(frozenset(), scorer=None, peer=lambda ctx, enc, bb, s: RetrievalLocalizer(ctx, enc, bb, s)),
}
#: the methods whose pose comes from the map's scorer (the final pose stages apply to them)
SCORER_METHODS = tuple(n for n, m in METHODS.items() if m.scorer is not None)


def split_method(method: str) -> tuple[str, bool]:
    """(base method, refine?) of a method name such as ``gauscoremap+refine``."""
    m = str(method)
    if m.endswith(REFINE_SUFFIX):
        return m[: -len(REFINE_SUFFIX)], True
    return m, False


def method_of(name: str) -> Method:
    """The composition of ``name`` (without ``+refine``); :class:`UnknownMethodError` otherwise."""
    try:
        return METHODS[name]
    except KeyError:
        raise UnknownMethodError(f"unknown localization method {name!r}; known: {', '.join(METHODS)}") from None


def staged_localizer(name: str, ctx, text_encoder, backbone, settings: LocalizationSettings) -> Localizer:
    """The stages of ``name`` built on the map ``ctx`` (no final stages)."""
    m = method_of(name)
    if m.peer is not None:
        return m.peer(ctx, text_encoder, backbone, settings)
    scoring = scoring_of(name, ctx, backbone, settings)
    pose = m.pose(ctx, settings, scoring)
    return StagedLocalizer(name, ctx, text_encoder, settings, selection=m.selection(ctx, text_encoder, settings, pose),
                           pose=pose, target=m.target(ctx, settings), scoring=scoring)


def make_localizer(method: str, ctx, text_encoder, backbone, settings: LocalizationSettings | None = None) -> Localizer:
    """The localizer of ``method`` on the map ``ctx`` (:class:`~services.localization.mapstate.MapContext`):
    a name of :data:`METHODS`, optionally with the suffix ``+refine`` (render-and-match refinement of its
    pose); with ``RefineConfig.enabled`` the scorer methods are refined without the suffix too, and with
    ``KeyframePoseConfig.enabled`` they end with the keyframe-matching pose. :class:`UnknownMethodError`
    otherwise."""
    base, refine = split_method(method)
    settings = settings or ctx.settings
    loc = staged_localizer(base, ctx, text_encoder, backbone, settings)
    if refine or (settings.refine.enabled and base in SCORER_METHODS):
        loc = RefinedLocalizer(loc, ctx, settings, method if refine else base)
    if settings.keyframe_pose.enabled and base in SCORER_METHODS:
        loc = KeyframePosedLocalizer(loc, ctx, backbone, settings)
    return loc


def methods_needing(method: str) -> set[str]:
    """What a method needs of a map: ``lifted`` and/or ``trained``."""
    return set(method_of(split_method(method)[0]).needs)


def scoring_of(method: str, ctx, backbone, settings: LocalizationSettings) -> RayScoring | None:
    """The ray scorer a method's stages use on ``ctx`` (None for a method without one)."""
    m = method_of(split_method(method)[0])
    return None if m.scorer is None else RayScoring(ctx, backbone, settings, finetuned=m.scorer == "finetuned")
