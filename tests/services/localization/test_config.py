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
