"""The wire format: round trips, one crafted payload per reject reason, and the JSON Schemas."""

import functools
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from starnetd.wire import messages
from starnetd.wire.messages import (
    DETECTIONS_SCHEMA,
    PREDICTIONS_SCHEMA,
    REJECT_REASONS,
    TIERS,
    VERSION,
    MessageError,
    decode_detections,
    decode_predictions,
    encode_detections,
    encode_predictions,
    encode_tiers,
    summarize,
)

SCHEMAS = Path(__file__).resolve().parents[2] / "schemas"
FLOAT_FIELDS = {"xy": "<f4", "position": "<f4", "mean": "<f4", "cov": "<f4"}
FLOAT_FIELDS.update(trajectories="<f4", weights="<f4", trajectories_f16="<f2")
FAST = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _pack(**fields) -> bytes:
    return msgpack.packb(fields, use_bin_type=True)


def _det(**override) -> bytes:
    """A valid two-track detection map with some fields replaced (None deletes)."""
    m = {
        "schema": DETECTIONS_SCHEMA,
        "version": 1,
        "stamp_s": 12.5,
        "ids": [1, "b"],
        "xy": [0.0, 1.0, 2.0, 3.0],
    }
    m.update(override)
    return _pack(**{k: v for k, v in m.items() if v is not None})


def _prediction_inputs(N=3, K=4, T=5, seed=0):
    rng = np.random.default_rng(seed)
    return dict(
        scene="site-a/cam3",
        tick=31,
        stamp_s=31 * 0.4,
        dt_s=0.4,
        model_id="starnet-test",
        ids=[*range(100, 100 + N - 1), "s"] if N else [],
        history_len=rng.integers(2, 9, size=N),
        positions=rng.normal(size=(N, 2)),
        samples=rng.normal(size=(K, T, N, 2)).astype(np.float32),
    )


def _as_json(payload: bytes) -> dict:
    """The raw map with every bin float field turned into a list of numbers."""
    m = msgpack.unpackb(payload, raw=False)
    for name, dtype in FLOAT_FIELDS.items():
        if isinstance(m.get(name), bytes):
            m[name] = np.frombuffer(m[name], dtype=dtype).astype(float).tolist()
    return m


