"""The streaming engine against the batch model, and its track table under abuse."""

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from starnetd.config import EngineConfig
from starnetd.engine.noise import decoder_latent
from starnetd.engine.streaming import (
    HELD,
    REJECT_REASONS,
    SceneEngine,
    last_tick,
    supersedes,
    validate_detections,
)
from starnetd.model.fused import select_rollout
from starnetd.research import data
from starnetd.research.batch import collate
from starnetd.research.evaluate import (
    replay_recording,
    run_evaluation,
    streamed_samples,
    streamed_weights,
)

# against the batch model (float32): on a CPU with AMX or AVX-512 BF16 "auto" would be bfloat16
FLOAT32 = "float32"


def _batch_samples(model, w, samples=20, pred_len=12, seed=0):
    b = collate([w])
    with torch.no_grad():
        z = decoder_latent(model, seed, b.agent_key, b.agent_tick, samples)
        return model(b, z, pred_len, rollout=select_rollout(model, fused=True)).numpy()


@pytest.mark.slow
def test_replay_equals_batch_model_on_every_zara1_target(zara1_model, zara1_test):
    preds = replay_recording(
        SceneEngine(zara1_model, EngineConfig(max_tracks=500, decoder_gemm=FLOAT32)), zara1_test[0]
    )
    windows = data.windows(zara1_test)
    worst = 0.0
    for w in windows:
        offline = _batch_samples(zara1_model, w)
        streamed = streamed_samples(preds, w)  # raises if the decoded sets differ
        worst = max(worst, float(np.abs(offline - streamed)[:, :, w.target].max()))
    assert worst < 1e-5, worst


@pytest.mark.slow
@pytest.mark.parametrize(
    "model_path, noise",
    # the shipped model decodes its learned hypotheses; quasi-random noise needs a noise model
    [("models/starnet-zara1.pt", "gaussian"), ("models/noise/starnet-zara1.pt", "sobol")],
)
def test_eval_streaming_prints_the_same_metrics(data_root, model_path, noise):
    kw = dict(dataset="zara1", model_path=model_path, data_root=data_root, noise=noise)
    batch = run_evaluation(**kw)
    stream = run_evaluation(streaming=True, **kw)
    assert (
        (batch["windows"], batch["agents"]) == (stream["windows"], stream["agents"]) == (602, 2253)
    )
    for key in ("ade", "fde", "ade_joint", "fde_joint"):
        assert stream[key] == pytest.approx(batch[key], abs=1e-6), key


@pytest.mark.slow
def test_replay_equals_batch_model_on_hotel(zara1_model, data_root):
    recs = data.load_split(data_root, "hotel", "test")
    preds = replay_recording(
        SceneEngine(zara1_model, EngineConfig(max_tracks=500, decoder_gemm=FLOAT32)), recs[0]
    )
    for w in data.windows(recs)[::3]:
        diff = np.abs(_batch_samples(zara1_model, w) - streamed_samples(preds, w))
        assert diff[:, :, w.target].max() < 1e-5


def _upsampled_frames(rec: data.Recording, per_tick: int, jitter_s: float = 0.0, seed: int = 0):
    """The 2.5 Hz file resampled at per_tick frames per tick by linear interpolation."""
    rng = np.random.default_rng(seed)
    stamps = rec.timestamps_s()
    frames = []
    for f in range(len(rec.frames)):
        cur = {
            int(rec.ped_ids[c]): rec.positions[f, c].astype(np.float64)
            for c in np.flatnonzero(rec.present[f])
        }
        if f > 0 and rec.frames[f] - rec.frames[f - 1] == data.FRAME_STEP:
            prev = {
                int(rec.ped_ids[c]): rec.positions[f - 1, c].astype(np.float64)
                for c in np.flatnonzero(rec.present[f - 1])
            }
            for i in range(1, per_tick):
                w = i / per_tick + rng.uniform(-jitter_s, jitter_s) / data.DT_S
                t = stamps[f - 1] + w * data.DT_S
                frames.append(
                    (t, [(k, *(prev[k] + w * (cur[k] - prev[k]))) for k in prev if k in cur])
                )
        w = 0.0
        if jitter_s and f > 0:
            # jitter the on-tick frame too: then the tick itself is interpolated
            w = rng.uniform(0, jitter_s)
            nxt = f + 1 < len(rec.frames) and rec.frames[f + 1] - rec.frames[f] == data.FRAME_STEP
            if nxt and w > 0:
                after = {
                    int(rec.ped_ids[c]): rec.positions[f + 1, c].astype(np.float64)
                    for c in np.flatnonzero(rec.present[f + 1])
                }
                frames.append(
                    (
                        stamps[f] + w,
                        [
                            (k, *(cur[k] + w / data.DT_S * (after[k] - cur[k])))
                            for k in cur
                            if k in after
                        ],
                    )
                )
                continue
        frames.append((stamps[f], [(k, *v) for k, v in cur.items()]))
    return frames


