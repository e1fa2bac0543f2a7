import json

import numpy as np

from services.cli import main
from shared.datasets import Frame, write_gsm
from shared.gaussians import load_ply
from shared.mapdir import MapDir


def test_map_build_from_a_gsm_recording(tmp_path, small_frames):
    rec = tmp_path / "rec"
    write_gsm(rec, [Frame(f.rgb, f.depth, f.K, f.world_from_camera, f.stamp_ns, i) for i, f in enumerate(small_frames)],
              source="test room")
    out = tmp_path / "map"
    rc = main(["map", "build", "--input", str(rec), "--format", "gsm", "--out", str(out), "--holdout-every", "4",
               "--iters-per-keyframe", "2", "--iters-new-submap", "3", "--quiet"])
    assert rc == 0
    md = MapDir.open(out)
    assert md.status("mapping") == "done" and md.meta["num_gaussians"] > 500
    g = load_ply(out / "gaussians.ply")  # a plain 3DGS PLY
    assert len(g) == md.meta["num_gaussians"]
    rep = json.loads((out / "artifacts" / "mapping" / "report.json").read_text())
    assert rep["frames_held_out"] == 3 and rep["heldout_psnr_db"] > 15
    assert (out / "artifacts" / "mapping" / "preview.png").is_file()
    assert len(md.keyframe_ids()) == rep["keyframes"]
    # refuses to overwrite; bad input is a clear error
    assert main(["map", "build", "--input", str(rec), "--format", "gsm", "--out", str(out), "--quiet"]) == 2
    assert main(["map", "build", "--input", str(tmp_path / "nope"), "--format", "gsm", "--out",
                 str(tmp_path / "m2"), "--quiet"]) == 2