@functools.cache
def _validator(name: str) -> jsonschema.Draft202012Validator:
    schema = json.loads((SCHEMAS / name).read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


# ---- detections round trips ---------------------------------------------------------------


@pytest.mark.parametrize("binary", [True, False])
def test_detections_round_trip(binary):
    xy = np.array([[1.25, -2.5], [0.1, 3.0], [1e3, -7.7]])
    payload = encode_detections(
        4.8, [7, "ped-2", np.int64(9)], xy, frame="map", seq=12, source="cam3", binary=binary
    )
    det = decode_detections(payload)
    assert det.stamp_s == 4.8 and det.ids == [7, "ped-2", 9]
    assert (det.frame, det.seq, det.source) == ("map", 12, "cam3")
    expected = xy.astype(np.float32).astype(np.float64) if binary else xy
    np.testing.assert_array_equal(det.xy, expected)
    assert det.xy.dtype == np.float64 and det.xy.shape == (3, 2)
    tracks = det.tracks()
    assert tracks[1] == ("ped-2", float(expected[1, 0]), float(expected[1, 1]))
    assert all(type(v) is float for _, x, y in tracks for v in (x, y))
    assert isinstance(msgpack.unpackb(payload)["xy"], bytes if binary else list)


def test_empty_frame_and_unknown_keys_ignored():
    m = {**msgpack.unpackb(_det(ids=[], xy=b"")), "future_field": {"a": [1]}, 7: None}
    det = decode_detections(msgpack.packb(m, use_bin_type=True))
    assert det.ids == [] and det.xy.shape == (0, 2) and det.tracks() == []
    assert decode_detections(encode_detections(1, [], np.zeros((0, 2)))).ids == []


track_ids = st.one_of(st.integers(-(1 << 63), (1 << 63) - 1), st.text(min_size=1, max_size=16))


@FAST
@given(st.data(), st.booleans())
def test_random_detections_round_trip_exactly(data, binary):
    ids = data.draw(st.lists(track_ids, max_size=30))
    width = 32 if binary else 64
    coord = st.floats(allow_nan=False, allow_infinity=False, width=width)
    xy = np.array(
        data.draw(st.lists(st.tuples(coord, coord), min_size=len(ids), max_size=len(ids))),
        dtype=np.float64,
    ).reshape(-1, 2)
    stamp = data.draw(
        st.one_of(
            st.floats(allow_nan=False, allow_infinity=False), st.integers(-(1 << 53), 1 << 53)
        )
    )
    det = decode_detections(encode_detections(stamp, ids, xy, binary=binary))
    assert det.ids == ids and det.stamp_s == float(stamp)
    np.testing.assert_array_equal(det.xy, xy)  # width 32: exactly representable in float32


@FAST
@given(st.binary(max_size=200))
def test_garbage_bytes_raise_only_message_error(payload):
    try:
        decode_detections(payload)
    except MessageError as exc:
        assert exc.reason in REJECT_REASONS


wire_ints = st.integers(-(1 << 63), (1 << 64) - 1)  # what msgpack can carry
leaves = st.one_of(
    st.none(), st.booleans(), wire_ints, st.floats(), st.text(max_size=8), st.binary(max_size=24)
)
values = st.recursive(
    leaves,
    lambda inner: st.one_of(
        st.lists(inner, max_size=6),
        st.dictionaries(st.one_of(st.text(max_size=6), wire_ints), inner, max_size=4),
    ),
    max_leaves=20,
)
field_names = st.sampled_from(
    [
        "schema",
        "version",
        "stamp_s",
        "ids",
        "xy",
        "frame",
        "seq",
        "source",
        "scene",
        "tick",
        "dt_s",
        "pred_len",
        "samples",
        "model",
        "history_len",
        "position",
        "mean",
        "cov",
        "trajectories",
        "summary",
    ]
)


@FAST
@given(
    st.one_of(values, st.dictionaries(field_names, values, max_size=8)),
    st.booleans(),
    st.sampled_from([decode_detections, decode_predictions]),
)
def test_random_msgpack_objects_raise_only_message_error(obj, with_header, decode):
    if with_header and isinstance(obj, dict):  # get past the schema check to the fields
        obj = {
            **obj,
            "version": 1,
            "schema": DETECTIONS_SCHEMA if decode is decode_detections else PREDICTIONS_SCHEMA,
        }
    try:
        decode(msgpack.packb(obj, use_bin_type=True))
    except MessageError as exc:
        assert exc.reason in REJECT_REASONS


# ---- every reject reason ------------------------------------------------------------------

REJECTS = [
    ("too_large", _det(), {"max_bytes": 10}, "payload"),
    ("not_msgpack", b"\xc1", {}, "payload"),
    ("not_msgpack", _det()[:-3], {}, "payload"),
    ("not_a_map", msgpack.packb([1, 2, 3]), {}, "payload"),
    ("unknown_schema", _det(schema=None), {}, "schema"),
    ("unknown_schema", _det(schema=PREDICTIONS_SCHEMA), {}, "schema"),
    ("unknown_version", _det(version=2), {}, "version"),
    ("missing_field", _det(version=None), {}, "version"),
    ("missing_field", _det(stamp_s=None), {}, "stamp_s"),
    ("missing_field", _det(ids=None), {}, "ids"),
    ("missing_field", _det(xy=None), {}, "xy"),
    ("wrong_type", _det(version="1"), {}, "version"),
    ("wrong_type", _det(stamp_s="12.5"), {}, "stamp_s"),
    ("wrong_type", _det(stamp_s=True), {}, "stamp_s"),
    ("wrong_type", _det(ids="ab"), {}, "ids"),
    ("wrong_type", _det(ids=[1, True]), {}, "ids[1]"),
    ("wrong_type", _det(ids=[1, ""]), {}, "ids[1]"),
    ("wrong_type", _det(ids=["é" * 33, 2]), {}, "ids[0]"),
    ("wrong_type", _det(ids=[1 << 63, 2]), {}, "ids[0]"),
    ("wrong_type", _det(xy="0 1 2 3"), {}, "xy"),
    ("wrong_type", _det(xy=[0.0, 1.0, None, 3.0]), {}, "xy[2]"),
    ("wrong_type", _det(frame=3), {}, "frame"),
    ("wrong_type", _det(seq=1.5), {}, "seq"),
    ("wrong_type", _det(source=b"cam"), {}, "source"),
    ("bad_value", _det(frame="m" * 257), {}, "frame"),
    ("bad_value", _det(source="é" * 129), {}, "source"),
    ("bad_length", _det(xy=[0.0, 1.0, 2.0]), {}, "xy"),
    ("bad_length", _det(xy=np.zeros(3, "<f4").tobytes()), {}, "xy"),
    ("non_finite", _det(stamp_s=math.nan), {}, "stamp_s"),
    ("non_finite", _det(xy=[0.0, 1.0, math.inf, 3.0]), {}, "xy[2]"),
    ("non_finite", _det(xy=np.array([0, 1, 2, np.nan], "<f4").tobytes()), {}, "xy[3]"),
    ("too_many_tracks", _det(), {"max_tracks": 1}, "ids"),
]


@pytest.mark.parametrize("reason, payload, limits, field", REJECTS)
def test_each_reject_reason_names_the_field(reason, payload, limits, field):
    with pytest.raises(MessageError) as info:
        decode_detections(payload, **limits)
    assert info.value.reason == reason
    assert field in str(info.value)


def test_a_payload_that_is_not_msgpack_is_described_by_its_size_and_first_bytes():
    with pytest.raises(MessageError) as info:  # msgpack's FormatError has no message
        decode_detections(b"\xc1\xff garbage")
    assert "10 bytes" in str(info.value) and "starts c1 ff 20" in str(info.value)


def test_reject_reasons_are_all_produced():
    produced = {r[0] for r in REJECTS} | {"bad_value"}  # bad_value: predictions, below
    assert produced == set(REJECT_REASONS)


def test_messages_name_versions_and_truncate_values():
    with pytest.raises(MessageError, match=r"reads version\(s\) 1") as info:
        decode_detections(_det(version=7))
    assert "7" in str(info.value)
    with pytest.raises(MessageError) as info:
        decode_detections(_det(frame=list(range(1000))))
    assert "..." in str(info.value) and len(str(info.value)) < 200


@pytest.mark.parametrize(
    "override, reason, field",
    [
        ({"dt_s": 0.0}, "bad_value", "dt_s"),
        ({"pred_len": 0}, "bad_value", "pred_len"),
        ({"summary": 1}, "wrong_type", "summary"),
        ({"summary": False}, "missing_field", "trajectories"),
        ({"history_len": [2]}, "bad_length", "history_len"),
        ({"mean": b"\0" * 8}, "bad_length", "mean"),
        ({"scene": 3}, "wrong_type", "scene"),
        ({"version": 0}, "unknown_version", "version"),
    ],
)
def test_prediction_rejects(override, reason, field):
    m = msgpack.unpackb(encode_predictions(**_prediction_inputs(), tier="summary"), raw=False)
    m.update(override)
    with pytest.raises(MessageError) as info:
        decode_predictions(msgpack.packb(m, use_bin_type=True))
    assert info.value.reason == reason and field in str(info.value)


NO_TRACKS = {"ids": [], "history_len": [], "position": b"", "mean": b"", "cov": b""}


@pytest.mark.parametrize(
    "override, field",
    [
        # no tracks: every array is empty whatever K and T say; the shapes must still exist
        ({**NO_TRACKS, "pred_len": 1 << 40}, "pred_len"),
        ({**NO_TRACKS, "samples": messages.MAX_SAMPLES + 1}, "samples"),
        ({"tick": (1 << 64) - 1}, "tick"),  # msgpack's uint64: past int64 and float's ints
        ({"tick": -(1 << 53) - 1}, "tick"),
        ({"history_len": [(1 << 64) - 1, 2, 2]}, "history_len[0]"),
        ({"history_len": [2, 0, 2]}, "history_len[1]"),  # the schema's minimum: 1
        ({"weights": [0.25] * 4 + [0.5] * 4 + [0.25] * 4}, "row 1 sums to 2"),
        ({"weights": [0.0] * 12}, "row 0 sums to 0"),
    ],
)
def test_a_prediction_with_sizes_or_counts_no_array_can_have_is_a_bad_value(override, field):
    """Each of these got past the decoder once and raised OverflowError or ValueError from
    numpy (reshape, np.array) or from step_stamps() later, killing the thread of the
    dashboard or a client that read it."""
    m = msgpack.unpackb(encode_predictions(**_prediction_inputs(), tier="summary"), raw=False)
    with pytest.raises(MessageError) as info:
        decode_predictions(msgpack.packb({**m, **override}, use_bin_type=True))
    assert info.value.reason == "bad_value" and field in str(info.value)
    most = {"tick": 1 << 53, "pred_len": messages.MAX_PRED_LEN, "samples": messages.MAX_SAMPLES}
    ok = {**m, **NO_TRACKS, **most}
    decoded = decode_predictions(msgpack.packb(ok, use_bin_type=True))
    assert decoded.step_stamps().shape == (messages.MAX_PRED_LEN,)


@pytest.mark.parametrize("decode", [decode_detections, decode_predictions])
def test_a_payload_of_a_million_empty_arrays_is_refused_before_they_are_built(decode):
    """msgpack builds every object before a check sees one: 1 MiB of empty arrays (or maps)
    took 0.3 s and 70 MB to build for the daemon's worker to refuse it; at 100 frames a second
    one scene asked for 30 s of CPU a second."""
    for empty in ([], {}):
        m = msgpack.unpackb(_det(), raw=False) if decode is decode_detections else {}
        payload = msgpack.packb({**m, "ids": [empty] * 1_000_000}, use_bin_type=True)
        assert len(payload) < 1 << 20
        with pytest.raises(MessageError) as info:
            decode(payload)
        assert info.value.reason == "wrong_type", info.value
        most = messages.MAX_CONTAINERS + messages.CONTAINERS_PER_TRACK * 10_000  # max_tracks
        assert f"more than {most} arrays and maps" in str(info.value)
    # a message with a few nested fields it does not know is a message
    extra = {"future": [[1, 2], {"a": [3]}], "more": [[]] * 10}
    assert decode_detections(_pack(**msgpack.unpackb(_det(), raw=False), **extra)).ids == [1, "b"]


def test_fields_a_v1_decoder_does_not_know_may_carry_a_few_arrays_a_track():
    """Forward compatibility: a producer's per-track boxes and attributes (two containers a
    track) at max_tracks tracks are ignored, not refused as too many arrays."""
    n = 1000
    ids, xy = list(range(n)), np.zeros(2 * n).tolist()
    boxes, attributes = [[0, 0, 1, 2]] * n, [{"class": "person"}] * n
    payload = _det(ids=ids, xy=xy, boxes=boxes, attributes=attributes)
    assert len(decode_detections(payload, max_tracks=n).ids) == n


def test_encoders_refuse_bad_arguments():
    with pytest.raises(MessageError, match="xy") as info:
        encode_detections(1.0, [1, 2], np.zeros((3, 2)))
    assert info.value.reason == "bad_length"
    with pytest.raises(MessageError, match="ids") as info:
        encode_detections(1.0, [1.5], [[0.0, 0.0]])
    assert info.value.reason == "wrong_type"
    with pytest.raises(MessageError, match="stamp_s"):
        encode_detections("now", [1], [[0.0, 0.0]])
    with pytest.raises(MessageError, match="samples"):
        encode_predictions(**{**_prediction_inputs(), "samples": np.zeros((4, 5, 2, 2))})
    with pytest.raises(MessageError) as info:
        encode_predictions(**_prediction_inputs(), track=999)
    assert info.value.reason == "unknown_track" and "999" in str(info.value)


@pytest.mark.parametrize(
    "stamp_s, xy, binary, field",
    [
        (1.0, [[1e39, 0.0]], True, "xy[0]"),  # overflows float32 on the way out
        (math.inf, [[0.0, 0.0]], False, "stamp_s"),
        (1.0, [[0.0, math.nan]], False, "xy[1]"),
    ],
)
def test_encoder_passes_values_through_for_the_decoder_to_refuse(stamp_s, xy, binary, field):
    payload = encode_detections(stamp_s, [1], xy, binary=binary)
    with pytest.raises(MessageError) as info:
        decode_detections(payload)
    assert info.value.reason == "non_finite" and field in str(info.value)


# ---- predictions --------------------------------------------------------------------------


def test_summary_equals_numpy_mean_and_cov():
    inputs = _prediction_inputs(N=3, K=20, T=6)
    samples = inputs["samples"].astype(np.float64)
    mean, cov = summarize(samples)
    assert mean.shape == (3, 6, 2) and cov.shape == (3, 6, 3)
    decoded = decode_predictions(encode_predictions(**inputs, tier="summary"))
    assert decoded.summary and decoded.samples is None
    for n in range(3):
        for t in range(6):
            ref = np.cov(samples[:, t, n, :].T, bias=True)  # [2, 2], divided by K
            np.testing.assert_allclose(mean[n, t], samples[:, t, n].mean(axis=0), atol=1e-12)
            np.testing.assert_allclose(cov[n, t], [ref[0, 0], ref[0, 1], ref[1, 1]], atol=1e-12)
            # the encoder summarises the float32 samples in float32: a few float32 ulps
            np.testing.assert_allclose(decoded.cov[n, t], cov[n, t], rtol=1e-6, atol=5e-7)
            np.testing.assert_allclose(decoded.mean[n, t], mean[n, t], rtol=1e-6, atol=5e-7)


def test_large_messages_round_trip():
    rng = np.random.default_rng(1)
    ids = list(range(500))
    xy = rng.uniform(-50, 50, size=(500, 2))
    det = decode_detections(encode_detections(3.2, ids, xy))
    assert det.ids == ids
    np.testing.assert_array_equal(det.xy, xy.astype(np.float32))

    inputs = _prediction_inputs(N=100, K=20, T=12)
    d = decode_predictions(encode_predictions(**inputs))
    assert (d.scene, d.tick, d.pred_len, d.num_samples) == ("site-a/cam3", 31, 12, 20)
    assert d.ids == inputs["ids"] and d.model == "starnet-test" and not d.summary
    np.testing.assert_array_equal(d.history_len, inputs["history_len"])
    np.testing.assert_array_equal(d.positions, inputs["positions"].astype(np.float32))
    assert d.samples.shape == (100, 20, 12, 2)
    np.testing.assert_array_equal(d.samples, inputs["samples"].transpose(2, 0, 1, 3))
    np.testing.assert_array_equal(d.samples[7], inputs["samples"][:, :, 7])
    mean, cov = summarize(inputs["samples"])
    np.testing.assert_allclose(d.mean, mean, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(d.cov, cov, rtol=1e-5, atol=1e-6)


def test_track_selection_keeps_one_track():
    inputs = _prediction_inputs(N=5, K=3, T=4)
    d = decode_predictions(encode_predictions(**inputs, track="s"))
    assert d.ids == ["s"] and d.samples.shape == (1, 3, 4, 2)
    np.testing.assert_array_equal(d.samples[0], inputs["samples"][:, :, 4])
    np.testing.assert_array_equal(d.history_len, inputs["history_len"][4:])


# ---- schemas and examples -----------------------------------------------------------------


def test_examples_validate_and_decode():
    det_json = json.loads((SCHEMAS / "examples/detections.v1.json").read_text())
    _validator("detections.v1.schema.json").validate(det_json)
    det = decode_detections(msgpack.packb(det_json))
    assert det.ids == det_json["ids"] and det.xy.shape == (len(det_json["ids"]), 2)

    pred_json = json.loads((SCHEMAS / "examples/predictions.v1.summary.json").read_text())
    _validator("predictions.v1.schema.json").validate(pred_json)
    d = decode_predictions(msgpack.packb(pred_json))
    N, T = len(pred_json["ids"]), pred_json["pred_len"]
    assert d.summary and d.mean.shape == (N, T, 2) and d.cov.shape == (N, T, 3)
    assert (d.cov[..., 0] >= 0).all() and (d.cov[..., 2] >= 0).all()


@pytest.mark.parametrize("tier", TIERS)
def test_encoded_messages_validate_and_list_form_decodes(tier):
    det_payload = encode_detections(1.5, [3, "x"], [[1.0, 2.0], [3.0, 4.0]], seq=4)
    _validator("detections.v1.schema.json").validate(_as_json(det_payload))

    payload = encode_predictions(**_prediction_inputs(), tier=tier)
    as_json = _as_json(payload)
    _validator("predictions.v1.schema.json").validate(as_json)
    # The number-array form of every float field decodes to the same arrays as the bin form.
    from_lists = decode_predictions(msgpack.packb(as_json))
    from_bin = decode_predictions(payload)
    for name in ("positions", "mean", "cov", "samples"):
        if getattr(from_bin, name) is None:
            assert getattr(from_lists, name) is None
        else:
            np.testing.assert_array_equal(getattr(from_lists, name), getattr(from_bin, name))


def test_schema_requires_trajectories_unless_summary():
    as_json = _as_json(encode_predictions(**_prediction_inputs(), tier="full"))
    del as_json["trajectories"]
    with pytest.raises(jsonschema.ValidationError):
        _validator("predictions.v1.schema.json").validate(as_json)
    as_json["summary"] = True
    _validator("predictions.v1.schema.json").validate(as_json)


def test_version_constant_matches_schemas():
    for name in ("detections.v1.schema.json", "predictions.v1.schema.json"):
        assert json.loads((SCHEMAS / name).read_text())["properties"]["version"]["const"] == VERSION


def test_messages_does_not_import_torch():
    code = "import sys, starnetd.wire.messages; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_tiers_together_are_the_single_encodings():
    kw = _prediction_inputs(N=4, K=6, T=3, seed=5)
    together = encode_tiers(TIERS, **kw)
    assert together == {tier: encode_predictions(**kw, tier=tier) for tier in TIERS}
    assert len(together["summary"]) < len(together["compact"]) < len(together["full"])


@pytest.mark.parametrize("N", [0, 1, 7])
def test_samples_that_are_a_view_of_track_major_rows_encode_alike_without_a_copy(N):
    """The engine's samples (native kernels) are a [K, T, N, 2] view of an [N, K, T, 2] array,
    the tiers' layout: each tier's bytes are those of the same samples in [K, T, N, 2] order,
    and the full tier sends that array as it is."""
    kw = _prediction_inputs(N=N, K=6, T=3, seed=7)
    by_track = np.ascontiguousarray(kw["samples"].transpose(2, 0, 1, 3))  # [N, K, T, 2]
    view = by_track.transpose(1, 2, 0, 3)
    assert np.array_equal(view, kw["samples"])
    assert encode_tiers(TIERS, **{**kw, "samples": view}) == encode_tiers(TIERS, **kw)
    assert np.shares_memory(messages._track_major(view), by_track) == (N > 0)
    # samples in [K, T, N, 2] order are copied (but where one track's are already together)
    plain = messages._track_major(kw["samples"])
    assert np.shares_memory(plain, kw["samples"]) == (N == 1)


def test_compact_tier_keeps_centimetres_and_a_v1_reader_takes_it_for_a_summary():
    kw = _prediction_inputs(N=30, K=20, T=12, seed=2)
    # a scene 500 m from its origin, samples up to ~20 m from the last position
    kw["positions"] = kw["positions"] + 500.0
    kw["samples"] = kw["positions"].T[None, None].transpose(0, 1, 3, 2) + kw["samples"] * 5
    payload = encode_predictions(**kw, tier="compact")
    d = decode_predictions(payload)
    assert d.tier == "compact" and not d.summary and d.samples.shape == (30, 20, 12, 2)
    offsets = kw["samples"].transpose(2, 0, 1, 3) - kw["positions"][:, None, None, :]
    assert np.abs(offsets).max() > 8  # the test covers float16's 1/128 m spacing above 8 m
    error = np.abs(d.samples - kw["samples"].transpose(2, 0, 1, 3)).max()
    assert error < 0.01, error  # float16 offsets: cm resolution below 16 m from the position
    full = decode_predictions(encode_predictions(**kw, tier="full"))
    np.testing.assert_array_equal(d.mean, full.mean)  # the summary is computed before f16
    # What a v1 reader that knows nothing of the compact tier sees: a valid summary.
    m = msgpack.unpackb(payload, raw=False)
    assert m["summary"] is True and "trajectories" not in m
    _validator("predictions.v1.schema.json").validate(_as_json(payload))


def test_a_tick_whose_offsets_overflow_float16_goes_on_the_compact_key_as_the_full_tier():
    """One teleporting track (offsets past 65504 m) must not cost the others their samples."""
    kw = _prediction_inputs(N=4, K=5, T=3, seed=3)
    kw["samples"][:, :, 1] += 2e5  # track 1: 200 km from its last position
    d = decode_predictions(encode_predictions(**kw, tier="compact"))
    full = decode_predictions(encode_predictions(**kw, tier="full"))
    assert d.tier == "full" and not d.summary
    np.testing.assert_array_equal(d.samples, full.samples)
    kw["samples"][:, :, 1] -= 2e5  # in range again: float16 offsets
    assert decode_predictions(encode_predictions(**kw, tier="compact")).tier == "compact"


def test_weights_travel_and_weight_the_summary():
    kw = _prediction_inputs(N=3, K=4, T=2, seed=1)
    rng = np.random.default_rng(0)
    weights = rng.random((3, 4))
    weights /= weights.sum(axis=1, keepdims=True)
    d = decode_predictions(encode_predictions(**kw, weights=weights))
    np.testing.assert_allclose(d.weights, weights, rtol=1e-6)
    s = kw["samples"].astype(np.float64)  # [K, T, N, 2]
    for n in range(3):
        mean = np.einsum("k,ktd->td", weights[n], s[:, :, n])
        np.testing.assert_allclose(d.mean[n], mean, rtol=1e-5, atol=1e-6)
        dx = s[:, :, n] - mean  # [K, T, 2]
        xy = np.einsum("k,kt,kt->t", weights[n], dx[..., 0], dx[..., 1])
        np.testing.assert_allclose(d.cov[n, :, 1], xy, rtol=1e-4, atol=1e-6)
    assert decode_predictions(encode_predictions(**kw)).weights is None
    m = msgpack.unpackb(encode_predictions(**kw, weights=weights), raw=False)
    m["weights"] = np.full((3, 4), -0.25, "<f4").tobytes()
    with pytest.raises(MessageError) as info:
        decode_predictions(msgpack.packb(m, use_bin_type=True))
    assert info.value.reason == "bad_value" and info.value.field == "weights"


@pytest.mark.parametrize("weighted", [False, True])
def test_float32_summary_keeps_its_digits_far_from_the_origin(weighted):
    """The engine's float32 samples are summarised in float32; 200 m from the origin (a float32
    ulp there is 1.5e-5 m) the mean and covariance stay within a float32 rounding of the float64
    summary, where sums of positions there lose about 4e-5 m."""
    rng = np.random.default_rng(5)
    centre = np.array([200.0, -150.0])
    samples = (rng.normal(size=(20, 12, 50, 2)) + centre).astype(np.float32)
    weights = rng.random((50, 20)) if weighted else None
    mean, cov = summarize(samples, weights)
    assert mean.dtype == cov.dtype == np.float32
    mean64, cov64 = summarize(samples.astype(np.float64), weights)
    assert np.abs(mean - mean64).max() < 1.6e-5
    assert np.abs(cov - cov64).max() < 2e-6


def test_a_given_summary_is_the_one_sent_and_a_track_query_keeps_its_row():
    """The engine hands its own summary (computed with the tick): encode sends that, not its
    own, for the selected track alone on a query; one of the wrong shape is refused."""
    kw = _prediction_inputs(N=3, K=4, T=5, seed=2)
    rng = np.random.default_rng(3)
    mean, cov = rng.normal(size=(3, 5, 2)), rng.random((3, 5, 3))
    d = decode_predictions(encode_predictions(**kw, summary=(mean, cov), tier="summary"))
    np.testing.assert_array_equal(d.mean, mean.astype(np.float32))
    np.testing.assert_array_equal(d.cov, cov.astype(np.float32))
    d = decode_predictions(encode_predictions(**kw, summary=(mean, cov), track="s"))
    assert d.ids == ["s"]
    np.testing.assert_array_equal(d.mean, mean[2:].astype(np.float32))
    np.testing.assert_array_equal(d.cov, cov[2:].astype(np.float32))
    for bad, reason in [
        ((mean[:2], cov), "bad_length"),
        ((mean, cov[..., :2]), "bad_length"),
        (mean, "wrong_type"),
    ]:
        with pytest.raises(MessageError) as info:
            encode_predictions(**kw, summary=bad)
        assert (info.value.reason, info.value.field) == (reason, "summary")


def test_instance_is_optional_and_step_stamps_follow_the_ticks():
    kw = _prediction_inputs(N=2, K=3, T=4, seed=3)
    d = decode_predictions(encode_predictions(**kw, instance="node-a"))
    assert d.instance == "node-a" and decode_predictions(encode_predictions(**kw)).instance is None
    np.testing.assert_allclose(d.step_stamps(), (d.tick + 1 + np.arange(4)) * d.dt_s)
    assert d.index_of(d.ids[1]) == 1


@pytest.mark.parametrize(
    "ids, bad",
    [
        ([-(1 << 63), (1 << 63) - 1, 7], None),  # int64's ends: the all-int fast path
        ([5, 1 << 63], "ids[1]"),
        ([5, -(1 << 63) - 1], "ids[1]"),
        ([5, True], "ids[1]"),  # a bool is an int to isinstance, not a track id
        ([5, ""], "ids[1]"),
    ],
)
def test_track_ids_are_int64_or_short_strings_in_both_directions(ids, bad):
    """The decoder and the encoder check ids alike, where every id is an int (one check of
    types and range) and where one is not (each id in turn)."""
    inputs = _prediction_inputs(N=len(ids)) | {"ids": ids}
    calls = [lambda: encode_predictions(**inputs)]
    if min(i for i in ids if type(i) is int) >= -(1 << 63):  # msgpack carries no less
        payload = _det(ids=ids, xy=[0.0] * (2 * len(ids)))
        calls.append(lambda: decode_detections(payload))
    if bad is None:
        assert decode_detections(payload).ids == ids
        assert decode_predictions(encode_predictions(**inputs)).ids == ids
        return
    for call in calls:
        with pytest.raises(MessageError, match=re.escape(bad)) as err:
            call()
        assert err.value.reason == "wrong_type"


# ---- integers: msgpack ints, or floats of a whole value as the schemas' integer ------------


def _det_map() -> dict:
    return msgpack.unpackb(_det(), raw=False)


def _prediction_map(N=3) -> dict:
    payload = encode_predictions(**_prediction_inputs(N=N), tier="summary")
    return msgpack.unpackb(payload, raw=False)


DET = (decode_detections, "detections.v1.schema.json")
PRED = (decode_predictions, "predictions.v1.schema.json")
# Each integer field of either message, and how to put a value there; a message of no tracks
# for K and T, whose arrays are empty whatever they say (others would not match the arrays)
INTEGER_PLACES = {
    "version": (*DET, lambda v: _det_map() | {"version": v}),
    "seq": (*DET, lambda v: _det_map() | {"seq": v}),
    "ids[0]": (*DET, lambda v: _det_map() | {"ids": [v, "b"]}),
    "ids[1] among ints": (*DET, lambda v: _det_map() | {"ids": [5, v]}),
    "predictions version": (*PRED, lambda v: _prediction_map() | {"version": v}),
    "predictions ids[2]": (*PRED, lambda v: _prediction_map() | {"ids": [100, 101, v]}),
    "tick": (*PRED, lambda v: _prediction_map() | {"tick": v}),
    "history_len[1]": (*PRED, lambda v: _prediction_map() | {"history_len": [2, v, 8]}),
    "pred_len": (*PRED, lambda v: _prediction_map(N=0) | {"pred_len": v}),
    "samples": (*PRED, lambda v: _prediction_map(N=0) | {"samples": v}),
}
# what an integer field may hold on the wire: ints msgpack carries, whole floats (some past an
# int range once rounded), any float (fractions, NaN, inf, 1e300) and booleans
integer_values = st.one_of(
    wire_ints,
    wire_ints.map(float),
    st.integers(-(1 << 53), 1 << 53).map(float),
    st.floats(),
    st.booleans(),
    st.sampled_from([1.0, -0.0, 2.0**53, -(2.0**53), 2.0**63, -(2.0**63), 2.0**64, 4096.0]),
)


@FAST
@given(st.sampled_from(sorted(INTEGER_PLACES)), integer_values, st.booleans())
def test_an_integer_field_decodes_exactly_when_the_schema_takes_its_value(place, value, f32):
    """The schemas are the contract: whatever an integer field holds (an int, a float whole or
    not, float32 or float64, NaN, a bool), the decoder takes the message if and only if the
    JSON Schema does (JSON Schema's integer takes 1.0)."""
    decode, schema, message = INTEGER_PLACES[place]
    if f32 and type(value) is float:  # what a float32 writer has of it: inf past its range
        with np.errstate(over="ignore"):
            value = float(np.float32(value))
    payload = msgpack.packb(message(value), use_bin_type=True, use_single_float=f32)
    valid = _validator(schema).is_valid(_as_json(payload))
    try:
        decode(payload)
    except MessageError as exc:
        assert not valid, f"schema-valid {place} = {value!r} refused: {exc}"
        assert exc.reason in ("wrong_type", "bad_value", "unknown_version"), exc
    else:
        assert valid, f"{place} = {value!r} decoded, but the schema refuses it"


exact_float_ints = st.integers(-(1 << 53), 1 << 53)  # every one is exactly a float64


@FAST
@given(st.data())
def test_messages_valid_by_the_schemas_with_floats_for_integers_decode_as_ints(data):
    """A producer whose msgpack writes whole numbers as floats, as the schemas allow: each
    integer (version, ids, seq; tick, pred_len, samples, history_len) drawn as int or float,
    the message is schema-valid and decodes to what the all-int message does, as ints."""
    as_float = st.booleans()

    def maybe_float(v: int):
        return float(v) if data.draw(as_float) else v

    ids = data.draw(st.lists(st.one_of(exact_float_ints, st.text(min_size=1, max_size=8))))
    seq = data.draw(st.one_of(st.none(), exact_float_ints))
    ints = {"version": 1, "stamp_s": 3.5, "ids": ids, "xy": [0.5] * (2 * len(ids))}
    ints = _det_map() | ints | ({} if seq is None else {"seq": seq})
    floats = {
        **ints,
        "version": maybe_float(1),
        "ids": [maybe_float(i) if type(i) is int else i for i in ids],
    }
    if seq is not None:
        floats["seq"] = maybe_float(seq)
    _validator("detections.v1.schema.json").validate(floats)
    got, want = (decode_detections(msgpack.packb(m)) for m in (floats, ints))
    assert (got.ids, got.seq, got.stamp_s) == (want.ids, want.seq, want.stamp_s)
    np.testing.assert_array_equal(got.xy, want.xy)
    assert [type(i) for i in got.ids] == [type(i) for i in ids] and type(got.seq) is type(seq)

    N = data.draw(st.integers(0, 4))
    inputs = _prediction_inputs(N=N, K=3, T=2)
    inputs["ids"] = data.draw(st.lists(exact_float_ints, min_size=N, max_size=N))
    inputs["tick"] = data.draw(st.integers(-(1 << 53), 1 << 53))
    ints = msgpack.unpackb(encode_predictions(**inputs, tier="summary"), raw=False)
    floats = {k: maybe_float(ints[k]) for k in ("version", "tick", "pred_len", "samples")}
    floats = ints | floats | {"ids": [maybe_float(i) for i in ints["ids"]]}
    floats["history_len"] = [maybe_float(h) for h in ints["history_len"]]
    _validator("predictions.v1.schema.json").validate(_as_json(msgpack.packb(floats)))
    got, want = (decode_predictions(msgpack.packb(m)) for m in (floats, ints))
    assert (got.version, got.tick, got.pred_len, got.num_samples, got.ids) == (
        want.version,
        want.tick,
        want.pred_len,
        want.num_samples,
        want.ids,
    )
    assert all(type(v) is int for v in (got.version, got.tick, got.pred_len, *got.ids))
    np.testing.assert_array_equal(got.history_len, want.history_len)
    assert got.history_len.dtype == np.int64


def test_the_audits_whole_floats_decode_and_one_track_is_one_track():
    """version 1.0, id 17.0, seq 1042.0 (detections); tick 4334988211.0, history_len [8.0, 5]
    (predictions) were schema-valid and refused as wrong_type. 17.0 is track 17: in a frame
    with 17 the engine's table sees a duplicate, and predictions echo the int."""
    det = decode_detections(_det(version=1.0, ids=[17.0, "b"], seq=1042.0))
    assert det.ids == [17, "b"] and type(det.ids[0]) is int and det.seq == 1042
    assert type(det.seq) is int
    twice = decode_detections(_det(ids=[17, 17.0]))
    assert twice.ids == [17, 17] and len(dict((t, xy) for t, *xy in twice.tracks())) == 1
    m = _prediction_map(N=2) | {"tick": 4334988211.0, "history_len": [8.0, 5], "ids": det.ids}
    d = decode_predictions(msgpack.packb(m, use_bin_type=True))
    assert d.tick == 4334988211 and type(d.tick) is int and d.history_len.tolist() == [8, 5]
    echoed = msgpack.unpackb(encode_predictions(**_prediction_inputs(N=2) | {"ids": d.ids}))
    assert echoed["ids"] == [17, "b"] and type(echoed["ids"][0]) is int


@pytest.mark.parametrize(
    "place, value, reason, field",
    [
        ("version", 1.5, "wrong_type", "version"),
        ("version", math.nan, "wrong_type", "version"),
        ("ids[0]", 17.5, "wrong_type", "ids[0]"),
        ("ids[1] among ints", math.inf, "wrong_type", "ids[1]"),
        ("ids[0]", 2.0**63, "wrong_type", "ids[0]"),  # a whole float past int64
        ("seq", 1042.5, "wrong_type", "seq"),
        ("seq", True, "wrong_type", "seq"),
        ("seq", -math.inf, "wrong_type", "seq"),
        ("seq", 2.0**64, "bad_value", "seq"),  # past what an int on the wire can be
        ("tick", 31.5, "wrong_type", "tick"),
        ("tick", 2.0**60, "bad_value", "tick"),
        ("history_len[1]", 5.5, "wrong_type", "history_len[1]"),
        ("history_len[1]", 0.0, "bad_value", "history_len[1]"),
        ("pred_len", 12.5, "wrong_type", "pred_len"),
        ("samples", math.nan, "wrong_type", "samples"),
        ("samples", 4097.0, "bad_value", "samples"),
    ],
)
def test_an_integer_field_holding_no_whole_number_in_range_is_refused(place, value, reason, field):
    decode, schema, message = INTEGER_PLACES[place]
    payload = msgpack.packb(message(value), use_bin_type=True)
    assert not _validator(schema).is_valid(_as_json(payload))
    with pytest.raises(MessageError) as info:
        decode(payload)
    assert info.value.reason == reason and field in str(info.value), info.value


def test_the_readme_lists_every_reject_reason():
    readme = (SCHEMAS / "README.md").read_text()
    rejections = readme[readme.index("## Rejections") :]
    missing = [r for r in REJECT_REASONS if f"`{r}`" not in rejections]
    assert not missing, f"schemas/README.md, Rejections, does not list {missing}"
