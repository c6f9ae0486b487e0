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
import shlex
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from starnetd.client import Client
from starnetd.config import DaemonConfig, EngineConfig, ZenohConfig
from starnetd.dashboard import Dashboard
from starnetd.engine.noise import model_samples
from starnetd.model.checkpoint import load_model
from starnetd.research import data
from starnetd.research.evaluate import trained_on_test
from starnetd.serve.daemon import Daemon
from starnetd.serve.transport import DaemonTransport
from starnetd.tools.commands import replay_frames
from starnetd.tools.loopback import loopback_endpoint
from starnetd.tools.plot import pick_prediction, plot_scene, prediction_views
from starnetd.tools.recording import GroundTruth, complete_futures, future_stamps, write_recording
from starnetd.tools.sim import Crowd, SimConfig

log = logging.getLogger(__name__)

INSTANCE = "demo"
KEEP_PREDICTIONS = 60  # recent decoded predictions kept for the figure (~24 s at 2.5 Hz)
SETTLE_TIMEOUT_S = 5.0  # after the last frame, how long to wait for the last predictions
BAR_WIDTH = 24


class Robot:
    """A robot, as the client library gives it one: a subscription to the full tier of every
    scene (latest wins per scene: a tick replaced before it was read counts as ``dropped``),
    and when recording, the raw samples tapped on Zenoh's thread."""

    def __init__(self, client: Client, record: bool):
        self.raw: list = []  # (received_ns, key, payload) when recording
        tap = (
            (lambda key, payload: self.raw.append((time.monotonic_ns(), key, payload)))
            if (record)
            else None
        )
        self.sub = client.subscribe("**", tier="full", tap=tap)

    @property
    def undecodable(self) -> int:
        return self.sub.undecodable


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
        for i, tid in enumerate(p.ids):
            future = self.truth.path(tid, stamps, prefix=True)  # [<=T, 2]
            if len(future) < len(stamps):
                continue
            err = np.linalg.norm(p.samples[i] - future[None], axis=-1)  # [K, T]
            self._ade += float(err.mean(axis=1).min())
            self._fde += float(err[:, -1].min())
            self.pairs += 1
            counted = True
        self.predictions += counted

    def result(self) -> dict:
        n = max(self.pairs, 1)
        return {
            "ade": self._ade / n if self.pairs else None,
            "fde": self._fde / n if self.pairs else None,
            "pairs": self.pairs,
            "predictions": self.predictions,
        }


def _ms(value) -> str:
    return "  -  " if value is None else f"{value:5.1f}"


def _summary_line(
    elapsed_s: float, total_s: float, ticks: int, tracks: int, seen: int, status: dict
) -> str:
    done = min(max(elapsed_s / total_s, 0.0), 1.0) if total_s > 0 else 1.0
    filled = round(done * BAR_WIDTH)
    lat = status["tick_latency_ms"]
    return (
        f"[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {elapsed_s:5.1f}/{total_s:.0f} s"
        f" | predictions {ticks:4d} | tracks {tracks:3d} now, {seen:4d} seen"
        f" | tick latency p50 {_ms(lat['p50'])} ms  p99 {_ms(lat['p99'])} ms"
        f" | rejected {status['frames_rejected']}"
    )


@dataclass
class Source:
    """What the tracker publishes and what is known of it (phase 1)."""

    scene: str
    kind: str  # "sim" | "replay"
    frames: Iterator  # (stamp_s, ids, xy [N, 2])
    truth: GroundTruth  # grows while a simulation runs; the whole file for a replay
    speed: float
    what: str
    bounds: tuple | None = None
    crowd: Crowd | None = None
    live_errors: LiveErrors | None = None
    recording: str | None = None  # a replay's file stem, and its set
    dataset: str | None = None


