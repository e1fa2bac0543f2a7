import subprocess
import sys

from services import cli


def test_parser_has_core_and_service_commands():
    parser = cli.build_parser()
    choices = parser._subparsers._group_actions[0].choices  # noqa: SLF001 - argparse has no public accessor
    for name in ("up", "node", "schemas", "bench"):
        assert name in choices
    for svc in cli.service_names():
        assert svc.isidentifier()


def test_gsm_schemas_check_runs_as_a_command():
    r = subprocess.run([sys.executable, "-m", "services.cli", "schemas", "--check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "matches the code" in r.stdout


def test_unknown_command_is_an_error():
    r = subprocess.run([sys.executable, "-m", "services.cli", "fly"], capture_output=True, text=True)
    assert r.returncode == 2 and "invalid choice" in r.stderr
