import pytest
import zenoh

from shared import keys


def test_every_key_is_versioned_lowercase_and_valid():
    for name, spec in keys.KEYS.items():
        full = keys.wildcard(name)
        assert full.startswith("gsm/v1/") and full == full.lower()
        zenoh.KeyExpr(full)  # parses


def test_concrete_keys_intersect_their_wildcards_only():
    concrete = {
        "robot.rgbd": keys.key("robot.rgbd", robot_id="r1"),
        "map.localize": keys.key("map.localize", map_id="home-3"),
        "map.plan": keys.key("map.plan", map_id="home-3"),
        "service.health": keys.key("service.health", service="mapping", instance="h-1"),
    }
    for name, k in concrete.items():
        for other in keys.KEYS:
            hit = zenoh.KeyExpr(keys.wildcard(other)).intersects(zenoh.KeyExpr(k))
            assert hit == (other == name), (name, other)


def test_fields_round_trip():
    k = keys.key("map.render", map_id="kitchen_2")
    assert keys.fields_of("map.render", k) == {"map_id": "kitchen_2"}


@pytest.mark.parametrize("bad", ["Has-Upper", "a/b", "x*", "", "$z", "a" * 65])
def test_bad_ids_rejected(bad):
    with pytest.raises(ValueError):
        keys.key("robot.rgbd", robot_id=bad)


def test_missing_field_rejected():
    with pytest.raises(KeyError):
        keys.key("robot.rgbd")
