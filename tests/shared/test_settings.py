import json

import pytest
from pydantic import ValidationError

from shared.settings import CommonSettings, zenoh_config


def test_env_lists_and_defaults(monkeypatch):
    monkeypatch.setenv("GSM_ZENOH_CONNECT", "tcp/127.0.0.1:7447, tcp/127.0.0.2:7447")
    monkeypatch.setenv("GSM_ZENOH_MODE", "client")
    s = CommonSettings()
    assert s.zenoh_connect == ["tcp/127.0.0.1:7447", "tcp/127.0.0.2:7447"]
    assert s.zenoh_mode == "client" and s.zenoh_multicast is False
    conf = json.loads(zenoh_config(s).get_json("connect/endpoints"))
    assert conf == s.zenoh_connect
    assert json.loads(zenoh_config(s).get_json("mode")) == "client"


def test_json_list_and_bad_endpoint(monkeypatch):
    monkeypatch.setenv("GSM_ZENOH_LISTEN", '["tcp/127.0.0.1:9000"]')
    assert CommonSettings().zenoh_listen == ["tcp/127.0.0.1:9000"]
    monkeypatch.setenv("GSM_ZENOH_LISTEN", "localhost")
    with pytest.raises(ValidationError):
        CommonSettings()


def test_peer_without_listen_does_not_take_default_port():
    conf = zenoh_config(CommonSettings(zenoh_mode="peer"))
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
