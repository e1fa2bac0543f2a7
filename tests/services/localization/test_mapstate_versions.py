"""Localization reads one map version: a crash at any step of a commit, or a commit while it reads,
never pairs the lifted field of one version with the Gaussians of another; damaged files are typed."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from shared.field import FeatureField, Projection, save_field
from services.localization.errors import NoMapError, NotLiftedError
from services.localization.mapstate import MapContext, readiness
from shared.encoders.base import EncoderIdentity
from shared.mapdir import MapDir

ENC = EncoderIdentity("test", "1", 4, {})


def lift(md: MapDir) -> None:
    """A field of the handle's version (what lifting writes), and the status that says so."""
    n = len(md.load_gaussians())
    f = FeatureField(ENC, Projection.identity(4), np.ones((n, 4), np.float16), np.ones(n, np.float32),
                     md.load_gaussians().ids, np.arange(2), 0.0, md.version)
    save_field(md, f)
    md.set_status("lifting", "done", map_version=md.version)


@pytest.fixture(scope="module")
def template(tmp_path_factory, seeded_gmap) -> Path:
    p = tmp_path_factory.mktemp("tpl") / "m"
    md = MapDir.create(p, map_id="m")
    for seed in (1, 2, 3):
        md.save_gaussians(seeded_gmap(seed))
    md.set_status("mapping", "done")
    lift(md)
    return p


def test_after_a_crash_at_any_step_the_readers_see_one_version(tmp_path, template, seeded_gmap, crashing_commit):
    gmap = seeded_gmap
    probe = tmp_path / "probe"
    shutil.copytree(template, probe, symlinks=True)
    n_steps = len(crashing_commit(probe, 0, 4).stdout.strip().split("\n"))
    seen = set()
    for k in range(1, n_steps + 1):
        p = tmp_path / f"m{k}"
        shutil.copytree(template, p, symlinks=True)
        assert crashing_commit(p, k, 4).returncode == 86
        ctx = MapContext(p)
        v = ctx.version
        seen.add(v)
        assert ctx.gmap.allclose(gmap(v)) and np.array_equal(ctx.gmap.ids, gmap(v).ids)
        r = readiness(p)
        if v == 3:  # the old version, its field
            assert r.lifted and ctx.field.map_version == 3 and np.array_equal(ctx.field.ids, ctx.gmap.ids)
        else:  # the new version: lifting has not caught up, and that is what the readers say
            assert not r.lifted and r.lifting == "stale"
            with pytest.raises(NotLiftedError, match="version 3"):
                ctx.field
            lift(MapDir.open(p))
            ctx = MapContext(p)
            assert readiness(p).lifted and np.array_equal(ctx.field.ids, ctx.gmap.ids)
    assert seen == {3, 4}


def test_a_reader_never_pairs_versions_while_the_map_moves(tmp_path, template, seeded_gmap):
    gmap = seeded_gmap
    p = tmp_path / "m"
    shutil.copytree(template, p, symlinks=True)
    ctx = MapContext(p)  # opened at version 3
    writer = MapDir.open(p)
    writer.save_gaussians(gmap(4))
    assert ctx.gmap.allclose(gmap(3))  # its own version, not the newer commit
    lift(writer)  # the field of version 4 replaces that of version 3
    with pytest.raises(NotLiftedError, match="version 4"):
        ctx.field
    assert MapContext(p).field.map_version == 4


def test_damaged_gaussians_are_a_typed_error(tmp_path, template):
    p = tmp_path / "m"
    shutil.copytree(template, p, symlinks=True)
    md = MapDir.open(p)
    data = md.gaussians_path().read_bytes()
    md.gaussians_path().write_bytes(data[: len(data) // 2])  # a count mismatch with the sidecar, once
    with pytest.raises(NoMapError, match="cannot be read.*bytes"):
        MapContext(p).gmap
