"""Bad input against the decoder and the streaming engine together: it is refused with a
documented reason, and a refused frame leaves no trace.

The oracle is a second engine per scene that never sees a refused frame: every frame the
engine under attack takes or holds goes to it too, and both must answer it identically, the
predictions to the bit. Refused frames are the decoder's (junk in any field of the msgpack map)
and the engine's (stamps that repeat, go back, jump or are no time; ids and coordinates of any
type; duplicates; one track too many), between the frames of two scenes."""

import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from starnetd.config import EngineConfig
from starnetd.engine import streaming
from starnetd.engine.streaming import HELD, SceneEngine, supersedes
from starnetd.wire import messages
from starnetd.wire.messages import DETECTIONS_SCHEMA, MessageError, decode_detections

ENGINE_REASONS = (*streaming.REJECT_REASONS, HELD)
# ids that collide in some reading: 7 and "7" (one noise key), the int64 ends, 64 UTF-8 bytes
POOL = [0, 1, 7, "7", -(1 << 63), (1 << 63) - 1, "é" * 32, "ped-a"]
BAD_COORDS = [math.nan, math.inf, -math.inf, 1e5 * (1 + 1e-9), -1e300]
# what no decoder produces, but push is given in-process: refused, never raised
BAD_IDS = [True, 1.5, None, "", b"ped", (1,), 1 << 63, 10**5000, "\ud800"]
BAD_VALUES = ["1.5", b"2", None, True, [1.0], 10**400]
NO_TIMES = [math.nan, math.inf, -math.inf, 1e12, -1e12, 10**400]
BAD_DETECTION = st.one_of(
    st.tuples(st.sampled_from(BAD_IDS), st.just(0.0), st.just(0.0)),
    st.tuples(st.sampled_from(POOL), st.just(0.0), st.sampled_from(BAD_VALUES)),
)

junk = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(1 << 63), (1 << 64) - 1),
        st.floats(),
        st.text(max_size=8),
        st.binary(max_size=16),
    ),
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=4), inner, max_size=3)
    ),
    max_leaves=8,
)


# drawn once per frame (strategies made once: hypothesis builds one anew each call)
KINDS = st.sampled_from(["next"] * 6 + ["repeat", "back", "far", "silence", "no_time"])
STEPS = st.sampled_from([0.4, 0.4, 0.1, 0.2, 0.05, 0.8, 1.2, 1.6, 0.4 - 1e-4, 0.4 + 1e-4])
RUN_STEPS = st.sampled_from([0.4, 0.1, 5.0])
BACK = st.sampled_from([0.1, 1.0, 2.7])  # all within reset_backward_s = 3: stale
FAR = st.sampled_from([-1e3, -4.5, 1e3])  # beyond it, or max_forward_jump_s = 10: held
CHANGES = st.sampled_from([None] * 3 + ["enter", "leave"])
HARMS = st.sampled_from([None] * 6 + ["coord", "duplicate", "crowd"])
SEEDS = st.integers(0, 2**32 - 1)
SILENCES = st.sampled_from([0.4, 4.0])
NO_TIME = st.sampled_from(NO_TIMES)
BAD_COORD = st.sampled_from(BAD_COORDS)
FIELDS = st.sampled_from([None] * 9 + ["schema", "version", "stamp_s", "ids", "xy", "extra"])
KEYS = st.text(max_size=6)
JUNK_OR_NONE = st.one_of(junk, st.just(None))
WAITS = st.sampled_from([0.4, 0.0, 0.1, 0.4, 2.0])  # between arrivals, s
DECODES = st.sampled_from(["all", "last", "none"])


def _stamp(data, engine: SceneEngine, cfg: EngineConfig) -> float:
    """A stamp around the scene's clock (``engine``: the oracle's, which refused frames do not
    move), most of them on it; half of them after a held frame continue its run."""
    last = engine.last_stamp_s if engine.last_stamp_s is not None else 0.0
    if engine.held and data.draw(st.booleans()):
        return engine._held[-1].stamp_s + data.draw(RUN_STEPS)
    kind = data.draw(KINDS)
    if kind == "next":
        return last + data.draw(STEPS)
    if kind == "repeat":
        return last
    if kind == "back":
        return last - data.draw(BACK)
    if kind == "far":  # held, then refused or taken with the run it starts
        return last + data.draw(FAR)
    if kind == "silence":  # every track times out
        return last + cfg.track_timeout_s + data.draw(SILENCES)
    return data.draw(NO_TIME)


