"""The adapter's settings from the environment, and ``gsm up`` starting it only when enabled."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from services.ros.config import RosConfig
from services.up import default_services


def test_settings_from_the_environment(monkeypatch):
    monkeypatch.setenv("GSM_ROS_LAYOUT", "bridge")
    monkeypatch.setenv("GSM_ROS_TOPICS__COLOUR", "/cam/rgb/compressed")
    monkeypatch.setenv("GSM_ROS_TOPICS__COLOUR_TRANSPORT", "compressed")
    monkeypatch.setenv("GSM_ROS_NAMESPACE", "/bot7")
    monkeypatch.setenv("GSM_ROS_SLOP_S", "0.05")
    c = RosConfig()
    assert c.layout == "bridge" and c.topics.colour_transport == "compressed"
    assert c.resolve(c.topics.colour) == "/cam/rgb/compressed" and c.resolve(c.topics.depth).startswith("/bot7/camera/")
    assert c.stream().slop_ns == 50_000_000
    with pytest.raises(ValidationError):
        RosConfig(layout="dds")
    with pytest.raises(ValidationError):
        RosConfig(namespace="bot7/")


def test_gsm_up_starts_the_adapter_only_when_enabled(monkeypatch):
    monkeypatch.delenv("GSM_ROS_ENABLED", raising=False)
    assert "ros" not in default_services() and "mapping" in default_services()
    monkeypatch.setenv("GSM_ROS_ENABLED", "true")
    s = default_services()
    assert "ros" in s and s.index("ros") < s.index("mapping")
