"""EfficientNet-Lite0 with its real ImageNet weights (17 MB, shipped as a package)."""

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from shared.encoders.efficientnet import build_lite0, cell_centres, default_weights_path
from shared.encoders.errors import EncoderInputError, EncoderUnavailableError, UnknownCategoryError

BOXES = json.loads((Path(__file__).parent / "data" / "relevancy_boxes.json").read_text())


def _linearised(model):
    """The same network with constant positive kernels, identity BN and no activation: the gradient of
    one output cell w.r.t. the input is then a symmetric bump around the cell's true input position."""
    lin = copy.deepcopy(model)
    for mod in lin.modules():
        if isinstance(mod, torch.nn.Conv2d):
            mod.weight.data.fill_(1.0 / mod.weight[0].numel())
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.weight.data.fill_(1.0)
            mod.bias.data.zero_()
            mod.running_mean.zero_()
            mod.running_var.fill_(1.0 - mod.eps)
    for mod in list(lin.modules()):
        for name, child in list(mod.named_children()):
            if isinstance(child, torch.nn.ReLU6):
                setattr(mod, name, torch.nn.Identity())
    lin._swish = torch.nn.Identity()
    return lin


def _measured_centre(lin, H, W, i, j):
    x = torch.zeros(1, 3, H, W, requires_grad=True)
    y = lin.extract_features(x)
    y[0, :, i, j].sum().backward()
    g = x.grad[0].abs().sum(0).numpy().astype(np.float64)
    return (g.sum(0) * np.arange(W)).sum() / g.sum(), (g.sum(1) * np.arange(H)).sum() / g.sum(), y.shape[-2:]


def test_cell_centres_formula():
    m16 = build_lite0(default_weights_path(), 16)
    m32 = build_lite0(default_weights_path(), 32)
    assert np.allclose(cell_centres(m16, 640), 16 * np.arange(40) + 15)
    assert np.allclose(cell_centres(m16, 480), 16 * np.arange(30) + 15)
    assert np.allclose(cell_centres(m32, 640), 32 * np.arange(20) + 31)
    # odd sizes shift the SAME padding: not 16 i + 15 any more
    assert not np.allclose(cell_centres(m16, 509), 16 * np.arange(32) + 15)


@pytest.mark.parametrize("H,W,i,j", [(512, 512, 15, 15), (383, 509, 12, 16)])
def test_cell_centres_match_the_receptive_field(H, W, i, j):
    torch.set_num_threads(2)
    m = build_lite0(default_weights_path(), 16)
    cx, cy, grid = _measured_centre(_linearised(m), H, W, i, j)
    assert tuple(grid) == (len(cell_centres(m, H)), len(cell_centres(m, W)))
    px, py = cell_centres(m, W)[j], cell_centres(m, H)[i]
    # borders truncate the (image-wide) receptive field a little; the naive 16 j + 7.5 is far off
    assert abs(cx - px) < 1.5 and abs(cy - py) < 1.5, (cx, cy, px, py)


def test_dense_features_shape_and_cells(effnet, real_frame):
    rgb = real_frame("sun3d-studyroom/seq-01/frame-000000.color.png")
    d = effnet.dense_features(rgb)
    assert d.features.shape == (30, 40, 1280) and d.features.dtype == np.float32
    assert np.allclose(d.xs, 16 * np.arange(40) + 15) and np.allclose(d.ys, 16 * np.arange(30) + 15)
    # a half-size image: same cells in original pixels (the encoder resizes to its long side)
    small = np.ascontiguousarray(rgb[::2, ::2])
    d2 = effnet.dense_features(small)
    assert d2.grid_hw == (30, 40) and d2.image_hw == (240, 320)
    assert np.allclose(d2.xs, (16 * np.arange(40) + 15 + 0.5) / 2 - 0.5)
    assert effnet.feature_dim == 1280
    p = effnet.patch_features(rgb)
    assert p.grid_hw == (15, 20) and p.tokens.shape == (300, 1280)


def test_relevancy_equals_head_on_interpolated_features(effnet):
    rng = np.random.default_rng(0)
    rgb = (rng.random((96, 128, 3)) * 255).astype(np.uint8)
    d = effnet.dense_features(rgb)
    q = effnet.text_query("couch")
    rel = effnet.relevancy_image(rgb, "couch", dense=d)
    vv, uu = np.mgrid[0:96:7, 0:128:9]
    f = d.sample(uu.ravel(), vv.ravel())
    ref = q.readout.relevancy(f)  # the head is linear: interpolating logits = interpolating features
    assert np.allclose(rel[vv.ravel(), uu.ravel()], ref, atol=1e-4)
    assert q.readout.group_names[0] == "couch" and q.readout.mode == "softmax"
    assert abs(np.linalg.norm(q.embedding) - 1) < 1e-5


