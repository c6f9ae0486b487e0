"""The daemon in-process, without a network: supervision, resource bounds, queries (issue 11)."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import zenoh

from starnetd.config import ConfigError, DaemonConfig, EngineConfig, ZenohConfig
from starnetd.engine.cpu import sched_idle_reversible
from starnetd.engine.streaming import SceneEngine
from starnetd.model.checkpoint import load_model
from starnetd.serve import daemon as daemon_module
from starnetd.serve.admission import Admission
from starnetd.serve.daemon import (
    EXIT_CONFIG,
    EXIT_OK,
    EXIT_WORKER,
    STAGES,
    Daemon,
    SceneRouting,
    scene_shares,
    supervise,
    tick_threads,
    worker_of,
)
from starnetd.serve.inbox import Frame
from starnetd.serve.transport import DaemonTransport, Holder
from starnetd.session import open_session
from starnetd.tools.loopback import loopback_endpoint
from starnetd.wire.messages import (
    Detections,
    decode_predictions,
    encode_detections,
)

MODEL = Path(__file__).resolve().parents[2] / "models" / "starnet-zara1.pt"


class RecordingTransport:
    """The daemon's transport seam without a network: what would be published is kept."""

    instance = "unit"

    def __init__(self):
        self.published: list[str] = []  # scenes, one per full-tier message
        self.full: list[bytes] = []  # the full-tier messages
        self.subscribed = {"full"}  # the tiers someone subscribes to
        self.closed_at: float | None = None
        self.leaving = False
        self.elder: Holder | None = None  # another daemon answering for our name

    def open(self, *callbacks, leaving_grace_s: float = 0.0) -> None:
        pass

    def elder_twin(self) -> Holder | None:
        return self.elder

    def wanted_tiers(self, scene: str, tiers: tuple[str, ...]) -> tuple[str, ...]:
        return tuple(t for t in tiers if t in self.subscribed)

    def publish(self, scene: str, payload: bytes, tier: str = "full") -> None:
        if tier == "full":
            self.published.append(scene)
            self.full.append(payload)

    def forget_scene(self, scene: str) -> None:
        pass

    def close(self) -> None:
        self.closed_at = self.closed_at or time.monotonic()


@pytest.fixture(scope="module")
def model_and_meta():
    return load_model(MODEL)


def make_daemon(model_and_meta, **cfg) -> tuple[Daemon, RecordingTransport]:
    """Lossless unless told otherwise: every frame decoded, so counts do not depend on speed."""
    cfg.setdefault("lossless", True)
    model, meta = model_and_meta
    transport = RecordingTransport()
    return Daemon(DaemonConfig(model_path=str(MODEL), **cfg), model, meta, transport), transport


def put(daemon: Daemon, scene: str, k: int, ids=(1, 2)) -> None:
    """Frame k of a small scene, as Zenoh's thread would hand it over."""
    xy = np.array([[0.4 * k + i, 0.3 * k] for i, _ in enumerate(ids)])
    payload = encode_detections(0.4 * k, list(ids), xy)
    daemon._on_detection(scene, len(payload), lambda: payload)


def wait_until(predicate, timeout_s: float = 30.0, what=""):
    """predicate()'s first true result within timeout_s; else fails with ``what`` (a callable
    is called then: a status, say, to show why)."""
    deadline = time.monotonic() + timeout_s
    while not (result := predicate()):
        assert time.monotonic() < deadline, (what() if callable(what) else what) or predicate
        time.sleep(0.02)
    return result


def walking(stamp_s: float, ids=(1, 2)) -> Detections:
    """Tracks ``ids`` at x = stamp_s (a walk along x at 1 m/s), y = 0, 1, ..."""
    return Detections(stamp_s, list(ids), np.array([[stamp_s, float(i)] for i in range(len(ids))]))


def walking_frame(scene: str, stamp_s: float, came_s: float, ids=(1, 2)) -> Frame:
    """``walking`` as Zenoh's thread hands it over, come at came_s (monotonic s), whatever
    the test's own pace."""
    det = walking(stamp_s, ids)
    came = int(came_s * 1e9)
    return Frame(scene, encode_detections(stamp_s, det.ids, det.xy), came, came, "msgpack")


def settled(daemon: Daemon, frames: int):
    """The status once every one of ``frames`` is accepted or rejected (or None)."""
    status = daemon.status()
    done = status["frames_accepted"] + status["frames_rejected"]
    return status if done >= frames and status["inbox"]["depth"] == 0 else None


def gate_pushes(monkeypatch) -> tuple[threading.Event, threading.Event]:
    """SceneEngine.push held until ``gate`` is set; ``entered`` once a push waits there (the
    frames put meanwhile wait behind it in the inbox)."""
    gate, entered = threading.Event(), threading.Event()

    def hold() -> None:
        entered.set()
        assert gate.wait(30)

    before_each_push(monkeypatch, hold)
    return gate, entered


def count_decodes(daemon: Daemon) -> list[float]:
    """The daemon's detections decoder wrapped: -> the stamps it decoded, in order."""
    decodes: list[float] = []
    real_decode = daemon.decoders["msgpack"]

    def decode(payload, **limits):
        det = real_decode(payload, **limits)
        decodes.append(det.stamp_s)
        return det

    daemon.decoders["msgpack"] = decode
    return decodes


def before_each_push(monkeypatch, look) -> list:
    """SceneEngine.push wrapped: ``look()`` is called as each tick starts (on the worker's
    thread); -> the list of what it returned, one per tick."""
    seen: list = []
    real_push = SceneEngine.push

    def push(self, *args, **kwargs):
        seen.append(look())
        return real_push(self, *args, **kwargs)

    monkeypatch.setattr(SceneEngine, "push", push)
    return seen


def names_owned(worker: int, workers: int, count: int, prefix: str) -> list[str]:
    names = (f"{prefix}{i}" for i in range(10_000))
    return [n for n in names if worker_of(n, workers) == worker][:count]


def test_a_full_worker_evicts_its_longest_idle_scene_but_never_an_active_one(model_and_meta):
    """max_scenes 4 over 2 workers: 2 each. Newcomers evict scenes idle longer than
    track_timeout_s; while every held scene is active, a flood of new names is refused."""
    assert scene_shares(5, 2) == [3, 2] and scene_shares(4, 4) == [1, 1, 1, 1]
    daemon, transport = make_daemon(model_and_meta, workers=2, max_scenes=4)
    timeout_s = daemon.engine_cfg.track_timeout_s
    old = names_owned(0, 2, 2, "old") + names_owned(1, 2, 2, "old")
    new = names_owned(0, 2, 2, "new") + names_owned(1, 2, 2, "new")
    flood = names_owned(0, 2, 3, "flood") + names_owned(1, 2, 3, "flood")
    daemon.start()
    try:
        for scene in old:
            for k in range(3):
                put(daemon, scene, k)
        wait_until(lambda: settled(daemon, 12))
        quiet_from = time.monotonic()
        # the behaviour is time-based: the old scenes must have been idle track_timeout_s
        wait_until(lambda: time.monotonic() - quiet_from > timeout_s + 0.1)
        for scene in new:
            for k in range(3):
                put(daemon, scene, k)
        for scene in flood:  # right after: every held scene is active
            put(daemon, scene, 0)
        status = wait_until(lambda: settled(daemon, 12 + 12 + 6))
    finally:
        daemon.stop(2.0)
    assert status["frames_received"] == 30 and status["frames_accepted"] == 24
    assert status["rejected_by_reason"] == {"too_many_scenes": 6}
    assert status["scenes"] == 4 and status["scenes_evicted"] == 4
    assert set(daemon.latest) == set(new) and set(transport.published) == set(old + new)