def _run(engine, frames):
    out = {}
    for t, dets in frames:
        r = engine.push(float(t), dets)
        assert r.accepted, r.detail
        for p in r.predictions:
            out[p.scene_tick] = p
    return out


def _compare(a, b, tol):
    assert set(a) == set(b)
    for tick in a:
        pa, pb = a[tick], b[tick]
        assert sorted(pa.track_ids) == sorted(pb.track_ids), tick
        order = [pb.track_ids.index(t) for t in pa.track_ids]
        assert np.abs(pa.samples - pb.samples[:, :, order]).max() <= tol, tick


@pytest.mark.slow
def test_ten_hertz_input_gives_the_same_predictions(random_model, zara1_test):
    # The first 300 frames (2 minutes, a few dozen people entering and leaving) are enough.
    full = zara1_test[0]
    rec = data.Recording(
        full.name, full.frames[:300], full.ped_ids, full.positions[:300], full.present[:300]
    )
    cfg = EngineConfig(samples=4, max_tracks=500)
    base = _run(SceneEngine(random_model, cfg), _upsampled_frames(rec, 1))
    fast = _run(SceneEngine(random_model, cfg), _upsampled_frames(rec, 4))
    _compare(base, fast, 1e-5)


def test_jittered_frames_are_resampled_at_tick_times(random_model):
    # Walkers on straight lines: any frame lies on the path, so interpolating jittered 15 Hz
    # frames at tick times must recover the 2.5 Hz on-tick positions.
    rng = np.random.default_rng(1)
    v = rng.uniform(-1.5, 1.5, (6, 2))
    x0 = rng.uniform(0, 10, (6, 2))

    def frame(t):
        return [(i, *(x0[i] + v[i] * t)) for i in range(6)]

    ticks = [(0.4 * k, frame(0.4 * k)) for k in range(30)]
    stamps = np.arange(0, 0.4 * 29, 1 / 15) + rng.uniform(
        -0.02, 0.02, len(np.arange(0, 0.4 * 29, 1 / 15))
    )
    stamps = np.concatenate([[0.0], np.sort(stamps[1:])])
    jittered = [(t, frame(t)) for t in stamps]
    cfg = EngineConfig(samples=4, max_gap_ticks=2)
    base = _run(SceneEngine(random_model, cfg), ticks)
    fast = _run(SceneEngine(random_model, cfg), jittered)
    common = sorted(set(base) & set(fast))
    assert len(common) >= 25
    _compare({t: base[t] for t in common}, {t: fast[t] for t in common}, 1e-4)


def test_noise_does_not_depend_on_track_order(random_model):
    frames = [(0.4 * k, [(i, 0.5 * i + 0.3 * k, 0.1 * i * k) for i in range(6)]) for k in range(5)]
    rev = [(t, dets[::-1]) for t, dets in frames]
    cfg = EngineConfig(samples=3)
    _compare(
        _run(SceneEngine(random_model, cfg), frames),
        _run(SceneEngine(random_model, cfg), rev),
        1e-5,
    )


def _walkers(ticks, ids, dt=0.4):
    return [(dt * k, [(i, 0.4 * k + i, 0.2 * i) for i in ids]) for k in range(ticks)]


