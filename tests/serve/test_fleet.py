"""Fleet mode's parts without a network: ownership by weighted rendezvous hashing, the standby
frames, the takeover replay (exact to 1e-5 against an engine that saw everything) and which
handover messages count."""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from starnetd.config import EngineConfig, FleetConfig, KeysConfig
from starnetd.engine.noise import model_samples
from starnetd.engine.streaming import HELD, SceneEngine
from starnetd.model.checkpoint import load_model
from starnetd.research import data
from starnetd.serve.fleet import (
    Fleet,
    StandbyFrames,
    kept_cost,
    membership_epoch,
    rendezvous_owner,
    replay,
)
from starnetd.tools.commands import replay_frames
from starnetd.wire.messages import Detections

MODEL = Path(__file__).resolve().parents[2] / "models" / "starnet-zara1.pt"
SCENES = [f"site-{i // 10}/cam{i % 10}" for i in range(3000)]


def owners(members: dict[str, float]) -> dict[str, str | None]:
    return {scene: rendezvous_owner(scene, members) for scene in SCENES}


def test_rendezvous_shares_follow_the_weights_and_are_the_same_everywhere():
    members = {"a": 1.0, "b": 1.0, "c": 2.0}
    got = owners(members)
    assert got == owners(dict(reversed(list(members.items()))))  # order of discovery is moot
    share = Counter(got.values())
    assert set(share) == {"a", "b", "c"}
    for member, weight in members.items():  # 3,000 scenes: within 4 % of the weight's share
        assert share[member] / len(SCENES) == pytest.approx(weight / 4, abs=0.04), share
    assert rendezvous_owner("x", {}) is None


def test_only_the_scenes_of_a_member_that_comes_or_goes_move():
    before = owners({"a": 1.0, "b": 1.0, "c": 1.0})
    gone = owners({"a": 1.0, "b": 1.0})  # c left
    moved = [s for s in SCENES if before[s] != gone[s]]
    assert moved and all(before[s] == "c" for s in moved)
    joined = owners({"a": 1.0, "b": 1.0, "c": 1.0, "d": 1.0})
    moved = [s for s in SCENES if before[s] != joined[s]]
    assert moved and all(joined[s] == "d" for s in moved)
    assert len(moved) / len(SCENES) == pytest.approx(0.25, abs=0.04)


def test_the_epoch_names_a_membership():
    assert membership_epoch({"a": 1.0, "b": 2.0}) == membership_epoch({"b": 2.0, "a": 1.0})
    assert membership_epoch({"a": 1.0}) != membership_epoch({"a": 1.0, "b": 2.0})
    assert membership_epoch({"a": 1.0}) != membership_epoch({"a": 2.0})


def det(stamp: float, ids=(1,)) -> Detections:
    return Detections(stamp_s=stamp, ids=list(ids), xy=np.zeros((len(ids), 2)))


def test_standby_frames_keep_a_window_per_scene_and_forget_idle_ones():
    frames = StandbyFrames(window_s=4.0, max_scenes=2, clock=EngineConfig(reset_backward_s=5.0))
    for k in range(20):
        frames.add("a", det(0.4 * k), now=k)
        assert frames.whole() == (0.4 * k >= 4.0)  # kept since a whole window
    kept = [d.stamp_s for d in frames.before("a", 100.0)]
    assert kept[0] >= 0.4 * 19 - 4.0 and kept[-1] == pytest.approx(0.4 * 19)
    assert [d.stamp_s for d in frames.before("a", 0.4 * 19)] == kept[:-1]  # older than the stamp
    frames.add("a", det(1.0), now=20)  # one frame from the past: kept out, nothing wiped
    assert [d.stamp_s for d in frames.before("a", 100.0)] == kept
    frames.add("a", det(0.4 * 19), now=20)  # not newer: kept out
    frames.add("a", det(1e4), now=20)  # far ahead (> max_forward_jump_s): kept out
    assert [d.stamp_s for d in frames.before("a", 100.0)] == kept
    for k in range(3):  # a restarted clock, confirmed by three frames in a row
        frames.add("a", det(1.0 + 0.4 * k), now=20)
    assert [d.stamp_s for d in frames.before("a", 100.0)] == pytest.approx([1.0, 1.4, 1.8])
    # stamps that run ahead of the time passed (now), as the engine holds them: one, then
    # the clock goes on (the run refused) ...
    frames.add("a", det(9.6), now=20)
    frames.add("a", det(2.2), now=20)
    for k in range(2):  # ... then a run of them: held until three agree ...
        frames.add("a", det(10.0 + 0.4 * k), now=20)
    assert [d.stamp_s for d in frames.before("a", 100.0)] == pytest.approx([1.0, 1.4, 1.8, 2.2])
    frames.add("a", det(10.8), now=20)  # ... then kept, all three (the window: 4 s)
    assert [d.stamp_s for d in frames.before("a", 100.0)] == pytest.approx([10.0, 10.4, 10.8])
    frames.add("b", det(0.0), now=21)
    frames.add("c", det(0.0), now=22)  # a third scene, "a" heard 2 s ago (active): not kept
    assert len(frames) == 2 and frames.counters == {"scenes_refused": 1}
    frames.add("c", det(0.0), now=22.5)  # "a" idle for track_timeout_s: it goes
    assert len(frames) == 2 and frames.before("a", 100.0) == []
    assert not frames.whole() and frames.whole(now=30, quiet_s=5)  # b, c: quiet since 21, 22.5
    frames.forget_idle(now=30, idle_s=8.5)  # b was last heard at 21
    assert len(frames) == 1 and frames.before("c", 100.0)


