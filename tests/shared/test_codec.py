"""Round trip of every bus message through the binary codec, property-based."""

import json
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from shared import codec
from shared import messages as m

ident = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789_-", min_size=1, max_size=20)
text = st.text(max_size=40)
f = st.floats(-1e6, 1e6, allow_nan=False, width=32)
vec3 = st.lists(f, min_size=3, max_size=3)
unit = st.floats(0, 1)
stamp = st.integers(0, 2**63 - 1)


@st.composite
def quats(draw):
    q = np.asarray(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    if np.linalg.norm(q) < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    return (q / np.linalg.norm(q)).tolist()


poses = st.builds(m.Pose, position=vec3, orientation=quats(), frame_id=ident)
intr = st.builds(
    lambda w, h, fx: m.CameraIntrinsics(width=w, height=h, K=[[fx, 0, w / 2], [0, fx, h / 2], [0, 0, 1]],
                                        distortion_model="plumb_bob", distortion=[0.1, -0.01, 0, 0, 0]),
    st.integers(1, 40), st.integers(1, 40), st.floats(1, 1e4),
)


@st.composite
def frames(draw):
    h, w = draw(st.integers(1, 24)), draw(st.integers(1, 24))
    rgb = draw(hnp.arrays(np.uint8, (h, w, 3)))
    if draw(st.booleans()):
        depth = draw(hnp.arrays(np.uint16, (h, w)))
    else:
        depth = draw(hnp.arrays(np.float32, (h, w), elements=st.floats(0, 1e4, width=32)))
    i = draw(intr)
    i = i.model_copy(update={"width": w, "height": h})
    return m.RgbdFrame(stamp_ns=draw(stamp), seq=draw(st.integers(0, 2**40)), frame_id=draw(ident),
                       robot_id=draw(ident), rgb=rgb, depth=depth, world_from_camera=draw(poses), intrinsics=i)


@st.composite
def gaussian_sets(draw):
    n = draw(st.integers(0, 30))
    arr = lambda c: draw(hnp.arrays(np.float32, (n, c), elements=st.floats(-1e3, 1e3, width=32)))  # noqa: E731
    ids = draw(st.none() | st.just(np.arange(n, dtype=np.int64) * 7))
    return m.GaussianSet(map_id=draw(ident), means=arr(3), quats_xyzw=arr(4), log_scales=arr(3),
                         opacity_logits=arr(1)[:, 0], sh_dc=arr(3), ids=ids)


images = st.integers(16, 40).flatmap(lambda s: hnp.arrays(np.uint8, (s, s + 3, 3)))
candidates = st.builds(m.Candidate, region_id=st.integers(-5, 10**6), centroid=vec3, extent=vec3,
                       n_gaussians=st.integers(0, 10**7), semantic_score=f, geometric_score=st.none() | f)
timings = st.dictionaries(ident, st.floats(allow_nan=False), max_size=4)  # inf included: edge value

STRATEGIES = {
    "CameraIntrinsics": intr,
    "Pose": poses,
    "RgbdFrame": frames(),
    "RobotState": st.builds(m.RobotState, stamp_ns=stamp, robot_id=ident, world_from_base=poses,
                            camera_pitch_rad=f, step=st.integers(0, 10**9), collided=st.booleans()),
    "VelocityCommand": st.builds(m.VelocityCommand, stamp_ns=stamp, linear_mps=st.floats(-10, 10),
                                 angular_radps=st.floats(-20, 20), camera_pitch_radps=st.floats(-1, 1),
                                 duration_s=st.floats(0.01, 10), stop=st.booleans()),
    "MapStatus": st.builds(m.MapStatus, mapping=st.sampled_from(m.MapStage), lifting=st.sampled_from(m.MapStage),
                           training=st.sampled_from(m.MapStage), message=text),
    "MapInfo": st.builds(m.MapInfo, map_id=ident, n_gaussians=st.integers(0, 10**9), bounds_min=st.none() | vec3,
                         bounds_max=st.none() | vec3, encoder=st.none() | text, updated_ns=stamp),
    "MapList": st.builds(m.MapList, maps=st.lists(st.builds(m.MapInfo, map_id=ident), max_size=3)),
    "MapRequest": st.builds(m.MapRequest, map_id=ident, bounds_min=st.none() | vec3,
                            max_gaussians=st.none() | st.integers(1, 10**6)),
    "MapUpdated": st.builds(m.MapUpdated, map_id=ident, stamp_ns=stamp, n_gaussians=st.integers(0, 10**8),
                            n_keyframes=st.integers(0, 10**5), new_keyframes=st.lists(st.integers(0, 10**5), max_size=5)),
    "Progress": st.builds(m.Progress, service=ident, map_id=st.none() | ident, stage=text, fraction=unit,
                          message=text, stamp_ns=stamp),
    "GaussianSet": gaussian_sets(),
    "RenderRequest": st.builds(m.RenderRequest, map_id=ident, world_from_camera=poses, intrinsics=intr),
    "RenderReply": st.integers(1, 16).flatmap(lambda s: st.builds(
        m.RenderReply, rgb=hnp.arrays(np.uint8, (s, s, 3)),
        depth=hnp.arrays(np.float32, (s, s), elements=st.floats(width=32)),  # NaN / inf allowed in renders
        alpha=hnp.arrays(np.float32, (s, s), elements=st.floats(0, 1, width=32)))),
    "ImageRequest": st.builds(m.ImageRequest, map_id=ident, kind=st.sampled_from(["topdown", "scores", "occupancy"])),
    "ImageReply": st.builds(m.ImageReply, png=st.binary(max_size=200), width=st.integers(1, 10**4), height=st.integers(1, 10**4)),
    "ScoreRequest": st.builds(m.ScoreRequest, map_id=ident, query=st.text(min_size=1, max_size=50),
                              gaussian_ids=st.none() | hnp.arrays(np.int64, st.integers(0, 20))),
    "ScoreReply": st.builds(m.ScoreReply, map_id=ident, query=text, encoder=text,
                            scores=hnp.arrays(np.float32, st.integers(0, 50), elements=st.floats(-1, 1, width=32))),
    "GoalQuery": st.builds(m.GoalQuery, request_id=ident, map_id=ident, image=images, category=st.none() | ident,
                           robot_pose=st.none() | poses, method=ident, hfov_deg=st.none() | st.floats(10, 170),
                           oracle_position=st.none() | vec3),
    "Candidate": candidates,
    "TargetEstimate": st.builds(m.TargetEstimate, request_id=ident, map_id=ident, method=ident, category=ident,
                                goal_camera=poses, target_position=vec3, confidence=unit,
                                region_id=st.none() | st.integers(0, 100), candidates=st.lists(candidates, max_size=3),
                                timings_ms=timings),
    "PlanRequest": st.builds(m.PlanRequest, request_id=ident, map_id=ident, start=st.lists(f, min_size=2, max_size=2),
                             goal=vec3, goal_is_object=st.booleans(), target_extent=st.none() | vec3,
                             success_radius_m=st.floats(0.01, 10)),
    "PlannedPath": st.builds(m.PlannedPath, request_id=ident, map_id=ident, reachable=st.booleans(),
                             reason=st.none() | text, waypoints=st.lists(st.lists(f, min_size=2, max_size=2), max_size=20),
                             final_yaw_rad=st.none() | f, length_m=st.floats(0, 1e4)),
    "NavigateCommand": st.builds(m.NavigateCommand, robot_id=ident, map_id=ident, action=st.just("go"),
                                 request_id=st.none() | ident, goal=vec3, goal_is_object=st.booleans(),
                                 target_extent=st.none() | vec3, success_radius_m=st.floats(0.01, 10),
                                 max_steps=st.integers(1, 100000)),
    "NavigateStatus": st.builds(m.NavigateStatus, robot_id=ident, map_id=st.none() | ident,
                                state=st.sampled_from(["idle", "driving", "arrived", "stopped", "failed"]),
                                steps=st.integers(0, 10**6), path_length_m=st.floats(0, 1e4),
                                remaining_m=st.none() | st.floats(0, 1e4), reason=st.none() | text),
    "ExploreCommand": st.builds(m.ExploreCommand, robot_id=ident, action=st.sampled_from(["start", "stop", "status"])),
    "ExploreStatus": st.builds(m.ExploreStatus, robot_id=ident, running=st.booleans(), steps=st.integers(0, 10**6),
                               coverage_m2=st.floats(0, 1e4), frontiers=st.integers(0, 100), done_reason=st.none() | text),
    "ErrorReply": st.builds(m.ErrorReply, code=st.sampled_from(m.ErrorCode), reason=text,
                            service=st.none() | ident, request_id=st.none() | ident),
    "Empty": st.just(m.Empty()),
    "HealthStatus": st.builds(m.HealthStatus, service=ident, instance=ident, version=ident, pid=st.integers(1, 2**22),
                              state=st.sampled_from(["starting", "ready", "unhealthy", "stopping"]),
                              reason=st.none() | text, uptime_s=st.floats(0, 1e7),
                              counters=st.dictionaries(ident, st.integers(0, 2**62), max_size=5),
                              queues=st.dictionaries(ident, st.integers(0, 100), max_size=3),
                              detail=st.dictionaries(ident, st.integers() | text | st.booleans(), max_size=3)),
}
STRATEGIES.update({  # the events of answers: they carry the answers' messages
    "GoalLocalized": st.builds(m.GoalLocalized, stamp_ns=stamp, map_id=ident, request_id=ident, image=images,
                               robot_pose=st.none() | poses, estimate=STRATEGIES["TargetEstimate"]),
    "PathPlanned": st.builds(m.PathPlanned, stamp_ns=stamp, source=st.sampled_from(["plan", "navigate"]),
                             start=st.lists(f, min_size=2, max_size=2), goal=vec3, path=STRATEGIES["PlannedPath"]),
    "OccupancyGrid": st.builds(m.OccupancyGrid, stamp_ns=stamp, map_id=ident, frame_id=ident,
                               resolution_m=st.floats(0.001, 10), origin_xy=st.lists(f, min_size=2, max_size=2),
                               floor_z=st.none() | f, version=st.integers(0, 10**9),
                               cells=hnp.arrays(np.int8, st.tuples(st.integers(1, 20), st.integers(1, 20)),
                                                elements=st.sampled_from([-1, 0, 100]))),
})


def test_every_registered_message_has_a_strategy():
    assert set(STRATEGIES) == set(m.REGISTRY), "add a hypothesis strategy for each new message"


def assert_same(a, b):
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    else:
        assert a == b or (isinstance(a, float) and np.isnan(a) and np.isnan(b))


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_round_trip(name):
    @settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(STRATEGIES[name])
    def run(msg):
        data = codec.encode(msg)
        assert codec.peek_type(data) == (name, 1)
        back = codec.decode(bytes(data), type(msg))
        assert type(back) is type(msg)
        assert_same(msg.model_dump(mode="python"), back.model_dump(mode="python"))
        # Buffers are 64-byte aligned, so receivers can view them without copying.
        header = json.loads(bytes(data[8 : 8 + struct.unpack_from("<I", data, 4)[0]]))
        assert all(a["offset"] % codec.ALIGN == 0 for a in header["arrays"])

    run()


def _frame_bytes():
    return bytes(codec.encode(m.Pose(position=[1.0, 2.0, 3.0])))


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda b: b[:5], "shorter"),
        (lambda b: b"XXXX" + b[4:], "magic"),
        (lambda b: b[:4] + struct.pack("<I", 10**9) + b[8:], "past the end"),
        (lambda b: b[:8] + b"!" + b[9:], "not JSON"),
    ],
)
def test_malformed_payloads_raise_codec_error(mutate, reason):
    with pytest.raises(codec.CodecError, match=reason):
        codec.decode(mutate(_frame_bytes()))


