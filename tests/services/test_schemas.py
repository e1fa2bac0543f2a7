from services import schemas
from shared.messages import REGISTRY


def test_committed_schemas_match_the_code():
    problems = schemas.check()
    assert problems == [], "run `gsm schemas` and commit api_schemas/: " + "; ".join(problems)


def test_every_message_has_a_schema_with_array_layout():
    files = schemas.generate()
    for name, cls in REGISTRY.items():
        assert f"bus/{name}.v{cls.msg_version}.json" in files
    assert '"x-ndarray"' in files["bus/RgbdFrame.v1.json"]
    assert "keys.json" in files


def test_check_detects_drift(tmp_path):
    schemas.write(tmp_path / "api", tmp_path)
    assert schemas.check(tmp_path / "api", tmp_path) == []
    (tmp_path / "api" / "bus" / "Pose.v1.json").write_text("{}")
    (tmp_path / "api" / "bus" / "Old.v1.json").write_text("{}")
    (tmp_path / "docs" / "configuration.md").write_text("# hand-edited\n")
    problems = schemas.check(tmp_path / "api", tmp_path)
    assert "differs: bus/Pose.v1.json" in problems and "stale (no longer generated): bus/Old.v1.json" in problems
    assert "differs: docs/configuration.md" in problems
