"""``starnetd demo``: the whole system in one process, for a first look.

Three Zenoh sessions on loopback, no router, nothing leaves 127.0.0.1:
* the daemon (the same ``Daemon`` as ``starnetd run``), listening on a free port;
* a "tracker" that publishes detections on ``starnet/det/demo/<scene>``: a social-force crowd
  crossing a plaza (``sim.py``) in real time, or with ``data_root`` an ETH/UCY test file replayed
  at ``speed`` x real time;
* a "robot" subscribed to ``starnet/pred/**``; its callback only decodes and stores.

Once a second it prints a one-line summary; at the end it draws one tick as a PNG (observed,
K samples, actual future) and, for a replayed file, live best-of-K ADE/FDE of what the robot
received against what the file says happened.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from pathlib import Path

import numpy as np

from starnetd.research import data
from starnetd.model.checkpoint import load_model
from starnetd.config import DaemonConfig, EngineConfig, ZenohConfig
from starnetd.serve.daemon import Daemon
from starnetd.wire.messages import MessageError, decode_predictions, encode_detections
from starnetd.tools.plot import pick_prediction, plot_scene, prediction_views
from starnetd.tools.recording import GroundTruth, complete_futures, future_stamps, write_recording
from starnetd.tools.sim import Crowd, SimConfig
from starnetd.tools.commands import replay_frames
from starnetd.tools.loopback import loopback_endpoint
from starnetd.serve.transport import MSGPACK, DaemonTransport, open_session

log = logging.getLogger(__name__)

INSTANCE = "demo"
KEEP_PREDICTIONS = 60          # recent decoded predictions kept for the figure (~24 s at 2.5 Hz)
SETTLE_TIMEOUT_S = 5.0         # after the last frame, how long to wait for the last predictions
BAR_WIDTH = 24


class Robot:
    """A prediction subscriber as a robot would hold one: the callback only decodes and stores
    (Zenoh's thread must not block); the main loop drains ``inbox``."""

    def __init__(self, session, keyexpr: str, record: bool):
        self.inbox: deque = deque()            # decoded messages, appended on Zenoh's thread
        self.raw: list = []                    # (received_ns, key, payload) when recording
        self.undecodable = 0

        def on_sample(sample) -> None:
            payload = sample.payload.to_bytes()
            try:
                p = decode_predictions(payload)
            except MessageError:
                self.undecodable += 1
                return
            self.inbox.append(p)
            if record:
                self.raw.append((time.monotonic_ns(), str(sample.key_expr), payload))

        self.sub = session.declare_subscriber(keyexpr, on_sample)   # kept: GC would undeclare


class LiveErrors:
    """Best-of-K ADE/FDE of received predictions against the file (data mode only).

    Every prediction of every tick counts, for the tracks present at all of its pred_len future
    ticks: the min over samples of the mean and of the final displacement, averaged over those
    (prediction, track) pairs. Not the benchmark protocol (standard windows, ``starnetd eval``).
    """

    def __init__(self, truth: GroundTruth):
        self.truth = truth
        self.pairs = 0
        self.predictions = 0
        self._ade = 0.0
        self._fde = 0.0

    def add(self, p: dict) -> None:
        stamps = future_stamps(p)
        counted = False
        for i, tid in enumerate(p["ids"]):
            future = self.truth.path(tid, stamps, prefix=True)              # [<=T, 2]
            if len(future) < len(stamps):
                continue
            err = np.linalg.norm(p["trajectories"][i] - future[None], axis=-1)  # [K, T]
            self._ade += float(err.mean(axis=1).min())
            self._fde += float(err[:, -1].min())
            self.pairs += 1
            counted = True
        self.predictions += counted

    def result(self) -> dict:
        n = max(self.pairs, 1)
        return {"ade": self._ade / n if self.pairs else None,
                "fde": self._fde / n if self.pairs else None,
                "pairs": self.pairs, "predictions": self.predictions}


def _ms(value) -> str:
    return "  -  " if value is None else f"{value:5.1f}"


def _summary_line(elapsed_s: float, total_s: float, ticks: int, tracks: int, seen: int,
                  status: dict) -> str:
    done = min(max(elapsed_s / total_s, 0.0), 1.0) if total_s > 0 else 1.0
    filled = int(round(done * BAR_WIDTH))
    lat = status["tick_latency_ms"]
    return (f"[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {elapsed_s:5.1f}/{total_s:.0f} s"
            f" | predictions {ticks:4d} | tracks {tracks:3d} now, {seen:4d} seen"
            f" | tick latency p50 {_ms(lat['p50'])} ms  p99 {_ms(lat['p99'])} ms"
            f" | rejected {status['frames_rejected']}")


def run_demo(model_path="models/best.pt", duration_s: float = 20.0, rate_hz: float = 10.0,
             out_png="demo.png", record=None, data_root=None, dataset: str = "zara1",
             speed: float = 4.0, seed: int = 0, echo=print) -> dict:
    """Run the demo for duration_s of wall time; -> what it measured.

    Without data_root: a simulated plaza (seeded by seed) published at rate_hz in real time.
    With data_root: the first test file of dataset, upsampled to rate_hz and published at speed
    x real time, plus live ADE/FDE. record: write every detection sent and prediction received
    to this file (see plot.py for the format; ``plot_recording`` draws it again).
    """
    if duration_s <= 0 or rate_hz <= 0 or speed <= 0:
        raise ValueError(f"duration_s, rate_hz and speed must be > 0, got {duration_s}, "
                         f"{rate_hz}, {speed}")
    model, meta = load_model(model_path)
    dt_s, pred_len = meta["dt_s"], meta["pred_len"]
    truth = GroundTruth()
    live_errors = None
    if data_root is None:
        scene, source = "demo/plaza", "sim"
        crowd = Crowd(SimConfig(), seed=seed)
        frames = crowd.frames(duration_s, rate_hz)
        speed = 1.0
        bounds = (0.0, 0.0, crowd.cfg.width_m, crowd.cfg.height_m)
        what = (f"simulated plaza {crowd.cfg.width_m:.0f} x {crowd.cfg.height_m:.0f} m, "
                f"{crowd.cfg.groups} groups at a time, seed {seed}")
    else:
        root = data.resolve_data_root(data_root)
        path = data.split_files(root, dataset, "test")[0]
        rec = data.read_recording(path)
        scene, source = f"demo/{dataset}", "replay"
        for stamp, ids, xy in replay_frames(rec, None):      # the file's own frames: the truth
            truth.add(stamp, ids, xy)
        live_errors = LiveErrors(truth)
        frames = replay_frames(rec, rate_hz)
        bounds = None
        what = f"{dataset} test file {path.name} at {speed:g}x real time"

    endpoint = loopback_endpoint()
    cfg = DaemonConfig(model_path=str(model_path), instance=INSTANCE,
                       engine=EngineConfig(seed=seed), zenoh=ZenohConfig(mode="peer", listen=(endpoint,)))
    daemon = Daemon(cfg, model, meta, DaemonTransport(cfg.zenoh, cfg.keys, INSTANCE))
    client = ZenohConfig(mode="peer", connect=(endpoint,), listen=("tcp/127.0.0.1:0",),
                         multicast_scouting=False)
    det_key = cfg.keys.detection_key(scene)
    echo(f"starnetd demo: {what}; model {Path(model_path).name} (dt {dt_s} s, horizon "
         f"{pred_len * dt_s:.1f} s); daemon on {endpoint}; {duration_s:g} s")

    sessions, started = [], False
    recent: deque = deque(maxlen=KEEP_PREDICTIONS)
    sent_log: list = []                       # (sent_ns, key, payload) when recording
    received = 0
    seen_ids: set = set()
    published_ids: set = set()
    last_tracks = 0
    sent = 0

    def drain(robot: Robot) -> None:
        nonlocal received, last_tracks
        while robot.inbox:
            p = robot.inbox.popleft()
            if p["scene"] != scene:
                continue
            received += 1
            last_tracks = len(p["ids"])
            seen_ids.update(p["ids"])
            recent.append(p)
            if live_errors is not None:
                live_errors.add(p)

    try:
        daemon.start()
        started = True
        robot_session = open_session(client)
        sessions.append(robot_session)
        robot = Robot(robot_session, f"{cfg.keys.predictions}/**", record is not None)
        tracker = open_session(client)
        sessions.append(tracker)
        pub = tracker.declare_publisher(det_key, encoding=MSGPACK)   # kept referenced

        t0 = time.monotonic()
        next_summary = t0 + 1.0
        stamp0 = None
        for stamp, ids, xy in frames:
            stamp0 = stamp if stamp0 is None else stamp0
            if (stamp - stamp0) / speed >= duration_s:
                break
            if source == "sim":
                truth.add(stamp, ids, xy)
            due = t0 + (stamp - stamp0) / speed
            while True:                        # sleep until the frame is due, summarising
                now = time.monotonic()
                drain(robot)
                if now >= next_summary:
                    echo(_summary_line(now - t0, duration_s, received, last_tracks,
                                       len(seen_ids), daemon.status()))
                    next_summary += 1.0
                if now >= due:
                    break
                time.sleep(min(due, next_summary) - now)
            payload = encode_detections(stamp, ids, xy, seq=sent, source=f"starnetd-demo-{source}")
            pub.put(payload)
            if record is not None:
                sent_log.append((time.monotonic_ns(), det_key, payload))
            sent += 1
            published_ids.update(ids)

        # Let the daemon finish the frames in flight and the robot receive the last tick.
        deadline = time.monotonic() + SETTLE_TIMEOUT_S
        while time.monotonic() < deadline:
            drain(robot)
            st = daemon.status()
            latest = daemon.latest.get(scene)
            newest = max((p["tick"] for p in recent), default=None)
            if st["frames_received"] >= sent and st["inbox"]["depth"] == 0 and (
                    latest is None or newest == latest.pred.scene_tick):
                break
            time.sleep(0.05)
        drain(robot)
        elapsed = time.monotonic() - t0
        status = daemon.status()
        echo(_summary_line(elapsed, duration_s, received, last_tracks, len(seen_ids), status))
    finally:
        for s in reversed(sessions):
            s.close()
        if started:
            daemon.stop(cfg.shutdown_timeout_s)
        else:
            daemon.transport.close()

    if source == "sim":
        # Keep simulating (unpublished) for one horizon so the last ticks have a known future.
        for stamp, ids, xy in crowd.frames(pred_len * dt_s + 1.0, rate_hz):
            truth.add(stamp, ids, xy)

    result = {
        "source": source, "scene": scene, "model": str(model_path), "seed": seed,
        "elapsed_s": elapsed, "frames_sent": sent, "ticks": received,
        "daemon_ticks": status["ticks"], "tracks_seen": len(seen_ids),
        "tracks_published": len(published_ids), "tick_latency_ms": status["tick_latency_ms"],
        "frames_rejected": status["frames_rejected"],
        "rejected_by_reason": status["rejected_by_reason"],
        "skipped_decodes": status["skipped_decodes"], "undecodable": robot.undecodable,
        "status": status, "png": None, "plot_tick": None, "record": None,
    }
    lat = status["tick_latency_ms"]
    echo(f"received {received} predictions ({status['ticks']} daemon ticks, {sent} frames sent), "
         f"{len(seen_ids)} tracks predicted; tick latency p50 {_ms(lat['p50']).strip()} ms, "
         f"p99 {_ms(lat['p99']).strip()} ms; {status['frames_rejected']} frames rejected")

    if live_errors is not None:
        live = live_errors.result()
        result.update(ade=live["ade"], fde=live["fde"], live_pairs=live["pairs"])
        if live["pairs"]:
            echo(f"live best-of-{daemon.engine_cfg.samples} "
                 f"ADE {live['ade']:.3f} m, FDE {live['fde']:.3f} m over {live['pairs']} "
                 f"(prediction, track) pairs of {live['predictions']} ticks: every tick of the "
                 f"stream, tracks present for the whole {pred_len * dt_s:.1f} s future. Live "
                 f"numbers, not the benchmark protocol (that is `starnetd eval`).")
        else:
            echo("live ADE/FDE: no received prediction had a track with a complete future")

    chosen = pick_prediction(list(recent), truth)
    if chosen is not None:
        observed, samples, actual = prediction_views(chosen, truth)
        title = (f"starnetd demo: {what}\nscene {scene}, tick {chosen['tick']} "
                 f"(t = {chosen['stamp_s']:.1f} s), {len(chosen['ids'])} tracks, "
                 f"K = {chosen['samples']}, horizon {chosen['pred_len'] * chosen['dt_s']:.1f} s")
        png = plot_scene(out_png, observed, samples, actual, title, bounds=bounds)
        result.update(png=str(png), plot_tick=chosen["tick"])
        echo(f"wrote {png}: tick {chosen['tick']}, {len(observed)} tracks drawn, "
             f"{complete_futures(chosen, truth)} with their whole future known")
    else:
        echo("no prediction received: no figure written")

    if record is not None:
        entries = sorted(sent_log + robot.raw, key=lambda e: e[0])
        n = write_recording(record, ((key, payload) for _, key, payload in entries))
        result["record"] = str(record)
        echo(f"recorded {n} messages to {record} (starnetd plot --recording {record} "
             f"--scene {scene})")
    return result