def test_a_flood_of_new_scene_names_wipes_no_live_scenes_window():
    """At standby_scenes, a new name took the place of the scene heard from longest ago, live
    or not: 2,048 new names in 0.2 s wiped a live scene's window, so a takeover then replayed
    nothing. Now only an idle scene (silent for track_timeout_s) makes room; else the new
    name is not kept, and counted."""
    clock = EngineConfig(track_timeout_s=2.0)
    frames = StandbyFrames(window_s=4.0, max_scenes=2, clock=clock)
    frames.add("quiet", det(0.0), now=0.0)
    for k in range(12):
        frames.add("live", det(0.4 * k), now=0.4 * k)
    for i in range(100):
        frames.add(f"junk/{i}", det(5.0), now=5.0)
    assert len(frames.before("live", 100.0)) >= 10  # "live": its window kept
    assert frames.counters == {"scenes_evicted": 1, "scenes_refused": 99}  # "quiet" made room
    frames.add("junk/late", det(9.0), now=9.0)  # "live" silent since 4.4 s: idle now
    assert frames.before("live", 100.0) == [] and frames.counters["scenes_evicted"] == 2


def test_standby_frames_keep_within_their_bytes():
    """Beyond max_bytes, an idle scene goes first, then the oldest frames of the scene
    keeping most (clearing its whole window made a scene over its share cycle, never whole);
    the count of bytes kept is what the kept frames cost."""
    one = kept_cost(det(0.0, ids=range(10)))
    frames = StandbyFrames(
        window_s=100.0, max_scenes=10, clock=EngineConfig(track_timeout_s=2.0), max_bytes=10 * one
    )

    def add(scene: str, k: int, start_s: float = 0.0) -> None:  # frame k, in real time
        frames.add(scene, det(0.4 * k, ids=range(10)), now=start_s + 0.4 * k)

    for k in range(4):
        add("idle", k)
    for k in range(6):
        add("big", k, start_s=10.0)
    assert frames.kept_bytes == 10 * one and not frames.counters
    add("small", 0, start_s=12.0)  # "idle" (silent 10 s) goes
    assert frames.counters == {"scenes_evicted": 1} and frames.kept_bytes == 7 * one
    for k in range(6, 9):
        add("big", k, start_s=10.0)
    assert frames.kept_bytes == 10 * one and not frames.counters["frames_trimmed"]
    add("small", 1, start_s=12.0)  # every scene live: "big" (9 frames) loses its oldest
    assert frames.counters["frames_trimmed"] == 1 and frames.kept_bytes == 10 * one
    assert frames.oldest("big") == pytest.approx(0.4)
    assert len(frames.before("small", 100.0)) == 2
    for k in range(9, 60):  # both live, under pressure for good: they slide, never cycle
        add("big", k, start_s=10.0)
        add("small", k - 7, start_s=12.0)
        kept = [len(frames.before(s, 100.0)) for s in ("big", "small")]
        assert min(kept) >= (4 if k > 20 else 2) and frames.kept_bytes == 10 * one, (k, kept)
    assert not frames.whole()  # each kept whole only from its oldest frame: not a window
    frames.forget("small")
    assert frames.kept_bytes == len(frames.before("big", 100.0)) * one