def _detections(data, cfg: EngineConfig, walkers: dict) -> list:
    """The scene's walkers (id -> position, moved a step; one may enter or leave), or that
    frame harmed: a bad coordinate, an id twice, or a crowd of new tracks."""
    change = data.draw(CHANGES)
    if change == "enter":
        walkers.setdefault(POOL[data.draw(st.integers(0, len(POOL) - 1))], (0.0, 0.0))
    elif change == "leave" and walkers:
        del walkers[sorted(walkers, key=str)[data.draw(st.integers(0, len(walkers) - 1))]]
    steps = np.random.default_rng(data.draw(SEEDS)).uniform(-0.5, 0.5, (len(walkers), 2))
    for (tid, (x, y)), (dx, dy) in zip(list(walkers.items()), steps.tolist(), strict=True):
        walkers[tid] = (x + dx, y + dy)
    dets = [(tid, x, y) for tid, (x, y) in walkers.items()]
    harm = data.draw(HARMS)
    if harm == "coord" and dets:
        tid, x, _ = dets[0]
        dets[0] = (tid, x, data.draw(BAD_COORD))
    elif harm == "duplicate" and dets:
        dets.append((dets[0][0], 0.0, 0.0))
    elif harm == "crowd":  # more new tracks than the table holds
        dets += [(100 + i, float(i), 0.0) for i in range(cfg.max_tracks)]
    return dets


def _payload(data, stamp_s, dets) -> bytes:
    """The frame as a tracker would put it, or with junk in one field of the map."""
    m = {
        "schema": DETECTIONS_SCHEMA,
        "version": 1,
        "stamp_s": stamp_s if not isinstance(stamp_s, int) or abs(stamp_s) < 1 << 63 else 0.5,
        "ids": [tid for tid, _, _ in dets],
        "xy": [float(v) for _, x, y in dets for v in (x, y)],
    }
    if data.draw(st.booleans()):
        with np.errstate(over="ignore"):  # -1e300 becomes -inf, which the decoder refuses
            m["xy"] = np.array(m["xy"], "<f4").tobytes()  # float32: both get it rounded
    field = data.draw(FIELDS)
    if field == "extra":
        m[data.draw(KEYS)] = data.draw(junk)
    elif field is not None:
        m[field] = data.draw(JUNK_OR_NONE)
    return msgpack.packb({k: v for k, v in m.items() if v is not None}, use_bin_type=True)


def _same(a, b) -> None:
    assert (a.accepted, a.reason) == (b.accepted, b.reason), (a.reason, a.detail, b.detail)
    assert len(a.predictions) == len(b.predictions)
    for pa, pb in zip(a.predictions, b.predictions, strict=True):
        assert (pa.scene_tick, pa.track_ids) == (pb.scene_tick, pb.track_ids)
        for name in ("samples", "positions", "history_len", "weights"):
            va, vb = getattr(pa, name), getattr(pb, name)
            assert (va is None) == (vb is None) and (va is None or np.array_equal(va, vb)), name


def _state(engine: SceneEngine) -> tuple:
    """What a frame's answer depends on besides the LSTM state: the clock, the held run, the
    track table (ids in admission order, their slots and ticks)."""
    held = [(h.stamp_s, h.frame, h.behind) for h in engine._held]
    table = [(tid, t.slot, t.first_tick, t.last_tick) for tid, t in engine.tracks.items()]
    return engine.last_stamp_s, engine.next_tick, held, table


def _assert_bounded(engine: SceneEngine) -> None:
    cfg, c = engine.cfg, engine.counters
    slots = [t.slot for t in engine.tracks.values()]
    assert len(set(slots)) == len(slots) <= cfg.max_tracks
    assert sorted(slots + engine._free_slots) == list(range(cfg.max_tracks))
    assert engine.held < cfg.jump_confirm_frames
    assert c["frames"] == c["accepted"] + c["rejected"] + engine.held
    assert c["resets_after_error"] == 0


@settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(
    data=st.data(),
    events=st.integers(10, 40),
    arrivals=st.booleans(),
    max_tracks=st.integers(2, 5),
    confirm=st.integers(1, 3),
)
def test_a_refused_frame_changes_nothing_in_its_scene_or_another(
    random_model, data, events, arrivals, max_tracks, confirm
):
    cfg = EngineConfig(
        samples=2,
        pred_len=2,
        max_tracks=max_tracks,
        track_timeout_s=1.2,
        jump_confirm_frames=confirm,
        reset_backward_s=3.0,
        max_forward_jump_s=10.0,
        decoder_gemm="float32",
    )
    # per scene: (the engine under attack, the one that sees only what that one took or held)
    scenes = [(SceneEngine(random_model, cfg), SceneEngine(random_model, cfg)) for _ in "ab"]
    walkers: list[dict] = [{1: (0.0, 0.0), "7": (1.0, 1.0)}, {7: (0.0, 0.0), "ped-a": (2.0, 0.0)}]
    came = 100.0
    for _ in range(events):
        scene = data.draw(st.integers(0, 1))
        engine, oracle = scenes[scene]
        stamp_s, dets = _stamp(data, oracle, cfg), _detections(data, cfg, walkers[scene])
        came += data.draw(WAITS)
        if data.draw(st.integers(0, 9)) == 9:  # in-process: what no decoder gives
            i = data.draw(st.integers(0, max(len(dets) - 1, 0)))
            bad = data.draw(BAD_DETECTION)
            dets = [*dets[:i], bad, *dets[i + 1 :]]
        else:
            try:
                det = decode_detections(_payload(data, stamp_s, dets), max_tracks=max_tracks)
            except MessageError as exc:
                assert exc.reason in messages.REJECT_REASONS and str(exc)
                continue  # the engine never sees it
            stamp_s, dets = det.stamp_s, det.tracks()
        decode = data.draw(DECODES)
        arrived_s = came if arrivals else None
        r = engine.push(stamp_s, dets, decode=decode, arrived_s=arrived_s)
        assert r.accepted or (r.reason in ENGINE_REASONS and r.detail), (r.reason, r.detail)
        if r.accepted or r.reason == HELD or r.predictions:
            _same(r, oracle.push(stamp_s, dets, decode=decode, arrived_s=arrived_s))
        assert _state(engine) == _state(oracle)
        for pair in scenes:
            for e in pair:
                _assert_bounded(e)
    # every track forgotten after track_timeout_s unseen: nothing but the table's slots left
    for engine, oracle in scenes:
        if engine.last_stamp_s is None:
            continue
        # (arrivals 10 s later: on the clock however far its stamps had run ahead)
        stamp_s, came = engine.last_stamp_s + cfg.track_timeout_s + 0.8, came + 10.0
        for e in (engine, oracle):
            e.push(stamp_s, [], arrived_s=came if arrivals else None)
            assert not e.tracks and len(e._free_slots) == max_tracks, e.tracks