def _forge(header: dict, tail: bytes = b"") -> bytes:
    h = json.dumps(header).encode()
    return codec.MAGIC + struct.pack("<I", len(h)) + h + tail


def test_forged_headers_rejected():
    with pytest.raises(codec.CodecError, match="unknown message type"):
        codec.decode(_forge({"type": "Nope", "v": 1, "body": {}, "arrays": []}))
    with pytest.raises(codec.CodecError, match="version 2"):
        codec.decode(_forge({"type": "Empty", "v": 2, "body": {}, "arrays": []}))
    with pytest.raises(codec.CodecError, match="do not match"):
        codec.decode(_forge({"type": "ScoreReply", "v": 1, "body": {}, "arrays": [
            {"dtype": "<f4", "shape": [10], "offset": 0, "nbytes": 3}]}))
    with pytest.raises(codec.CodecError, match="runs past"):
        codec.decode(_forge({"type": "ScoreReply", "v": 1, "body": {}, "arrays": [
            {"dtype": "<f4", "shape": [1000], "offset": 64, "nbytes": 4000}]}))
    with pytest.raises(codec.CodecError, match="out of range"):
        codec.decode(_forge({"type": "ScoreReply", "v": 1, "body": {"map_id": "a", "query": "q", "encoder": "e",
                                                                   "scores": {"$nd": 3}}, "arrays": []}))
    with pytest.raises(codec.CodecError, match="invalid Pose"):
        codec.decode(_forge({"type": "Pose", "v": 1, "body": {"position": [1, 2]}, "arrays": []}))
    with pytest.raises(codec.CodecError, match="plain numeric"):
        codec.decode(_forge({"type": "ScoreReply", "v": 1, "body": {}, "arrays": [
            {"dtype": "|O", "shape": [1], "offset": 0, "nbytes": 8}]}))