@dataclass
class Received:
    """What the robot got, drained on the main thread (phase 2)."""

    scene: str
    live_errors: LiveErrors | None
    recent: deque = field(default_factory=lambda: deque(maxlen=KEEP_PREDICTIONS))
    count: int = 0
    last_tracks: int = 0
    seen_ids: set = field(default_factory=set)

    def drain(self, robot: Robot) -> None:
        while (p := robot.sub.get(0)) is not None:
            if p.scene != self.scene:
                continue
            self.count += 1
            self.last_tracks = len(p.ids)
            self.seen_ids.update(p.ids)
            self.recent.append(p)
            if self.live_errors is not None:
                self.live_errors.add(p)


@dataclass
class Sent:
    """What the tracker published."""

    frames: int = 0
    ids: set = field(default_factory=set)
    log: list = field(default_factory=list)  # (sent_ns, key, payload) when recording


def run_demo(
    model_path="models/best.pt",
    duration_s: float = 20.0,
    rate_hz: float = 10.0,
    out_png="demo.png",
    record=None,
    data_root=None,
    dataset: str = "zara1",
    speed: float = 4.0,
    seed: int = 0,
    echo=print,
    dashboard: str | None = None,
) -> dict:
    """Run the demo for duration_s of wall time; -> what it measured.

    Without data_root: a simulated plaza (seeded by seed) published at rate_hz in real time.
    With data_root: the first test file of dataset, upsampled to rate_hz and published at speed
    x real time, plus live ADE/FDE. record: write every detection sent and prediction received
    to this file (recording.py has the format; ``plot_recording`` draws it again).
    dashboard: "HOST:PORT" to serve the fleet dashboard on while the demo runs.
    """
    if duration_s <= 0 or rate_hz <= 0 or speed <= 0:
        raise ValueError(
            f"duration_s, rate_hz and speed must be > 0, got {duration_s}, {rate_hz}, {speed}"
        )
    model, meta = load_model(model_path)
    source = _source(data_root, dataset, duration_s, rate_hz, speed, seed)
    endpoint = loopback_endpoint()
    cfg = DaemonConfig(
        model_path=str(model_path),
        instance=INSTANCE,
        engine=EngineConfig(seed=seed, samples=model_samples(model)),
        zenoh=ZenohConfig(mode="peer", listen=(endpoint,)),
    )
    daemon = Daemon(
        cfg, model, meta, DaemonTransport(cfg.zenoh, cfg.keys, INSTANCE, cfg.matching_warmup_s)
    )
    echo(
        f"starnetd demo: {source.what}; model {Path(model_path).name} (dt {meta['dt_s']} s, "
        f"horizon {meta['pred_len'] * meta['dt_s']:.1f} s); daemon on {endpoint}; {duration_s:g} s"
    )
    received = Received(source.scene, source.live_errors)
    sent = Sent()
    robot, status, elapsed = _run_live(
        daemon,
        cfg,
        endpoint,
        source,
        duration_s,
        record is not None,
        received,
        sent,
        echo,
        dashboard,
    )
    if source.crowd is not None:
        # Keep simulating (unpublished) for one horizon so the last ticks have a known future.
        for stamp, ids, xy in source.crowd.frames(meta["pred_len"] * meta["dt_s"] + 1.0, rate_hz):
            source.truth.add(stamp, ids, xy)
    result = _report(daemon, model_path, seed, source, received, sent, robot, status, elapsed, echo)
    _draw(result, source, received, out_png, echo)
    if record is not None:
        entries = sorted(sent.log + robot.raw, key=lambda e: e[0])
        n = write_recording(record, ((key, payload) for _, key, payload in entries))
        result["record"] = str(record)
        echo(
            f"recorded {n} messages to {record} (starnetd plot --stream "
            f"{shlex.quote(str(record))} --scene {shlex.quote(source.scene)})"
        )
    return result


