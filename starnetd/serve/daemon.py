"""The daemon: Zenoh detections in, one streaming engine per scene, predictions out.

Threads: Zenoh's receive thread checks a frame's size, scene and rate (admission.py) and only
then copies it into the bounded inbox of the worker that owns the scene (a fixed hash of its
name); each of ``workers`` worker threads decodes, steps its own scenes' engines and publishes;
the main thread waits for a signal and supervises the workers. Under overload a worker stays
current: every frame still advances its scene's encoders (encoder steps are never skipped), but
a frame whose scene already has a newer frame waiting that completes a later tick is not decoded
(counted as a skipped decode), so the newest tick is the one predicted; a scene that takes most
of its worker's time waits while other scenes have frames (inbox.py). In ``lossless`` mode
(replays, tests) every frame is decoded and a full inbox blocks Zenoh's delivery instead. torch
ops release the GIL, so workers with one intra-op thread each run on separate cores.

Supervision (crash-only): an exception in a worker's loop is counted and logged (rate-limited)
and the worker goes on. A worker thread that dies anyway, or that has work and makes no progress
for ``stall_timeout_s``, makes the daemon withdraw its liveliness token and exit with
EXIT_WORKER, for systemd or compose to restart it: a daemon that answers status but no longer
predicts is worse than one that is visibly gone.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import math
import os
import resource
import socket
import threading
import time
import zlib
from collections import Counter, OrderedDict, deque
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import zenoh

from starnetd.config import (
    PREDICTION_TIERS,
    ConfigError,
    DaemonConfig,
    EngineConfig,
    verbatim_chunk,
)
from starnetd.engine.cpu import (
    cpu_info,
    heap_state,
    intra_op_threads,
    keep_freed_heap,
    resolve_gemm_dtype,
    sched_idle_reversible,
)
from starnetd.engine.streaming import (
    HELD,
    SceneEngine,
    TickPrediction,
    last_tick,
    supersedes,
    validate_detections,
)
from starnetd.model import native
from starnetd.model.checkpoint import CheckpointError, load_model
from starnetd.model.fused import REFERENCE_ENV, reference_forced
from starnetd.serve.admission import Admission
from starnetd.serve.fleet import HANDOVER_KINDS, Fleet, StandbyFrames, replay
from starnetd.serve.inbox import Frame, Inbox
from starnetd.serve.lifecycle import (
    EXIT_CONFIG,
    EXIT_MODEL,
    EXIT_OK,
    EXIT_TRANSPORT,
    EXIT_WORKER,
    HUNG_AFTER_S,
    exit_if_still_running,
    run_until_signalled,
)
from starnetd.serve.ros2_side import CLOSE_WAIT_S as ROS2_CLOSE_WAIT_S
from starnetd.serve.ros2_side import Ros2Side
from starnetd.serve.service_manager import ServiceManager
from starnetd.serve.transport import (
    DaemonTransport,
    InstanceNameTaken,
    StartInterrupted,
    TransportError,
)
from starnetd.session import check_session, security_warnings, zenoh_error
from starnetd.wire.messages import (
    Detections,
    MessageError,
    decode_detections,
    encode_predictions,
    encode_tiers,
)

log = logging.getLogger(__name__)

# A worker whose every step raises (e.g. it can no longer publish) is as good as dead.
FAILURES_IN_A_ROW = 50
# How often a daemon asks who else answers for its instance name (Daemon._watch_for_twins):
# two twins publish every scene of theirs twice until the younger leaves.
TWIN_CHECK_S = 2.0
# What closing the Zenoh session and the ROS side may add to a stop (Daemon.stop_takes_s).
STOP_MARGIN_S = 2.0


class Latest:
    """The last prediction of a scene: the tiers published with it, and any other tier encoded
    once, when a query first asks for it (two queries racing encode the same bytes twice)."""

    def __init__(self, fields: dict, pred: TickPrediction, encoded: dict[str, bytes]):
        self.fields, self.pred = fields, pred
        self._encoded = dict(encoded)

    def payload(self, tier: str) -> bytes:
        payload = self._encoded.get(tier)
        if payload is None:
            payload = self._encoded[tier] = encode_predictions(**self.fields, tier=tier)
        return payload


# The stages of a frame's way through the daemon, timed by the worker (status "stages_ms"):
# callback (admission and the copy out of Zenoh's buffer), inbox (waiting for the worker),
# decode, tick (SceneEngine.push: resampling, hub, encoder, decoder, and with native kernels
# the samples' summary), encode (the tiers' msgpack), publish (Zenoh puts), total (callback to
# the last put of the frame).
STAGES = ("callback", "inbox", "decode", "tick", "encode", "publish", "total")


# a keep-warm wait returns to the worker's loop this often (its housekeeping, the stop)
KEEP_WARM_SLICE_S = 0.005
# one keep_awake call: its empty regions for this long (µs), then the inbox is looked at
KEEP_AWAKE_US = 200
# a keep_awake call past its first in a window that takes this long (s, by its own clock)
# waited for a helper kept from its core; the window is given up at the KEEP_WARM_STALLS-th
# (status: keep_warm_stalls). One alone is often the host: measured on a quiet 2-vCPU VM, 100
# tracks at 2.5 Hz, 7 and 13 of 99 windows had one.
KEEP_WARM_STALL_S = 0.002
KEEP_WARM_STALLS = 2


def _keep_awake_kernel(daemon: Daemon):
    """The native kernels' keep_awake where keep-warm applies (DaemonConfig.keep_warm_s: more
    than one torch thread, kernels that build), else None."""
    if daemon.cfg.torch_threads < 2 or not daemon.cfg.keep_warm_s:
        return None
    kernels = native.resolve(daemon.engine_cfg.decoder_kernels)
    return None if kernels is None else kernels.keep_awake


def _helpers_sched_idle_kernel(daemon: Daemon):
    """The native kernels' helpers_sched_idle where it applies (DaemonConfig.helpers_sched_idle),
    else None."""
    if daemon.helpers_sched_idle != "on":
        return None
    kernels = native.resolve(daemon.engine_cfg.decoder_kernels)
    return None if kernels is None else kernels.helpers_sched_idle


def helpers_sched_idle_state(cfg: DaemonConfig, kernels: str) -> str:
    """Whether DaemonConfig.helpers_sched_idle applies here (``kernels``: the setting of
    EngineConfig.decoder_kernels): "on", or "off: why"."""
    if not cfg.helpers_sched_idle:
        return "off: helpers_sched_idle = false"
    if cfg.torch_threads < 2:
        return "off: one torch thread, no helpers"
    if native.resolve(kernels) is None:
        return "off: no native kernels"
    if not sched_idle_reversible():
        return "off: no right to leave SCHED_IDLE (RLIMIT_NICE < 20, no CAP_SYS_NICE)"
    return "on"


def tick_threads(cfg: DaemonConfig, tracks: int, idle_s: float) -> int:
    """Intra-op threads for a worker's tick of ``tracks`` detections, ``idle_s`` after its last
    tick ended: every one of torch_threads, but one for a small tick of a worker that was idle
    (DaemonConfig.cold_after_s: the other threads' cores are asleep, and waking them costs
    more than they give)."""
    cold = idle_s >= cfg.cold_after_s and tracks < cfg.cold_one_thread_below
    return 1 if cold else cfg.torch_threads


class LatencyWindow:
    """Percentiles over the most recent latencies of one kind."""

    def __init__(self, size: int = 2048):
        self._ms: deque = deque(maxlen=size)

    def add(self, ms: float) -> None:
        self._ms.append(ms)

    def values(self) -> np.ndarray:
        """A copy; taken by the thread that adds, so the window cannot change meanwhile."""
        return np.fromiter(self._ms, dtype=np.float64, count=len(self._ms))

    @staticmethod
    def percentiles_of(arr: np.ndarray) -> dict:
        """Of the values of one or more windows, concatenated."""
        if not len(arr):
            return {"p50": None, "p99": None, "n": 0}
        return {
            "p50": float(np.percentile(arr, 50)),
            "p99": float(np.percentile(arr, 99)),
            "n": len(arr),
        }


class RateLimitedLog:
    """At most one line per key every ``every_s``, saying how many were held back meanwhile."""

    def __init__(self, every_s: float, clock=time.monotonic):
        self.every_s, self._clock = every_s, clock
        self._at: dict[str, float] = {}
        self._missed: Counter = Counter()
        self._lock = threading.Lock()

    def __call__(self, key: str, emit, msg: str, *args) -> None:
        now = self._clock()
        with self._lock:
            if now - self._at.get(key, -1e18) < self.every_s:
                self._missed[key] += 1
                return
            self._at[key] = now
            missed = self._missed.pop(key, 0)
        emit(msg + (f" [+{missed} more since the last such line]" if missed else ""), *args)


def model_id(path: str, sha256: str) -> str:
    """``<file stem>-<first 12 hex digits of the loaded bytes' sha256>``."""
    return f"{Path(path).stem}-{sha256[:12]}"