def test_bad_frames_are_rejected_counted_and_harmless(random_model):
    cfg = EngineConfig(samples=2, max_tracks=4)
    good = _walkers(6, [1, 2, 3])
    clean = _run(SceneEngine(random_model, cfg), good)
    engine = SceneEngine(random_model, cfg)
    bad = {
        "non_finite": [(1, math.nan, 0.0)],
        "absurd_coordinate": [(1, 1e9, 0.0)],
        "duplicate_id": [(1, 0.0, 0.0), (1, 1.0, 1.0)],
        "bad_track_id": [(1.5, 0.0, 0.0)],
        "too_many_tracks": [(i, 0.0, 0.0) for i in range(10, 15)],
    }
    out = {}
    for k, (t, dets) in enumerate(good):
        if k == 3:
            for reason, dets_bad in bad.items():
                r = engine.push(t + 0.01, dets_bad)
                assert not r.accepted and r.reason == reason and r.detail
            assert engine.push(float("nan"), []).reason == "bad_timestamp"
            assert engine.push(t + 1e4, dets).reason == HELD  # one spoofed frame ...
        r = engine.push(t, dets)
        assert r.accepted and not engine.held  # ... refused by the next on the clock
        if k == 4:
            assert engine.push(t, dets).reason == "stale_timestamp"  # repeated
            assert engine.push(t - 0.2, dets).reason == "stale_timestamp"  # backwards
        for p in r.predictions:
            out[p.scene_tick] = p
    _compare(clean, out, 0.0)
    c = engine.counters
    assert c["rejected"] == len(bad) + 4 and c["frames"] == c["accepted"] + c["rejected"]
    for reason in REJECT_REASONS:
        assert c[f"rejected_{reason}"] >= 1, reason


def test_tracks_coming_back_after_timing_out_count_against_max_tracks(random_model):
    """They time out at the frame's tick and are admitted afresh: each needs a slot again."""
    cfg = EngineConfig(samples=2, max_tracks=4, track_timeout_s=0.8)  # 2 ticks
    engine = SceneEngine(random_model, cfg)
    crowd = [(i, float(i), 0.0) for i in range(3)]
    assert engine.push(0.0, [*crowd, ("b", 5.0, 5.0)]).accepted  # every slot taken
    for k in (1, 2):
        assert engine.push(0.4 * k, [("b", 5.0, 5.0 + 0.1 * k)]).accepted
    # the crowd times out at tick 3, the tick of the frame it comes back in
    r = engine.push(1.2, [*crowd, ("new", 9.0, 9.0)])  # b lives on: 5 tracks
    assert not r.accepted and r.reason == "too_many_tracks" and "4 new" in r.detail, r.detail
    r = engine.push(1.2, [*crowd, ("b", 5.0, 5.3)])  # within max_tracks: taken
    assert r.accepted and set(engine.tracks) == {0, 1, 2, "b"}
    c = engine.counters
    assert c["frames"] == c["accepted"] + c["rejected"] and c["resets_after_error"] == 0


def test_a_tick_that_fails_resets_its_scene_and_is_not_counted_accepted(random_model, monkeypatch):
    engine = SceneEngine(random_model, EngineConfig(samples=2))
    frames = _walkers(4, [1, 2])
    for t, dets in frames[:3]:
        assert engine.push(t, dets).accepted

    def broken(*args, **kwargs):
        raise RuntimeError("a bug in a tick")

    monkeypatch.setattr(engine, "_tick", broken)
    with pytest.raises(RuntimeError):
        engine.push(*frames[3])
    c = engine.counters
    assert (c["accepted"], c["resets_after_error"]) == (3, 1) and not engine.tracks
    monkeypatch.undo()  # the scene starts afresh from its next frame
    assert engine.push(frames[3][0] + 0.4, frames[3][1]).accepted and set(engine.tracks) == {1, 2}


def test_a_jump_back_resets_the_scene_once_frames_confirm_it(random_model):
    cfg = EngineConfig(samples=2, reset_backward_s=5.0, jump_confirm_frames=3)
    engine = SceneEngine(random_model, cfg)
    _run(engine, _walkers(20, [1, 2]))  # up to 7.6 s
    assert engine.push(4.0, [(1, 0.0, 0.0)]).reason == "stale_timestamp"  # 3.6 s back
    # one spoofed frame far back: held, refused by the next frame on the clock, which goes on
    assert engine.push(0.0, [(1, 0.0, 0.0)]).reason == HELD and engine.held == 1
    assert engine.push(8.0, [(1, 3.2, 0.0), (2, 4.2, 0.4)]).accepted and not engine.held
    assert engine.counters["scene_resets"] == 0 and set(engine.tracks) == {1, 2}
    assert engine.counters["rejected_stale_timestamp"] == 2
    # a replay restarting: three frames in a row, 0.4 s apart, far back: held, then taken, all
    assert engine.push(0.0, [(1, 0.0, 0.0)]).reason == HELD
    assert engine.push(0.4, [(1, 0.1, 0.0)]).reason == HELD
    r = engine.push(0.8, [(1, 0.2, 0.0)])
    assert r.accepted and engine.counters["scene_resets"] == 1 and not engine.held
    assert list(engine.tracks) == [1] and engine.tracks[1].first_tick == 0
    assert [p.scene_tick for p in r.predictions] == [1, 2]  # from the run's second frame on
    c = engine.counters
    assert c["frames"] == c["accepted"] + c["rejected"]