@pytest.mark.parametrize("arrivals", [True, False])
def test_standby_frames_keep_the_frames_the_engine_takes(random_model, arrivals):
    """One rule for both (streaming.clock_verdict): a takeover replays what the owner took.
    Frames on the clock, spoofs ahead and behind, clock jumps and restarts, silences, and
    frames whose detections the engine refuses (on the clock, or far from it)."""
    cfg = EngineConfig(samples=1, pred_len=1, reset_backward_s=5.0, max_forward_jump_s=20.0)
    engine = SceneEngine(random_model, cfg)
    taken: list[float] = []
    real_accept = engine._accept

    def accept(stamp_s, frame, decode, arrived_s):  # what the engine takes, in order
        taken.append(stamp_s)
        return real_accept(stamp_s, frame, "none", arrived_s)

    engine._accept = accept  # type: ignore[method-assign]
    standby = StandbyFrames(1e9, 1, max_frames=100_000, clock=cfg, arrivals=arrivals)
    rng = np.random.default_rng(3)
    t, at, since_reset = 0.0, 100.0, []
    for _ in range(600):
        u = rng.random()
        stamp = t
        if u < 0.7:  # on the clock, with a latency that varies
            t += 0.4
            at += 0.4 + rng.uniform(-0.15, 0.15)
            stamp = t
        elif u < 0.78:  # one frame stamped ahead, one behind
            stamp, at = t + rng.uniform(1.5, 40.0), at + 0.01
        elif u < 0.84:
            stamp, at = t - rng.uniform(0.0, 20.0), at + 0.01
        elif u < 0.9:  # the clock jumps ahead, or restarts behind, for good
            t += rng.choice([1.0, -1.0]) * rng.uniform(2.0, 30.0)
            at += 0.4
            stamp = t
        else:  # a silence
            gap = rng.uniform(1.0, 8.0)
            t, at, stamp = t + gap, at + gap, t + gap
        x = 1e6 if rng.random() < 0.06 else 0.0  # beyond max_abs_coord_m: refused
        before, resets = len(taken), engine.counters["scene_resets"]
        engine.push(stamp, [(1, x, 0.0)], arrived_s=at if arrivals else None)
        if engine.counters["scene_resets"] > resets:  # a restarted clock: its run, after it
            since_reset = taken[before:]
        else:
            since_reset += taken[before:]
        standby.add("a", Detections(stamp_s=stamp, ids=[1], xy=np.array([[x, 0.0]])), at)
        assert [d.stamp_s for d in standby.before("a", np.inf)] == since_reset
    c = engine.counters
    assert c["clock_jumps_taken"] + c["scene_resets"] > 3 and c["held"] > 20
    assert c["rejected_absurd_coordinate"] > 10


@pytest.mark.parametrize("takeover_frame", [9, 23, 61])
def test_a_takeover_replay_predicts_what_the_previous_owner_would_have(data_root, takeover_frame):
    """The owner saw every frame; the new owner only the standby window before the takeover
    frame. From that frame on, their predictions are the same (noise keyed by track and
    tick), on a real recording with people coming, going and missing frames."""
    model, meta = load_model(MODEL)
    cfg = EngineConfig(dt_s=meta["dt_s"], obs_len=meta["obs_len"], pred_len=meta["pred_len"])
    rec = data.read_recording(data_root / "zara1" / "test" / "crowds_zara01.txt")
    frames = [
        Detections(stamp_s=stamp, ids=list(ids), xy=np.asarray(xy))
        for stamp, ids, xy in replay_frames(rec)
    ][: takeover_frame + 10]
    owner = SceneEngine(model, cfg)
    standby = StandbyFrames((cfg.obs_len + cfg.max_gap_ticks + 2) * cfg.dt_s, max_scenes=1)
    for k, d in enumerate(frames[:takeover_frame]):
        # undecoded: decoding reads the state and leaves it as it was (tests/engine)
        owner.push(d.stamp_s, d.tracks(), decode="none")
        standby.add("zara1", d, now=k)
    taker = SceneEngine(model, cfg)
    replay(taker, standby.before("zara1", frames[takeover_frame].stamp_s))
    assert sum(taker.counters.values()) == 0  # counted once, when they arrived
    compared = 0
    for d in frames[takeover_frame:]:
        a, b = owner.push(d.stamp_s, d.tracks()), taker.push(d.stamp_s, d.tracks())
        assert len(a.predictions) == len(b.predictions)
        for pa, pb in zip(a.predictions, b.predictions, strict=True):
            assert pa.scene_tick == pb.scene_tick and list(pa.track_ids) == list(pb.track_ids)
            np.testing.assert_array_equal(pa.history_len, pb.history_len)
            np.testing.assert_allclose(pb.samples, pa.samples, atol=1e-5, rtol=0)
            compared += len(pa.track_ids)
    assert compared > 20


