"""A map version is one atomic step: a crash after any file operation of a commit leaves the previous
version or the new one, complete and verified; damaged files are typed errors; dead writers show."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shared.mapdir import KEEP_VERSIONS, MapDir, MapDirError, effective_status, writer_gone

ROOT = Path(__file__).resolve().parents[2]
CRASH = 86


@pytest.fixture(scope="module")
def template(tmp_path_factory, seeded_gmap) -> Path:
    """A map at version 3 (all KEEP_VERSIONS slots used) with a derived artifact of version 3."""
    gmap = seeded_gmap
    p = tmp_path_factory.mktemp("tpl") / "m"
    md = MapDir.create(p, map_id="home")
    for seed in (1, 2, 3):
        md.save_gaussians(gmap(seed))
    md.write_artifact_npz("test/derived.npz", n=np.array(len(gmap(3))), map_version=np.array(3))
    return p


def leftovers(p: Path) -> list[str]:
    out = [str(x.relative_to(p)) for x in p.rglob("*") if ".tmp-" in x.name or ".staging-" in x.name]
    named = {f"{v:06d}" for v in MapDir.open(p).stored_versions()}
    return out + [x.name for x in (p / "versions").iterdir() if x.name not in named]


def check_consistent(p: Path, allowed: set[int], gmap) -> int:
    md = MapDir.open(p)  # open-time recovery runs here
    assert md.version in allowed
    assert leftovers(p) == []
    for v in md.stored_versions():
        assert md.verify(v) is None, v
        assert md.load_gaussians(v).allclose(gmap(v))
    g = md.load_gaussians()
    want = gmap(md.version)
    assert g.allclose(want) and np.array_equal(g.ids, want.ids) and np.array_equal(g.extra["source"], want.extra["source"])
    assert md.meta["num_gaussians"] == len(want) and md.meta["format_version"] == 2
    assert os.readlink(p / "gaussians.ply") == f"versions/{md.version:06d}/gaussians.ply"
    assert (p / "gaussians.ply").read_bytes() == md.gaussians_path().read_bytes()
    # a derived artifact names its version: a reader pairs it with that version's Gaussians or not at all
    d = md.read_artifact_npz("test/derived.npz")
    if int(d["map_version"]) == md.version:
        assert int(d["n"]) == len(g)
    else:
        assert int(d["map_version"]) < md.version and int(d["map_version"]) in md.stored_versions()
        assert int(d["n"]) == len(md.load_gaussians(int(d["map_version"])))
    return md.version


def test_the_commit_steps_are_what_the_crash_test_walks(tmp_path, template, seeded_gmap, crashing_commit):
    gmap = seeded_gmap
    p = tmp_path / "m"
    shutil.copytree(template, p, symlinks=True)
    r = crashing_commit(p, 0, 4)
    assert r.returncode == 0, r.stderr
    steps = r.stdout.strip().split("\n")
    # the staging files, the rename of the version folder, the pointer switch, the link, the gc of v1
    assert steps[:3] == ["version: staging folder made", "version: gaussians.ply written",
                         "version: gaussians.attrs.npz written"]
    assert "meta: renamed" in steps and steps[-1] == "gc: removed 000001"
    assert check_consistent(p, {4}, gmap) == 4 and MapDir.open(p).stored_versions() == [4, 3, 2]
    assert len(MapDir.open(p).stored_versions()) == KEEP_VERSIONS


def test_a_crash_after_every_file_operation_leaves_a_complete_version(tmp_path, template, seeded_gmap, crashing_commit):
    gmap = seeded_gmap
    probe = tmp_path / "probe"
    shutil.copytree(template, probe, symlinks=True)
    steps = crashing_commit(probe, 0, 4).stdout.strip().split("\n")
    committed = steps.index("meta: renamed") + 1  # from this step on the new version exists
    seen = set()
    for k in range(1, len(steps) + 1):
        p = tmp_path / f"m{k}"
        shutil.copytree(template, p, symlinks=True)
        r = crashing_commit(p, k, 4)
        assert r.returncode == CRASH, (k, r.stderr)
        v = check_consistent(p, {3} if k < committed else {4}, gmap)
        seen.add(v)
        # the map goes on: the next commit works and is complete
        md = MapDir.open(p)
        assert md.save_gaussians(gmap(v + 1)) == v + 1
        check_consistent(p, {v + 1}, gmap)
    assert seen == {3, 4}


def test_a_crash_during_recovery_is_recovered_too(tmp_path, template, seeded_gmap, crashing_commit):
    gmap = seeded_gmap
    p = tmp_path / "m"
    shutil.copytree(template, p)  # (follows the viewers' link: open re-makes it)
    assert crashing_commit(p, 4, 4).returncode == CRASH  # a staged, uncommitted version 4 is left behind
    assert (p / "versions" / "000004").is_dir() or any(x.name.startswith(".") for x in (p / "versions").iterdir())
    script = ("import os, sys, shared.mapdir as m\n"
              "m.STEP_HOOK = lambda name: os._exit(86) if name.startswith('recover') else None\n"
              "m.MapDir.open(sys.argv[1])\n")
    r = subprocess.run([sys.executable, "-c", script, str(p)], env=dict(os.environ, PYTHONPATH=str(ROOT)),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == CRASH, r.stderr
    assert check_consistent(p, {3}, gmap) == 3


def test_damaged_files_are_typed_errors_and_fallback_is_explicit(tmp_path, template, seeded_gmap):
    gmap = seeded_gmap
    p = tmp_path / "m"
    shutil.copytree(template, p, symlinks=True)
    md = MapDir.open(p)
    ply = md.gaussians_path()
    data = bytearray(ply.read_bytes())
    data[-5] ^= 0xFF
    ply.write_bytes(bytes(data))
    with pytest.raises(MapDirError, match="sha256"):
        md.load_gaussians()
    assert "sha256" in md.verify()
    v, g = md.load_verified(fallback=True)  # the newest older version that verifies
    assert v == 2 and g.allclose(gmap(2))
    ply.write_bytes(bytes(data[:100]))
    with pytest.raises(MapDirError, match="100 bytes"):
        md.load_gaussians()
    (md.path / "versions" / "000003" / "gaussians.attrs.npz").unlink()
    with pytest.raises(MapDirError, match="missing"):
        md.load_gaussians()
    with pytest.raises(MapDirError, match="not stored"):
        md.load_gaussians(7)  # never committed (or garbage-collected)
    (md.path / "meta.json").write_text("{broken")
    with pytest.raises(MapDirError, match="not valid JSON"):
        MapDir.open(p)


def test_a_reader_keeps_its_version_while_a_newer_one_is_committed(tmp_path, template, seeded_gmap):
    gmap = seeded_gmap
    p = tmp_path / "m"
    shutil.copytree(template, p, symlinks=True)
    reader = MapDir.open(p)
    MapDir.open(p).save_gaussians(gmap(4))
    assert reader.version == 3 and reader.load_gaussians().allclose(gmap(3))
    assert reader.reload().version == 4 and reader.load_gaussians().allclose(gmap(4))


def test_open_migrates_a_format_1_map(tmp_path, template, seeded_gmap):
    gmap = seeded_gmap
    from shared.gaussians import attrs_bytes, ply_bytes

    p = tmp_path / "old"
    MapDir.create(p, map_id="old")
    meta = json.loads((p / "meta.json").read_text())
    for k in ("gaussians", "previous"):
        meta.pop(k)
    meta.update(format_version=1, version=5, num_gaussians=len(gmap(5)))
    (p / "meta.json").write_text(json.dumps(meta))
    (p / "gaussians.ply").write_bytes(ply_bytes(gmap(5)))
    (p / "gaussians.attrs.npz").write_bytes(attrs_bytes(gmap(5)))
    shutil.rmtree(p / "versions")
    md = MapDir.open(p)
    assert md.version == 5 and md.meta["format_version"] == 2 and md.verify() is None
    assert md.load_gaussians().allclose(gmap(5)) and np.array_equal(md.load_gaussians().ids, gmap(5).ids)
    assert (p / "gaussians.ply").is_symlink() and not (p / "gaussians.attrs.npz").exists()


def test_recover_clears_orphan_keyframe_and_artifact_temp_files(tmp_path, template):
    p = tmp_path / "m"
    shutil.copytree(template, p, symlinks=True)
    md = MapDir.open(p)
    rgb = np.zeros((4, 5, 3), np.uint8)
    md.add_keyframe(rgb, np.ones((4, 5), np.float32), np.array([[5.0, 0, 2], [0, 5, 2], [0, 0, 1]]), np.eye(4), 1)
    kd = p / "keyframes"
    (kd / "000001.rgb.png").write_bytes(b"half")  # its json never came
    (kd / ".000001.depth.png.tmp-1-abcd.png").write_bytes(b"x")
    old = p / "artifacts" / "test" / ".derived.npz.tmp-1-abcd.npz"
    old.write_bytes(b"x")
    os.utime(old, (1, 1))
    fresh = p / "artifacts" / "test" / ".other.npz.tmp-1-beef.npz"
    fresh.write_bytes(b"x")  # maybe a live writer's: kept
    removed = md.recover()
    assert sorted(removed) == sorted(["keyframes/000001.rgb.png", "keyframes/.000001.depth.png.tmp-1-abcd.png",
                                      "artifacts/test/.derived.npz.tmp-1-abcd.npz"])
    assert fresh.exists() and md.keyframe_ids() == [0] and md.keyframe(0).rgb.shape == (4, 5, 3)


def test_a_dead_writer_reads_interrupted(tmp_path):
    p = tmp_path / "m"
    MapDir.create(p)
    script = ("import os, sys, shared.mapdir as m\n"
              "m.MapDir.open(sys.argv[1]).set_status('lifting', 'running')\n"
              "print(os.getpid()); os._exit(0)\n")
    r = subprocess.run([sys.executable, "-c", script, str(p)], env=dict(os.environ, PYTHONPATH=str(ROOT)),
                       capture_output=True, text=True, timeout=60)
    pid = int(r.stdout.strip())
    md = MapDir.open(p)
    assert md.status("lifting") == "interrupted"
    assert f"pid {pid}" in md.meta["status"]["lifting"]["reason"] and "gone" in md.meta["status"]["lifting"]["reason"]
    # this process, running: running; stays so across status updates of the same run
    md.set_status("lifting", "running", step=1)
    w = json.loads((p / "meta.json").read_text())["status"]["lifting"]["writer"]
    md.set_status("lifting", "running", step=2)
    assert md.status("lifting") == "running" and md.meta["status"]["lifting"]["writer"]["started_ns"] == w["started_ns"]
    # another host: only a missed heartbeat tells
    other = {"pid": 1, "host": "elsewhere", "heartbeat_ns": 1, "heartbeat_s": 10.0}
    assert "heartbeat" in writer_gone(other)
    assert writer_gone({**other, "heartbeat_ns": __import__("time").time_ns()}) is None
    assert writer_gone({**other, "heartbeat_s": None}) is None  # no beats promised: cannot tell
    assert effective_status({"state": "done", "writer": other})["state"] == "done"


def test_a_heartbeat_keeps_a_running_stage_alive(tmp_path):
    md = MapDir.create(tmp_path / "m")
    with md.running("mapping", heartbeat_s=0.05):
        hb0 = md.stage_status("mapping")["writer"]["heartbeat_ns"]
        __import__("time").sleep(0.3)
        st = md.stage_status("mapping")
        assert st["state"] == "running" and st["writer"]["heartbeat_ns"] > hb0 and st["writer"]["heartbeat_s"] == 0.05
    md.set_status("mapping", "done")
    assert "writer" not in md.stage_status("mapping")
