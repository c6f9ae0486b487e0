"""CDR payloads: what we encode reads back field by field, and the input decoder refuses every
malformed payload with a MessageError (reason from REJECT_REASONS), never another exception."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from starnetd.ros2 import cdr, naming
from starnetd.wire.messages import REJECT_REASONS, Detections, MessageError

RNG = np.random.default_rng(7)
N, K, T = 3, 6, 4
IDS = [4, "bob", 11]
POSITIONS = RNG.normal(size=(N, 2))
SAMPLES = RNG.normal(size=(K, T, N, 2))
MEAN = SAMPLES.mean(axis=0).transpose(1, 0, 2)  # [N, T, 2]


def read(payload: bytes, typename: str, distro: str = "jazzy"):
    assert payload[:4] == b"\x00\x01\x00\x00"  # CDR, little-endian
    return naming.typestore(distro).deserialize_cdr(payload, typename)


@pytest.mark.parametrize("distro", ["humble", "jazzy"])
def test_markers_read_back(distro):
    weights = np.array([1.0, 5.0, 2.0, 0.0, 4.0, 3.0])
    payload = cdr.encode_markers(
        distro,
        ids=IDS,
        positions=POSITIONS,
        samples=SAMPLES,
        mean=MEAN,
        stamp_s=1_700_000_000.25,
        frame_id="odom",
        lifetime_s=0.8,
        samples_drawn=2,
        weights=weights,
    )
    markers = read(payload, cdr.MARKERS_TYPE, distro).markers
    assert len(markers) == N * (3 + 2)
    by_ns: dict = {}
    for m in markers:
        by_ns.setdefault(m.ns, {})[m.id] = m
        assert (m.header.frame_id, m.header.stamp.sec, m.header.stamp.nanosec) == (
            "odom",
            1_700_000_000,
            250_000_000,
        )
        assert (m.lifetime.sec, m.lifetime.nanosec, m.action) == (0, 800_000_000, 0)
        assert m.pose.orientation.w == 1.0
    # a namespace per layer, not per track (RViz keeps every namespace it ever saw)
    assert sorted(by_ns) == ["labels", "mean", "people", "samples"]
    assert sorted(by_ns["samples"]) == list(range(2 * N))  # slot * drawn + rank
    for i, track_id in enumerate(IDS):  # slot i: the default, 0..N-1
        body, label, mean = by_ns["people"][i], by_ns["labels"][i], by_ns["mean"][i]
        first, second = by_ns["samples"][2 * i], by_ns["samples"][2 * i + 1]
        assert body.type == cdr.CYLINDER
        assert (body.pose.position.x, body.pose.position.y) == tuple(POSITIONS[i])
        assert label.type == cdr.TEXT_VIEW_FACING and label.text == str(track_id)
        assert mean.type == cdr.LINE_STRIP and mean.scale.x > first.scale.x
        path = np.array([(p.x, p.y) for p in mean.points])
        np.testing.assert_array_equal(path, np.vstack([POSITIONS[i], MEAN[i]]))
        # the two highest weights are samples 1 (5.0) then 4 (4.0), the first drawn opaquer
        for marker, k in ((first, 1), (second, 4)):
            drawn = np.array([(p.x, p.y) for p in marker.points])
            np.testing.assert_array_equal(drawn, np.vstack([POSITIONS[i], SAMPLES[k, :, i]]))
        assert first.color.a > second.color.a
        assert body.color.r == mean.color.r  # one colour per track


@pytest.mark.parametrize("distro", ["humble", "jazzy"])
@pytest.mark.parametrize("frame_id", ["", "ab", "map", "odom"])  # every length mod 4
@pytest.mark.parametrize("ids", [IDS, [], ["a", "bb", "ccc", "dddd", "é", 12345, "x" * 64]])
def test_markers_are_the_bytes_rosbags_writes_for_them(distro, frame_id, ids):
    """The MarkerArray is written field by field, not through rosbags: every alignment and
    field must be CDR's. rosbags reads it and writes it back byte for byte (frame ids and
    labels of every length mod 4 shift what follows them)."""
    n = len(ids)
    rng = np.random.default_rng(n)
    samples = rng.normal(size=(K, T, n, 2))
    payload = cdr.encode_markers(
        distro,
        ids=ids,
        positions=rng.normal(size=(n, 2)),
        samples=samples,
        mean=samples.mean(axis=0).transpose(1, 0, 2),
        stamp_s=1_700_000_000.3,
        frame_id=frame_id,
        lifetime_s=1.0,
        samples_drawn=3,
        weights=rng.random(K),
        slots=list(range(5, 5 + n)),
    )
    store = naming.typestore(distro)
    message = store.deserialize_cdr(payload, cdr.MARKERS_TYPE)
    assert len(message.markers) == n * (3 + 3)
    assert bytes(store.serialize_cdr(message, cdr.MARKERS_TYPE)) == payload


def test_marker_slots_stay_with_their_tracks_and_are_reused_once_free():
    slots = cdr.MarkerSlots()
    assert slots.assign([7, "a", 9]) == [0, 1, 2]
    assert slots.assign(["a", 9, 7]) == [1, 2, 0]  # the same, whatever the order
    assert slots.assign([9, "new"]) == [2, 0]  # 7 and "a" left: the lowest free one first
    assert slots.assign([9, "new", "b", "c"]) == [2, 0, 1, 3]


def test_planner_reads_back():
    payload = cdr.encode_planner(
        "jazzy", ids=IDS, positions=POSITIONS, mean=MEAN, stamp_s=12.5, dt_s=0.4, frame_id="map"
    )
    message = read(payload, cdr.PLANNER_TYPE)
    assert message.joint_names == ["4", "bob", "11"]
    assert (message.header.frame_id, message.header.stamp.sec) == ("map", 12)
    assert len(message.points) == T + 1
    for j, point in enumerate(message.points):
        assert point.time_from_start.sec + point.time_from_start.nanosec * 1e-9 == pytest.approx(
            0.4 * j
        )
        xy = np.array([(t.translation.x, t.translation.y) for t in point.transforms])
        np.testing.assert_array_equal(xy, POSITIONS if j == 0 else MEAN[:, j - 1])
        assert all(t.rotation.w == 1.0 for t in point.transforms)


def test_encoders_refuse_bad_arrays_with_message_error():
    common = dict(stamp_s=1.0, frame_id="map", lifetime_s=1.0, samples_drawn=1)
    with pytest.raises(MessageError, match="samples"):
        cdr.encode_markers(
            "jazzy", ids=IDS, positions=POSITIONS, samples=SAMPLES[:, :, :2], mean=MEAN, **common
        )
    bad = SAMPLES.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(MessageError) as info:
        cdr.encode_markers("jazzy", ids=IDS, positions=POSITIONS, samples=bad, mean=MEAN, **common)
    assert info.value.reason == "non_finite"
    with pytest.raises(MessageError) as info:
        cdr.encode_planner(
            "jazzy", ids=IDS, positions=POSITIONS, mean=MEAN, stamp_s=1e12, dt_s=0.4, frame_id="map"
        )
    assert info.value.reason == "bad_value"  # int32 seconds


def test_empty_scene_encodes():
    empty = dict(ids=[], positions=np.zeros((0, 2)), mean=np.zeros((0, T, 2)))
    payload = cdr.encode_markers(
        "jazzy",
        samples=np.zeros((K, T, 0, 2)),
        stamp_s=1.0,
        frame_id="map",
        lifetime_s=1.0,
        samples_drawn=3,
        **empty,
    )
    assert read(payload, cdr.MARKERS_TYPE).markers == []


# ---- people in ----------------------------------------------------------------------------

PEOPLE = cdr.encode_people(
    "jazzy",
    ids=["7", "person_2"],
    xy=[[1.5, -2.0], [0.0, 3.25]],
    stamp_s=1_700_000_000.5,
    frame_id="map",
)


def test_people_decode_to_detections():
    d = cdr.decode_people(PEOPLE)
    assert isinstance(d, Detections)
    assert d.ids == ["7", "person_2"]
    assert d.xy.dtype == np.float64
    np.testing.assert_array_equal(d.xy, [[1.5, -2.0], [0.0, 3.25]])
    assert d.stamp_s == 1_700_000_000.5 and d.frame == "map"
    assert d.tracks() == [("7", 1.5, -2.0), ("person_2", 0.0, 3.25)]


def test_big_endian_cdr_is_read_too():
    store = naming.typestore("jazzy")
    message = store.deserialize_cdr(PEOPLE, cdr.PEOPLE_TYPE)
    big = bytes(store.serialize_cdr(message, cdr.PEOPLE_TYPE, little_endian=False))
    assert big[:2] == b"\x00\x00"
    assert cdr.decode_people(big).ids == ["7", "person_2"]


def _people(overrides: dict) -> bytes:
    """PEOPLE with fields of its transforms replaced: {(index, "dotted.path"): value}."""
    store = naming.typestore("jazzy")
    message = store.deserialize_cdr(PEOPLE, cdr.PEOPLE_TYPE)
    for (i, path), value in overrides.items():
        obj = message.transforms[i]
        *parents, last = path.split(".")
        for name in parents:
            obj = getattr(obj, name)
        setattr(obj, last, value)
    return bytes(store.serialize_cdr(message, cdr.PEOPLE_TYPE))


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "unknown_schema"),
        (b"\x00\x01\x00", "unknown_schema"),
        (b"\x89PNG\r\n\x1a\n" + bytes(80), "unknown_schema"),
        (b"\x00\x01\x00\x00" + struct.pack("<I", 0), "missing_field"),
        (b"\x00\x01\x00\x00" + struct.pack("<I", 0xFFFFFFFF), "too_many_tracks"),
        (b"\x00\x01\x00\x00" + struct.pack("<I", 500) + bytes(100), "bad_length"),
        (PEOPLE[:-9], "bad_length"),
        (_people({(1, "header.frame_id"): "odom"}), "bad_value"),
        # copied into every marker's header: 100 kB of it made 8 MB of markers from 10 tracks
        (
            _people({(0, "header.frame_id"): "m" * 257, (1, "header.frame_id"): "m" * 257}),
            "bad_value",
        ),
        (_people({(1, "header.stamp.nanosec"): 1}), "bad_value"),
        (
            _people(
                {
                    (0, "header.stamp.nanosec"): 2_000_000_000,
                    (1, "header.stamp.nanosec"): 2_000_000_000,
                }
            ),
            "bad_value",
        ),
        (_people({(1, "transform.translation.x"): float("nan")}), "non_finite"),
        (_people({(0, "child_frame_id"): ""}), "wrong_type"),
        (_people({(0, "child_frame_id"): "x" * 65}), "wrong_type"),
        (PEOPLE.replace(b"person_2", b"person\xff2"), "wrong_type"),
    ],
)
def test_malformed_people_are_refused_with_a_reason(payload, reason):
    with pytest.raises(MessageError) as info:
        cdr.decode_people(payload)
    assert info.value.reason == reason
    assert reason in REJECT_REASONS


def test_limits():
    with pytest.raises(MessageError) as info:
        cdr.decode_people(PEOPLE, max_bytes=len(PEOPLE) - 1)
    assert info.value.reason == "too_large"
    with pytest.raises(MessageError) as info:
        cdr.decode_people(PEOPLE, max_tracks=1)
    assert info.value.reason == "too_many_tracks"
    with pytest.raises(TypeError):
        cdr.decode_people("not bytes")  # a caller's bug, as in starnetd.wire


def _only_message_errors(payload: bytes) -> None:
    try:
        cdr.decode_people(payload)
    except MessageError as exc:
        assert exc.reason in REJECT_REASONS


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_random_bytes_never_escape_as_another_exception(payload):
    _only_message_errors(payload)
    _only_message_errors(b"\x00\x01\x00\x00" + payload)


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_corrupted_people_never_escape_as_another_exception(data):
    payload = bytearray(PEOPLE)
    for _ in range(data.draw(st.integers(1, 8))):
        at = data.draw(st.integers(0, len(payload) - 1))
        payload[at] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(payload)))
    _only_message_errors(bytes(payload))
    _only_message_errors(bytes(payload[:cut]))