def _source(
    data_root, dataset: str, duration_s: float, rate_hz: float, speed: float, seed: int
) -> Source:
    """Phase 1: the simulated plaza, or the first test file of ``dataset``."""
    if data_root is None:
        crowd = Crowd(SimConfig(), seed=seed)
        return Source(
            scene="demo/plaza",
            kind="sim",
            frames=crowd.frames(duration_s, rate_hz),
            truth=GroundTruth(),
            speed=1.0,
            bounds=(0.0, 0.0, crowd.cfg.width_m, crowd.cfg.height_m),
            what=(
                f"simulated plaza {crowd.cfg.width_m:.0f} x {crowd.cfg.height_m:.0f} m, "
                f"{crowd.cfg.groups} groups at a time, seed {seed}"
            ),
            crowd=crowd,
        )
    root = data.resolve_data_root(data_root)
    path = data.split_files(root, dataset, "test")[0]
    rec = data.read_recording(path)
    truth = GroundTruth()
    for stamp, ids, xy in replay_frames(rec, None):  # the file's own frames: the truth
        truth.add(stamp, ids, xy)
    return Source(
        scene=f"demo/{dataset}",
        kind="replay",
        frames=iter(replay_frames(rec, rate_hz)),
        truth=truth,
        speed=speed,
        what=f"{dataset} test file {path.name} at {speed:g}x real time",
        live_errors=LiveErrors(truth),
        recording=rec.name,
        dataset=dataset,
    )


def _run_live(
    daemon, cfg, endpoint, source, duration_s, record, received, sent, echo, dashboard=None
):
    """Phase 2: the daemon, a robot and a tracker on loopback until the frames are sent and
    the last predictions are in; -> (robot, final status, elapsed s)."""
    client = ZenohConfig(
        mode="peer", connect=(endpoint,), listen=("tcp/127.0.0.1:0",), multicast_scouting=False
    )
    sessions, started = [], False
    try:
        daemon.start()
        started = True
        robot_client = Client(zenoh_config=client, keys=cfg.keys)
        sessions.append(robot_client)
        if dashboard is not None:
            host, _, port = dashboard.rpartition(":")
            board = Dashboard(robot_client, host or "127.0.0.1", int(port)).start()
            sessions.append(board)  # closed in reverse: the board before its client
            echo(f"dashboard on {board.url}")
        robot = Robot(robot_client, record)
        tracker = Client(zenoh_config=client, keys=cfg.keys)
        sessions.append(tracker)
        pub = tracker.publisher(source.scene)
        t0 = time.monotonic()
        _publish(pub, source, duration_s, t0, record, robot, received, sent, daemon, echo)
        _settle(daemon, robot, received, sent)
        elapsed = time.monotonic() - t0
        status = daemon.status()
        echo(
            _summary_line(
                elapsed,
                duration_s,
                received.count,
                received.last_tracks,
                len(received.seen_ids),
                status,
            )
        )
    finally:
        for s in reversed(sessions):
            s.close()
        if started:
            daemon.stop(cfg.shutdown_timeout_s)
        else:
            daemon.transport.close()
    return robot, status, elapsed


def _publish(pub, source, duration_s, t0, record, robot, received, sent, daemon, echo):
    """Each frame at its due time (stamp / speed after the first), a summary line a second."""
    next_summary = t0 + 1.0
    stamp0 = None
    for stamp, ids, xy in source.frames:
        stamp0 = stamp if stamp0 is None else stamp0
        if (stamp - stamp0) / source.speed >= duration_s:
            break
        if source.kind == "sim":
            source.truth.add(stamp, ids, xy)
        due = t0 + (stamp - stamp0) / source.speed
        while True:  # sleep until the frame is due, summarising
            now = time.monotonic()
            received.drain(robot)
            if now >= next_summary:
                echo(
                    _summary_line(
                        now - t0,
                        duration_s,
                        received.count,
                        received.last_tracks,
                        len(received.seen_ids),
                        daemon.status(),
                    )
                )
                next_summary += 1.0
            if now >= due:
                break
            time.sleep(min(due, next_summary) - now)
        payload = pub.put(stamp, ids, xy, seq=sent.frames, source=f"starnetd-demo-{source.kind}")
        if record:
            sent.log.append((time.monotonic_ns(), pub.key, payload))
        sent.frames += 1
        sent.ids.update(ids)


