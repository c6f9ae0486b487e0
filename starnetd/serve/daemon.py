"""The daemon: Zenoh detections in, one streaming engine per scene, predictions out.

Threads: Zenoh's receive thread only appends (scene, bytes) to the bounded inbox of the worker
that owns the scene (a fixed hash of its name); each of ``workers`` worker threads decodes,
steps its own scenes' engines and publishes; the main thread waits for a signal. Under
overload a worker stays current: every frame still advances its scene's encoders (encoder
steps are never skipped), but a frame whose scene already has a newer frame waiting is not
decoded (counted as a skipped decode), so the newest tick is the one predicted. torch ops
release the GIL, so workers with one intra-op thread each run on separate cores.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import signal
import socket
import threading
import time
import zlib
from collections import Counter, deque
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from starnetd.model.checkpoint import CheckpointError, load_model
from starnetd.config import DaemonConfig
from starnetd.wire.messages import (MessageError, decode_detections, encode_full_and_summary,
                       encode_predictions)
from starnetd.engine.streaming import SceneEngine, TickPrediction
from starnetd.serve.transport import DaemonTransport, TransportError

log = logging.getLogger(__name__)

EXIT_OK, EXIT_CONFIG, EXIT_MODEL, EXIT_TRANSPORT = 0, 2, 3, 4


class Inbox:
    """Bounded FIFO of (scene, payload, received_ns) shared by all scenes.

    ``put`` never blocks (it runs on a Zenoh thread): when full, the frame is refused and the
    caller counts it.
    """

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.received = 0
        self.refused = 0
        self._items: deque = deque()
        self._pending: Counter = Counter()
        self._cond = threading.Condition()

    def put(self, scene: str, payload: bytes) -> bool:
        with self._cond:
            self.received += 1
            if len(self._items) >= self.capacity:
                self.refused += 1
                return False
            self._items.append((scene, payload, time.monotonic_ns()))
            self._pending[scene] += 1
            self._cond.notify()
            return True

    def get(self, timeout_s: float):
        """-> (scene, payload, received_ns, newer_waiting) or None after timeout."""
        with self._cond:
            if not self._items and not self._cond.wait(timeout_s):
                return None
            if not self._items:
                return None
            scene, payload, received = self._items.popleft()
            self._pending[scene] -= 1
            newer = self._pending[scene] > 0
            if not newer:
                del self._pending[scene]
            return scene, payload, received, newer

    def __len__(self) -> int:
        return len(self._items)


@dataclass(frozen=True)
class Latest:
    """The last prediction of a scene, pre-encoded for the common queries."""

    full: bytes
    summary: bytes
    pred: TickPrediction


class LatencyWindow:
    """Percentiles over the most recent tick latencies (frame received -> published)."""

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
        return {"p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99)),
                "n": len(arr)}


def model_id(path: str) -> str:
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]
    return f"{Path(path).stem}-{digest}"


def worker_of(scene: str, workers: int) -> int:
    """The worker that owns ``scene``: a fixed function of the name, so that every frame of a
    scene goes to the same engine, in order, whichever Zenoh thread delivers it."""
    return zlib.crc32(scene.encode()) % workers


class _SceneWorker:
    """One thread and the engines of the scenes it owns; nothing here is touched by another
    worker. What others read (the status) is ``part``, an immutable snapshot it replaces."""

    def __init__(self, daemon: "Daemon", index: int, inbox_frames: int):
        self.daemon = daemon
        self.inbox = Inbox(inbox_frames)
        self.engines: dict[str, SceneEngine] = {}
        self._last_frame_at: dict[str, float] = {}
        self.counters: Counter = Counter()       # worker-level; engine counters are summed in
        self._retired: Counter = Counter()       # counters of scenes forgotten when idle
        self.latency = LatencyWindow()
        self._log_at: dict[str, float] = {}
        self._log_missed: Counter = Counter()
        self._refusals_logged = 0
        self._part_at = 0.0
        self.part = self._make_part()
        self.thread = threading.Thread(target=self._work, name=f"starnetd-worker-{index}",
                                       daemon=True)

    def _work(self) -> None:
        while not self.daemon.stopping.is_set():
            item = self.inbox.get(0.1)
            if self.inbox.refused > self._refusals_logged:
                self._reject("inbox_full", "*", f"{self.inbox.refused - self._refusals_logged} "
                             "frames refused: the worker is behind", already_counted=True)
                self._refusals_logged = self.inbox.refused
            if item is None:
                self._forget_idle_scenes()
                self._refresh_part(force=True)
                continue
            try:
                self._handle(*item)
            except Exception:  # a bug must not kill the worker: log it, count it, go on
                log.exception("internal error while handling a frame of scene %r", item[0])
                self.counters["internal_errors"] += 1
            self._refresh_part()

    def _handle(self, scene: str, payload: bytes, received_ns: int, newer_waiting: bool) -> None:
        daemon = self.daemon
        if not scene:
            return self._reject("bad_scene", scene, "empty scene name")
        try:
            det = decode_detections(payload, max_bytes=daemon.cfg.max_message_bytes,
                                    max_tracks=daemon.engine_cfg.max_tracks)
        except MessageError as exc:
            return self._reject(exc.reason, scene, str(exc))
        engine = self.engines.get(scene)
        if engine is None:
            if not daemon.admit_scene():
                return self._reject("too_many_scenes", scene,
                                    f"max_scenes={daemon.cfg.max_scenes} reached")
            engine = self.engines[scene] = SceneEngine(daemon.model, daemon.engine_cfg)
            log.info("new scene %r", scene)
        self._last_frame_at[scene] = time.monotonic()
        result = engine.push(det.stamp_s, det.tracks(), decode="none" if newer_waiting else "last")
        if not result.accepted:
            return self._reject(result.reason, scene, result.detail, already_counted=True)
        for pred in result.predictions:
            full, summary = encode_full_and_summary(**daemon.message_fields(scene, pred))
            daemon.transport.publish(scene, full)
            daemon.latest[scene] = Latest(full, summary, pred)
            self.latency.add((time.monotonic_ns() - received_ns) / 1e6)

    def _reject(self, reason: str, scene: str, detail: str | None,
                already_counted: bool = False) -> None:
        if not already_counted:
            self.counters[f"rejected_{reason}"] += 1
            self.counters["rejected"] += 1
        now = time.monotonic()
        if now - self._log_at.get(reason, -1e9) >= self.daemon.cfg.log_every_s:
            missed = self._log_missed.pop(reason, 0)
            log.warning("rejected a frame of scene %r (%s): %s%s", scene, reason, detail,
                        f" [+{missed} more since the last such line]" if missed else "")
            self._log_at[reason] = now
        else:
            self._log_missed[reason] += 1

    def _forget_idle_scenes(self) -> None:
        now = time.monotonic()
        for scene, at in list(self._last_frame_at.items()):
            if now - at > self.daemon.cfg.scene_idle_s:
                self._retired.update(self.engines.pop(scene).counters)
                self._last_frame_at.pop(scene)
                self.daemon.latest.pop(scene, None)
                self.daemon.transport.forget_scene(scene)
                self.daemon.release_scene()
                log.info("scene %r idle for %.0f s: forgotten", scene, self.daemon.cfg.scene_idle_s)

    def _make_part(self) -> dict:
        engines = Counter(self._retired)
        for engine in self.engines.values():
            engines.update(engine.counters)
        return {"counters": self.counters + engines, "refused": self.inbox.refused,
                "received": self.inbox.received, "depth": len(self.inbox),
                "scenes": len(self.engines),
                "tracks": sum(len(e.tracks) for e in self.engines.values()),
                "latency_ms": self.latency.values()}

    def _refresh_part(self, force: bool = False) -> None:
        """At most every 0.2 s: status queries read parts that old at worst."""
        now = time.monotonic()
        if force or now - self._part_at >= 0.2:
            self.part = self._make_part()
            self._part_at = now
            self.daemon.refresh_status()


class Daemon:
    def __init__(self, cfg: DaemonConfig, model, meta: dict, transport: DaemonTransport):
        self.cfg = cfg
        self.model = model
        self.meta = meta
        self.model_id = model_id(cfg.model_path)
        self.engine_cfg = replace(cfg.engine, dt_s=meta["dt_s"], obs_len=meta["obs_len"],
                                  pred_len=meta["pred_len"])
        self.transport = transport
        self.latest: dict[str, Latest] = {}      # written by the scene's owner, read by queries
        self.stopping = threading.Event()
        self._scenes = 0                         # engines across workers, for max_scenes
        self._scenes_lock = threading.Lock()
        self._started = time.monotonic()
        self.workers = [_SceneWorker(self, i, cfg.inbox_frames // cfg.workers)
                        for i in range(cfg.workers)]
        self._snapshot = json.dumps(self.status()).encode()

    # ---- lifecycle -----------------------------------------------------------------------

    def start(self) -> None:
        torch.set_num_threads(self.cfg.torch_threads)
        self.transport.open(self._on_detection, self._answer_predictions, self._status_bytes)
        for worker in self.workers:
            worker.thread.start()

    def stop(self, timeout_s: float) -> None:
        self.stopping.set()
        deadline = time.monotonic() + timeout_s
        for worker in self.workers:
            worker.thread.join(max(0.0, deadline - time.monotonic()))
        self.transport.close()

    # ---- Zenoh threads: hand over only -----------------------------------------------------

    def _on_detection(self, scene: str, payload: bytes) -> None:
        # Zenoh's thread: enqueue or count a refusal (the inbox counts), nothing else.
        self.workers[worker_of(scene, len(self.workers))].inbox.put(scene, payload)

    def _answer_predictions(self, wanted, params: dict) -> list[tuple[str, bytes]]:
        summary = params.get("summary", "false").lower() in ("1", "true", "yes")
        track = params.get("track")
        out = []
        for scene, latest in list(self.latest.items()):
            if not wanted(scene):
                continue
            if track is None:
                out.append((scene, latest.summary if summary else latest.full))
                continue
            ids = [str(t) for t in latest.pred.track_ids]
            if track in ids:
                out.append((scene, encode_predictions(
                    **self.message_fields(scene, latest.pred), summary=summary,
                    track=latest.pred.track_ids[ids.index(track)])))
        return out

    # ---- shared by the workers -----------------------------------------------------------

    def admit_scene(self) -> bool:
        """Count one more engine, unless max_scenes are already running (across workers)."""
        with self._scenes_lock:
            if self._scenes >= self.cfg.max_scenes:
                return False
            self._scenes += 1
            return True

    def release_scene(self) -> None:
        with self._scenes_lock:
            self._scenes -= 1

    def message_fields(self, scene: str, pred: TickPrediction) -> dict:
        return dict(scene=scene, tick=pred.scene_tick, stamp_s=pred.stamp_s,
                    dt_s=self.engine_cfg.dt_s, model_id=self.model_id, ids=pred.track_ids,
                    history_len=pred.history_len, positions=pred.positions, samples=pred.samples)

    # ---- status --------------------------------------------------------------------------

    def status(self) -> dict:
        """Merged from the workers' latest parts (each at most 0.2 s old)."""
        parts = [w.part for w in self.workers]
        counters = sum((p["counters"] for p in parts), Counter())
        rejected = {k[len("rejected_"):]: v for k, v in counters.items()
                    if k.startswith("rejected_")}
        refused = sum(p["refused"] for p in parts)
        if refused:
            rejected["inbox_full"] = refused
        latency = LatencyWindow.percentiles_of(np.concatenate([p["latency_ms"] for p in parts]))
        return {
            "instance": self.transport.instance,
            "model": self.model_id,
            "parameters": self.meta.get("parameters"),
            "uptime_s": time.monotonic() - self._started,
            "workers": len(self.workers),
            "frames_received": sum(p["received"] for p in parts),
            "frames_accepted": counters["accepted"],
            "frames_rejected": sum(rejected.values()),
            "rejected_by_reason": rejected,
            "ticks": counters["ticks"],
            "decodes": counters["decodes"],
            "skipped_decodes": counters["skipped_decodes"],
            "scenes": sum(p["scenes"] for p in parts),
            "tracks": sum(p["tracks"] for p in parts),
            "tick_latency_ms": latency,
            "inbox": {"depth": sum(p["depth"] for p in parts),
                      "capacity": sum(w.inbox.capacity for w in self.workers)},
            "internal_errors": counters["internal_errors"],
        }

    def refresh_status(self) -> None:
        # Any worker may rebuild it; each reads only the others' immutable parts.
        self._snapshot = json.dumps(self.status()).encode()

    def _status_bytes(self) -> bytes:
        return self._snapshot


