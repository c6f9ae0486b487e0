"""A small scene's end to end beside a heavy one (`starnetd bench --neighbours`): what one
scene's load costs another's robot.

One daemon per case: a scene of 10 walkers at 2.5 Hz in real time, as the bench's end-to-end
case sends it, and beside it nothing, a scene of 1,000 walkers in real time, or the same
1,000 walkers stamped 0.4 s apart but sent at 20 Hz (a replay run too fast, a tracker whose
clock races: inside every admission limit, but 8 x the work a real-time scene brings), all
on one worker; and the real-time neighbour pinned to the other of two workers
(DaemonConfig.worker_scenes). The worker does not preempt a tick, so a small scene's frame
that comes during a heavy tick waits for it; a scene that takes over half of its worker's time
waits while the others' frames do (serve/inbox.py).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from starnetd.config import KeysConfig
from starnetd.session import Demand
from starnetd.tools.bench_zenoh import DaemonProcess, run_case
from starnetd.tools.sim import WalkerScene
from starnetd.wire.messages import encode_detections

SMALL_TRACKS = 10
SMALL_TAG = "nb"
KEYS = KeysConfig()  # the daemon's default keys, which the benchmark runs


@dataclass(frozen=True)
class Heavy:
    """The neighbour: ``tracks`` walkers, frames stamped ``step_s`` apart, ``rate_hz`` of them
    a second (step_s x rate_hz: how many times faster than real time its stamps run)."""

    tracks: int
    rate_hz: float
    step_s: float = 0.4
    # 2: the daemon has two workers (the threads split between them) and the neighbour is
    # pinned to one of them (DaemonConfig.worker_scenes), the small scene hashed to the other
    workers: int = 1

    def label(self) -> str:
        speed = self.step_s * self.rate_hz
        if abs(speed - 1) < 1e-9:
            pace = "in real time"
        elif abs(speed - 1) <= 0.01 + 1e-9:  # SWEEP_HZ
            pace = f"in real time but {abs(1 - speed):.0%} slower (every phase)"
        else:
            pace = f"{speed:g} x real time"
        where = "" if self.workers == 1 else f", pinned to the other of {self.workers} workers"
        return f"beside {self.tracks} tracks at {self.rate_hz:.3g} Hz, {pace}{where}"


# The neighbour "in real time" sends 1 % slower than the small scene (its stamps 0.4 s apart,
# a frame every 0.404 s): over the small scene's 100 frames their phase sweeps a whole period,
# so the figures hold every phase once (at 2.5 Hz both, the phase was whatever the start left,
# and a run's p50 was 10 ms or 175 ms by that alone).
SWEEP_HZ = 2.5 * 0.99


def default_cases(quick: bool = False) -> list[Heavy | None]:
    """Alone (None); beside a heavy scene in real time (SWEEP_HZ), and 8 x real time, on the
    same worker; beside it in real time on another worker."""
    tracks = 300 if quick else 1000
    return [
        None,
        Heavy(tracks, SWEEP_HZ),
        Heavy(tracks, 20.0),
        Heavy(tracks, SWEEP_HZ, workers=2),
    ]


HEAVY_KEY = "nbheavy"


class HeavySender:
    """Sends the neighbour's frames on a thread of its own until ``stop``, and counts the
    ticks the daemon predicts for it."""

    def __init__(self, d: DaemonProcess, key: str, heavy: Heavy):
        self.heavy, self.sent, self.predicted = heavy, 0, 0
        self._stop = threading.Event()
        self._sub = d.session.declare_subscriber(KEYS.prediction_key(key), self._on_prediction)
        self._pub = d.session.declare_publisher(KEYS.detection_key(key))
        deadline = time.monotonic() + 10.0
        while not Demand(self._pub, 0.0) and time.monotonic() < deadline:
            time.sleep(0.01)  # its first frames would be lost before the daemon's subscriber
        self._world = WalkerScene(heavy.tracks, seed=100, dt_s=heavy.step_s)
        self._thread = threading.Thread(target=self._send, daemon=True)
        self._thread.start()

    def _on_prediction(self, _sample) -> None:
        # a message a tick; not decoded: this process shares the daemon's cores
        self.predicted += 1

    def _send(self) -> None:
        start = time.monotonic()
        while not self._stop.is_set():
            stamp, dets = self._world.frame(self.sent)
            xy = np.array([t[1:] for t in dets])  # [tracks, 2]
            self._pub.put(encode_detections(stamp, [t[0] for t in dets], xy))
            self.sent += 1
            self._stop.wait(max(0.0, start + self.sent / self.heavy.rate_hz - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._pub.undeclare()
        self._sub.undeclare()


def neighbour_figures(
    threads: int = 2, ticks: int = 100, cases: list[Heavy | None] | None = None
) -> dict:
    """One row per case (default_cases()): the small scene's ticks predicted and latency (put
    -> received, ms) over ``ticks`` frames, the neighbour's frames sent and ticks predicted,
    and what the daemon's status said."""
    rows = []
    for heavy in default_cases() if cases is None else cases:
        workers = 1 if heavy is None else heavy.workers
        pin = (f'worker_scenes = ["{HEAVY_KEY}=0"]',) if workers > 1 else ()
        d = DaemonProcess(max(threads // workers, 1), workers, pin)
        try:
            sender = None if heavy is None else HeavySender(d, HEAVY_KEY, heavy)
            try:
                small = run_case(d, SMALL_TAG, 1, SMALL_TRACKS, ticks, drain_s=1.0)
            finally:
                if sender is not None:
                    sender.stop()
            status = d.status()
        finally:
            d.close()
        rows.append(
            {
                "case": "alone" if heavy is None else heavy.label(),
                "workers": status["workers"],
                "worker_status": status["worker_status"],
                "small": small,
                "heavy_sent": 0 if sender is None else sender.sent,
                "heavy_ticks": 0 if sender is None else sender.predicted,
                "skipped_decodes": status["skipped_decodes"],
                "rejected_by_reason": status["rejected_by_reason"],
                "stages_ms": status["stages_ms"],
            }
        )
    return {"threads": threads, "small_tracks": SMALL_TRACKS, "ticks": ticks, "cases": rows}


def format_neighbours(r: dict) -> str:
    from starnetd.engine.cpu import cpu_info
    from starnetd.tools.bench import cpu_line

    lines = [
        f"{cpu_line(cpu_info())}; one worker of {r['threads']} torch threads (two workers: "
        f"the threads split between them); a scene of {r['small_tracks']} walkers at 2.5 Hz, "
        f"{r['ticks']} frames, alone or beside a neighbour:",
        "",
        "| neighbour | small scene: ticks predicted | end to end p50 / p99 / max ms | "
        "neighbour: frames sent, ticks predicted | refused, by reason |",
        "|---|---|---|---|---|",
    ]
    for row in r["cases"]:
        s = row["small"]
        refused = ", ".join(f"{k} {v}" for k, v in sorted(row["rejected_by_reason"].items()))
        lines.append(
            f"| {row['case']} | {s['received']} / {s['expected']} | "
            f"{s['p50']:.1f} / {s['p99']:.1f} / {s['max']:.1f} | "
            f"{row['heavy_sent']}, {row['heavy_ticks']} | {refused or 'none'} |"
        )
    return "\n".join(lines)
