"""Every settings model is found without a list, every GSM_ variable belongs to one, names come from fields."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from services import configuration as conf
from services.localization.config import LocalizationSettings
from services.mapping.config import MappingConfig
from shared.settings import NESTED, CommonSettings

REPO = Path(__file__).resolve().parents[2]


def test_every_settings_model_in_the_tree_is_found():
    # the models are found by their base class: any module defining one is seen, none is listed by hand
    defined = set()
    for pkg in ("shared", "services"):
        for p in (REPO / pkg).rglob("*.py"):
            defined |= set(re.findall(r"^class (\w+)\(BaseSettings\)", p.read_text(), re.M))
    found = {m.__name__ for m in conf.settings_models()}
    assert defined and defined <= found


def test_one_convention_in_every_model():
    for m in conf.settings_models():
        cfg = m.model_config
        assert cfg.get("env_nested_delimiter") == NESTED and cfg.get("env_parse_none_str") == "null", m.__name__
        # the shared model shares its prefix with every service's, so it alone ignores their variables
        assert cfg.get("extra") == ("ignore" if m is CommonSettings else "forbid"), m.__name__


def test_unknown_variables_are_named_and_known_ones_pass():
    env = {"GSM_MAPPING_QUEUE_SIZE": "4", "GSM_LOCALIZATION_TRAIN__ITERATIONS": "3", "GSM_RENDER_PROJECTION": "torch",
           "GSM_MAPS_DIR": "/srv/maps", "GSM_MAPING_QUEUE_SIZE": "4", "GSM_TEST_HOME_SEED": "6", "HOME": "/root",
           "GSM_BUS_CREDENTIALS": "./bus-credentials"}
    assert conf.unknown_variables(env) == ["GSM_MAPING_QUEUE_SIZE"]
    with pytest.raises(conf.UnknownSettingError, match="GSM_MAPING_QUEUE_SIZE .did you mean GSM_MAPPING_QUEUE_SIZE"):
        conf.check_environment(env)
    conf.check_environment({"GSM_GATEWAY_PORT": "8080"})
    with pytest.raises(conf.UnknownSettingError, match=r"GSM_PLANNING_MAPS_DIR \(renamed: GSM_MAPS_DIR\)"):
        conf.check_environment({"GSM_PLANNING_MAPS_DIR": "/srv/maps"})


def test_names_are_built_from_fields_and_a_renamed_field_fails_loudly():
    assert conf.env_name(LocalizationSettings, "train.time_budget_s") == "GSM_LOCALIZATION_TRAIN__TIME_BUDGET_S"
    assert conf.env_name(CommonSettings, "maps_dir") == "GSM_MAPS_DIR"
    with pytest.raises(KeyError, match="train.time_budget"):
        conf.env_name(LocalizationSettings, "train.time_budget")
    env = conf.settings_env(MappingConfig, {"queue_size": 8, "optim.loss_weighted": False})
    assert env == {"GSM_MAPPING_QUEUE_SIZE": "8", "GSM_MAPPING_OPTIM__LOSS_WEIGHTED": "false"}


def test_a_built_environment_is_what_the_model_reads(monkeypatch):
    for k, v in conf.settings_env(MappingConfig, {"queue_size": 8, "optim.iters_per_keyframe": 3}).items():
        monkeypatch.setenv(k, v)
    cfg = MappingConfig()
    assert cfg.queue_size == 8 and cfg.optim.iters_per_keyframe == 3


def test_the_configuration_reference_lists_every_variable():
    text = conf.markdown()
    for name, (_, _, info) in conf.env_variables().items():
        if conf.section_model(info) is None:  # sections are listed through their fields
            assert f"`{name}`" in text, name