def test_a_clock_far_ahead_is_held_until_frames_confirm_it(random_model):
    cfg = EngineConfig(samples=2, max_forward_jump_s=30.0, jump_confirm_frames=3)
    engine = SceneEngine(random_model, cfg)
    _run(engine, _walkers(5, [1, 2]))  # up to 1.6 s
    dets = [(1, 0.0, 0.0), (2, 1.0, 0.0)]
    # scattered far-future stamps never agree with each other: each one's run is refused
    for stamp in (5e3, 9e5, 2e3):
        assert engine.push(stamp, dets).reason == HELD and engine.held == 1
    assert engine.push(2.0, dets).accepted  # the real clock goes on, the scene unharmed
    assert engine.counters["scene_resets"] == 0 and set(engine.tracks) == {1, 2}
    assert engine.counters["rejected_future_timestamp"] == 3 and not engine.held
    # a stale frame between two future ones does not end their run; an accepted frame does
    assert engine.push(1000.0, dets).reason == HELD
    assert engine.push(1.0, dets).reason == "stale_timestamp"
    assert engine.push(1000.4, dets).reason == HELD and engine.held == 2
    assert engine.push(2.4, dets).accepted and engine.counters["rejected_future_timestamp"] == 5
    assert engine.push(1000.8, dets).reason == HELD  # a new run starts
    assert engine.push(1001.2, dets).reason == HELD
    r = engine.push(1001.6, dets)  # the third: the run is taken, its frames in order
    assert r.accepted and engine.counters["clock_jumps_taken"] == 1
    assert engine.counters["scene_resets"] == 0 and [p.scene_tick for p in r.predictions] == [
        2503,
        2504,
    ]
    assert engine.push(1002.0, dets).accepted
    assert engine.push(1e300, dets).reason == "bad_timestamp"  # no clock at all
    c = engine.counters
    assert c["frames"] == c["accepted"] + c["rejected"]


def test_a_frame_that_runs_ahead_of_the_time_passed_is_held_and_harms_nothing(random_model):
    """With arrival times (the daemon's): one frame stamped 9 s ahead among frames that come in
    real time is held and then refused, and the scene predicts what it would have without it;
    a tracker back after a silence (stamps and arrivals alike later) is taken at once."""
    cfg = EngineConfig(samples=2)
    frames = _walkers(24, [1, 2])
    came = [100.0 + t for t, _ in frames]  # each frame comes at its stamp (+100 s)
    del frames[12:17], came[12:17]  # a silence of 2.4 s: the tracker saw nobody
    clean = SceneEngine(random_model, cfg)
    spoofed = SceneEngine(random_model, cfg)
    out: dict[str, dict] = {"clean": {}, "spoofed": {}}
    for k, ((t, dets), at) in enumerate(zip(frames, came, strict=True)):
        if k == 6:
            r = spoofed.push(t + 9.0, [(7, 50.0, 50.0)], arrived_s=at - 0.2)
            assert r.reason == HELD and "max_clock_lead_s" in r.detail, r.detail
        for name, engine in (("clean", clean), ("spoofed", spoofed)):
            r = engine.push(t, dets, arrived_s=at)
            assert r.accepted, r.detail  # after the silence too: at once
            out[name].update({p.scene_tick: p for p in r.predictions})
    _compare(out["clean"], out["spoofed"], 0.0)
    c = spoofed.counters
    assert c["rejected_future_timestamp"] == 1 and not spoofed.held and 7 not in spoofed.tracks
    # a tracker whose clock jumped 10 s ahead: its frames agree with each other, so three in a
    # row are taken, every one of them
    t, at = frames[-1][0], came[-1]
    for k in (1, 2):
        assert spoofed.push(t + 10 + 0.4 * k, frames[-1][1], arrived_s=at + 0.4 * k).reason == HELD
    r = spoofed.push(t + 10 + 1.2, frames[-1][1], arrived_s=at + 1.2)
    assert r.accepted and c["clock_jumps_taken"] == 1 and len(r.predictions) == 2