def _settle(daemon, robot, received, sent) -> None:
    """Let the daemon finish the frames in flight and the robot receive the last tick."""
    deadline = time.monotonic() + SETTLE_TIMEOUT_S
    while time.monotonic() < deadline:
        received.drain(robot)
        st = daemon.status()
        latest = daemon.latest.get(received.scene)
        newest = max((p.tick for p in received.recent), default=None)
        if (
            st["frames_received"] >= sent.frames
            and st["inbox"]["depth"] == 0
            and (latest is None or newest == latest.pred.scene_tick)
        ):
            break
        time.sleep(0.05)
    received.drain(robot)


def _report(daemon, model_path, seed, source, received, sent, robot, status, elapsed, echo):
    """Phase 3: what was measured, printed and returned."""
    lat = status["tick_latency_ms"]
    result = {
        "source": source.kind,
        "scene": source.scene,
        "model": str(model_path),
        "seed": seed,
        "elapsed_s": elapsed,
        "frames_sent": sent.frames,
        "ticks": received.count,
        "daemon_ticks": status["ticks"],
        "tracks_seen": len(received.seen_ids),
        "tracks_published": len(sent.ids),
        "tick_latency_ms": lat,
        "frames_rejected": status["frames_rejected"],
        "rejected_by_reason": status["rejected_by_reason"],
        "skipped_decodes": status["skipped_decodes"],
        "undecodable": robot.undecodable,
        "dropped_by_robot": robot.sub.dropped,
        "status": status,
        "png": None,
        "plot_tick": None,
        "record": None,
    }
    echo(
        f"received {received.count} predictions ({status['ticks']} daemon ticks, {sent.frames} "
        f"frames sent), {len(received.seen_ids)} tracks predicted; tick latency p50 "
        f"{_ms(lat['p50']).strip()} ms, p99 {_ms(lat['p99']).strip()} ms; "
        f"{status['frames_rejected']} frames rejected"
    )
    if source.live_errors is not None:
        live = source.live_errors.result()
        result.update(ade=live["ade"], fde=live["fde"], live_pairs=live["pairs"])
        horizon_s = daemon.engine_cfg.pred_len * daemon.engine_cfg.dt_s
        seen = trained_on_test(daemon.meta, [source.recording] if source.recording else []) or []
        result["trained_on_test"] = seen
        if live["pairs"]:
            echo(
                f"live best-of-{daemon.engine_cfg.samples} "
                f"ADE {live['ade']:.3f} m, FDE {live['fde']:.3f} m over {live['pairs']} "
                f"(prediction, track) pairs of {live['predictions']} ticks: every tick of the "
                f"stream, tracks present for the whole {horizon_s:.1f} s future. Live "
                f"numbers, not the benchmark protocol (that is `starnetd eval`)."
            )
        else:
            echo("live ADE/FDE: no received prediction had a track with a complete future")
        if seen:
            echo(
                f"the model trained on (part of) {seen[0]}: these are no test scores; "
                f"models/starnet-{source.dataset}.pt has not seen it (--model)"
            )
    return result


def _draw(result, source, received, out_png, echo) -> None:
    """Phase 4: one received tick as a Figure-3-style PNG."""
    chosen = pick_prediction(list(received.recent), source.truth)
    if chosen is None:
        echo("no prediction received: no figure written")
        return
    observed, samples, actual = prediction_views(chosen, source.truth)
    title = (
        f"starnetd demo: {source.what}\nscene {source.scene}, tick {chosen.tick} "
        f"(t = {chosen.stamp_s:.1f} s), {len(observed)} of {len(chosen.ids)} tracks, "
        f"K = {chosen.num_samples}, horizon {chosen.pred_len * chosen.dt_s:.1f} s"
    )
    png = plot_scene(out_png, observed, samples, actual, title, bounds=source.bounds)
    result.update(png=str(png), plot_tick=chosen.tick)
    echo(
        f"wrote {png}: tick {chosen.tick}, {len(observed)} of {len(chosen.ids)} tracks drawn, "
        f"{complete_futures(chosen, source.truth)} with their whole future known"
    )