def test_wrong_expected_type_and_size_limit():
    data = bytes(codec.encode(m.Empty()))
    with pytest.raises(codec.CodecError, match="expected Pose"):
        codec.decode(data, m.Pose)
    with pytest.raises(codec.CodecError, match="exceeds"):
        codec.decode(data, max_bytes=4)


def test_schema_names():
    assert codec.schema_of(m.RgbdFrame) == "gsm/RgbdFrame/1"
    assert codec.parse_schema("gsm/RgbdFrame/1") == ("RgbdFrame", 1)
    with pytest.raises(codec.CodecError):
        codec.parse_schema("text/plain")


# ------------------------------------------------------------------ fuzzing: any bytes -> CodecError only
# Structured-but-wrong payloads: a real message's header, parsed, then one part replaced by hostile JSON
# (junk values, "$f"/"$nd"/"$bytes" markers with wrong payloads, deep nesting, huge or zero-size array
# descriptors), re-framed with the real buffers behind it. Decoding must give a message or a CodecError.
json_scalars = (st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats() | st.text(max_size=8)
                | st.sampled_from(["nan", "inf", "-inf", "1e999", "", "$nd", "$f"]))
json_values = st.recursive(json_scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c,
                                                                                          max_size=4), max_leaves=12)
markers = st.builds(lambda k, v: {k: v}, st.sampled_from(["$f", "$nd", "$bytes"]), json_values)
nested = st.builds(lambda depth, kind, leaf: _nest(depth, kind, leaf), st.integers(1, 600),
                   st.sampled_from(["list", "dict", "marker"]), json_scalars)