def test_a_burst_of_frames_each_a_little_ahead_moves_the_clock_by_max_clock_lead_s_at_most(
    random_model,
):
    engine = SceneEngine(random_model, EngineConfig(samples=2))  # max_clock_lead_s 1.2
    frames = _walkers(10, [1, 2])
    for t, dets in frames:
        assert engine.push(t, dets, arrived_s=100.0 + t).accepted
    t, at = frames[-1][0], 100.0 + frames[-1][0]
    # eight frames 1 ms apart, each stamped 1.2 s after the one before: the first is within
    # the lead allowed; after it the stamps have run ahead, and no two more agree as a run
    burst = [
        engine.push(t + 1.2 * k, [(1, 0.0, 0.0)], arrived_s=at + 1e-3 * k) for k in range(1, 9)
    ]
    assert burst[0].accepted and all(r.reason == HELD for r in burst[1:])
    assert engine.last_stamp_s == pytest.approx(t + 1.2) and engine.held == 1
    # the real frames go on: stale while the clock is ahead (1.2 s: the third is at its stamp,
    # give or take a rounding), then taken
    real = [engine.push(t + 0.4 * k, frames[-1][1], arrived_s=at + 0.4 * k) for k in range(1, 5)]
    assert [r.reason for r in real[:2]] == ["stale_timestamp"] * 2 and real[3].accepted
    c = engine.counters
    assert c["rejected_future_timestamp"] == 7 and not engine.held
    assert c["frames"] == c["accepted"] + c["rejected"]


def test_a_newer_frame_supersedes_one_only_if_it_completes_a_later_tick():
    cfg = EngineConfig()  # dt 0.4 s, tick_tolerance_s 1e-4 s, max_forward_jump_s 60 s
    assert [last_tick(cfg, s) for s in (0.35, 0.39995, 0.79, 1.2)] == [0, 1, 1, 3]
    assert not supersedes(cfg, 0.4, 0.79)  # the same tick: the 10 Hz tracker's next frames
    assert supersedes(cfg, 0.4, 0.8) and supersedes(cfg, 0.1, 0.4)
    assert not supersedes(cfg, 0.8, 0.4)  # behind
    assert not supersedes(cfg, 0.4, 0.4 + 61.0)  # beyond max_forward_jump_s: held for sure
    for no_time in (math.inf, -math.inf, math.nan, 1.8e308, -1e12):  # the soak sends them
        assert not supersedes(cfg, 0.4, no_time) and not supersedes(cfg, no_time, 0.4)


def test_newer_frames_are_taken_next_only_if_each_is_on_the_clock_valid_and_within_capacity(
    random_model,
):
    """SceneEngine.takes_next: the frames waiting after one, each checked as push would take
    it after the one before (validate_detections's frame, or None where it refused it)."""
    cfg = EngineConfig(max_tracks=3, decoder_gemm=FLOAT32)
    engine = SceneEngine(random_model, cfg)
    engine.push(0.0, [(1, 0.0, 0.0), (2, 0.0, 1.0)], arrived_s=100.0)

    def frame(*ids):
        return validate_detections(cfg, [(i, 0.8, float(i)) for i in ids])[0]

    def takes(*run, ids=(1, 2)):
        return engine.takes_next(0.4, list(ids), 100.4, list(run))

    assert takes((0.8, frame(1, 2), 100.8)) and takes((0.8, frame(1, 2, 3), 100.8))
    assert not takes((0.8, frame(1, 2, 3), 100.8), ids=(1, 2, 4))  # four tracks live: > 3
    # a frame in between adds track 3, the newest track 4: four live when the newest comes
    assert not takes((0.6, frame(1, 2, 3), 100.6), (0.8, frame(1, 2, 4), 100.8))
    assert not takes((0.8, None, 100.8))  # refused (absurd coordinate, duplicate id)
    assert not takes((0.4, frame(1, 2), 100.8))  # not after the frame before it
    assert not takes((6.0, frame(1, 2), 100.41))  # its stamp ran ahead: held
    assert not takes((math.nan, frame(1, 2), 100.8))
    # the lead as push sums it, frame by frame: 1.8 s came 1.05 s after 0.4 s (0.35 s
    # ahead), but 0.05 s after 0.45 s, which came late: 1.3 s ahead of it, more than
    # max_clock_lead_s (1.2), so push holds it
    newest = (1.8, frame(1, 2), 101.45)
    assert takes(newest)
    assert not takes((0.45, frame(1, 2), 101.4), newest)
    assert engine.counters["frames"] == 1 and engine.next_tick == 1  # a check, no state