@pytest.fixture
def walked(random_model):
    """-> (a fresh engine, the frames of three walkers: 6 ticks)."""
    cfg = EngineConfig(samples=2, pred_len=3, max_tracks=4)
    frames = [(0.4 * k, [(i, 0.3 * k + i, 0.1 * i * k) for i in (1, 2, 3)]) for k in range(6)]
    return (lambda: SceneEngine(random_model, cfg)), frames


# (what push was given, the stamp, the detections, its reason); the comment says what it did
ABUSE = [
    ("stamp 10**400", 10**400, [], "bad_timestamp"),  # raised OverflowError
    ("stamp -10**400", -(10**400), [], "bad_timestamp"),
    ("stamp str", "1.6", [], "bad_timestamp"),
    ("stamp None", None, [], "bad_timestamp"),
    ("detections None", 1.8, None, "bad_track_id"),  # raised TypeError
    ("detections 5", 1.8, 5, "bad_track_id"),
    ("x 10**400", 1.8, [(4, 10**400, 0.0)], "absurd_coordinate"),  # raised OverflowError
    ("y -10**400", 1.8, [(4, 0.0, -(10**400))], "absurd_coordinate"),
    ("x str", 1.8, [(4, "1.5", 0.0)], "non_finite"),  # was taken as 1.5
    ("y bytes", 1.8, [(4, 0.0, b"2")], "non_finite"),
    ("x bool", 1.8, [(4, True, 0.0)], "non_finite"),  # was taken as 1.0
    # the tick's noise key could not encode these ids: it raised half-way, the scene was reset
    ("id surrogate", 1.8, [(1, 1.5, 0.0), ("\ud800", 0.0, 0.0)], "bad_track_id"),
    ("id 10**5000", 1.8, [(1, 1.5, 0.0), (10**5000, 0.0, 0.0)], "bad_track_id"),
    ("id 2**63", 1.8, [(1, 1.5, 0.0), (1 << 63, 0.0, 0.0)], "bad_track_id"),
    ("id tuple", 1.8, [((1,), 0.0, 0.0)], "bad_track_id"),
]


@pytest.mark.parametrize("given, stamp_s, dets, reason", ABUSE, ids=[a[0] for a in ABUSE])
def test_in_process_abuse_is_refused_with_a_reason_and_costs_the_scene_nothing(
    walked, given, stamp_s, dets, reason
):
    """push's caller gets a reason for any value, not an exception; before, these raised
    (OverflowError, TypeError; an id the tick's noise key cannot encode also reset the scene,
    its tracks and their LSTM state lost) or were taken as numbers."""
    new_engine, frames = walked
    clean, engine = new_engine(), new_engine()
    for k, (t, good) in enumerate(frames):
        if k == 4:
            r = engine.push(stamp_s, dets)
            assert (r.accepted, r.reason) == (False, reason), r.detail
            assert r.detail and len(r.detail) < 200, r.detail
        _same(clean.push(t, good), engine.push(t, good))
    assert set(engine.tracks) == {1, 2, 3} and engine.counters["resets_after_error"] == 0
    assert engine.counters["rejected"] == 1


def test_a_stamp_past_floats_range_supersedes_nothing_and_is_taken_next_by_no_one(walked):
    new_engine, frames = walked
    engine = new_engine()
    engine.push(*frames[0])
    cfg = engine.cfg
    assert not supersedes(cfg, 10**400, 0.4) and not supersedes(cfg, 0.0, 10**400)
    assert not engine.takes_next(10**400, [1], None, [])
    assert not engine.takes_next(0.4, [1], None, [(10**400, {1: (0.0, 0.0)}, None)])
