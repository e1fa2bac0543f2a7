"""Atomic writes: readers never see a torn file, failures leave the old one, modes follow the umask."""

import os
import stat

import numpy as np
import pytest

from shared.fsutil import atomic_output, atomic_write_bytes, atomic_write_json, atomic_write_npz


def test_written_files_get_the_usual_mode_and_content(tmp_path):
    mask = os.umask(0)
    os.umask(mask)
    p = atomic_write_bytes(tmp_path / "a" / "b.bin", b"xyz")
    assert p.read_bytes() == b"xyz"
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask
    atomic_write_json(tmp_path / "c.json", {"n": np.int64(3), "v": np.arange(2)})
    assert (tmp_path / "c.json").read_text().count("3") == 1
    atomic_write_npz(tmp_path / "d.npz", x=np.ones(3))
    assert np.load(tmp_path / "d.npz")["x"].sum() == 3
    assert sorted(f.name for f in tmp_path.iterdir()) == ["a", "c.json", "d.npz"]  # no temporaries left


def test_a_failed_write_leaves_the_old_file(tmp_path):
    p = atomic_write_bytes(tmp_path / "f.txt", b"old")
    with pytest.raises(RuntimeError):
        with atomic_output(p) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("crash mid-write")
    assert p.read_bytes() == b"old" and [f.name for f in tmp_path.iterdir()] == ["f.txt"]