def test_gaps_are_bridged_then_restart_then_time_out(random_model):
    cfg = EngineConfig(samples=2, max_gap_ticks=2, track_timeout_s=2.0)
    engine = SceneEngine(random_model, cfg)
    frames = _walkers(4, [1, 2])
    frames += [(0.4 * 4, [(1, 1.6, 0.0)])]  # 2 missing
    frames += [(0.4 * 5, [(1, 2.0, 0.0), (2, 2.0 + 1, 0.2)])]  # 2 back: bridged
    _run(engine, frames)
    assert engine.counters["ticks_bridged"] == 1
    assert engine.tracks[2].first_tick == 0  # same run
    r = engine.push(0.4 * 6, [(1, 2.4, 0.0), (2, 3.4, 0.2)])
    p = r.predictions[0]
    assert dict(zip(p.track_ids, p.history_len, strict=True))[2] == 7  # 0..6 bridged
    # track 2 missing for 3 ticks (> max_gap_ticks): its history restarts
    for k in (7, 8, 9):
        engine.push(0.4 * k, [(1, 0.4 * k, 0.0)])
    engine.push(0.4 * 10, [(1, 4.0, 0.0), (2, 5.0, 0.2)])
    assert engine.tracks[2].first_tick == 10 and engine.counters["tracks_restarted"] == 1
    # unseen beyond the timeout: dropped and its slot freed
    for k in range(11, 18):
        engine.push(0.4 * k, [(1, 0.4 * k, 0.0)])
    assert 2 not in engine.tracks and engine.counters["tracks_timed_out"] >= 1
    assert len(engine._free_slots) == cfg.max_tracks - 1


def _assert_consistent(engine):
    slots = [t.slot for t in engine.tracks.values()]
    assert len(set(slots)) == len(slots)
    assert not set(slots) & set(engine._free_slots)
    assert len(slots) + len(engine._free_slots) == engine.cfg.max_tracks
    c = engine.counters
    assert c["frames"] == c["accepted"] + c["rejected"] + engine.held
    assert c["held"] - c["held_resolved"] == engine.held
    for t in engine.tracks.values():
        assert t.first_tick <= t.last_tick + 1


_dets = st.lists(
    st.tuples(st.integers(0, 12), st.floats(-20, 20), st.floats(-20, 20)),
    max_size=10,
    unique_by=lambda d: d[0],
)
# (kind, stamp step, detections, arrival step): "jump" runs far ahead (held until a run agrees)
event = st.one_of(
    st.tuples(st.just("frame"), st.floats(0.05, 1.5), _dets, st.floats(0.0, 2.0)),
    st.tuples(st.just("jump"), st.floats(1.5, 100.0), _dets, st.floats(0.0, 2.0)),
    st.tuples(
        st.just("bad"),
        st.floats(-1.0, 1.0),
        st.sampled_from(
            [
                [(1, math.nan, 0.0)],
                [(1, 0.0, math.inf)],
                [(2, 0, 0), (2, 1, 1)],
                [(None, 0, 0)],
                [("x", 1e12, 0)],
                "garbage",
                [(1, 2)],
            ]
        ),
        st.floats(0.0, 2.0),
    ),
    st.tuples(st.just("back"), st.floats(0.0, 30.0), st.just([]), st.floats(0.0, 2.0)),
)
# 1.6 s ahead of the time passed, then two more in real time after it: a run of three (on ticks)
_RUN_OF_NEW_IDS = [
    ("jump", 1.6, [(i, 0.0, 0.0) for i in range(4)], 0.0),
    ("frame", 0.4, [(i, 0.0, 0.0) for i in range(4, 8)], 0.4),
    ("frame", 0.4, [(i, 0.0, 0.0) for i in range(8, 12)], 0.4),
]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(event, min_size=1, max_size=40), st.booleans())
# a run ahead, each frame with 4 new ids, beside 4 live tracks: taken in turn within max_tracks
@example([("frame", 0.4, [(i, 0.0, 0.0) for i in range(20, 24)], 0.4), *_RUN_OF_NEW_IDS], True)
@example([("frame", 1.5, [(1, 0.0, 0.0)], 0.0)] * 8 + [("back", 30.0, [], 0.0)], True)
def test_random_streams_never_raise_and_keep_the_table_consistent(random_model, events, arrivals):
    engine = SceneEngine(random_model, EngineConfig(samples=2, pred_len=3, max_tracks=8))
    t = came = 0.0
    for kind, dt, dets, waited in events:
        if kind == "back":
            t = max(0.0, t - dt)
        else:
            t += dt if kind in ("frame", "jump") else 0.0
        came += waited
        r = engine.push(t, dets, arrived_s=came if arrivals else None)
        assert r.accepted or r.reason in (*REJECT_REASONS, HELD)
        for p in r.predictions:
            assert np.isfinite(p.samples).all()
            assert (p.history_len >= 2).all() and (p.history_len <= 8).all()
            assert len(set(p.track_ids)) == len(p.track_ids)
        _assert_consistent(engine)


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


