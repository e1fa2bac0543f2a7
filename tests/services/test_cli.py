import os
import subprocess
import sys
import time

import pytest

import services
from services import cli


def test_parser_has_core_and_service_commands(capsys):
    parser = cli.build_parser()
    for name in ("up", "node", "schemas", "bench"):
        with pytest.raises(SystemExit) as ei:  # a known sub-command prints its help and exits 0 (unknown: 2)
            parser.parse_args([name, "--help"])
        assert ei.value.code == 0 and f"gsm {name}" in capsys.readouterr().out
    with pytest.raises(SystemExit) as ei:
        parser.parse_args(["no-such-command"])
    assert ei.value.code == 2
    for svc in services.service_names():
        assert svc.isidentifier()


def test_gsm_schemas_check_runs_as_a_command():
    r = subprocess.run([sys.executable, "-m", "services.cli", "schemas", "--check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "matches the code" in r.stdout


def test_unknown_command_is_an_error():
    r = subprocess.run([sys.executable, "-m", "services.cli", "fly"], capture_output=True, text=True)
    assert r.returncode == 2 and "invalid choice" in r.stderr


def test_an_unknown_gsm_variable_stops_a_command_with_its_name():
    import os

    env = {**os.environ, "GSM_MAPPING_QUEUE_SIZ": "4"}
    r = subprocess.run([sys.executable, "-m", "services.cli", "schemas", "--check"], capture_output=True, text=True,
                       env=env)
    assert r.returncode == 2
    assert "GSM_MAPPING_QUEUE_SIZ (did you mean GSM_MAPPING_QUEUE_SIZE?)" in r.stderr


def test_health_is_a_client_that_listens_nowhere(spawn, port):
    """As in the router's container: ``gsm health router`` beside the router's own GSM_ZENOH_LISTEN
    must not try to bind the router's port."""
    endpoint = f"tcp/127.0.0.1:{port}"
    spawn("-m", "services.cli", "router", "--listen", endpoint, env={"GSM_LOG_FORMAT": "text"})
    env = {**os.environ, "GSM_ZENOH_MODE": "client", "GSM_ZENOH_CONNECT": endpoint, "GSM_ZENOH_LISTEN": endpoint}
    end = time.monotonic() + 30
    while True:
        r = subprocess.run([sys.executable, "-m", "services.cli", "health", "router", "--timeout", "2"],
                           env=env, capture_output=True, text=True, timeout=60)
        if r.returncode == 0 or time.monotonic() > end:
            break
        time.sleep(0.5)
    assert r.returncode == 0, r.stderr
    assert '"state": "ready"' in r.stdout and "Address already in use" not in r.stderr