hostile = json_values | markers | nested
dtypes = st.sampled_from(["<f4", ">f8", "|u1", "<i8", "|b1", "V0", "S0", "<U0", "|V8", "O", "|O", "<M8[ns]", "<m8",
                          "(2,)<f4", "(0,)<f4", "<c16", "f4,i4", "a", "<f16", "", "S", "?", "<U4"]) | json_values
dims = st.integers(-3, 2**64) | st.sampled_from([0, 1, 2**31, 2**62, 2**63 - 1]) | json_scalars
shapes = st.lists(dims, max_size=70) | json_values


def _nest(depth: int, kind: str, leaf):
    x = leaf
    for _ in range(depth):
        x = [x] if kind == "list" else {"k": x} if kind == "dict" else {"$f": x} if depth % 2 else {"$nd": x}
    return x


def _paths(x, prefix=()):
    yield prefix
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _paths(v, prefix + (i,))


def _replace(x, path, value):
    if not path:
        return value
    x[path[0]] = _replace(x[path[0]], path[1:], value)
    return x


@st.composite
def hostile_payloads(draw):
    name = draw(st.sampled_from(sorted(STRATEGIES)))
    data = bytes(codec.encode(draw(STRATEGIES[name])))
    hlen = struct.unpack_from("<I", data, 4)[0]
    header, tail = json.loads(data[8 : 8 + hlen]), data[8 + hlen:]
    where = draw(st.sampled_from(["body", "array", "header", "type"]))
    if where == "array" and header["arrays"]:
        spec = draw(st.sampled_from(header["arrays"]))
        field = draw(st.sampled_from(["dtype", "shape", "offset", "nbytes", "bytes", "all"]))
        if field == "all":  # a self-consistent descriptor of a huge or zero-size array
            shape = draw(st.lists(st.integers(0, 2**40), min_size=1, max_size=40))
            dt = draw(dtypes.filter(lambda d: isinstance(d, str)))
            spec.update(shape=shape, dtype=dt, nbytes=draw(st.integers(0, 2**66)))
        else:
            gen = {"dtype": dtypes, "shape": shapes, "offset": dims, "nbytes": dims}.get(field, json_values)
            spec[field] = draw(gen)
    elif where == "header":
        header[draw(st.sampled_from(["v", "arrays", "body"]))] = draw(hostile)
    elif where == "type":
        header["type"] = draw(st.sampled_from(sorted(m.REGISTRY)) | json_values)
    else:
        path = draw(st.sampled_from(list(_paths(header["body"]))))
        header["body"] = _replace(header["body"], path, draw(hostile))
    h = json.dumps(header).encode()
    return codec.MAGIC + struct.pack("<I", len(h)) + h + tail