def worker_of(scene: str, workers: int) -> int:
    """The worker that owns ``scene`` where no pin says (SceneRouting): a fixed function of
    the name, so that every frame of a scene goes to the same engine, in order, whichever
    Zenoh thread delivers it."""
    return zlib.crc32(scene.encode()) % workers


class SceneRouting:
    """Which worker owns a scene: the first of DaemonConfig.worker_scenes' pins that includes
    it, else worker_of over the workers that no pin names. Like worker_of, a fixed function
    of the scene's name."""

    def __init__(self, cfg: DaemonConfig):
        try:
            self.pins = [(zenoh.KeyExpr(pattern), worker) for pattern, worker in cfg.worker_pins]
        except zenoh.ZError as exc:
            raise ConfigError(f"worker_scenes: {zenoh_error(exc)}") from exc
        named = {worker for _, worker in self.pins}
        self.free = [i for i in range(cfg.workers) if i not in named] or list(range(cfg.workers))

    def worker_of(self, scene: str) -> int:
        pinned = self._pinned(scene) if self.pins else None
        return self.free[worker_of(scene, len(self.free))] if pinned is None else pinned

    def _pinned(self, scene: str) -> int | None:
        """The worker of the first pin that includes the scene, if one does. A scene is a
        Zenoh key, or a people scene checked as one; one that is not would be hashed."""
        try:
            key = zenoh.KeyExpr(scene)
        except zenoh.ZError:
            return None
        return next((worker for pattern, worker in self.pins if pattern.includes(key)), None)