def test_pinned_scenes_go_to_their_worker_and_the_others_to_the_workers_no_pin_names(
    model_and_meta,
):
    """worker_scenes: a large scene's worker does not preempt its ticks, so a deployment pins
    its large scenes to a worker of their own; every other scene keeps off that worker."""
    daemon, _ = make_daemon(
        model_and_meta, workers=3, worker_scenes=("plaza/**=0", "plaza/north=2", "gate=2")
    )
    routing = daemon.routing
    # "plaza/north=2" comes after "plaza/**=0": the first pin that includes a scene decides
    assert [routing.worker_of(s) for s in ("plaza/north", "plaza/a/b", "gate")] == [0, 0, 2]
    others = [f"robot{i}" for i in range(40)]
    assert {routing.worker_of(s) for s in others} == {1}  # the one worker no pin names
    # with every worker named, the others are hashed over all of them
    everyone = SceneRouting(DaemonConfig(workers=2, worker_scenes=("a=0", "b=1")))
    assert {everyone.worker_of(s) for s in others} == {0, 1}
    daemon.start()
    try:
        for scene in ("plaza/east", "plaza/west", "robot1", "robot2", "gate"):
            for k in range(3):
                put(daemon, scene, k)
        status = wait_until(lambda: settled(daemon, 15))
    finally:
        daemon.stop(2.0)
    assert [w["scenes"] for w in status["worker_status"]] == [2, 2, 1]
    for bad, needle in (
        (("plaza/**",), "expected '<key expression>=<worker index>'"),
        (("plaza/**=3",), "below workers (3)"),
        (("/plaza=0",), "not a key expression"),
    ):
        with pytest.raises(ConfigError, match=re.escape(needle)):
            DaemonConfig(workers=3, worker_scenes=bad)
    with pytest.raises(ConfigError, match="worker_scenes"):
        SceneRouting(DaemonConfig(workers=3, worker_scenes=("plaza?=0",)))


def test_a_small_tick_of_an_idle_worker_runs_on_one_thread_a_busy_workers_on_all(
    model_and_meta, monkeypatch
):
    """DaemonConfig.cold_after_s / cold_one_thread_below (tick_threads), and in a worker: the
    threads each tick ran on, as the engine's push saw them. The idle times are chosen so that
    no machine's speed changes the outcome: 0 s (every tick is cold) and an hour (only the
    first, after no tick at all)."""
    two = DaemonConfig(torch_threads=2)
    assert tick_threads(two, tracks=10, idle_s=1.0) == 1
    assert tick_threads(two, tracks=10, idle_s=0.01) == 2  # busy: every thread
    assert tick_threads(two, tracks=100, idle_s=1.0) == 2  # large enough to split
    assert tick_threads(DaemonConfig(torch_threads=2, cold_one_thread_below=0), 10, 1.0) == 2
    assert tick_threads(DaemonConfig(torch_threads=1), tracks=10, idle_s=1.0) == 1
    seen = before_each_push(monkeypatch, torch.get_num_threads)
    threads = torch.get_num_threads()
    try:
        for cold_after_s, expected in ((0.0, [1, 1, 1]), (3600.0, [1, 2, 2])):
            seen.clear()
            daemon, _ = make_daemon(model_and_meta, torch_threads=2, cold_after_s=cold_after_s)
            daemon.start()
            try:
                for k in range(3):
                    put(daemon, "s", k)
                status = wait_until(lambda d=daemon: settled(d, 3))
            finally:
                daemon.stop(2.0)
            assert seen == expected, cold_after_s
            assert status["ticks_cold_one_thread"] == expected.count(1)
            assert status["torch_threads"] == 2
    finally:
        torch.set_num_threads(threads)


def run_four_frames(daemon: Daemon, look=lambda: None) -> tuple[dict, object]:
    """Frames 0-3 of a small scene through ``daemon``; -> its status once all are handled,
    and what ``look()`` returned then, before the stop (whose workers' helpers end with them)."""
    threads = torch.get_num_threads()
    daemon.start()
    try:
        for k in range(4):
            put(daemon, "s", k)
        return wait_until(lambda: settled(daemon, 4)), look()
    finally:
        daemon.stop(2.0)
        torch.set_num_threads(threads)


@pytest.mark.parametrize("enabled", [True, False])
def test_a_workers_helpers_rest_at_sched_idle_between_its_ticks(
    model_and_meta, native_kernels, sched_idle_threads, monkeypatch, enabled
):
    """DaemonConfig.helpers_sched_idle: a 2-thread worker's helper is at SCHED_IDLE between its
    2-thread ticks (seen as the worker sets it back) and after the last, and no thread of the
    process is during a tick (as the engine's push sees it), so a tick never runs starved.
    The first tick, cold (cold_after_s: an hour, so only it), runs on one thread and leaves
    the policies alone. Off: nothing changes."""
    assert sched_idle_reversible(), "needs CAP_SYS_NICE or RLIMIT_NICE 20 (ulimit -e 20)"
    baseline = sched_idle_threads()
    during = before_each_push(monkeypatch, lambda: sched_idle_threads() - baseline)
    real_set = daemon_module._SceneWorker._set_helpers_idle
    policy_calls: list[tuple[bool, int]] = []  # (idle?, threads at SCHED_IDLE just before)

    def set_helpers_idle(self, idle: bool) -> None:
        policy_calls.append((idle, len(sched_idle_threads() - baseline)))
        real_set(self, idle)

    monkeypatch.setattr(daemon_module._SceneWorker, "_set_helpers_idle", set_helpers_idle)
    daemon, _ = make_daemon(
        model_and_meta, torch_threads=2, cold_after_s=3600.0, helpers_sched_idle=enabled
    )
    status, resting = run_four_frames(daemon, lambda: sched_idle_threads() - baseline)
    assert status["frames_accepted"] == 4 and status["ticks_cold_one_thread"] == 1, status
    assert during == [set()] * 4
    if enabled:  # ticks 2-4: back before each (the helper idle from tick 3 on), idle after
        assert policy_calls == [(False, 0), (True, 0), (False, 1), (True, 0), (False, 1), (True, 0)]
    else:
        assert policy_calls == []
    assert len(resting) == (1 if enabled else 0), resting
    assert daemon.workers[0].thread.native_id not in resting  # the worker itself never
    assert status["helpers_sched_idle"] == ("on" if enabled else "off: helpers_sched_idle = false")
    assert status["helper_policy_failures"] == 0


