"""The stretch protocol of ``gsm eval localize-real``: which frames are mapped and which are goals, the
summary's numbers, the CLI's arguments."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from services.eval.localize_real import FrameSubset, parse_stretch, split_frames, summarize


def test_stretch_split():
    mapped, near, far = split_frames(400, 4, (200, 260))
    assert mapped[:3] == [0, 4, 8] and 196 in mapped and 260 in mapped
    assert not any(200 <= i < 260 for i in mapped)
    assert far == list(range(202, 260, 4))
    ms = set(mapped)
    assert all(i - 2 in ms and i + 2 in ms and not (200 <= i < 260) for i in near)
    assert not set(near) & ms and not set(far) & ms
    _, near16, far8 = split_frames(400, 4, (200, 260), 8)
    assert len(near16) == 8 and len(far8) == 8 and far8[0] == 202 and far8[-1] == 258
    with pytest.raises(ValueError):
        split_frames(100, 4, (90, 120))
    with pytest.raises(ValueError):
        split_frames(100, 1, (10, 20))


def test_parse_stretch_and_subset():
    assert parse_stretch("200:260") == (200, 260)
    for bad in ("200", "a:b", "50:10"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_stretch(bad)
    sub = FrameSubset(list("abcdef"), [0, 2, 5])
    assert len(sub) == 3 and [sub[i] for i in range(3)] == ["a", "c", "f"]


def test_summary_counts_failures_as_misses():
    rows = [{"position_cm": 1.0, "rotation_deg": 0.5, "cpu_s": 1.0}, {"position_cm": 4.0, "rotation_deg": 1.0, "cpu_s": 2.0},
            {"position_cm": 30.0, "rotation_deg": 9.0, "cpu_s": 3.0}, {"error": "NoCandidatesError: x"}]
    s = summarize(rows)
    assert s["n"] == 4 and s["errors"] == 1
    assert s["position_cm_median"] == 4.0 and s["rotation_deg_median"] == 1.0 and s["cpu_s_median"] == 2.0
    assert s["recall_5cm_5deg"] == 0.5 and s["recall_2cm_2deg"] == 0.25
    assert np.isnan(summarize([])["position_cm_median"])