def scene_shares(max_scenes: int, workers: int) -> list[int]:
    """max_scenes split between the workers (the first ones take the remainder)."""
    return [max_scenes // workers + (i < max_scenes % workers) for i in range(workers)]


class _SceneWorker:
    """One thread and the engines of the scenes it owns; nothing here is touched by another
    worker. What others read (the status) is ``part``, an immutable snapshot it replaces."""

    def __init__(
        self, daemon: Daemon, index: int, inbox_frames: int, inbox_bytes: int, max_scenes: int
    ):
        cfg = daemon.cfg
        self.daemon, self.index, self.max_scenes = daemon, index, max_scenes
        self.inbox = Inbox(inbox_frames, inbox_bytes, cfg.lossless, daemon.stopping)
        # least recently active first: the end of the order is the scene that sent last
        self.engines: OrderedDict[str, SceneEngine] = OrderedDict()
        self._last_frame_at: dict[str, float] = {}
        self.counters: Counter = Counter()  # worker-level; engine counters are summed in
        self._retired: Counter = Counter()  # counters of scenes forgotten or evicted
        self.latency = LatencyWindow()  # frame arrived -> its predictions published
        self.stages = {stage: LatencyWindow() for stage in STAGES}
        # fleet mode: every scene's recent frames, for a takeover; scenes being handed over
        # (-> when that began); scenes taken over, to announce at their first published tick
        ec = daemon.engine_cfg
        # a tick's state depends on this much of the past; the standby keeps more, so that a
        # newcomer can publish the frames it kept while it waited for a release (up to twice
        # handover_timeout_s of them) exactly as the member it takes the scene from would have
        history_s = (ec.obs_len + ec.max_gap_ticks + 2) * ec.dt_s
        window_s = history_s + 2 * cfg.fleet.handover_timeout_s
        fleet_share = scene_shares(cfg.fleet.standby_scenes, cfg.workers)[index]
        bytes_share = scene_shares(cfg.fleet.standby_mib << 20, cfg.workers)[index]
        rate = cfg.max_scene_rate_hz or 100.0
        self.standby = StandbyFrames(
            window_s,
            max(1, fleet_share),
            max_frames=math.ceil(window_s * max(rate, 1 / ec.dt_s)) + 1,
            clock=ec,
            arrivals=not cfg.lossless,  # as the engine is given them (_handle)
            history_s=history_s,
            max_bytes=bytes_share,
        )
        self._handing_over: dict[str, float] = {}
        self._awaiting: dict[str, tuple[str, float]] = {}  # scene -> (its owner, since when)
        self._to_announce: set[str] = set()
        # scene -> its waiting frames decoded ahead (_superseding), in order
        # (the frame, decoded, its detections checked: validate_detections's frame or None)
        self._decoded_ahead: dict[
            str, deque[tuple[Frame, Detections | MessageError, dict | None]]
        ] = {}
        self.replay_ms = LatencyWindow(256)  # a takeover's replay of the standby frames
        self._log = daemon.log_limited
        self._refusals_logged = 0
        self._idle_every_s = min(1.0, cfg.scene_idle_s / 4)
        self._next_idle_check = 0.0
        self._part_at = 0.0
        self.progress_at = time.monotonic()
        self._ticked_at = -math.inf  # when this worker's last tick ended (tick_threads)
        # large scenes (keep_warm_tracks tracks or more): their last frame's arrival and
        # their frames' mean interval, monotonic s (keep-warm)
        self._large_arrivals: dict[str, tuple[float, float | None]] = {}
        self._warm_window_of: float | None = None  # the due time of the window being kept
        self._woken = False  # the window's first keep_awake region has run
        self._stalled = 0  # the window's keep_awake calls that took over KEEP_WARM_STALL_S
        self._given_up: float | None = None  # the due time of a window that stalled
        self._warming = False  # the last wait was a keep-warm slice (not an idle one)
        self._keep_awake = _keep_awake_kernel(daemon)
        self._helpers_sched_idle = _helpers_sched_idle_kernel(daemon)
        # its intra-op threads: torch_threads, but 1 once a helper could not be set back from
        # SCHED_IDLE (_set_helpers_idle)
        self.threads = daemon.cfg.torch_threads
        self.busy = False  # handling a frame: a failure is that frame's (rejected)
        self.working = False  # past the inbox's wait in a step: a hang is a stall (health)
        self.failures_in_a_row = 0
        self.part = self._make_part()
        self.thread = threading.Thread(
            target=self._work, name=f"starnetd-worker-{index}", daemon=True
        )

    def _work(self) -> None:
        # this thread's own intra-op count, set before any tick reads it: a new thread starts
        # from torch's process default, which another worker's intra_op_threads may hold at 1
        torch.set_num_threads(self.daemon.cfg.torch_threads)
        while not self.daemon.stopping.is_set():
            try:
                self._step()
                self.failures_in_a_row = 0
            except Exception:  # a bug must not kill the worker: log it, count it, go on
                self.counters["internal_errors"] += 1
                self.failures_in_a_row += 1
                if self.busy:  # the frame it was handling is accounted for as rejected
                    self.counters["rejected_internal_error"] += 1
                    self.counters["rejected"] += 1
                self._log(
                    "internal_error", log.exception, "internal error in worker %d", self.index
                )
            finally:
                self.busy = self.working = False
                self.progress_at = time.monotonic()

    def _step(self) -> None:
        item = self._next_frame()
        self.working = True
        refused = sum(self.inbox.refused.values())
        if refused > self._refusals_logged:
            self._log(
                "inbox_full",
                log.warning,
                "%d frames refused by worker %d: it is behind",
                refused - self._refusals_logged,
                self.index,
            )
            self._refusals_logged = refused
        if item is not None:
            self.busy = True
            began = time.monotonic()
            try:
                self._handle(*item)
            finally:  # what the scene cost its worker: a heavy one's frames wait (Inbox)
                self.inbox.charge(item[0].scene, time.monotonic() - began)
            self.busy = False  # handled: a failure in the housekeeping below is not the frame's
        now = time.monotonic()
        if now >= self._next_idle_check:  # on a timer, whatever the load
            self._forget_idle_scenes(now)
            self._next_idle_check = now + self._idle_every_s
        self._refresh_part(force=item is None and not self._warming)

    def _next_frame(self):
        """Inbox.get, but from keep_warm_s before a large scene's next frame is due until
        keep_warm_s after: waiting there keeps the threads' cores awake (DaemonConfig), in
        slices of a few ms so that the worker's housekeeping runs between them."""
        self._warming = False
        lead = self.daemon.cfg.keep_warm_s
        now = time.monotonic()
        due = self._next_due(now) if self._keep_awake is not None else None
        if due is None:
            return self.inbox.get(0.1)
        if now < due - lead:
            return self.inbox.get(min(0.1, due - lead - now))
        if self._warm_window_of != due:
            self._warm_window_of = due
            self._woken = False
            self._stalled = 0
            self.counters["keep_warm_windows"] += 1
        self._warming = True
        until = min(due + lead, now + KEEP_WARM_SLICE_S)
        while time.monotonic() < until and not self.daemon.stopping.is_set():
            item = self.inbox.get(0)
            if item is not None:
                self._woken = False  # the helpers may sleep by the time it is handled
                return item
            took_us = self._keep_awake(KEEP_AWAKE_US)  # the GIL released
            if self._woken and took_us > 1e6 * KEEP_WARM_STALL_S:
                # A region waited for a helper kept from its core (at SCHED_IDLE, by another
                # process; or the host took the vCPU, once), and a frame put meanwhile
                # waited too: the second such call ends the window.
                self._stalled += 1
                if self._stalled >= KEEP_WARM_STALLS:
                    self.counters["keep_warm_stalls"] += 1
                    self._given_up = due
                    return None
            self._woken = True  # the first region of a window wakes the cores: it may be slow
        return None

    def _next_due(self, now: float) -> float | None:
        """When the earliest next frame of this worker's large scenes is due (monotonic s),
        of those whose keep-warm window has not passed (a late or stopped scene does not hold
        the others' back) and whose frames come no faster than every 4 keep_warm_s (faster,
        the window would be most of the interval: both cores busy for good), but for a window
        given up (a stall: _next_frame)."""
        lead = self.daemon.cfg.keep_warm_s
        due = [
            last + every
            for last, every in self._large_arrivals.values()
            if every
            and every >= 4 * lead
            and last + every + lead > now
            and last + every != self._given_up  # a window that stalled
        ]
        return min(due) if due else None

    def _note_arrival(self, scene: str, tracks: int, arrived_s: float) -> None:
        if tracks < self.daemon.cfg.keep_warm_tracks:
            self._large_arrivals.pop(scene, None)
            return
        last, every = self._large_arrivals.get(scene, (None, None))
        gap = None if last is None else arrived_s - last
        if gap is not None and gap > 0:
            every = gap if every is None else 0.8 * every + 0.2 * gap
        self._large_arrivals[scene] = (arrived_s, every)

    def _decode(self, frame: Frame) -> Detections | MessageError:
        """The frame's detections, or why they are refused; decoded once: a frame decoded
        ahead, as its scene's newest (_superseding), was kept for its turn."""
        ahead = self._decoded_ahead.get(frame.scene)
        if ahead is not None:
            # a scene's frames come in order: one kept and older than this was refused since
            # (a heavy scene's, displaced)
            while ahead and ahead[0][0].queued_ns < frame.queued_ns:
                ahead.popleft()
            kept = ahead.popleft()[1] if ahead and ahead[0][0] is frame else None
            if not ahead:
                del self._decoded_ahead[frame.scene]
            if kept is not None:
                return kept
        return self._decode_payload(frame)

    def _decode_payload(self, frame: Frame) -> Detections | MessageError:
        try:
            return self.daemon.decoders[frame.codec](
                frame.payload,
                max_bytes=self.daemon.cfg.max_message_bytes,
                max_tracks=self.daemon.engine_cfg.max_tracks,
            )
        except MessageError as exc:
            return exc

    def _superseding(
        self, frame: Frame, det: Detections, waiting: tuple[Frame, ...]
    ) -> list[tuple[Frame, Detections, dict | None]] | None:
        """The frames of the scene waiting in the inbox (oldest first), each decoded and its
        detections checked (streaming.validate_detections: its frame, or None), if the newest
        completes a later tick (streaming.supersedes), else None: then this frame's predictions
        may need no decode (_decode_mode). A tracker at 10 Hz sends four frames a tick; a
        backlog of them must not skip the tick's decode for a newer frame that completes no
        tick. Each is decoded and checked once, kept in order for its turn; one that cannot
        be decoded is left out (the engine never sees it)."""
        if not waiting:
            return None
        ahead = self._decoded_ahead.setdefault(frame.scene, deque())
        for later in waiting:
            if not ahead or later.queued_ns > ahead[-1][0].queued_ns:
                decoded = self._decode_payload(later)
                checked = (
                    None
                    if isinstance(decoded, MessageError)
                    else validate_detections(self.daemon.engine_cfg, decoded.tracks())[0]
                )
                ahead.append((later, decoded, checked))
        newest = ahead[-1][1]
        if isinstance(newest, MessageError):
            return None
        if not supersedes(self.daemon.engine_cfg, det.stamp_s, newest.stamp_s):
            return None
        still = {id(f) for f in waiting}  # not one displaced since it was decoded
        return [
            (f, d, checked)
            for f, d, checked in ahead
            if id(f) in still and not isinstance(d, MessageError)
        ]

    def _decode_mode(self, engine: SceneEngine, frame: Frame, det: Detections, superseding):
        """push's decode for a frame: "none" if the frames waiting after it, of which the
        newest supersedes it, would each be taken in turn (SceneEngine.takes_next), "last"
        otherwise; "all" if lossless. (Not foreseen: a fleet handing the scene over at one of
        them, or a heavy scene's frame displaced from a full inbox.)"""
        if self.daemon.cfg.lossless:
            return "all"
        if superseding is None:
            return "last"
        run = [(d.stamp_s, checked, f.arrived_ns / 1e9) for f, d, checked in superseding]
        taken = engine.takes_next(det.stamp_s, det.ids, frame.arrived_ns / 1e9, run)
        return "none" if taken else "last"

    def _handle(self, frame: Frame, waiting: tuple[Frame, ...]) -> None:
        """waiting: the frames of the scene still waiting, oldest first."""
        daemon, scene = self.daemon, frame.scene
        clock = [frame.arrived_ns, frame.queued_ns, time.monotonic_ns()]  # stage boundaries
        det = self._decode(frame)
        if isinstance(det, MessageError):
            return self._reject(det.reason, scene, str(det))
        superseding = None if daemon.cfg.lossless else self._superseding(frame, det, waiting)
        clock.append(time.monotonic_ns())
        released_at = None  # fleet: the stamp up to which a live member served this scene
        if daemon.fleet is not None:
            serves, released_at = self._serves(scene, det, frame.arrived_ns / 1e9)
            if not serves:
                return
        engine = self.engines.get(scene)
        new = engine is None
        if engine is None:
            # Admitted only once its first frame is accepted: junk under new names evicts no one.
            if len(self.engines) >= self.max_scenes and not self._evict_longest_idle(scene):
                return self._reject(
                    "too_many_scenes",
                    scene,
                    f"{self.max_scenes} scenes of worker {self.index} are all active",
                )
            engine = SceneEngine(daemon.model, daemon.engine_cfg, fused=True)
            if daemon.fleet is not None:
                with (  # its replay's ticks, as a tick's below
                    self._helpers_at_work(self.threads) as threads,
                    intra_op_threads(threads, after=self.threads),
                ):
                    self._rebuild(scene, engine, det, released_at)
        threads = tick_threads(daemon.cfg, len(det.ids), time.monotonic() - self._ticked_at)
        if threads < self.threads:
            self.counters["ticks_cold_one_thread"] += 1
        # the helpers' policy first and back last: their return to SCHED_IDLE is a region of
        # the whole team, after intra_op_threads has restored the worker's count
        with (
            self._helpers_at_work(min(threads, self.threads)) as threads,
            intra_op_threads(threads, after=self.threads),
        ):
            # lossless (replays as fast as they go): stamps may run ahead of the time passed
            arrived_s = None if daemon.cfg.lossless else frame.arrived_ns / 1e9
            decode = self._decode_mode(engine, frame, det, superseding)
            result = engine.push(det.stamp_s, det.tracks(), decode=decode, arrived_s=arrived_s)
        clock.append(time.monotonic_ns())
        self._ticked_at = time.monotonic()
        if new:
            # An engine with a clock is kept, whatever became of this frame: it took a frame
            # (this one, a run's, or one a fleet's rebuild replayed or published as caught up,
            # which must not be published again on the next frame), or it holds this one.
            if engine.last_stamp_s is None and result.reason != HELD:
                self._retired.update(engine.counters)  # the rejection still counts
            else:
                self.engines[scene] = engine
                self._last_frame_at[scene] = time.monotonic()  # (idle from now, at worst)
                if daemon.fleet is not None:
                    self._awaiting.pop(scene, None)
                    # used, or taken without it: a later wait needs its own
                    daemon.fleet.forget_released(scene)
                    if released_at is None:
                        self._to_announce.add(scene)  # announced at its first published tick
                log.info("new scene %r", scene)
        if result.reason == HELD:  # neither taken nor refused yet (status frames_held)
            return self._log(HELD, log.info, "held a frame of scene %r: %s", scene, result.detail)
        if not result.accepted:
            self._reject(result.reason or "rejected", scene, result.detail, already_counted=True)
            if not result.predictions:  # a held run taken but its newest frame has some
                return
        self.engines.move_to_end(scene)
        self._last_frame_at[scene] = time.monotonic()
        if self._keep_awake is not None:  # keep-warm applies (_keep_awake_kernel)
            self._note_arrival(scene, len(det.ids), frame.arrived_ns / 1e9)
        encode_ns, publish_ns = self._publish(scene, result.predictions, det, frame.arrived_ns)
        if result.predictions:
            self._time_stages(clock, encode_ns, publish_ns)
            if scene in self._to_announce and daemon.fleet is not None:
                daemon.fleet.announce_took(scene, result.predictions[0].scene_tick)
                self._to_announce.discard(scene)

    @contextlib.contextmanager
    def _helpers_at_work(self, threads: int):
        """A tick of ``threads`` with its helpers at the normal policy, SCHED_IDLE again after
        it (DaemonConfig.helpers_sched_idle); -> the threads the tick may use: one where a
        helper refused to come back (this call may be the one that finds it). A one-thread
        tick leaves them be: a region to set them back would wake the cores it spares."""
        if threads < 2 or self._helpers_sched_idle is None:
            yield threads
            return
        self._set_helpers_idle(False)
        try:
            yield min(threads, self.threads)
        finally:
            if self._helpers_sched_idle is not None:  # not turned off meanwhile
                self._set_helpers_idle(True)

    def _set_helpers_idle(self, idle: bool) -> None:
        set_idle = self._helpers_sched_idle
        assert set_idle is not None
        failed = set_idle(idle)
        if not failed:
            return
        # Off for this worker, every helper set back as far as it can be. One that cannot be
        # (its policy refused) may stay at SCHED_IDLE, starved on a busy host, and a tick on
        # two threads would wait for it: the worker's ticks then run on one thread.
        self._helpers_sched_idle = None
        self.counters["helper_policy_failures"] += failed
        stuck = set_idle(False) if idle else failed  # those set idle before the refusal, back
        if stuck:
            self.threads = 1  # for good: every tick, replay and keep-warm of this worker
            torch.set_num_threads(1)  # this thread's count (the worker's), where ticks run
            self._keep_awake = None
        self._log(
            "helper_policy",
            log.error,
            "worker %d: %d helper threads refused a scheduling policy; helpers_sched_idle is off "
            "for it%s",
            self.index,
            failed,
            ", and its ticks run on one thread (a helper may stay at SCHED_IDLE)" if stuck else "",
        )

    def _publish(self, scene: str, predictions, det: Detections, arrived_ns: int | None):
        """Encode and publish each tick's predictions; -> (encode ns, publish ns)."""
        daemon, transport = self.daemon, self.daemon.transport
        encode_ns = publish_ns = 0
        for pred in predictions:
            t0 = time.monotonic_ns()
            fields = daemon.message_fields(scene, pred)
            tiers = transport.wanted_tiers(scene, daemon.cfg.tiers)
            encoded = encode_tiers(tiers, **fields) if tiers else {}
            t1 = time.monotonic_ns()
            for tier, payload in encoded.items():
                transport.publish(scene, payload, tier)
                self.counters[f"published_{tier}"] += 1
            if not encoded:
                self.counters["published_none"] += 1  # nobody subscribed: nothing encoded
            if daemon.ros2 is not None:
                daemon.ros2.offer(scene, fields, det.frame)
            daemon.latest[scene] = Latest(fields, pred, encoded)
            done = time.monotonic_ns()
            encode_ns, publish_ns = encode_ns + t1 - t0, publish_ns + done - t1
            if arrived_ns is not None:  # a caught-up tick's frame came long ago
                self.latency.add((done - arrived_ns) / 1e6)
        return encode_ns, publish_ns

    # ---- fleet mode ----------------------------------------------------------------------

    def _serves(self, scene: str, det: Detections, arrived_s: float) -> tuple[bool, float | None]:
        """Whether this member handles the frame (else it is only kept for a takeover), and,
        for a scene released to us by a live member, the stamp up to which it served it."""
        fleet = self.daemon.fleet
        assert fleet is not None
        now = time.monotonic()
        owner = fleet.owner_of(scene)
        self.standby.add(scene, det, arrived_s, owner)  # when it came, as the engine sees it
        if owner == fleet.instance:
            self._handing_over.pop(scene, None)
            if scene in self.engines:
                return True, None
            return self._takes(scene, det, now)
        self._awaiting.pop(scene, None)  # (it was ours to wait for; no longer)
        if scene not in self.engines:
            self.counters["frames_standby"] += 1
            return False, None
        if not fleet.leaving and owner is not None:
            # A live member lost the scene: a newcomer won it and waits for our word.
            engine = self.engines[scene]
            assert engine.last_stamp_s is not None  # an engine is kept once a frame is accepted
            fleet.announce_released(scene, engine.next_tick, engine.last_stamp_s, owner)
            return self._hand_over(scene, owner, "released")
        # Leaving: the others take our scenes at once (they cannot tell us from a dead
        # member); serve on until the new owner has published, or the timeout.
        started = self._handing_over.setdefault(scene, now)
        dt_s = self.daemon.engine_cfg.dt_s
        timeout_s = self.daemon.cfg.fleet.handover_timeout_s
        tick = last_tick(self.daemon.engine_cfg, det.stamp_s)  # the newest it completes
        taken = fleet.taken(scene, tick, math.ceil(2 * timeout_s / dt_s))
        if taken is None and now - started < timeout_s:
            return True, None  # serve on until the new owner has published
        if taken is not None and tick < taken:
            return True, None  # behind the new owner: serve up to the tick it starts from
        return self._hand_over(scene, owner, "taken" if taken is not None else "timed out")

    def _hand_over(self, scene: str, owner: str | None, how: str) -> tuple[bool, None]:
        self._forget(scene)
        self.counters["scenes_handed_over"] += 1
        self.counters["frames_standby"] += 1
        log.info("scene %r handed over to %s (%s)", scene, owner, how)
        return False, None

    def _takes(self, scene: str, det: Detections, now: float) -> tuple[bool, float | None]:
        """A scene that just became ours. Won from a live member (we joined): wait, keeping
        frames, until it says up to which frame it served the scene, or the handover timeout.
        Else (a new scene, or its owner left or died): take it now."""
        fleet = self.daemon.fleet
        assert fleet is not None
        # (the wait ends in _handle, once the scene's engine is admitted)
        previous, since = self._awaiting.get(scene, (self.standby.owner_before(scene), now))
        if previous in (None, fleet.instance):
            return True, None  # a scene nobody served (as far as we saw)
        timeout_s = self.daemon.cfg.fleet.handover_timeout_s
        released_at = fleet.released(scene)
        if released_at is not None:
            if released_at < det.stamp_s:
                return True, released_at
            restarted = self.standby.restarted_at(scene)
            if restarted is not None and restarted >= since:
                # the scene's clock restarted behind the release while we waited (the standby
                # took the run, as the engine would): no stamp passes the release for a long
                # while, and the kept frames are all of the new clock. Taken now, from them.
                self.counters["release_clock_restarts"] += 1
                log.info("scene %r: its clock restarted behind %s's release", scene, previous)
                return True, None
            # it served this frame too (we are behind it): we start at the next (no handover
            # timeout, it did release; a backlog's, at most the span a clock may go back)
            if now - since < self.daemon.engine_cfg.reset_backward_s + timeout_s:
                self._awaiting[scene] = (previous, since)
                self.counters["frames_standby"] += 1
                return False, None
            self.counters["release_timeouts"] += 1
            log.warning("scene %r: still behind %s's release; taken", scene, previous)
            return True, None
        if previous not in fleet.members():
            return True, None  # it left or died without a word: take at once
        if now - since >= timeout_s:
            self.counters["release_timeouts"] += 1
            log.warning("scene %r: %s did not release it in time; taken", scene, previous)
            return True, None
        self._awaiting[scene] = (previous, since)
        self.counters["frames_standby"] += 1
        return False, None

    def _rebuild(
        self, scene: str, engine: SceneEngine, det: Detections, released_at: float | None
    ) -> None:
        """A scene we take: replay its recent frames (fleet.replay), so the hub and encoder
        state is what its previous owner had. Released by a live member at ``released_at``:
        replay up to that frame, then publish the frames kept since (they are ours, and late)."""
        upto = det.stamp_s if released_at is None else math.nextafter(released_at, math.inf)
        frames = self.standby.before(scene, upto)
        started = time.monotonic_ns()
        replay(engine, frames)
        if frames or released_at is not None:
            ms = (time.monotonic_ns() - started) / 1e6
            self.replay_ms.add(ms)
            self.counters["scenes_taken_over"] += 1
            log.info("scene %r taken over (%d frames replayed in %.1f ms)", scene, len(frames), ms)
        if released_at is None:
            return
        # (a release older than every kept frame: the scene paused longer than the window,
        # which its state forgets; the kept frames alone rebuild it)
        late = self.standby.between(scene, released_at, det.stamp_s)
        decode = "all" if self.daemon.cfg.lossless else "last"
        # a kept frame with less than history_s of kept frames before it would be predicted
        # from a short history (the member we take from was that far behind us): not
        # published, counted
        oldest = self.standby.oldest(scene)
        exact_from = -math.inf if oldest is None else oldest + self.standby.history_s - 1e-6
        for kept in late:
            exact = kept.stamp_s >= exact_from
            result = engine.push(
                kept.stamp_s,
                kept.det.tracks(),
                decode=decode if exact else "none",
                arrived_s=kept.arrived_s,
            )
            if exact:
                self._publish(scene, result.predictions, kept.det, None)
                self.counters["ticks_caught_up"] += len(result.predictions)
            else:
                self.counters["ticks_not_caught_up"] += 1
        engine.counters.clear()  # the kept frames were counted when they came

    def _time_stages(self, clock: list[int], encode_ns: int, publish_ns: int) -> None:
        """clock: arrived, queued, dequeued, decoded, ticked (monotonic ns)."""
        arrived, queued, dequeued, decoded, ticked = clock
        for stage, ns in (
            ("callback", queued - arrived),
            ("inbox", dequeued - queued),
            ("decode", decoded - dequeued),
            ("tick", ticked - decoded),
            ("encode", encode_ns),
            ("publish", publish_ns),
            ("total", ticked + encode_ns + publish_ns - arrived),
        ):
            self.stages[stage].add(ns / 1e6)

    def _reject(
        self, reason: str, scene: str, detail: str | None, already_counted: bool = False
    ) -> None:
        if not already_counted:
            self.counters[f"rejected_{reason}"] += 1
            self.counters["rejected"] += 1
        self._log(
            reason, log.warning, "rejected a frame of scene %r (%s): %s", scene, reason, detail
        )

    def _forget(self, scene: str) -> None:
        engine = self.engines.pop(scene)
        engine.drop_held("the scene is forgotten")
        self._retired.update(engine.counters)
        self._last_frame_at.pop(scene, None)
        self._large_arrivals.pop(scene, None)
        self._to_announce.discard(scene)
        self._handing_over.pop(scene, None)
        self._decoded_ahead.pop(scene, None)
        self.daemon.latest.pop(scene, None)
        self.daemon.transport.forget_scene(scene)
        if self.daemon.ros2 is not None:
            self.daemon.ros2.forget_scene(scene)

    def _evict_longest_idle(self, newcomer: str) -> bool:
        """Make room by forgetting the scene idle longest, unless even that one is active (it
        sent within track_timeout_s: its tracks are alive); -> whether room was made."""
        victim = next(iter(self.engines))
        idle_s = time.monotonic() - self._last_frame_at[victim]
        if idle_s < self.daemon.engine_cfg.track_timeout_s:
            return False
        self._forget(victim)
        self.counters["scenes_evicted"] += 1
        self._log(
            "scenes_evicted",
            log.warning,
            "max_scenes reached: scene %r (idle %.1f s) evicted for %r",
            victim,
            idle_s,
            newcomer,
        )
        return True

    def _forget_idle_scenes(self, now: float) -> None:
        idle_s = self.daemon.cfg.scene_idle_s
        self.standby.forget_idle(now, idle_s)
        for scene in [s for s in self._decoded_ahead if not self.inbox.waiting(s)]:
            del self._decoded_ahead[scene]  # what it kept was refused since (displaced)
        for scene in [s for s in self._awaiting if self.standby.oldest(s) is None]:
            del self._awaiting[scene]  # forgotten while waiting for its release
        while self.engines:
            scene = next(iter(self.engines))  # the least recently active
            if now - self._last_frame_at[scene] <= idle_s:
                return
            self._forget(scene)
            self.counters["scenes_forgotten"] += 1
            log.info("scene %r idle for %.0f s: forgotten", scene, idle_s)

    def _make_part(self) -> dict:
        engines = Counter(self._retired)
        for engine in self.engines.values():
            engines.update(engine.counters)
        # A scene silent longer than track_timeout_s serves none of its tracks: they time out
        # at its next frame (the engine expires tracks only at a tick), and until then they
        # are neither live nor predicted.
        silent_after = time.monotonic() - self.daemon.engine_cfg.track_timeout_s
        served = {
            scene: len(e.tracks) if self._last_frame_at.get(scene, -math.inf) >= silent_after else 0
            for scene, e in self.engines.items()
        }
        return {
            "counters": self.counters + engines,
            "refused": Counter(self.inbox.refused),
            "depth": len(self.inbox),
            "queued_bytes": self.inbox.queued_bytes,
            "heavy_scenes": self.inbox.heavy_scenes(),
            "scenes": len(self.engines),
            "tracks": sum(served.values()),
            "served": served,
            "standby_scenes": len(self.standby),
            "standby_bytes": self.standby.kept_bytes,
            "standby_counters": Counter(self.standby.counters),
            # scenes quiet for a window do not count: they cannot fill theirs
            "standby_whole": self.standby.whole(time.monotonic(), self.standby.window_s),
            "replay_ms": self.replay_ms.values(),
            "latency_ms": self.latency.values(),
            "stages_ms": {stage: w.values() for stage, w in self.stages.items()},
        }

    def _refresh_part(self, force: bool = False) -> None:
        """At most every 0.2 s: status queries read parts that old at worst."""
        now = time.monotonic()
        if force or now - self._part_at >= 0.2:
            self._part_at = now  # first: a part that fails to make fails this step, not all
            self.part = self._make_part()

    def health(self, now: float) -> str | None:
        """Why this worker can no longer be trusted, or None."""
        if not self.thread.is_alive():
            return f"worker {self.index} died"
        stalled_s = now - self.progress_at
        if (self.working or len(self.inbox)) and stalled_s > self.daemon.cfg.stall_timeout_s:
            return f"worker {self.index} has work and made no progress for {stalled_s:.1f} s"
        if self.failures_in_a_row >= FAILURES_IN_A_ROW:
            return f"worker {self.index} failed its last {self.failures_in_a_row} steps"
        return None


class Daemon:
    def __init__(self, cfg: DaemonConfig, model, meta: dict, transport: DaemonTransport):
        self.cfg = cfg
        self.model = model
        self.meta = meta
        self.model_id = model_id(cfg.model_path, meta.get("sha256", "0" * 12))
        self.engine_cfg = replace(
            cfg.engine, dt_s=meta["dt_s"], obs_len=meta["obs_len"], pred_len=meta["pred_len"]
        )
        self.transport = transport
        self.ros2: Ros2Side | None = None  # when [ros2] is enabled, from start()
        self.fleet: Fleet | None = None  # when [fleet] name is set, from start()
        self.twin: str | None = None  # an elder answering for our name (_watch_for_twins)
        # how a worker decodes a payload, by the codec its inbox entry names
        self.decoders: dict[str, Callable[..., Detections]] = {"msgpack": decode_detections}
        self.latest: dict[str, Latest] = {}  # written by the scene's owner, read by queries
        self.stopping = threading.Event()
        self.admission = Admission(cfg)
        self.routing = SceneRouting(cfg)
        self.log_limited = RateLimitedLog(cfg.log_every_s)
        self._queries: Counter = Counter()  # on Zenoh threads: under _queries_lock
        self._queries_lock = threading.Lock()
        self._started = time.monotonic()
        self.helpers_sched_idle = helpers_sched_idle_state(cfg, self.engine_cfg.decoder_kernels)
        n = cfg.workers
        self.workers = [
            _SceneWorker(self, i, cfg.inbox_frames // n, cfg.inbox_bytes // n, share)
            for i, share in enumerate(scene_shares(cfg.max_scenes, n))
        ]
        self._snapshot = json.dumps(self.status()).encode()

    # ---- lifecycle -----------------------------------------------------------------------

    def start(self, interrupted: threading.Event | None = None) -> None:
        """interrupted: a stop asked for (a signal) while the transport still waits for our
        instance name (StartInterrupted)."""
        torch.set_num_threads(self.cfg.torch_threads)
        self.transport.open(
            self._on_detection,
            self._answer_predictions,
            self._status_bytes,
            interrupted,
            # a predecessor stopping as we would (a restart with start-first ordering)
            leaving_grace_s=self.stop_takes_s(handover=True),
        )
        threading.Thread(target=self._watch_for_twins, name="starnetd-twins", daemon=True).start()
        if self.cfg.fleet.name:
            assert self.transport.session is not None  # open() succeeded
            self.fleet = Fleet(
                self.transport.session, self.cfg.keys, self.cfg.fleet, self.transport.instance
            )
            self.fleet.watch()  # before the workers: the first frames go to their owners
            # Declare once every scene's standby window is whole, even when no member was
            # seen: under load a client's first liveliness query can come back empty while
            # members exist (measured: a member saw the fleet's three 10 ms after its query
            # had returned nothing, declared itself the first and took scenes it had no frames
            # of). The first member of a fleet thus serves one window after its start.
            threading.Thread(
                target=self._join_fleet_when_warm, name="starnetd-fleet-join", daemon=True
            ).start()
        if self.cfg.ros2.enabled:
            self._start_ros2()
        for worker in self.workers:
            worker.thread.start()

    def _watch_for_twins(self) -> None:
        """Every TWIN_CHECK_S, whether an elder daemon answers for our instance name too
        (DaemonTransport.elder_twin): if so, ``twin`` says so and the supervisor leaves."""
        while not self.stopping.wait(TWIN_CHECK_S) and not self.transport.leaving:
            try:
                elder = self.transport.elder_twin()
            except TransportError:  # the session closed meanwhile
                return
            if elder is not None and not self.transport.leaving:
                self.twin = (
                    f"instance {self.transport.instance!r} is also served by the daemon of "
                    f"Zenoh id {elder.zid}, which started first: give each daemon its own "
                    "instance name"
                )
                return

    def _start_ros2(self) -> None:
        from starnetd.ros2 import decode_people
        from starnetd.ros2.naming import member_node_name

        distro = self.cfg.ros2.distro
        self.decoders["cdr"] = lambda payload, **limits: decode_people(
            payload, distro=distro, **limits
        )
        assert self.transport.session is not None  # open() succeeded
        ros2 = self.cfg.ros2
        if self.cfg.fleet.name:  # each member a node of its own
            ros2 = replace(
                ros2, node_name=member_node_name(ros2.node_name, self.transport.instance)
            )
        self.ros2 = Ros2Side(
            self.transport.session, ros2, self.cfg.matching_warmup_s, self.log_limited
        )
        self.ros2.start(lambda scene, size, read: self._on_detection(scene, size, read, "cdr"))

    def stop(self, timeout_s: float) -> None:
        """In a fleet, leave first and serve until our scenes are taken (or the handover
        times out); then the workers (they may still publish), the token and the session."""
        self.transport.leaving = True
        if self.fleet is not None:
            self.fleet.leave()
            deadline = time.monotonic() + self.cfg.fleet.handover_timeout_s + 0.5
            while any(w.engines for w in self.workers) and time.monotonic() < deadline:
                time.sleep(0.02)
            self.fleet.close()
        self.stopping.set()
        deadline = time.monotonic() + timeout_s
        for worker in self.workers:
            worker.thread.join(max(0.0, deadline - time.monotonic()))
        self._close_ros2()
        self.transport.close()

    def stop_takes_s(self, handover: bool) -> float:
        return stop_takes_s(self.cfg, handover)

    def _join_fleet_when_warm(self) -> None:
        """Declare our fleet token once the workers' standby frames cover the window of every
        scene that sends (one window after the start at the earliest). With no frame at all
        after three windows there is nothing to take over: declare. Measured under `stress`:
        a member's first frames came so late that a three-window cap declared it with five
        of a scene's twelve frames kept, and its first two takeover ticks were wrong by up
        to 0.6 m; so a member that is receiving waits for whole windows, ten at most (a
        warning: some scene keeps restarting its window)."""
        assert self.fleet is not None
        window_s = self.workers[0].standby.window_s
        started = time.monotonic()
        while not self.stopping.wait(0.1):
            waited = time.monotonic() - started
            kept = sum(w.part["standby_scenes"] for w in self.workers)
            whole = all(w.part["standby_whole"] for w in self.workers)
            receiving_and_warm = waited >= window_s and kept and whole
            if receiving_and_warm or (waited >= 3 * window_s and not kept):
                self.fleet.declare()
                return
            if waited >= 10 * window_s:
                log.warning(
                    "fleet %s: joining with some scenes' standby windows incomplete after "
                    "%.0f s: their first ticks may differ from the previous owner's",
                    self.cfg.fleet.name,
                    waited,
                )
                self.fleet.declare()
                return

    def _close_ros2(self) -> None:
        if self.ros2 is not None:
            self.ros2.close()

    def abort(self, timeout_s: float) -> None:
        """The token before the workers (watchers see us gone at once, even if a worker hangs);
        ``stopping`` before both, so that a lossless put blocking a Zenoh thread lets go."""
        self.transport.leaving = True
        self.stopping.set()
        self._close_ros2()
        self.transport.close()
        deadline = time.monotonic() + timeout_s
        for worker in self.workers:
            worker.thread.join(max(0.0, deadline - time.monotonic()))

    def health(self) -> str | None:
        """None while every worker lives and keeps up with its work."""
        now = time.monotonic()
        return next((p for w in self.workers if (p := w.health(now)) is not None), None)

    # ---- Zenoh threads: decide and hand over only ------------------------------------------

    def _on_detection(self, scene: str, size: int, read, codec: str = "msgpack") -> None:
        """read None: a sample that carries no frame (a DELETE), refused as not_a_put. codec:
        "msgpack" (starnet/det) or "cdr" (a ROS 2 people topic)."""
        arrived_ns = time.monotonic_ns()
        if read is None:
            reason: str | None = self.admission.refuse("not_a_put")
        else:
            reason = self.admission.check(scene, size)
        if reason is not None:
            self.log_limited(
                reason,
                log.warning,
                "refused a frame of scene %r (%s, %d bytes)",
                scene,
                reason,
                size,
            )
            return
        worker = self.workers[self.routing.worker_of(scene)]
        worker.inbox.put(scene, read(), codec, arrived_ns)

    def _answer_predictions(self, wanted, params: dict, wildcard: bool):
        """-> ([(scene, payload)], note). A wildcard query gets summaries unless ``full=true``;
        a reply holds at most max_query_scenes scenes and max_query_bytes bytes, and the note
        says when it was cut. A note is {"error": text, "reason": bad_tier | cut | no_track}:
        the reason lets a client that asked several daemons for a track drop the no_track of
        those that do not have it once one did (schemas/README.md)."""
        cfg = self.cfg
        full = _is_true(params.get("full"))
        summary = _is_true(params["summary"]) if "summary" in params else wildcard and not full
        tier = params.get("tier") or ("summary" if summary else "full")
        if tier not in PREDICTION_TIERS:
            with self._queries_lock:
                self._queries["answered"] += 1
                self._queries["bad"] += 1
            text = f"tier={tier!r}: expected one of {', '.join(PREDICTION_TIERS)}"
            return [], {"error": text, "reason": "bad_tier"}
        track = params.get("track")
        # In a fleet, each scene is answered once: by its owner, or (while a leaver serves on
        # until the new owner has published) by the member still serving it. On a join the
        # member that released a scene no longer answers for it and the newcomer does from its
        # first published tick: for that moment (a tick at most) a query finds the scene nowhere.
        scenes = sorted(s for s in list(self.latest) if wanted(s) and self._answers_for(s))
        out: list[tuple[str, bytes]] = []
        size = matched = 0
        for scene in scenes:
            latest = self.latest.get(scene)
            if latest is None:  # forgotten meanwhile
                continue
            if track is None:
                payload = latest.payload(tier)
            else:
                ids = [str(t) for t in latest.pred.track_ids]
                if track not in ids:
                    continue
                payload = encode_predictions(
                    **latest.fields, tier=tier, track=latest.pred.track_ids[ids.index(track)]
                )
            matched += 1
            if len(out) < cfg.max_query_scenes and size + len(payload) <= cfg.max_query_bytes:
                out.append((scene, payload))
                size += len(payload)
        note = None
        if len(out) < matched:
            text = (
                f"reply cut to {len(out)} of {matched} scenes (max_query_scenes="
                f"{cfg.max_query_scenes}, max_query_bytes={cfg.max_query_bytes}): narrow "
                "the key expression, or ask for summaries"
            )
            note = {"error": text, "reason": "cut"}
        # scenes here match but none has the track: say so, rather than an empty reply that
        # reads like "no such scene" (a member without matching scenes stays silent)
        no_track = track is not None and bool(scenes) and not matched
        if no_track:
            text = (
                f"track={track!r}: not in the latest tick of the {len(scenes)} matching "
                f"scene(s) of {self.transport.instance} (an id as written in decimal, or a "
                "string id as it is)"
            )
            note = {"error": text, "reason": "no_track"}
        with self._queries_lock:
            self._queries["answered"] += 1
            self._queries["cut"] += len(out) < matched
            self._queries["no_track"] += no_track
        return out, note

    def _answers_for(self, scene: str) -> bool:
        fleet, latest = self.fleet, self.latest.get(scene)
        if fleet is None or fleet.owns(scene):
            return True
        if latest is None:
            return False
        dt_s, timeout_s = self.engine_cfg.dt_s, self.cfg.fleet.handover_timeout_s
        recent = math.ceil(2 * timeout_s / dt_s)
        return fleet.taken(scene, latest.pred.scene_tick, recent) is None

    # ---- shared by the workers -----------------------------------------------------------

    def message_fields(self, scene: str, pred: TickPrediction) -> dict:
        return dict(
            scene=scene,
            tick=pred.scene_tick,
            stamp_s=pred.stamp_s,
            dt_s=self.engine_cfg.dt_s,
            model_id=self.model_id,
            ids=pred.track_ids,
            history_len=pred.history_len,
            positions=pred.positions,
            samples=pred.samples,
            weights=pred.weights,
            instance=self.transport.instance,
            summary=pred.summary,
        )

    # ---- status --------------------------------------------------------------------------

    def _helpers_sched_idle_now(self) -> str:
        """helpers_sched_idle as it applies now: a worker turns it off for itself when a helper
        refuses a policy (_SceneWorker._set_helpers_idle)."""
        off = [w.index for w in self.workers if w._helpers_sched_idle is None]
        if self.helpers_sched_idle != "on" or not off:
            return self.helpers_sched_idle
        alone = [w.index for w in self.workers if w.threads < self.cfg.torch_threads]
        return f"off in worker(s) {off}: a helper refused a policy (helper_policy_failures)" + (
            f"; worker(s) {alone} tick on one thread, a helper may be left at SCHED_IDLE"
            if alone
            else ""
        )

    def status(self) -> dict:
        """Merged from the workers' latest parts (each at most 0.2 s old)."""
        parts = [w.part for w in self.workers]
        counters: Counter = sum((p["counters"] for p in parts), Counter())
        arrived, refused = self.admission.snapshot()
        for p in parts:
            refused.update(p["refused"])
        rejected = {
            k[len("rejected_") :]: v for k, v in counters.items() if k.startswith("rejected_")
        }
        for reason, n in refused.items():
            rejected[reason] = rejected.get(reason, 0) + n
        latency = LatencyWindow.percentiles_of(np.concatenate([p["latency_ms"] for p in parts]))
        now = time.monotonic()
        with self._queries_lock:
            queries = dict(self._queries)
        return {
            "instance": self.transport.instance,
            "model": self.model_id,
            "parameters": self.meta.get("parameters"),
            # the decoder's step GEMM as the engines run it, and the CPU that decided "auto"
            "decoder_gemm": {
                "setting": self.engine_cfg.decoder_gemm,
                "dtype": str(resolve_gemm_dtype(self.engine_cfg.decoder_gemm)).removeprefix(
                    "torch."
                ),
                "cpu": cpu_info(),
            },
            # the decoder's elementwise stages: native kernels built for this CPU, or ATen
            "decoder_kernels": native.describe(self.engine_cfg.decoder_kernels),
            # "reference" where the environment forces it (every engine, its options off)
            "decoder": f"reference ({REFERENCE_ENV})" if reference_forced() else "fused",
            "uptime_s": now - self._started,
            "workers": len(self.workers),
            "torch_threads": self.cfg.torch_threads,
            # ticks a worker ran on one thread because it had been idle (tick_threads)
            "ticks_cold_one_thread": counters["ticks_cold_one_thread"],
            # waits before a large scene's next frame spent keeping the cores awake
            "keep_warm_windows": counters["keep_warm_windows"],
            # windows given up: a region waited for a helper kept from its core
            "keep_warm_stalls": counters["keep_warm_stalls"],
            # helpers at SCHED_IDLE between ticks: "on" or "off: why"; helper threads whose
            # policy could not be changed (the worker then stops changing it)
            "helpers_sched_idle": self._helpers_sched_idle_now(),
            "helper_policy_failures": counters["helper_policy_failures"],
            # freed memory kept mapped (DaemonConfig.heap_keep_mb), as the process has it
            "heap_keep": heap_state(),
            # the process's minor page faults since it started (getrusage): a tick's buffers
            # faulted in afresh show here
            "minor_page_faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt,
            "lossless": self.cfg.lossless,
            "frames_received": arrived,
            "frames_accepted": counters["accepted"],
            # far from their scene's clock, until a run of them agrees or a frame refuses them
            "frames_held": counters["held"] - counters["held_resolved"],
            "frames_rejected": sum(rejected.values()),
            "rejected_by_reason": rejected,
            "ticks": counters["ticks"],
            "decodes": counters["decodes"],
            "skipped_decodes": counters["skipped_decodes"],
            "scenes": sum(p["scenes"] for p in parts),
            "scenes_forgotten": counters["scenes_forgotten"],
            "scenes_evicted": counters["scenes_evicted"],
            # a scene started afresh: its clock restarted (confirmed frames), or a tick failed
            "scene_resets": {
                "clock": counters["scene_resets"],
                "after_error": counters["resets_after_error"],
            },
            "tracks": sum(p["tracks"] for p in parts),
            "tick_latency_ms": latency,
            # where a predicted frame's time goes (STAGES), over each worker's last 2048
            "stages_ms": {
                stage: LatencyWindow.percentiles_of(
                    np.concatenate([p["stages_ms"][stage] for p in parts])
                )
                for stage in STAGES
            },
            "inbox": {
                "depth": sum(p["depth"] for p in parts),
                "capacity": sum(w.inbox.capacity for w in self.workers),
                "bytes": sum(p["queued_bytes"] for p in parts),
                "capacity_bytes": sum(w.inbox.max_bytes for w in self.workers),
                # scenes that took most of their worker lately: their frames wait for others'
                "heavy_scenes": sorted(s for p in parts for s in p["heavy_scenes"]),
            },
            "worker_status": [
                {
                    "index": w.index,
                    "alive": w.thread.is_alive(),
                    # the worker may progress after ``now`` was read
                    "last_progress_age_s": round(max(0.0, now - w.progress_at), 3),
                    "scenes": p["scenes"],
                    # a scene is one worker's: its inbox fills while the others' are empty
                    "inbox_depth": p["depth"],
                    "inbox_capacity": w.inbox.capacity,
                    "inbox_bytes": p["queued_bytes"],
                    "inbox_capacity_bytes": w.inbox.max_bytes,
                }
                for w, p in zip(self.workers, parts, strict=True)
            ],
            "queries": {
                "answered": queries.get("answered", 0),
                "cut": queries.get("cut", 0),
                "bad": queries.get("bad", 0),
                "no_track": queries.get("no_track", 0),
            },
            # ticks published per tier; "none": a tick nobody subscribed to (nothing encoded)
            "published": {t: counters[f"published_{t}"] for t in (*PREDICTION_TIERS, "none")},
            "internal_errors": counters["internal_errors"],
            "ros2": None if self.ros2 is None else self.ros2.status(),
            "fleet": None if self.fleet is None else self._fleet_status(parts, counters),
        }

    def _fleet_status(self, parts: list[dict], counters: Counter) -> dict:
        fleet = self.fleet
        assert fleet is not None
        served: dict[str, int] = {}
        for p in parts:
            served.update(p["served"])
        return {
            "name": self.cfg.fleet.name,
            "weight": self.cfg.fleet.weight,
            "epoch": fleet.epoch,
            "membership_changes": fleet.changes,
            "members": fleet.members(),
            "served_scenes": dict(sorted(served.items())),  # scene -> tracks
            "standby_scenes": sum(p["standby_scenes"] for p in parts),
            "standby_mib": round(sum(p["standby_bytes"] for p in parts) / (1 << 20), 1),
            # bounded (standby_scenes, standby_mib) as the engines are: idle scenes forgotten
            # for room; new scenes not kept, or the largest window trimmed, if none was idle
            **{
                f"standby_{name}": sum(p["standby_counters"][name] for p in parts)
                for name in ("scenes_evicted", "scenes_refused", "frames_trimmed")
            },
            "frames_standby": counters["frames_standby"],
            "scenes_taken_over": counters["scenes_taken_over"],
            "scenes_handed_over": counters["scenes_handed_over"],
            # published late on a takeover from a live member (kept while it released them)
            "ticks_caught_up": counters["ticks_caught_up"],
            "release_timeouts": counters["release_timeouts"],  # taken without its release
            # taken at a clock restarted behind the release (waiting would not have ended)
            "release_clock_restarts": counters["release_clock_restarts"],
            # kept frames too far behind to be predicted exactly on a takeover: not published
            "ticks_not_caught_up": counters["ticks_not_caught_up"],
            "takeover_replay_ms": LatencyWindow.percentiles_of(
                np.concatenate([p["replay_ms"] for p in parts])
            ),
        }

    def _status_bytes(self) -> bytes:
        # Fresh (the parts it merges are immutable), so that a hung worker's progress age
        # grows in what the asker sees.
        self._snapshot = json.dumps(self.status()).encode()
        return self._snapshot


def check_config(cfg: DaemonConfig) -> None:
    """What config.py (stdlib only) cannot check: every key, the instance name and every
    allowed_scenes and worker_scenes pattern must make Zenoh key expressions, and Zenoh must
    take the [zenoh] section (its file, endpoints of a form that can open, sections it reads
    only at open: session.check_open, a few ms); else ConfigError (exit 2, where a failed
    declaration or open would exit 4 and be restarted into the same failure)."""
    instance = cfg.instance or "instance"
    keys = cfg.keys
    for name, key in (
        ("keys.detections", keys.detections),
        ("keys.predictions", keys.prediction_key("scene")),
        ("keys.compact", keys.tier_key("compact", "scene")),
        ("keys.summaries", keys.tier_key("summary", "scene")),
        ("keys.alive", keys.alive_key(instance)),
        ("keys.status", keys.status_key(instance)),
        ("keys.fleet", f"{keys.fleet}/{cfg.fleet.name or 'fleet'}/{instance}/1"),
        ("instance", keys.alive_key(instance)),
    ):
        try:
            zenoh.KeyExpr(key)
        except zenoh.ZError as exc:
            problem = zenoh_error(exc)
            raise ConfigError(f"{name}: {key!r} is not a Zenoh key expression: {problem}") from exc
    owned = (  # the prefixes of the keys this daemon publishes, declares or answers on
        ("keys.predictions", keys.predictions),
        ("keys.compact", keys.compact),
        ("keys.summaries", keys.summaries),
        ("keys.alive", keys.alive),
        ("keys.status", keys.status),
        ("keys.fleet", keys.fleet),
    )
    for name, key in (*owned, ("instance", cfg.instance)):
        if "*" in key or "$" in key:
            raise ConfigError(f"{name} = {key!r}: expected no wildcard (it names keys we own)")
        if (why := verbatim_chunk(key)) is not None:  # watchers would never see us
            raise ConfigError(f"{name} = {key!r}: {why}")
    detections = zenoh.KeyExpr(keys.detections)
    for name, key in owned:
        if detections.intersects(zenoh.KeyExpr(f"{key}/**")):
            raise ConfigError(
                f"keys.detections = {keys.detections!r} covers {name}'s {key}/**: the daemon "
                "would take its own messages for detections"
            )
    try:
        check_session(cfg.zenoh)
    except TransportError as exc:
        raise ConfigError(str(exc)) from exc
    Admission(cfg)
    SceneRouting(cfg)
    for scene in cfg.ros2.people_scenes:  # they publish, as any scene, on their own keys
        for key in (keys.prediction_key(scene), keys.detection_key(scene)):
            try:
                zenoh.KeyExpr(key)
            except zenoh.ZError as exc:
                raise ConfigError(f"[ros2] people_scenes: {scene!r}: {zenoh_error(exc)}") from exc
    if cfg.fleet.name and ("/" in instance or instance in HANDOVER_KINDS):
        raise ConfigError(
            f"instance = {instance!r}: a fleet member's name is one key chunk, not one of "
            f"{', '.join(HANDOVER_KINDS)}"
        )
    if cfg.ros2.enabled:
        try:
            import starnetd.ros2  # noqa: F401  (rosbags, xxhash: the optional extra)
        except ImportError as exc:
            raise ConfigError(
                f"[ros2] enabled = true needs the ros2 extra (pip install 'starnetd[ros2]'): {exc}"
            ) from exc


def _is_true(value: str | None) -> bool:
    return value is not None and value.lower() in ("", "1", "true", "yes")


def trained_on(meta: dict) -> str:
    """What a checkpoint trained on, for the log: its files, and the folds whose train split
    they are (a fold's train split holds the other sets' files: starnet-zara1.pt never saw
    zara1, which "trained on zara1" said)."""
    files = ", ".join(str(f) for f in meta.get("train_files", [])) or "files not recorded"
    folds = ", ".join(str(s) for s in meta.get("train_sets", []))
    return f"{files} (the train split of {folds})" if folds else files


def default_instance() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


def stop_takes_s(cfg: DaemonConfig, handover: bool) -> float:
    """The longest a stop (handover: in a fleet, first serving until our scenes are taken) or
    an abort takes with this config: the ROS side's close, if any, and a margin for closing
    the session."""
    handing_over = cfg.fleet.handover_timeout_s + 0.5 if handover and cfg.fleet.name else 0
    ros2 = ROS2_CLOSE_WAIT_S if cfg.ros2.enabled else 0
    return handing_over + cfg.shutdown_timeout_s + ros2 + STOP_MARGIN_S


def supervise(
    daemon: Daemon,
    stop: threading.Event,
    poll_s: float = 0.2,
    manager: ServiceManager | None = None,
    hung_after_s: float | None = None,
) -> int:
    """Until ``stop`` is set (-> EXIT_OK after a clean stop), a worker dies or stalls
    (-> EXIT_WORKER, the token withdrawn first), or an elder twin is found (-> EXIT_CONFIG).
    The service manager's watchdog is kicked from here while the daemon is healthy: this loop
    stopping is what it watches for. hung_after_s: a stop (or abort) still running this long
    after the longest it should take (Daemon.stop_takes_s) ends the process, showing every
    thread's stack (lifecycle.exit_if_still_running); None for a caller that is not the
    process's own, as a test."""
    manager = manager or ServiceManager({})

    def announce_stop(status: str, handover: bool) -> None:
        within_s = daemon.stop_takes_s(handover)
        if hung_after_s is not None:
            within_s = exit_if_still_running(within_s + hung_after_s)
        manager.stopping(status, within_s=within_s)

    while not stop.wait(poll_s):
        # a twin's restart would only meet the elder again: EXIT_CONFIG, which is not restarted
        problem, code = daemon.twin, EXIT_CONFIG
        if problem is None:
            problem, code = daemon.health(), EXIT_WORKER
        if problem is not None:
            log.critical("%s: withdrawing the liveliness token, exiting with %d", problem, code)
            announce_stop(problem, handover=False)
            daemon.abort(daemon.cfg.shutdown_timeout_s)
            return code
        manager.kick_watchdog()
    announce_stop("stopping on a signal", handover=True)
    daemon.stop(daemon.cfg.shutdown_timeout_s)
    return EXIT_OK


def check_samples(model, engine: EngineConfig) -> None:
    """A model with K learned hypotheses predicts those K: [engine] samples must be K."""
    hypotheses = model.cfg.hypotheses
    if hypotheses and engine.samples != hypotheses:
        raise ConfigError(
            f"[engine] samples = {engine.samples}: the model predicts its {hypotheses} "
            f"learned hypotheses (with weights); set samples = {hypotheses}"
        )


def run(cfg: DaemonConfig) -> int:
    """Run until SIGINT/SIGTERM or a failed worker; -> exit code (EXIT_*), a signal's stop
    at any stage EXIT_OK (lifecycle.run_until_signalled)."""
    return run_until_signalled(lambda stop, loaded, manager: serve(cfg, stop, loaded, manager))


def serve(
    cfg: DaemonConfig,
    stop: threading.Event,
    loaded: threading.Event,
    manager: ServiceManager,
    hung_after_s: float | None = HUNG_AFTER_S,
) -> int:
    """run's body (a lifecycle.Body): ``stop`` is set by a signal; ``loaded`` is set here once
    the model and the kernels are (a signal before raises LoadingInterrupted where the main
    thread is). The process's own: from the stop on, a timer ends the process if it is still
    running hung_after_s past the longest the stop should take (supervise; None: no timer, for
    a caller that carries on after it)."""
    # before the model and the workers allocate: every later free follows it
    log.info("heap: %s", keep_freed_heap(cfg.heap_keep_mb))
    try:
        model, meta = load_model(cfg.model_path)
    except CheckpointError as exc:
        log.error("%s", exc)
        return EXIT_MODEL
    # The decoder's native kernels, built now if this CPU has no build yet (about a minute),
    # before any worker starts: a build inside a worker's first tick would trip the stall
    # supervisor, and a status query would wait on it.
    try:
        kernels = native.resolve(cfg.engine.decoder_kernels)
    except native.NativeUnavailable as exc:
        log.error("decoder_kernels = 'native': %s", exc)
        return EXIT_CONFIG
    log.info("decoder kernels: %s", native.describe(cfg.engine.decoder_kernels))
    del kernels  # cached: every SceneEngine gets the same module
    loaded.set()
    if stop.is_set():  # asked between the handler's check and here
        manager.stopping("stopped while loading")
        return EXIT_OK
    instance = cfg.instance or default_instance()
    log.info(
        "model %s: %d parameters, dt %.2f s, obs_len %d, pred_len %d, trained on %s",
        cfg.model_path,
        meta["parameters"],
        meta["dt_s"],
        meta["obs_len"],
        meta["pred_len"],
        trained_on(meta),
    )
    for warning in security_warnings(cfg.zenoh):
        log.warning("%s", warning)
    transport = DaemonTransport(cfg.zenoh, cfg.keys, instance, cfg.matching_warmup_s)
    try:
        check_samples(model, cfg.engine)
        daemon = Daemon(cfg, model, meta, transport)
    except ConfigError as exc:  # the config's engine keys against the checkpoint
        log.error("config and model %s do not fit: %s", cfg.model_path, exc)
        return EXIT_CONFIG
    # From the start on, the session closes on every way out (idempotent): one left open holds
    # the process for ever, as zenoh-python runs a queryable's callbacks in a non-daemon thread
    # that ends only with its entity.
    try:
        try:
            daemon.start(interrupted=stop)
        except StartInterrupted as exc:  # a signal while the session opened or the name waited
            log.info("%s", exc)
            manager.stopping(str(exc))
            return EXIT_OK
        except InstanceNameTaken as exc:  # two daemons configured alike: a restart won't do
            log.error("%s", exc)
            return EXIT_CONFIG
        except TransportError as exc:
            log.error("%s", exc)
            return EXIT_TRANSPORT
        _ready(cfg, daemon, instance, manager)
        try:
            code = supervise(daemon, stop, manager=manager, hung_after_s=hung_after_s)
        except Exception:  # a bug in the stop or the abort: the session closes all the same
            log.exception("internal error while stopping: closing the session")
            code = EXIT_WORKER
    finally:
        daemon.stopping.set()
        transport.close()
    log.info("stopped" if code == EXIT_OK else "aborted")
    return code


def _ready(cfg: DaemonConfig, daemon: Daemon, instance: str, manager: ServiceManager) -> None:
    """A started daemon: its start-up objects frozen, and READY said."""
    if reference_forced():
        log.warning("%s is set: every scene decodes through the reference (slow)", REFERENCE_ENV)
    # The start-up's objects (torch, numpy, Zenoh, the model: over 150,000) live as long
    # as the process; frozen, the collector no longer walks them. Measured in the bench's
    # end-to-end case before this: a full collection in the middle of the run paused the
    # worker for 100-300 ms.
    gc.collect()
    gc.freeze()
    log.debug("%d start-up objects frozen out of garbage collection", gc.get_freeze_count())
    log.info(
        "running as %s (samples %d, seed %d%s)",
        instance,
        daemon.engine_cfg.samples,
        daemon.engine_cfg.seed,
        ", lossless" if cfg.lossless else "",
    )
    manager.ready(f"serving as {instance}")