@pytest.mark.parametrize(
    "refuses, threads, failures",
    [
        ("idle", [1, 2, 2, 2], 1),  # off for the worker, its helpers back: ticks on two threads
        # a helper may stay at SCHED_IDLE: from the tick that finds it on, one thread
        ("back", [1, 2, 1, 1], 1),
    ],
)
def test_a_helper_that_refuses_a_policy_turns_it_off_for_its_worker(
    model_and_meta, native_kernels, monkeypatch, refuses, threads, failures
):
    """A kernel that reports a helper it could not change (refusing SCHED_IDLE, or the way
    back): the worker stops changing policies, counts it, and, where a helper may be left at
    SCHED_IDLE, runs its ticks on one thread; status says so. The frames are all predicted."""
    calls: list[bool] = []
    resting = [0]  # helpers the fake has at SCHED_IDLE

    def refusing_kernel(idle: bool) -> int:  # -> helpers it could not change, as the kernel's
        calls.append(idle)
        if idle:
            if refuses == "idle":
                return 1
            resting[0] = 1
            return 0
        if refuses == "back":
            return resting[0]  # still at SCHED_IDLE
        resting[0] = 0
        return 0

    monkeypatch.setattr(daemon_module, "_helpers_sched_idle_kernel", lambda d: refusing_kernel)
    seen = before_each_push(monkeypatch, torch.get_num_threads)
    daemon, _ = make_daemon(model_and_meta, torch_threads=2, cold_after_s=3600.0)
    status, _ = run_four_frames(daemon)
    assert status["frames_accepted"] == 4 and status["internal_errors"] == 0, status
    assert seen == threads
    assert calls == [False, True, False]  # "back": the third finds the helper stuck
    assert status["helper_policy_failures"] == failures
    assert status["helpers_sched_idle"].startswith("off in worker(s) [0]: a helper refused")
    alone = "; worker(s) [0] tick on one thread" in status["helpers_sched_idle"]
    assert alone == (refuses == "back"), status["helpers_sched_idle"]


