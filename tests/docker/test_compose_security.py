"""compose.yaml runs the secured bus: every container mounts only its own folder of ``gsm security init``."""

import subprocess
from pathlib import Path

import yaml

from shared import security

REPO = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((REPO / "compose.yaml").read_text())
MOUNT = "${GSM_BUS_CREDENTIALS:?"


def test_each_service_mounts_its_own_credentials_and_speaks_tls():
    principals = {p.name for p in security.default_principals(["robot0"])}
    for name, svc in COMPOSE["services"].items():
        creds = [v for v in svc["volumes"] if v.startswith(MOUNT)]
        assert len(creds) == 1, f"{name} mounts {creds}"
        source, target, mode = creds[0].split("}", 1)[1].split(":")
        assert source == f"/{name}" and name in principals and mode == "ro", (name, creds)
        if name == "router":
            assert target == "/etc/zenoh" and svc["working_dir"] == target
            assert svc["command"] == ["-c", f"{target}/{security.ROUTER_CONFIG}"]
            continue
        env = svc["environment"]
        assert env["GSM_ZENOH_CONFIG_FILE"] == f"{target}/{security.CLIENT_CONFIG}"
        assert env["GSM_ZENOH_CONNECT"].startswith("tls/")


def test_no_credential_is_committed():
    files = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    assert not {Path(f).name for f in files} & {"users.txt", "ca.key", "key.pem", security.CLIENT_CONFIG}
    assert "/bus-credentials/" in (REPO / ".gitignore").read_text().split()
