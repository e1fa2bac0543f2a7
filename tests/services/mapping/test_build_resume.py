"""A `gsm map build` killed with SIGKILL reads "interrupted" (its writer is gone), and `--resume`
finishes it with the keyframes it had already committed."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from services.cli import main
from shared.datasets import Frame, write_gsm
from shared.mapdir import MapDir

ROOT = Path(__file__).resolve().parents[3]


def _wait_for(cond, timeout_s: float, what: str, proc=None):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the build ended (rc {proc.returncode}) before {what}: {proc.stderr.read()}")
        v = cond()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_killed_build_is_interrupted_and_resume_finishes_it(tmp_path, small_frames, capsys):
    rec = tmp_path / "rec"
    write_gsm(rec, [Frame(f.rgb, f.depth, f.K, f.world_from_camera, f.stamp_ns, i) for i, f in enumerate(small_frames)],
              source="test room")
    out = tmp_path / "map"
    args = ["map", "build", "--input", str(rec), "--format", "gsm", "--out", str(out), "--holdout-every", "0", "--quiet"]
    # slow enough to be caught mid-run: many optimisation steps per keyframe
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", *args, "--iters-per-keyframe", "600",
                             "--iters-new-submap", "600"], env=dict(os.environ, PYTHONPATH=str(ROOT)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        def two_keyframes():
            try:
                md = MapDir.open(out)
            except Exception:
                return None
            return md if len(md.keyframe_ids()) >= 2 and md.status("mapping") == "running" else None

        md = _wait_for(two_keyframes, 240, "two keyframes on disk", proc)
        w = md.meta["status"]["mapping"]["writer"]
        assert w["pid"] == proc.pid and w["heartbeat_s"] > 0
        # a second writer is refused while the first one lives
        assert main(args + ["--resume"]) == 2
        assert f"being built by pid {proc.pid}" in capsys.readouterr().err
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=60)
        proc.stderr.close()
    md = MapDir.open(out)
    assert md.status("mapping") == "interrupted"
    assert f"pid {proc.pid}" in md.meta["status"]["mapping"]["reason"]
    before = {i: (out / "keyframes" / f"{i:06d}.json").read_bytes() for i in md.keyframe_ids()}
    assert len(before) >= 2
    capsys.readouterr()
    assert main(["map", "check", "--map", str(out)]) == 0
    assert f"mapping: interrupted (its writer (pid {proc.pid}" in capsys.readouterr().out

    assert main(args + ["--resume", "--iters-per-keyframe", "2", "--iters-new-submap", "3"]) == 0
    md = MapDir.open(out)
    assert md.status("mapping") == "done" and md.verify() is None
    assert len(md.load_gaussians()) == md.meta["num_gaussians"] > 100
    after = md.keyframe_ids()
    # the committed keyframes were reused as they were, and the rest of the recording was fused after them
    assert set(before) <= set(after) and len(after) > len(before)
    for i, data in before.items():
        assert (out / "keyframes" / f"{i:06d}.json").read_bytes() == data
    assert "writer" not in md.meta["status"]["mapping"]
    # a version damaged after its commit: check says which file and how
    capsys.readouterr()
    md.gaussians_path().write_bytes(b"ply\n")
    assert main(["map", "check", "--map", str(out), "--json"]) == 1
    assert "gaussians.ply has 4 bytes" in capsys.readouterr().out