def test_helpers_rest_only_where_the_process_may_set_them_back(native_kernels):
    """Without CAP_SYS_NICE (dropped by setpriv; it needs CAP_SETPCAP to) and with RLIMIT_NICE
    0 (prlimit), a thread cannot leave SCHED_IDLE (sched(7)); a helper that could not come
    back would be starved for good on a busy host, so the daemon leaves them be: the feature
    is off. The RLIMIT_NICE >= 20 way (deploy/starnetd.service: LimitNICE=+0) needs
    CAP_SYS_RESOURCE to set up, which the machines here lack; with CAP_SYS_NICE it is "on"
    (the test above)."""
    script = (
        "from starnetd.config import DaemonConfig\n"
        "from starnetd.serve.daemon import helpers_sched_idle_state\n"
        "print(helpers_sched_idle_state(DaemonConfig(torch_threads=2), 'native'))\n"
    )
    drop = ["setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice"]
    out = subprocess.run(
        ["prlimit", "--nice=0", *drop, sys.executable, "-c", script],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    assert (
        out.stdout.strip()
        == "off: no right to leave SCHED_IDLE (RLIMIT_NICE < 20, no CAP_SYS_NICE)"
    )


def test_a_worker_expects_a_large_scenes_next_frame_at_its_mean_interval(model_and_meta):
    """keep-warm's clock: arrival times (monotonic s) of a large scene's frames -> when the
    next is due; a scene that shrinks below keep_warm_tracks is no longer waited for."""
    daemon, _ = make_daemon(model_and_meta, torch_threads=2, keep_warm_tracks=100)
    worker = daemon.workers[0]
    lead = daemon.cfg.keep_warm_s
    assert lead == 0.015
    worker._note_arrival("s", 200, 10.0)
    assert worker._next_due(10.0) is None  # one frame: no interval yet
    worker._note_arrival("s", 200, 10.4)
    assert worker._next_due(10.4) == pytest.approx(10.8)
    worker._note_arrival("s", 200, 11.0)  # interval 0.8 x 0.4 + 0.2 x 0.6
    assert worker._next_due(11.0) == pytest.approx(11.0 + 0.44)
    worker._note_arrival("t", 150, 11.0)
    worker._note_arrival("t", 150, 11.1)
    assert worker._next_due(11.1) == pytest.approx(11.2)  # the earliest of the large scenes
    worker._note_arrival("t", 99, 11.15)  # below keep_warm_tracks: no longer waited for
    assert worker._next_due(11.0) == pytest.approx(11.44)
    # a scene whose frame is late past its window holds the others' back no longer
    worker._note_arrival("u", 150, 10.0)
    worker._note_arrival("u", 150, 11.0)
    assert worker._next_due(11.3) == pytest.approx(11.44)  # u's 12.0 is later
    assert worker._next_due(11.46) == pytest.approx(12.0)  # s's window (to 11.455) passed
    assert worker._next_due(12.1) is None
    worker._given_up = worker._next_due(11.3)  # s's (11.44) stalled: u's is next, not none
    assert worker._next_due(11.3) == pytest.approx(12.0)
    worker._given_up = None
    # frames faster than every 4 keep_warm_s: the window would be most of the interval
    worker._note_arrival("fast", 150, 20.0)
    worker._note_arrival("fast", 150, 20.05)
    assert worker._next_due(20.05) is None


def through_a_window_due_now(daemon: Daemon, counted: str | None) -> dict:
    """Frames 0 and 1 of a "large" scene (keep_warm_tracks = 1), then its clock set as
    _note_arrival would after frames every 120 s, the last 90 s ago (its next frame due now),
    a wait for status[counted] >= 1 (if given), and frame 2; -> the status once all three
    are handled."""
    threads = torch.get_num_threads()
    daemon.start()
    try:
        put(daemon, "s", 0)
        put(daemon, "s", 1)
        wait_until(lambda: settled(daemon, 2))
        daemon.workers[0]._large_arrivals["s"] = (time.monotonic() - 90.0, 120.0)
        if counted:
            wait_until(lambda: daemon.status()[counted] >= 1, what=f"no {counted}")
        put(daemon, "s", 2)
        return wait_until(lambda: settled(daemon, 3))
    finally:
        daemon.stop(2.0)
        torch.set_num_threads(threads)


@pytest.mark.parametrize(
    "cfg, windows",
    [
        ({"torch_threads": 2, "keep_warm_s": 30.0}, True),
        ({"torch_threads": 2, "keep_warm_s": 0.0}, False),
        ({"torch_threads": 1, "keep_warm_s": 30.0}, False),
    ],
)
def test_an_idle_worker_keeps_its_cores_awake_before_a_large_scenes_next_frame(
    model_and_meta, native_kernels, cfg, windows
):
    """A "large" scene (keep_warm_tracks = 1) whose next frame is due now (its clock set as
    _note_arrival would after frames every 120 s, the last 90 s ago; the clock itself is the
    test above): the worker waits in a keep-warm window of +- 30 s, whatever the machine's
    speed, in slices between which its status stays current; a frame put then is handled,
    and the stop ends the window. Off with keep_warm_s = 0 or one torch thread."""
    daemon, _ = make_daemon(model_and_meta, keep_warm_tracks=1, **cfg)
    status = through_a_window_due_now(daemon, "keep_warm_windows" if windows else None)
    assert status["frames_accepted"] == 3 and status["internal_errors"] == 0, status
    assert (status["keep_warm_windows"] > 0) == windows, status["keep_warm_windows"]


def test_a_keep_warm_window_whose_regions_stall_is_given_up(model_and_meta, monkeypatch):
    """keep_awake calls that take longer than KEEP_WARM_STALL_S past the window's first (a
    region waiting for a helper kept from its core; here a fake that sleeps 3x as long): the
    KEEP_WARM_STALLS-th ends the window for good, counted; the next frame is handled as ever."""
    calls: list[float] = []

    def stalling_keep_awake(us: int) -> int:  # -> the µs it took
        calls.append(us)
        time.sleep(3 * daemon_module.KEEP_WARM_STALL_S)
        return int(3e6 * daemon_module.KEEP_WARM_STALL_S)

    monkeypatch.setattr(daemon_module, "_keep_awake_kernel", lambda d: stalling_keep_awake)
    daemon, _ = make_daemon(model_and_meta, torch_threads=2, keep_warm_s=30.0, keep_warm_tracks=1)
    status = through_a_window_due_now(daemon, "keep_warm_stalls")
    assert status["frames_accepted"] == 3 and status["internal_errors"] == 0, status
    # one window, given up at its third call (the first wakes the cores and may be slow, the
    # second is its first stall);
    # frame 2 then moved the next due time ~100 s ahead: no window since
    assert (status["keep_warm_windows"], status["keep_warm_stalls"]) == (1, 1), status
    assert len(calls) == 1 + daemon_module.KEEP_WARM_STALLS


def test_one_frame_stamped_ahead_of_its_scene_is_held_then_refused_not_taken(model_and_meta):
    """Not lossless: the daemon gives the engine each frame's arrival time, and a frame whose
    stamp ran 9 s ahead of the time that passed (max_clock_lead_s) does not move the clock."""
    daemon, _ = make_daemon(model_and_meta, lossless=False)
    worker = daemon.workers[0]
    spoof = encode_detections(0.4 * 6 + 9.0, [7], np.array([[50.0, 50.0]]))
    base_ns = time.monotonic_ns() - 30 * 10**9  # frames that came in real time, to now

    def handle(payload: bytes, came_s: float) -> None:  # when it came, whatever the test's pace
        came = base_ns + int(came_s * 1e9)
        worker._handle(Frame("a", payload, came, came, "msgpack"), ())

    for k in range(20):
        xy = np.array([[0.4 * k, 0.3 * k], [0.4 * k + 1, 0.3 * k]])
        handle(encode_detections(0.4 * k, [1, 2], xy), 0.4 * k)
        if k == 6:
            handle(spoof, 0.4 * k + 0.01)
    worker._refresh_part(force=True)
    status = daemon.status()
    assert status["frames_accepted"] == 20 and status["frames_held"] == 0
    assert status["rejected_by_reason"] == {"future_timestamp": 1}
    latest = daemon.latest["a"].pred  # the real clock went on to its last frame
    assert latest.scene_tick == 19 and sorted(latest.track_ids) == [1, 2]


def test_a_backlog_skips_a_ticks_decode_only_for_a_newer_frame_that_completes_a_later_tick(
    model_and_meta, monkeypatch
):
    """Not lossless. A tracker at 10 Hz sends four frames a tick: a newer frame waiting that
    completes no tick does not make the tick's predictions stale. Each frame is decoded once,
    the newest of a backlog ahead of its turn."""
    daemon, transport = make_daemon(model_and_meta, lossless=False)
    decodes = count_decodes(daemon)
    gate, entered = gate_pushes(monkeypatch)
    stamps = [0.0, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]  # ticks 0, 1 (and three more), 2 (and one)

    def put_at(stamp):
        payload = encode_detections(stamp, [1, 2], np.array([[stamp, 0.0], [stamp, 1.0]]))
        daemon._on_detection("a", len(payload), lambda: payload)

    daemon.start()
    try:
        put_at(stamps[0])
        assert entered.wait(30)  # the worker is in frame 0's push: the rest wait behind it
        for stamp in stamps[1:]:
            put_at(stamp)
        gate.set()
        status = wait_until(lambda: settled(daemon, len(stamps)))
    finally:
        gate.set()
        daemon.stop(2.0)
    assert status["frames_accepted"] == len(stamps) and status["frames_held"] == 0, status
    assert sorted(decodes) == stamps  # each once: 0.9 was decoded ahead, as 0.4's newest
    # tick 1 (0.4) was stale on arrival, its newest waiting frame (0.9) completing tick 2; on
    # the old rule (any newer frame) 0.8 skipped tick 2's decode too, for 0.9
    ticks = [decode_predictions(m).tick for m in transport.full]
    assert ticks and ticks[-1] == 2 and 1 not in ticks, ticks
    assert status["skipped_decodes"] == 1, status


@pytest.mark.parametrize(
    "behind, accepted, cfg",
    [
        ([(0.8, [1, 2], [[1e9, 0.0], [0.8, 1.0]])], 2, {}),  # absurd_coordinate
        ([(0.8, [1, 1], [[0.8, 0.0], [0.8, 1.0]])], 2, {}),  # duplicate_id
        ([(6.0, [9], [[50.0, 50.0]])], 2, {}),  # 5.6 s ahead of the time passed: held
        # a frame in between (tick 2, taken) adds track 3, the newest (within tick 2) brings
        # track 4: one too many
        (
            [
                (0.8, [1, 2, 3], [[0.8, 0.0], [0.8, 1.0], [0.8, 2.0]]),
                (0.9, [1, 2, 4], [[0.9, 0.0], [0.9, 1.0], [0.9, 3.0]]),
            ],
            3,
            {"max_tracks": 3},
        ),
    ],
    ids=["refused", "duplicate", "held", "too-many-tracks-by-then"],
)
def test_newer_frames_the_engine_would_not_take_skip_no_decode(
    model_and_meta, monkeypatch, behind, accepted, cfg
):
    """Not lossless. Frames waiting behind tick 1's, the newest completing a later tick, but
    one of which the engine refuses or holds when its turn comes, supersede nothing: tick 1
    is decoded and published."""
    daemon, transport = make_daemon(
        model_and_meta, lossless=False, engine=EngineConfig(**cfg) if cfg else EngineConfig()
    )
    gate, entered = gate_pushes(monkeypatch)

    def put(stamp, ids, xy):
        payload = encode_detections(stamp, ids, np.array(xy, dtype=np.float64))
        daemon._on_detection("a", len(payload), lambda: payload)

    frames = 2 + len(behind)

    def handled():
        s = daemon.status()
        done = s["frames_accepted"] + s["frames_rejected"] + s["frames_held"]
        return s if done == frames and s["inbox"]["depth"] == 0 else None

    daemon.start()
    try:
        put(0.0, [1, 2], [[0.0, 0.0], [0.0, 1.0]])
        assert entered.wait(30)  # the worker is in frame 0's push: the rest wait behind it
        put(0.4, [1, 2], [[0.4, 0.0], [0.4, 1.0]])  # tick 1, then the frames behind it
        for frame in behind:
            put(*frame)
        gate.set()
        status = wait_until(handled)
    finally:
        gate.set()
        daemon.stop(2.0)
    assert status["frames_accepted"] == accepted and status["skipped_decodes"] == 0, status
    assert 1 in [decode_predictions(m).tick for m in transport.full]


def test_a_steady_backlog_decodes_each_frame_once(model_and_meta, monkeypatch):
    """Not lossless. Each frame's handling sees a newer one come (put from inside its push):
    every frame is decoded ahead, as the newest, and that decode is kept for its turn, however
    many are kept at once."""
    daemon, _ = make_daemon(model_and_meta, lossless=False)
    decodes = count_decodes(daemon)
    # Each frame came at its stamp's pace (a tracker at 10 Hz, frames waiting since), whatever
    # the test's: put as fast as the worker goes, 3 s of stamps ran up to max_clock_lead_s
    # ahead of the time passed, and the frames held then depended on the machine's speed
    # (two held at the end, no third to confirm them: the wait below timed out under load).
    base_ns = time.monotonic_ns() - 10**10

    def put_at(k):  # 10 Hz: stamps 0.1 s apart, 0.4 s of them a tick
        stamp = round(0.1 * k, 6)
        payload = encode_detections(stamp, [1, 2], np.array([[stamp, 0.0], [stamp, 1.0]]))
        daemon.workers[0].inbox.put("a", payload, "msgpack", base_ns + int(stamp * 1e9))

    frames = 30
    sent = [0]
    real_push = SceneEngine.push

    def push(self, *args, **kwargs):
        for _ in range(2 if sent[0] < 10 else 1):  # a backlog of ten builds, then holds
            if sent[0] < frames:
                sent[0] += 1
                put_at(sent[0])
        return real_push(self, *args, **kwargs)

    monkeypatch.setattr(SceneEngine, "push", push)
    daemon.start()
    try:
        put_at(0)
        status = wait_until(lambda: settled(daemon, frames + 1), what=daemon.status)
    finally:
        daemon.stop(2.0)
    assert status["frames_accepted"] == frames + 1 and status["frames_held"] == 0, status
    assert sorted(decodes) == sorted(round(0.1 * k, 6) for k in range(frames + 1)), decodes
    assert not daemon.workers[0]._decoded_ahead  # nothing kept once nothing waits


def test_a_scene_that_takes_most_of_its_worker_waits_while_another_scene_has_a_frame(
    model_and_meta, monkeypatch
):
    """The worker charges each frame's handling to its scene (the inbox's order: test_inbox).
    Each of the hog's ticks puts its next frame and is made dearer, so that it takes all of
    the worker however busy the machine, for two seconds of it: its share then outlasts the
    waits below by far. Then, with its backlog waiting behind one of its frames, a light
    scene's frame goes first."""
    daemon, _ = make_daemon(model_and_meta)  # lossless: no frame decoded or dropped by speed
    order: list[str] = []
    gate, entered, feeding = threading.Event(), threading.Event(), threading.Event()
    gate.set()
    feeding.set()
    fed = [1]  # hog frames put
    real_push = SceneEngine.push

    def push(self, stamp_s, detections, **kwargs):
        hog = detections[0][0] == 7
        order.append("hog" if hog else "light")
        if hog:
            entered.set()
            gate.wait(30)
            if feeding.is_set():  # its next frame waits before this one is done
                put(daemon, "hog", fed[0], ids=(7, 8))
                fed[0] += 1
                time.sleep(0.05)
        return real_push(self, stamp_s, detections, **kwargs)

    monkeypatch.setattr(SceneEngine, "push", push)
    daemon.start()
    try:
        put(daemon, "hog", 0, ids=(7, 8))
        usage = daemon.workers[0].inbox.usage
        wait_until(lambda: fed[0] >= 40 and usage.share("hog") > 0.9, what="the hog's share")
        wait_until(lambda: daemon.status()["inbox"]["heavy_scenes"] == ["hog"])
        feeding.clear()
        wait_until(lambda: settled(daemon, fed[0]))  # (no push runs once it has settled)
        k = fed[0]
        handled = len(order)
        gate.clear()
        entered.clear()
        put(daemon, "hog", k, ids=(7, 8))
        assert entered.wait(30)  # the worker is in the hog's tick
        for j in range(1, 4):
            put(daemon, "hog", k + j, ids=(7, 8))
        put(daemon, "light", 0)
        gate.set()
        status = wait_until(lambda: settled(daemon, k + 5))
    finally:
        gate.set()
        daemon.stop(2.0)
    assert order[handled:] == ["hog", "light", "hog", "hog", "hog"], order[handled:]
    assert status["frames_accepted"] == k + 5 and status["frames_rejected"] == 0, status


class _OwnAllFleet:
    """A fleet of one that owns every scene (the worker's takeover path without a network)."""

    instance, leaving = "me", False

    def owner_of(self, scene):
        return "me"

    def released(self, scene):
        return None

    def members(self):
        return {"me"}

    def forget_released(self, scene):
        pass

    def announce_took(self, scene, tick):
        pass


def test_a_takeover_whose_first_frame_is_held_keeps_a_scene_that_can_be_forgotten(
    model_and_meta,
):
    """The engine rebuilt from the standby frames has a clock: a first live frame 100 s ahead
    is held, the engine kept (its state replayed), and the scene is forgotten when idle."""
    daemon, _ = make_daemon(model_and_meta)
    daemon.fleet = _OwnAllFleet()  # type: ignore[assignment]
    worker = daemon.workers[0]
    for k in range(10):  # frames kept while another member served the scene
        kept = Detections(stamp_s=0.4 * k, ids=[1], xy=np.array([[0.4 * k, 0.0]]))
        worker.standby.add("a", kept, 100 + 0.4 * k)
    payload = encode_detections(104.0, [1], np.array([[1.0, 0.0]]))
    now = time.monotonic_ns()
    worker._handle(Frame("a", payload, now, now, "msgpack"), ())
    assert list(worker.engines) == ["a"] and worker.engines["a"].held == 1
    worker._forget_idle_scenes(time.monotonic() + 1e6)  # no KeyError: it has an idle time
    retired = worker._retired  # its held frame refused when it was forgotten
    assert not worker.engines and retired["held"] == retired["held_resolved"] == 1


def test_an_exception_in_a_worker_is_counted_and_the_worker_goes_on(model_and_meta, monkeypatch):
    daemon, transport = make_daemon(model_and_meta)
    real_tick = SceneEngine._tick
    calls = {"n": 0}

    def flaky_tick(self, *args, **kwargs):  # inside push, after the frame passed its checks
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("injected fault")
        return real_tick(self, *args, **kwargs)

    monkeypatch.setattr(SceneEngine, "_tick", flaky_tick)
    daemon.start()
    try:
        for k in range(6):
            put(daemon, "a", k)
        # one status, every frame in it (a worker's part is refreshed at most every 0.2 s,
        # so the publications may run ahead of it)
        status = wait_until(
            lambda: (
                (s := settled(daemon, 6)) is not None
                and s["internal_errors"] == 1
                and len(transport.published) >= 3
                and s
            )
        )
        assert daemon.health() is None and status["worker_status"][0]["alive"]
        # the frame it failed on is accounted for
        assert status["rejected_by_reason"] == {"internal_error": 1}
        assert status["frames_accepted"] + status["frames_rejected"] == 6
        # the scene whose tick failed half-way started afresh, and predicts again
        assert status["scene_resets"] == {"clock": 0, "after_error": 1}
    finally:
        daemon.stop(2.0)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_dead_worker_withdraws_the_token_and_exits_with_exit_worker(model_and_meta, monkeypatch):
    daemon, transport = make_daemon(model_and_meta)

    def fatal(self, *args, **kwargs):
        raise SystemExit("not an Exception: the loop cannot catch it")

    monkeypatch.setattr(SceneEngine, "push", fatal)
    daemon.start()
    put(daemon, "a", 0)
    code = supervise(daemon, threading.Event(), poll_s=0.05)
    assert code == EXIT_WORKER and transport.closed_at is not None
    assert daemon.health() == "worker 0 died"


def test_an_elder_twin_found_makes_the_daemon_leave_with_exit_config(model_and_meta):
    """Two daemons named alike: the younger one's transport finds the elder (asked every
    TWIN_CHECK_S); the supervisor then aborts it (the token first) and exits 2, which a
    restart would not fix. Until then it serves as any daemon."""
    daemon, transport = make_daemon(model_and_meta)
    daemon.start()
    try:
        put(daemon, "a", 0)
        wait_until(lambda: daemon.status()["frames_received"] == 1)
        assert daemon.twin is None
        transport.elder = Holder(1, "e1de4")
        wait_until(lambda: daemon.twin is not None, what=lambda: daemon.status())
        assert "Zenoh id e1de4, which started first" in daemon.twin
        assert supervise(daemon, threading.Event(), poll_s=0.01) == EXIT_CONFIG
        assert transport.closed_at is not None and transport.leaving
    finally:
        daemon.stop(2.0)


def test_a_stopping_daemon_says_so_to_its_twins(model_and_meta):
    """From the start of stop() (a fleet's handover may take handover_timeout_s) its holder
    reply says leaving, so that a daemon started meanwhile under its name is not the one
    that goes."""
    daemon, transport = make_daemon(model_and_meta)
    daemon.start()
    assert not transport.leaving
    daemon.stop(2.0)
    assert transport.leaving


def test_a_stalled_worker_withdraws_the_token_and_exits_with_exit_worker(
    model_and_meta, monkeypatch
):
    """Over real Zenoh: a second session watches the token go when the worker hangs."""
    endpoint = loopback_endpoint()
    model, meta = model_and_meta
    cfg = DaemonConfig(
        model_path=str(MODEL),
        stall_timeout_s=0.5,
        instance="stall",
        zenoh=ZenohConfig(listen=(endpoint,)),
    )
    daemon = Daemon(cfg, model, meta, DaemonTransport(cfg.zenoh, cfg.keys, "stall"))
    release = threading.Event()

    def hang(self, *args, **kwargs):
        release.wait(60)
        raise RuntimeError("released")

    monkeypatch.setattr(SceneEngine, "push", hang)
    watcher = open_session(ZenohConfig(connect=(endpoint,), listen=("tcp/127.0.0.1:0",)))
    alive, gone = threading.Event(), threading.Event()

    def on_token(sample):
        (gone if sample.kind == zenoh.SampleKind.DELETE else alive).set()

    daemon.start()
    try:
        sub = watcher.liveliness().declare_subscriber("starnet/alive/stall", on_token, history=True)
        assert alive.wait(30)
        put(daemon, "a", 0)
        wait_until(lambda: daemon.status()["worker_status"][0]["last_progress_age_s"] > 0.3)
        code = supervise(daemon, threading.Event(), poll_s=0.05)
        assert code == EXIT_WORKER
        assert gone.wait(10), "the liveliness token was not withdrawn"
        assert "made no progress" in (daemon.health() or "")
        sub.undeclare()
    finally:
        release.set()
        watcher.close()
        daemon.transport.close()


def test_supervise_returns_ok_on_stop(model_and_meta):
    daemon, _ = make_daemon(model_and_meta)
    daemon.start()
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    assert supervise(daemon, stop, poll_s=0.05) == EXIT_OK


def test_idle_scenes_are_forgotten_on_a_timer_while_another_scene_streams(model_and_meta):
    idle_s = 0.5
    daemon, _ = make_daemon(model_and_meta, scene_idle_s=idle_s)
    daemon.start()
    try:
        put(daemon, "once", 0)
        wait_until(lambda: daemon.status()["scenes"] == 1)
        k = 0
        deadline = time.monotonic() + 30
        # the busy scene's inbox never stays empty for long: eviction must not wait for it
        while daemon.status()["scenes_forgotten"] == 0:
            assert time.monotonic() < deadline, daemon.status()
            put(daemon, "busy", k)
            last_put = time.monotonic()
            k += 1
            time.sleep(0.02)
        latest = set(daemon.latest)
        checked = time.monotonic()
        assert "once" not in latest
        # "busy" was idle less than idle_s (since last_put at most) unless this thread was
        # held up that long: then it may have been forgotten too, rightly
        if checked - last_put < idle_s:
            assert "busy" in latest
    finally:
        daemon.stop(2.0)


def test_admission_checks_size_scene_and_rate_before_the_payload_is_copied():
    now = [0.0]
    cfg = DaemonConfig(max_message_bytes=100, allowed_scenes=("site-a/**",), max_scene_rate_hz=2.0)
    gate = Admission(cfg, clock=lambda: now[0])
    assert gate.check("site-a/cam1", 500) == "too_large"
    assert gate.check("site-b/cam1", 10) == "scene_not_allowed"
    assert gate.check("", 10) == "bad_scene"
    # a wildcard names every scene it matches, even inside allowed_scenes
    wildcards = ("site-a/*", "site-a/**", "site-a/cam$*")
    assert [gate.check(s, 10) for s in wildcards] == ["bad_scene"] * 3
    # a name no watcher or log should carry: over 256 bytes, a control character, verbatim
    odd = ("site-a/" + "é" * 125, "site-a/cam\n1", "site-a/cam\x7f", "site-a/@cam")
    assert [gate.check(s, 10) for s in odd] == ["bad_scene"] * 4
    assert gate.check("site-a/" + "é" * 124, 10) is None  # 255 bytes
    assert [gate.check("site-a/cam1", 10) for _ in range(3)] == [None, None, "rate_limited"]
    now[0] += 0.5  # one more token
    assert gate.check("site-a/cam1", 10) is None and gate.check("site-a/cam1", 10)
    arrived, rejected = gate.snapshot()
    assert arrived == 16 and sum(rejected.values()) == 12

    daemon_reads = []
    daemon, _ = make_daemon(
        (None, {"dt_s": 0.4, "obs_len": 8, "pred_len": 12}), max_message_bytes=100
    )
    daemon._on_detection("a", 10_000, lambda: daemon_reads.append(1) or b"")
    assert not daemon_reads and daemon.status()["rejected_by_reason"] == {"too_large": 1}
    assert Admission(DaemonConfig(lossless=True)).rate_hz == 0.0


def test_queries_answer_summaries_to_wildcards_and_are_capped(model_and_meta):
    daemon, _ = make_daemon(model_and_meta, max_query_scenes=3)
    scenes = [f"q{i}" for i in range(5)]
    daemon.start()
    try:
        for k in range(3):
            for scene in scenes:
                put(daemon, scene, k)
        wait_until(lambda: len(daemon.latest) == 5 and settled(daemon, 15))
    finally:
        daemon.stop(2.0)
    every = lambda scene: True  # noqa: E731
    replies, note = daemon._answer_predictions(every, {}, wildcard=True)
    assert [s for s, _ in replies] == ["q0", "q1", "q2"] and "3 of 5" in note["error"]
    assert note["reason"] == "cut"
    assert all(decode_predictions(p).summary for _, p in replies)
    replies, _ = daemon._answer_predictions(every, {"full": "true"}, wildcard=True)
    assert not any(decode_predictions(p).summary for _, p in replies)
    replies, _ = daemon._answer_predictions(every, {"tier": "compact"}, wildcard=True)
    assert {decode_predictions(p).tier for _, p in replies} == {"compact"}
    one, note = daemon._answer_predictions(lambda s: s == "q4", {}, wildcard=False)
    assert note is None and not decode_predictions(one[0][1]).summary  # exact key: full
    size = len(daemon.latest["q0"].payload("summary"))
    daemon.cfg = DaemonConfig(model_path=str(MODEL), max_query_bytes=max(1024, 2 * size))
    replies, note = daemon._answer_predictions(every, {}, wildcard=True)
    assert len(replies) == 2 and "max_query_bytes" in note["error"]
    replies, note = daemon._answer_predictions(every, {"tier": "f16"}, wildcard=True)
    assert replies == [] and "tier='f16'" in note["error"] and note["reason"] == "bad_tier"
    # a track that matching scenes do not hold: an error reply, not a silent empty one
    replies, note = daemon._answer_predictions(every, {"track": "999"}, wildcard=True)
    assert replies == [] and "track='999'" in note["error"] and "5 matching" in note["error"]
    assert note["reason"] == "no_track"
    replies, note = daemon._answer_predictions(lambda s: False, {"track": "999"}, False)
    assert replies == [] and note is None  # no scene here: another member may hold it
    assert daemon.status()["queries"] == {"answered": 8, "cut": 4, "bad": 1, "no_track": 1}


def test_a_tier_nobody_subscribes_to_is_not_encoded(model_and_meta, monkeypatch):
    daemon, transport = make_daemon(model_and_meta)
    transport.subscribed = {"summary"}
    encoded: list[tuple] = []
    real = daemon_module.encode_tiers
    monkeypatch.setattr(
        daemon_module,
        "encode_tiers",
        lambda tiers, **kw: encoded.append(tiers) or real(tiers, **kw),
    )
    daemon.start()
    try:
        for k in range(3):
            put(daemon, "a", k)
        wait_until(lambda: settled(daemon, 3) and daemon.status()["ticks"] >= 2)
        transport.subscribed = set()
        put(daemon, "a", 3)
        wait_until(lambda: settled(daemon, 4))
    finally:
        daemon.stop(2.0)
    status = daemon.status()
    assert encoded and all(tiers == ("summary",) for tiers in encoded)
    # frames 1 and 2 predicted with a summary subscriber, frame 3 with none (lossless: each
    # frame is decoded)
    assert status["published"] == {"full": 0, "compact": 0, "summary": 2, "none": 1}
    assert len(encoded) == 2 and transport.published == []
    # a query still gets the full message of a tick that was never published in full
    latest = daemon.latest["a"]
    full = decode_predictions(latest.payload("full"))
    assert full.tier == "full"
    # its mean is the engine's summary (native kernels: computed with the tick), as sent
    assert latest.pred.summary is not None
    np.testing.assert_array_equal(full.mean, latest.pred.summary[0])
    np.testing.assert_array_equal(full.cov, latest.pred.summary[1])


def test_the_status_breaks_each_predicted_frame_into_stages(model_and_meta):
    daemon, _ = make_daemon(model_and_meta)
    daemon.start()
    try:
        for k in range(5):
            put(daemon, "a", k)
        wait_until(lambda: settled(daemon, 5))
    finally:
        daemon.stop(2.0)
    stages = daemon.status()["stages_ms"]
    assert list(stages) == list(STAGES)
    assert {s["n"] for s in stages.values()} == {4}  # frames 1..4 were predicted
    # the stages are consecutive pieces of the total
    parts = sum(stages[s]["p50"] for s in STAGES if s != "total")
    assert stages["tick"]["p50"] <= stages["total"]["p50"] and parts > 0


class _ReleasingFleet:
    """A fleet in which we ("me") own scene "a", released to us by "b" (alive) at a stamp."""

    instance, leaving = "me", False

    def __init__(self, released_at: float):
        self.released_at, self.forgot = released_at, 0

    def owner_of(self, scene):
        return "me"

    def released(self, scene, by=None):  # Fleet.released: by whoever (formerly: by ``by``)
        return self.released_at if by in (None, "b") else None

    def members(self):
        return {"me": 1.0, "b": 1.0}

    def forget_released(self, scene):
        self.forgot += 1

    def announce_took(self, scene, tick):
        pass


def test_a_takeover_whose_first_live_frame_is_refused_publishes_the_caught_up_ticks_once(
    model_and_meta,
):
    """b served scene a up to frame 15; we kept frames 16-19 while we waited for its word.
    The first live frame (20) has a duplicate id: refused, but the rebuilt engine (it has
    published 16-19) is kept. Before, it was thrown away and frame 21 rebuilt and published
    16-19 again, the takeover counted twice."""
    daemon, transport = make_daemon(model_and_meta, lossless=False)
    daemon.fleet = _ReleasingFleet(released_at=0.4 * 15)
    worker = daemon.workers[0]
    base = time.monotonic() - 30  # frames that came in real time, up to now
    for k in range(20):
        worker.standby.add("a", walking(0.4 * k), base + 0.4 * k, "b")
    worker._awaiting["a"] = ("b", time.monotonic())
    worker._handle(walking_frame("a", 0.4 * 20, base + 0.4 * 20, ids=(1, 1)), ())
    worker._handle(walking_frame("a", 0.4 * 21, base + 0.4 * 21), ())
    assert [decode_predictions(m).tick for m in transport.full] == [16, 17, 18, 19, 21]
    assert worker.counters["scenes_taken_over"] == 1 and worker.counters["ticks_caught_up"] == 4
    assert worker.engines["a"].counters["rejected_duplicate_id"] == 1  # the engine kept
    assert "a" not in worker._awaiting and daemon.fleet.forgot == 1
    worker._forget_idle_scenes(time.monotonic())  # a scene like any other: it has an age
    assert worker._make_part()["served"] == {"a": 2}


class _OthersFleet(_ReleasingFleet):
    """A fleet in which "b" owns every scene: we keep its frames on standby."""

    def owner_of(self, scene):
        return "b"


def test_a_standby_scene_whose_first_frame_is_refused_does_not_fail_the_worker(model_and_meta):
    """A new scene's first frame with a duplicate id: every member kept an empty window for
    it, and each status part (its standby_whole) raised IndexError, every step, until the
    worker was failed and the whole fleet exited 5. The refused frame starts no window."""
    daemon, _ = make_daemon(model_and_meta, lossless=False)
    daemon.fleet = _OthersFleet(released_at=0.0)
    worker = daemon.workers[0]
    base = time.monotonic() - 30

    def handle(k: int, ids=(1, 2)) -> None:
        worker._handle(walking_frame("new", 0.4 * k, base + 0.4 * k, ids), ())

    handle(0, (1, 1))
    assert worker.failures_in_a_row == 0 and worker.counters["frames_standby"] == 1
    assert worker._make_part()["standby_whole"]  # a scene with nothing kept lacks nothing
    assert worker.standby.whole()  # ... heard from lately too (it raised IndexError)
    window = worker.standby.window_s
    last = next(k for k in range(1, 1000) if 0.4 * k - 0.4 >= window)  # frame 1's, + window
    for k in range(1, last + 1):
        handle(k)
        assert worker.standby.whole() == (k == last), k  # since frame 1, not the refused 0
    assert worker.failures_in_a_row == 0


def test_a_release_left_behind_by_a_restarted_clock_does_not_keep_the_scene_dark(
    model_and_meta,
):
    """b served scene a up to stamp 1000 s and released it to us; before our next frame
    the tracker restarted its clock at 0. We waited for a stamp past 1000 s, with no
    timeout (it did release): the scene was served by nobody for some 17 minutes. Once the
    standby takes the restarted clock (three frames agree), we take the scene from them."""
    daemon, transport = make_daemon(model_and_meta, lossless=False)
    daemon.fleet = _ReleasingFleet(released_at=1000.0)
    worker = daemon.workers[0]
    base = time.monotonic() - 35  # frames that came in real time, the last of them just now
    for k in range(26):  # b's, kept on standby: stamps 990..1000 s
        worker.standby.add("a", walking(990.0 + 0.4 * k), base + 0.4 * k, "b")
    worker._awaiting["a"] = ("b", base + 29.0)  # waiting since just before
    for j in range(12):  # the restarted clock, from 0 s, 20 s of time later
        worker._handle(walking_frame("a", 0.4 * j, base + 30.0 + 0.4 * j), ())
    ticks = [decode_predictions(m).tick for m in transport.full]
    assert ticks and ticks[-1] == 11, ticks
    assert worker.counters["release_clock_restarts"] == 1 and "a" not in worker._awaiting


def test_a_newcomer_only_behind_the_release_waits_for_it(model_and_meta):
    """Frames 15 s of stamps behind b's release (a backlog: a lossless fleet, a replay at
    full speed), but no restart: the newcomer waits for a stamp past it, as before (the first
    version of the restart rule took the scene and published ticks b had published)."""
    daemon, transport = make_daemon(model_and_meta, lossless=False)
    daemon.fleet = _ReleasingFleet(released_at=1000.0)
    worker = daemon.workers[0]
    base_s = time.monotonic() - 60
    for k in range(12):
        worker.standby.add("a", walking(980.0 + 0.4 * k), base_s + 0.4 * k, "b")
    worker._awaiting["a"] = ("b", time.monotonic())
    for s in (984.8, 985.2):
        worker._handle(walking_frame("a", s, base_s + s - 980.0), ())
    assert transport.full == [] and "a" in worker._awaiting
    assert worker.counters["release_clock_restarts"] == 0


class _ThreeFleet(_ReleasingFleet):
    """b and c live: c joined a moment before us (owner as our previous frame came: never
    served the scene), b served it and released it to us."""

    def members(self):
        return {"me": 1.0, "b": 1.0, "c": 1.0}


def test_a_release_from_the_member_that_served_counts_whoever_we_saw_own_the_scene(
    model_and_meta,
):
    """c and we joined within a frame; we saw c as the owner, but b served the scene and
    released it to us. We waited for c's word, never sent: the scene went dark until the
    handover timeout (ticks 26-31 published by nobody in the review's run)."""
    daemon, transport = make_daemon(model_and_meta, lossless=False)
    daemon.fleet = _ThreeFleet(released_at=0.4 * 15)
    worker = daemon.workers[0]
    base = time.monotonic() - 30
    for k in range(20):
        worker.standby.add("a", walking(0.4 * k), base + 0.4 * k, "b" if k < 19 else "c")
    worker._handle(walking_frame("a", 0.4 * 20, base + 0.4 * 20), ())
    assert [decode_predictions(m).tick for m in transport.full] == [16, 17, 18, 19, 20]
    assert worker.counters["release_timeouts"] == 0 and "a" not in worker._awaiting


class _TakenFleet(_ReleasingFleet):
    """We are leaving; "b" owns scene "a" now and said it serves it from tick ``took``."""

    leaving = True

    def __init__(self, took: int):
        super().__init__(released_at=0.0)
        self.took = took

    def owner_of(self, scene):
        return "b"

    def taken(self, scene, tick, recent_ticks):
        return self.took


def test_a_leaving_member_serves_up_to_the_tick_the_new_owner_starts_from(model_and_meta):
    """Stamps 0.3 s past the 0.4 s grid (a wall clock's phase): the frame at 3.9 s completes
    tick 9 (the engine's floor), which a new owner publishing from tick 10 leaves to us.
    Before, the leaver rounded 3.9 / 0.4 to tick 10 and handed tick 9 to nobody."""
    daemon, _ = make_daemon(model_and_meta, lossless=False)
    daemon.fleet = _TakenFleet(took=10)
    worker = daemon.workers[0]
    worker.engines["a"] = SceneEngine(daemon.model, daemon.engine_cfg)

    def serves(stamp_s: float) -> bool:
        det = Detections(stamp_s, [1], np.array([[stamp_s, 0.0]]))
        return worker._serves("a", det, time.monotonic())[0]

    assert serves(3.9) and "a" in worker.engines  # tick 9: ours
    assert not serves(4.3) and "a" not in worker.engines  # tick 10: the new owner's


def test_a_silent_scenes_tracks_are_not_counted_as_served(model_and_meta):
    """The engine expires tracks at a tick only: a scene whose tracker went quiet still holds
    them, neither live nor predicted. Status counts none of them once the scene has been
    silent for track_timeout_s (2 s)."""
    daemon, _ = make_daemon(model_and_meta)
    worker = daemon.workers[0]
    payload = encode_detections(0.0, [1, 2], np.array([[0.0, 0.0], [0.0, 1.0]]))
    came = time.monotonic_ns()
    worker._handle(Frame("a", payload, came, came, "msgpack"), ())
    part = worker._make_part()
    assert part["served"] == {"a": 2} and part["tracks"] == 2
    worker._last_frame_at["a"] -= 2.5  # its last frame came 2.5 s ago
    part = worker._make_part()
    assert part["served"] == {"a": 0} and part["tracks"] == 0 and part["scenes"] == 1


def test_a_fault_after_a_frame_was_handled_does_not_count_it_rejected_too(model_and_meta):
    """A worker's housekeeping after a frame (here its status refresh) that raises is an
    internal error, counted, but the frame was accepted: it is not rejected as well."""
    daemon, _ = make_daemon(model_and_meta)
    worker = daemon.workers[0]
    real_refresh, raised = worker._refresh_part, []

    def refresh(force: bool = False) -> None:
        if worker.engines and not raised:  # once, right after the frame's handling
            raised.append(True)
            raise RuntimeError("a fault in housekeeping")
        real_refresh(force)

    worker._refresh_part = refresh
    payload = encode_detections(0.0, [1, 2], np.zeros((2, 2)))
    daemon.start()
    try:
        daemon._on_detection("a", len(payload), lambda: payload)
        status = wait_until(lambda: (s := settled(daemon, 1)) and s["internal_errors"] and s)
    finally:
        daemon.stop(2.0)
    assert status["frames_accepted"] == 1 and status["frames_rejected"] == 0, status
    assert status["internal_errors"] == 1 and raised