def default_instance() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


def run(cfg: DaemonConfig) -> int:
    """Run until SIGINT/SIGTERM; -> exit code (EXIT_*)."""
    try:
        model, meta = load_model(cfg.model_path)
    except CheckpointError as exc:
        log.error("%s", exc)
        return EXIT_MODEL
    instance = cfg.instance or default_instance()
    log.info("model %s: %d parameters, dt %.2f s, obs_len %d, pred_len %d, trained on %s",
             cfg.model_path, meta["parameters"], meta["dt_s"], meta["obs_len"], meta["pred_len"],
             ",".join(meta.get("train_sets", [])))
    transport = DaemonTransport(cfg.zenoh, cfg.keys, instance)
    daemon = Daemon(cfg, model, meta, transport)
    stop = threading.Event()

    def on_signal(signum, _frame):
        if stop.is_set():
            log.warning("second signal: exiting now")
            os._exit(128 + signum)
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            daemon.start()
        except TransportError as exc:
            log.error("%s", exc)
            transport.close()
            return EXIT_TRANSPORT
        log.info("running as %s (samples %d, seed %d)", instance, daemon.engine_cfg.samples,
                 daemon.engine_cfg.seed)
        while not stop.wait(0.2):
            pass
        daemon.stop(cfg.shutdown_timeout_s)
        log.info("stopped")
        return EXIT_OK
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