def _decodes_or_codec_error(payload: bytes) -> None:
    try:
        out = codec.decode(payload)
    except codec.CodecError as exc:
        assert str(exc)  # a reason, always
    else:
        assert isinstance(out, m.Message)


@settings(max_examples=600, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])
@given(hostile_payloads())
def test_fuzz_structured_headers_and_bodies_raise_only_codec_error(payload):
    _decodes_or_codec_error(payload)


@settings(max_examples=300, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(STRATEGIES)).flatmap(lambda n: STRATEGIES[n]), st.data())
def test_fuzz_flipped_and_cut_bytes_raise_only_codec_error(msg, data):
    raw = bytearray(codec.encode(msg))
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.none() | st.integers(0, len(raw)))
    _decodes_or_codec_error(bytes(raw if cut is None else raw[:cut]))


@settings(max_examples=200, deadline=None, database=None)
@given(st.binary(max_size=300), hostile)
def test_fuzz_arbitrary_bytes_and_json_raise_only_codec_error(blob, value):
    _decodes_or_codec_error(blob)
    _decodes_or_codec_error(codec.MAGIC + blob)
    h = json.dumps(value).encode()
    _decodes_or_codec_error(codec.MAGIC + struct.pack("<I", len(h)) + h)


def test_the_issues_examples_are_codec_errors():
    """Payloads that ended a service's worker thread (TypeError / OverflowError / RecursionError / ValueError)."""
    bad = [
        {"type": "GoalQuery", "v": 1, "body": {"x": {"$f": [1]}}, "arrays": []},
        {"type": "Pose", "v": 1, "body": {"position": [{"$f": "1e999999"}, 0, 0]}, "arrays": []},
        {"type": "ScoreReply", "v": 1, "body": {}, "arrays": [
            {"dtype": "<f4", "shape": [2**62, 2**62, 4], "offset": 64, "nbytes": 0}]},
        {"type": "ScoreReply", "v": 1, "body": {}, "arrays": [{"dtype": "V0", "shape": [5], "offset": 0, "nbytes": 0}]},
        {"type": "ScoreReply", "v": 1, "body": {}, "arrays": [
            {"dtype": "<f4", "shape": [1e999], "offset": 0, "nbytes": 0}]},
        {"type": "Pose", "v": 1, "body": _nest(700, "list", 1), "arrays": []},
        {"type": "Pose", "v": 1, "body": {"position": _nest(700, "dict", 1)}, "arrays": []},
    ]
    for header in bad:
        with pytest.raises(codec.CodecError):
            codec.decode(_forge(header, bytes(64)))
    deep = b'{"type":"Pose","v":1,"arrays":[],"body":' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    with pytest.raises(codec.CodecError):
        codec.decode(codec.MAGIC + struct.pack("<I", len(deep)) + deep)
    digits = b'{"type":"Pose","v":1,"arrays":[],"body":{"position":[' + b"9" * 5000 + b',0,0]}}'
    with pytest.raises(codec.CodecError):
        codec.decode(codec.MAGIC + struct.pack("<I", len(digits)) + digits)