@pytest.mark.slow
def test_memory_stays_bounded_with_100k_ids(random_model):
    cfg = EngineConfig(samples=1, pred_len=1, max_tracks=500, track_timeout_s=0.8)
    engine = SceneEngine(random_model, cfg)
    per_frame, life, total = 100, 2, 100_000
    for k in range(total // per_frame + life):
        ids = [j for j in range((k - life + 1) * per_frame, (k + 1) * per_frame) if 0 <= j < total]
        r = engine.push(0.4 * k, [(j, 0.1 * j % 50, 0.4 * k % 50) for j in ids])
        assert r.accepted, r.detail
        if k == 100:
            rss_warm = _rss_bytes()
        assert len(engine.tracks) <= (life + 2) * per_frame  # live + lingering until timeout
    assert engine.counters["tracks_started"] == total
    assert _rss_bytes() - rss_warm < 20 * 2**20  # no growth with ids churned
    for k in range(1, 5):  # everyone times out
        engine.push(0.4 * (total // per_frame + life + k), [])
    assert not engine.tracks and len(engine._free_slots) == cfg.max_tracks


# ---- transfer variants (issue 12) ------------------------------------------------------------


def _variant(seed: int, **kw):
    from starnetd.config import ModelConfig
    from starnetd.model.starnet import StarNet

    torch.manual_seed(seed)
    model = StarNet(ModelConfig(**kw)).eval()
    if model.per_agent:  # Wm starts at 0: give the feature a say
        with torch.no_grad():
            model.agent_out.weight.normal_(0, 0.3)
    return model


@pytest.mark.slow
@pytest.mark.parametrize(
    "kw,every",
    [
        (dict(host_frame="agent", hub_input="bump", agent_feature="bump"), 1),
        (dict(host_frame="agent", hub_input="bump"), 5),
        (dict(host_frame="agent", hub_input="bump", agent_feature="bump-gated"), 9),
        (dict(host_frame="agent", hub_input="bump", agent_feature="local"), 3),
    ],
)
def test_replay_equals_batch_for_the_transfer_variants(zara1_test, kw, every):
    model = _variant(7, **kw)
    preds = replay_recording(
        SceneEngine(model, EngineConfig(max_tracks=500, decoder_gemm=FLOAT32)), zara1_test[0]
    )
    worst = 0.0
    for w in data.windows(zara1_test)[::every]:
        diff = np.abs(_batch_samples(model, w) - streamed_samples(preds, w))
        worst = max(worst, float(diff[:, :, w.target].max()))
    assert worst < 1e-5, worst


@pytest.mark.slow
def test_replay_equals_batch_with_learned_hypotheses_and_their_weights(zara1_test):
    """Issue 12: a model with K learned hypotheses, decoding in the heading frame, streams the
    batch model's K trajectories and its weights [N, K] (non-negative, rows summing to 1) to
    1e-5."""
    model = _variant(
        11, host_frame="agent", agent_feature="bump", hypotheses=20, decoder_frame="heading"
    )
    with torch.no_grad():  # an untrained head gives nearly flat weights: make them differ
        model.weight_head[-1].weight.normal_(0, 1.0)
    preds = replay_recording(
        SceneEngine(model, EngineConfig(max_tracks=500, decoder_gemm=FLOAT32)), zara1_test[0]
    )
    worst_samples = worst_weights = largest = 0.0
    for w in data.windows(zara1_test)[::4]:
        diff = np.abs(_batch_samples(model, w) - streamed_samples(preds, w))
        worst_samples = max(worst_samples, float(diff[:, :, w.target].max()))
        with torch.no_grad():
            batch_weights = model.hypothesis_weights(model.encode(collate([w])).enc_state[0])
        streamed = streamed_weights(preds, w)  # [A, K]
        assert streamed.min() >= 0 and np.allclose(streamed.sum(1), 1, atol=1e-6)
        largest = max(largest, float(streamed.max()))
        worst_weights = max(worst_weights, float(np.abs(batch_weights.numpy() - streamed).max()))
    assert worst_samples < 1e-5, worst_samples
    assert worst_weights < 1e-5, worst_weights
    assert largest > 2 / 20  # the head decides: not all 1 / K


@pytest.mark.parametrize("feature", ["bump", "local"])
def test_a_bridged_gap_reads_as_the_interpolated_positions_for_a_per_agent_model(feature):
    """With the hub blind (W1 = 0) a lone walker missing for a tick is predicted exactly as if
    it had been seen at the interpolated position: the bridged rows get their host origins and
    their (lone: 0) feature as observed rows do."""
    model = _variant(9, host_frame="agent", hub_input="bump", agent_feature=feature)
    with torch.no_grad():
        model.crowd_embed.weight.zero_()
    cfg = EngineConfig(samples=3, max_gap_ticks=2)
    path = [(0.4 * k, [(1, 0.3 * k, 0.5 - 0.1 * k)]) for k in range(12)]  # on a line
    gap = [(t, [] if k in (4, 5) else dets) for k, (t, dets) in enumerate(path)]  # unseen
    seen = _run(SceneEngine(model, cfg), path)
    bridged_engine = SceneEngine(model, cfg)
    bridged = _run(bridged_engine, gap)
    assert bridged_engine.counters["ticks_bridged"] == 2
    assert set(bridged) == set(seen) - {4, 5}
    for tick in bridged:
        assert np.abs(bridged[tick].samples - seen[tick].samples).max() < 1e-5, tick


def test_a_bridged_track_reads_the_neighbours_observed_at_the_missed_ticks():
    """agent_feature "local": a track bridged through missed ticks reads the people observed
    at those ticks (their positions and displacements), as if it had been seen there. Walkers
    1 and 3 walk straight lines (their interpolated positions are their true ones), each 1 m
    from a wiggling walker (2, 4); 1 and 3 are 10 m apart. Bridged together (1 unseen at
    ticks 4 and 5, 3 at tick 5 only: one neighbour search per missed tick serves both), each
    one's encoder state after the gap is that of the run where it was seen, and differs from a
    run where its neighbour was gone during the gap too. (Encoder states, not predictions:
    those read the neighbours' predicted paths, and a neighbour's own state saw the walker in
    one run and not in the other.)"""
    model = _variant(9, host_frame="agent", hub_input="bump", agent_feature="local")
    with torch.no_grad():
        model.crowd_embed.weight.zero_()  # the hub blind: only the local feature sees anyone
    cfg = EngineConfig(samples=3, max_gap_ticks=2, decoder_gemm=FLOAT32)

    def frame(k: int) -> list:
        wiggle = 0.2 * math.sin(k)
        return [
            (1, 0.3 * k, 0.5),
            (2, 0.3 * k + wiggle, 1.5),
            (3, 0.3 * k, 10.5),
            (4, 0.3 * k - wiggle, 11.5),
        ]

    def states(gone: dict) -> dict:
        engine = SceneEngine(model, cfg)
        for k in range(8):
            engine.push(0.4 * k, [d for d in frame(k) if d[0] not in gone.get(k, ())])
        return {tid: engine._enc_h[engine.tracks[tid].slot].clone() for tid in (1, 3)}

    seen = states({})
    bridged = states({4: {1}, 5: {1, 3}})
    alone = states({4: {1, 2}, 5: {1, 2, 3, 4}})
    for tid in (1, 3):
        assert (bridged[tid] - seen[tid]).abs().max() < 1e-5, tid
        assert (bridged[tid] - alone[tid]).abs().max() > 1e-4, tid