def test_a_takeover_holds_a_spoofed_frame_as_the_owner_would():
    """The replay gives the new owner's engine each kept frame's arrival, so its first live
    frame is checked for running ahead (max_clock_lead_s) as the owner's would be. Before,
    the replayed engine had no arrivals and took a frame stamped 9 s ahead: its scene went
    dark for 9 s."""
    model, meta = load_model(MODEL)
    cfg = EngineConfig(dt_s=meta["dt_s"], obs_len=meta["obs_len"], pred_len=meta["pred_len"])
    standby = StandbyFrames((cfg.obs_len + cfg.max_gap_ticks + 2) * cfg.dt_s, 1, clock=cfg)
    owner = SceneEngine(model, cfg)
    at = 100.0
    for k in range(12):  # in real time: stamps 0.4 s apart, arriving 0.4 s apart
        det = Detections(stamp_s=0.4 * k, ids=[1, 2], xy=np.array([[0.4 * k, 0], [0, 0.3 * k]]))
        owner.push(det.stamp_s, det.tracks(), decode="none", arrived_s=at + 0.4 * k)
        standby.add("a", det, now=at + 0.4 * k)
    taker = SceneEngine(model, cfg)
    replay(taker, standby.before("a", np.inf))
    spoof = [(7, 50.0, 50.0)]
    stamp, came = 0.4 * 11 + 9.0, at + 0.4 * 12
    assert owner.push(stamp, spoof, arrived_s=came).reason == HELD
    assert taker.push(stamp, spoof, arrived_s=came).reason == HELD
    assert taker.last_stamp_s == owner.last_stamp_s == pytest.approx(0.4 * 11)


def test_standby_frames_remember_the_owner_as_of_the_frame_before():
    """A newcomer's first frame as owner asks who owned the scene one frame earlier: that
    member is alive (we joined) and will release it, or gone (we take it at once)."""
    standby = StandbyFrames(window_s=10.0, max_scenes=4)
    assert standby.whole()  # nothing kept: the daemon tells that from a whole window
    frame = [Detections(stamp_s=0.4 * k, ids=[1], xy=np.zeros((1, 2))) for k in range(5)]
    standby.add("s", frame[0], now=0, owner=None)  # before we knew any member
    standby.add("s", frame[1], now=1, owner="m1")
    standby.add("s", frame[2], now=2, owner="m4")  # m4 (we) joined
    assert standby.owner_before("s") == "m1"
    standby.add("s", frame[3], now=3, owner="m4")
    assert standby.owner_before("s") == "m4"
    # released at frame 1: replay frames 0 and 1, publish frame 2 late, then handle frame 3
    assert [d.stamp_s for d in standby.before("s", np.nextafter(0.4, 1))] == [0.0, 0.4]
    assert [d.stamp_s for d in standby.between("s", 0.4, frame[3].stamp_s)] == [0.8]
    assert standby.oldest("s") == 0.0
    standby.forget("s")
    assert standby.owner_before("s") is None and standby.oldest("s") is None


class _Payload:
    def __init__(self, text: str):
        self.text = text

    def __len__(self) -> int:
        return len(self.text)

    def to_string(self) -> str:
        return self.text


class _Sample:
    def __init__(self, key: str, message: dict):
        self.key_expr, self.payload = key, _Payload(json.dumps(message))


def test_a_release_counts_only_if_addressed_to_us_and_sent_after_we_joined():
    fleet = Fleet(None, KeysConfig(), FleetConfig(name="f"), "m4")  # no session: not opened
    key = f"{fleet.prefix}/released/s"

    def release(to: str, stamp: float, by: str = "m1") -> None:
        message = {"scene": "s", "instance": by, "tick": 1, "stamp_s": stamp, "to": to}
        fleet._on_handover("released", _Sample(key, message))

    release("m4", 1.0)
    assert fleet.released("s") is None  # heard before we declared: an older membership
    fleet._declared_at = time.monotonic()
    release("m5", 2.0)  # released to another newcomer: not ours
    assert fleet.released("s") is None
    release("m4", 3.0)
    assert fleet.released("s") == 3.0
    release("m4", 3.4, by="m2")  # whoever served it last: the newest word counts
    assert fleet.released("s") == 3.4
    fleet.forget_released("s")
    assert fleet.released("s") is None
    fleet._on_handover("released", _Sample(key, {"instance": "m1"}))  # malformed: ignored
    assert fleet.released("s") is None


