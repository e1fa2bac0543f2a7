"""Localization settings from the environment."""

from services.localization.config import LocalizationSettings


def test_env_sets_nested_fields_and_null_turns_an_option_off(monkeypatch):
    monkeypatch.setenv("GSM_LOCALIZATION_RAYS__TARGET_CENTRE_MIN_INLIERS", "null")
    monkeypatch.setenv("GSM_LOCALIZATION_GLOBAL_SCORING__MIN_TOP_ABOVE_FLOOR_M", "0.1")
    monkeypatch.setenv("GSM_LOCALIZATION_RAYS__CAMERA_HEIGHT_RANGE_M", "null")
    monkeypatch.setenv("GSM_LOCALIZATION_RAYS__TARGET_CENTRE_WINDOW", "0.2")
    s = LocalizationSettings()
    assert s.rays.target_centre_min_inliers is None and s.global_scoring.min_top_above_floor_m == 0.1
    assert s.rays.camera_height_range_m is None and s.rays.target_centre_window == 0.2
    monkeypatch.delenv("GSM_LOCALIZATION_RAYS__TARGET_CENTRE_MIN_INLIERS")
    assert LocalizationSettings().rays.target_centre_min_inliers == 20


def test_the_paper_preset_sets_the_papers_choices_under_explicit_values(monkeypatch):
    import pytest
    from pydantic import ValidationError

    from services.localization.config import PRESETS, LocalizerConfig, RayConfig

    d = LocalizationSettings()
    assert d.localizer.preset == "default" and d.rays.pose_solver == "pnp" and d.open_category.enabled
    monkeypatch.setenv("GSM_LOCALIZATION_LOCALIZER__PRESET", "paper")
    monkeypatch.setenv("GSM_LOCALIZATION_RAYS__TOP_K", "50")
    p = LocalizationSettings()
    for section, values in PRESETS["paper"].items():
        assert {k: getattr(getattr(p, section), k) for k in values} == values
    assert p.rays.top_k == 50 and p.rays.dense_rays == d.rays.dense_rays  # the rest stays as set / default
    monkeypatch.setenv("GSM_LOCALIZATION_RAYS__VIEW_PASSES", "1")  # an explicit value wins over the preset
    assert LocalizationSettings().rays.view_passes == 1
    # a section given as a model is taken as it is
    s = LocalizationSettings(localizer=LocalizerConfig(preset="paper"), rays=RayConfig())
    assert s.rays.pose_solver == "pnp" and not s.open_category.enabled
    with pytest.raises(ValidationError, match="preset"):
        LocalizationSettings(localizer={"preset": "ours"})