def test_queries_and_errors(effnet):
    with pytest.raises(UnknownCategoryError):
        effnet.text_query("giraffe")
    assert effnet.text_query("sofa").category == "couch"
    with pytest.raises(EncoderInputError):
        effnet.dense_features(np.zeros((64, 64, 3), np.float32))
    g = effnet.goal_category(np.zeros((64, 64, 3), np.uint8), category="tv_monitor")
    assert g.category == "tv" and g.source == "caller"
    with pytest.raises(EncoderUnavailableError, match="GSM_ENCODER_EFFICIENTNET_WEIGHTS"):
        build_lite0(Path("/nonexistent/weights.pth"))


def _frames() -> list:
    return [pytest.param(fr, id=f"{fr['dataset']}/{Path(fr['path']).name}") for fr in BOXES["frames"]]


@pytest.mark.parametrize("frame", _frames())
def test_relevancy_peaks_on_annotated_objects(effnet, real_frame, frame):
    rgb = real_frame(f"{frame['dataset']}/{frame['path']}")
    assert rgb.shape == (480, 640, 3)
    d = effnet.dense_features(rgb)
    vv, uu = np.mgrid[0:120, 0:160]
    u, v = (uu + 0.5) * 4 - 0.5, (vv + 0.5) * 4 - 0.5
    for cat, boxes in frame["boxes"].items():
        r = effnet.relevancy_image(rgb, cat, dense=d, out_hw=(120, 160))
        k = int(np.argmax(r))
        pu, pv = u.ravel()[k], v.ravel()[k]
        # within one feature cell (16 px) of a hand-annotated box of that object
        m = 16
        assert any(b[0] - m <= pu <= b[2] + m and b[1] - m <= pv <= b[3] + m for b in boxes), (cat, pu, pv)
        inside = np.zeros(r.shape, bool)
        for b in boxes:
            inside |= (u >= b[0]) & (u <= b[2]) & (v >= b[1]) & (v <= b[3])
        assert r[inside].mean() > 2.0 * r[~inside].mean(), cat


@pytest.mark.parametrize("frame", [f for f in BOXES["frames"] if "classify" in f],
                         ids=lambda f: Path(f["path"]).name)
def test_frames_classify_to_their_category(effnet, real_frame, frame):
    rgb = real_frame(f"{frame['dataset']}/{frame['path']}")
    c = effnet.classify(rgb)
    assert c.category == frame["classify"], c.scores
    assert set(c.scores) == set(effnet.vocabulary)
    assert abs(sum(c.scores.values()) - 1) < 1e-5


def test_more_real_frames_classify(effnet, real_frame):
    # every SUN3D frame of the sofa corner reads "couch"; the NYU dining room reads "chair"
    for i in (1, 2):
        assert effnet.classify(real_frame(f"sun3d-studyroom/seq-01/frame-{i:06d}.color.png")).category == "couch"
    for i in (1, 3, 5):
        assert effnet.classify(real_frame(f"nyu-dining-5/color/{i}.png")).category == "chair"


@pytest.mark.parametrize("H,W", [(240, 320), (97, 131)])
def test_inference_fusion_keeps_the_network_s_outputs(H, W):
    """Folded batch norms and in-kernel padding compute what the plain network computes, at even and
    odd input sizes (odd: the strided layers' asymmetric SAME padding stays separate)."""
    from efficientnet_lite_pytorch import EfficientNet

    from shared.encoders.efficientnet import dilate_last_stage

    ref = EfficientNet.from_name("efficientnet-lite0", image_size=None)
    ref.load_state_dict(torch.load(str(default_weights_path()), map_location="cpu", weights_only=True))
    dilate_last_stage(ref, 16)
    ref.eval()
    fused = build_lite0(default_weights_path(), 16)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    x = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(0)) * 2 - 1
    with torch.inference_mode():
        a = ref.extract_features(x)
        b = fused.extract_features(x.contiguous(memory_format=torch.channels_last))
    assert a.shape == b.shape
    assert torch.allclose(a, b, rtol=1e-4, atol=1e-4 * float(a.abs().max()))


def test_classification_runs_undilated_on_the_same_weights(effnet):
    m, c = effnet.model, effnet.classify_model
    assert c is not m and effnet.classify_output_stride == 32
    # one set of parameters: the classifier reads the dense network's tensors
    assert all(p is q for p, q in zip(c.parameters(), m.parameters()))
    rgb = np.zeros((480, 640, 3), np.uint8)
    assert effnet.feature_map(rgb, 640, c).grid_hw == (15, 20)
    assert effnet.feature_map(rgb, 640).grid_hw == (30, 40)