def test_a_release_goes_once_a_third_member_has_owned_the_scene():
    """m1 releases s to us (m4); before we use it, m9 joins and wins s, then dies. Taking s
    again from m1's old stamp would publish again the ticks m9 published: the release goes
    when m9 wins s. A change that leaves s ours or m1's keeps it."""
    fleet = Fleet(None, KeysConfig(), FleetConfig(name="f"), "m4")  # no session: not opened
    for instance in ("m1", "m4"):
        fleet._set(instance, 1.0)
    fleet._declared_at = time.monotonic()

    def owner_with(scene: str, extra: str) -> str | None:
        return rendezvous_owner(scene, {**fleet.members(), extra: 1.0})

    ours = [s for s in (f"scene{i}" for i in range(500)) if fleet.owner_of(s) == "m4"]
    scene = next(s for s in ours if owner_with(s, "m9") == "m9")
    other = next(m for m in (f"x{i}" for i in range(500)) if owner_with(scene, m) == "m4")
    message = {"scene": scene, "instance": "m1", "tick": 7, "stamp_s": 2.8, "to": "m4"}
    fleet._on_handover("released", _Sample(f"{fleet.prefix}/released/{scene}", message))
    assert fleet.released(scene) == 2.8
    fleet._set(other, 1.0)  # joins, wins other scenes: s stays ours
    assert fleet.released(scene) == 2.8
    fleet._set("m9", 1.0)  # wins s
    assert fleet.released(scene) is None
    fleet._set("m9", None)  # dies: s is ours again, taken at once (its owner is dead)
    assert fleet.owns(scene) and fleet.released(scene) is None


def test_a_release_heard_before_our_own_token_was_seen_is_kept():
    """Our view without our own token is not yet ours: a change then drops nothing."""
    fleet = Fleet(None, KeysConfig(), FleetConfig(name="f"), "m4")
    fleet._set("m1", 1.0)
    fleet._declared_at = time.monotonic()
    third = {"m1": 1.0, "m2": 1.0}  # what we see before our own token: m2 owns the scene
    scene = next(s for s in (f"scene{i}" for i in range(500)) if rendezvous_owner(s, third) == "m2")
    message = {"scene": scene, "instance": "m1", "tick": 7, "stamp_s": 2.8, "to": "m4"}
    fleet._on_handover("released", _Sample(f"{fleet.prefix}/released/{scene}", message))
    fleet._set("m2", 1.0)
    assert fleet.released(scene) == 2.8


def test_frames_kept_while_waiting_for_a_release_are_exact_given_a_history_before_them():
    """A newcomer behind which the releasing member lags publishes the frames it kept since
    the release: each one exact when history_s of kept frames precede it (the daemon keeps
    history_s + 2 handover timeouts and publishes only those), wrong when fewer do."""
    from starnetd.tools.sim import Crowd, SimConfig

    model, _ = load_model(MODEL)
    cfg = EngineConfig(
        dt_s=0.4, obs_len=8, pred_len=12, samples=model_samples(model), decoder_gemm="float32"
    )
    history_s = (cfg.obs_len + cfg.max_gap_ticks + 2) * cfg.dt_s
    frames = [
        Detections(stamp_s=s, ids=list(ids), xy=np.asarray(xy, dtype=np.float64))
        for s, ids, xy in Crowd(SimConfig(groups=2), seed=0).frames(24.0, 2.5)
    ]
    reference, owner = {}, SceneEngine(model, cfg)
    for f in frames:
        reference.update((p.scene_tick, p) for p in owner.push(f.stamp_s, f.tracks()).predictions)

    def errors(window_s: float, late: int) -> list[tuple[bool, float]]:
        """(exact by the daemon's rule, largest error) of each late frame's ticks."""
        d = 40  # the takeover frame; the release came `late` frames before it
        standby = StandbyFrames(window_s, max_scenes=1, history_s=history_s)
        for k, f in enumerate(frames[: d + 1]):
            standby.add("s", f, now=k)
        released_at = frames[d - late - 1].stamp_s
        taker = SceneEngine(model, cfg)
        replay(taker, standby.before("s", np.nextafter(released_at, np.inf)))
        exact_from = standby.oldest("s") + history_s - 1e-6
        out = []
        for f in standby.between("s", released_at, frames[d].stamp_s):
            for p in taker.push(f.stamp_s, f.det.tracks()).predictions:
                error = np.abs(p.samples - reference[p.scene_tick].samples).max()
                out.append((f.stamp_s >= exact_from, float(error)))
        return out

    long_window = history_s + 2 * 2.0  # what the daemon keeps (handover_timeout_s = 2)
    for late in (0, 1, 3, 6):
        measured = errors(long_window, late)
        assert len(measured) == late and all(ok and e < 1e-5 for ok, e in measured), measured
    short = errors(history_s, 6)  # the window alone: the first late ticks lack history
    assert not short[0][0] and short[0][1] > 1e-3, short  # ruled out, and rightly: wrong
    assert all(e < 1e-5 for ok, e in short if ok), short
