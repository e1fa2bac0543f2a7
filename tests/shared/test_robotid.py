"""One robot id, one robot: a second session claiming a robot id is refused with a reason, and a
consumer watching the claims sees two robots on one id (real sessions in separate processes)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import zenoh

from shared import keys, robotid
from shared.settings import CommonSettings, zenoh_config
from tests.conftest import REPO, wait_until


def router(listen: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(CommonSettings(zenoh_mode="router", zenoh_listen=[listen])))


def claimer(endpoint: str, robot_id: str, hold_s: float, raw: bool = False) -> subprocess.Popen:
    """A process that claims ``robot_id`` (or, ``raw``, declares the token without asking: a robot
    that does not play by the rules) and holds it for ``hold_s`` seconds."""
    code = textwrap.dedent(f"""
        import sys, time, zenoh
        from shared import keys, robotid
        from shared.settings import CommonSettings, zenoh_config
        s = zenoh.open(zenoh_config(CommonSettings(zenoh_mode="client", zenoh_connect=[{endpoint!r}])))
        try:
            if {raw!r}:
                t = s.liveliness().declare_token(keys.key("robot.alive", robot_id={robot_id!r}, instance=str(s.info.zid())))
            else:
                t = robotid.claim(s, {robot_id!r}, wait_s=0.5)
        except robotid.RobotIdTaken as exc:
            print("REFUSED", exc, flush=True)
            sys.exit(3)
        print("CLAIMED", flush=True)
        time.sleep({hold_s!r})
        s.close()
    """)
    return subprocess.Popen([sys.executable, "-c", code], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_a_second_claim_on_one_robot_id_is_refused_with_a_reason(port):
    endpoint = f"tcp/127.0.0.1:{port}"
    with router(endpoint) as hub:
        first = claimer(endpoint, "robot7", hold_s=20)
        assert first.stdout.readline().strip() == "CLAIMED"
        second = claimer(endpoint, "robot7", hold_s=1)
        out, _ = second.communicate(timeout=60)
        assert second.returncode == 3 and "REFUSED" in out and "robot7" in out and "already claimed" in out, out
        other = claimer(endpoint, "robot8", hold_s=1)  # another id is no conflict
        assert other.communicate(timeout=60)[0].strip() == "CLAIMED"
        assert robotid.claimants(hub, "robot7") != []
        first.kill()
        first.wait()
        wait_until(lambda: robotid.claimants(hub, "robot7") == [], 10.0)  # a killed robot's claim drops with its session
        again = claimer(endpoint, "robot7", hold_s=1)
        assert again.communicate(timeout=60)[0].strip() == "CLAIMED"


def test_a_consumer_sees_two_robots_on_one_id_until_one_leaves(port):
    endpoint = f"tcp/127.0.0.1:{port}"
    with router(endpoint) as mapping:
        claims = robotid.RobotClaims.watch(mapping, "robot7")
        first = claimer(endpoint, "robot7", hold_s=30)
        assert first.stdout.readline().strip() == "CLAIMED"
        wait_until(lambda: claims.snapshot().get("robot7"), 10.0)
        assert claims.conflict("robot7") is None
        rogue = claimer(endpoint, "robot7", hold_s=30, raw=True)
        assert rogue.stdout.readline().strip() == "CLAIMED"
        wait_until(lambda: claims.conflict("robot7") is not None, 10.0)
        reason = claims.conflict("robot7")
        assert reason and "2 sessions" in reason and "refused" in reason
        rogue.kill()
        rogue.wait()
        wait_until(lambda: claims.conflict("robot7") is None, 10.0)
        assert claims.conflict("robot7") is None and len(claims.snapshot()["robot7"]) == 1
        first.kill()
        first.wait()
        claims.close()


def test_claim_keys_are_in_the_table():
    k = keys.key("robot.alive", robot_id="robot0", instance="abc123")
    assert keys.fields_of("robot.alive", k) == {"robot_id": "robot0", "instance": "abc123"}
    with pytest.raises(ValueError):
        keys.key("robot.alive", robot_id="robot0", instance="Bad/Zid")


def test_a_taken_robot_id_is_a_refusal_with_its_reason_and_exit_code(capsys):
    from shared.robotid import REFUSED_EXIT, RobotIdTaken, run_refused_if_taken

    def taken() -> int:
        raise RobotIdTaken("robot id 'robot0' is already claimed by session abc")

    assert run_refused_if_taken("gsm sim", taken) == REFUSED_EXIT == 3
    assert "gsm sim: refused: robot id 'robot0' is already claimed" in capsys.readouterr().err
    assert run_refused_if_taken("gsm sim", lambda: 0) == 0
