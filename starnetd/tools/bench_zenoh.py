"""End-to-end figures through a real daemon subprocess over Zenoh on loopback TCP.

Latency = detection ``put`` to prediction received, both on this process's monotonic clock.
Capacity = the most tracks (in scenes of 100) the daemon keeps current at 2.5 Hz: no skipped
decodes, every tick predicted, p99 latency under one tick; for a given split of the cores into
workers x torch threads.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from starnetd.config import KeysConfig, ZenohConfig
from starnetd.session import Demand, open_session
from starnetd.tools.loopback import loopback_endpoint
from starnetd.tools.sim import WalkerScene
from starnetd.wire.messages import decode_predictions, encode_detections

PROJECT = Path(__file__).resolve().parents[2]
KEYS = KeysConfig()  # the daemon's default keys, which the benchmark runs


def _model_path() -> str:
    for name in ("best.pt", "starnet-zara1.pt"):
        if (PROJECT / "models" / name).exists():
            return str(PROJECT / "models" / name)
    raise FileNotFoundError("no model in models/")


def spawn_daemon(
    model_path: str,
    endpoint: str,
    config: Path,
    stdout=subprocess.DEVNULL,
    instance: str | None = None,
) -> subprocess.Popen:
    """``starnetd run`` as a subprocess listening on ``endpoint`` with a TOML config file (the
    bench and the soak each write their own)."""
    args = [
        sys.executable,
        "-m",
        "starnetd.cli",
        "--log-level",
        "warning",
        "run",
        "--model",
        model_path,
        "--listen",
        endpoint,
        "--config",
        str(config),
    ]
    if instance is not None:
        args += ["--instance", instance]
    return subprocess.Popen(args, cwd=PROJECT, stdout=stdout, stderr=subprocess.STDOUT)


def wait_alive(
    session: zenoh.Session, instance: str, proc: subprocess.Popen, timeout_s: float = 60.0
) -> bool:
    """Poll the liveliness token until it is there (True) or the process ended or the deadline
    passed (False)."""
    deadline = time.monotonic() + timeout_s
    key = KEYS.alive_key(instance)
    while not any(r.ok for r in session.liveliness().get(key, timeout=1)):
        if time.monotonic() > deadline or proc.poll() is not None:
            return False
        time.sleep(0.2)
    return True


def daemon_status(session: zenoh.Session, instance: str, timeout_s: float = 3.0) -> dict | None:
    """The status JSON of one daemon, or None if it does not answer."""
    for r in session.get(KEYS.status_key(instance), timeout=timeout_s):
        if r.ok:
            return json.loads(r.ok.payload.to_string())
    return None


class DaemonProcess:
    def __init__(self, threads: int = 1, workers: int = 1, settings: tuple[str, ...] = ()):
        """``settings``: more top-level lines of its TOML config ("keep_warm_s = 0")."""
        self.endpoint = loopback_endpoint()
        cfg = PROJECT / "runs" / "bench-daemon.toml"
        cfg.parent.mkdir(exist_ok=True)
        top = [f"torch_threads = {threads}", f"workers = {workers}", *settings]
        cfg.write_text("\n".join(top) + "\n[engine]\nmax_tracks = 2000\n")
        self.proc = spawn_daemon(_model_path(), self.endpoint, cfg, instance="bench")
        self.session = open_session(
            ZenohConfig(connect=(self.endpoint,), listen=("tcp/127.0.0.1:0",))
        )
        if not wait_alive(self.session, "bench", self.proc):
            raise RuntimeError("benchmark daemon did not start")

    def status(self) -> dict:
        status = daemon_status(self.session, "bench")
        if status is None:
            raise RuntimeError("no status")
        return status

    def close(self) -> None:
        self.session.close()
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def run_case(
    d: DaemonProcess,
    tag: str,
    scenes: int,
    per_scene: int,
    ticks: int,
    rate_hz: float = 2.5,
    drain_s: float = 1.5,
) -> dict:
    sent: dict[tuple[str, int], int] = {}
    latencies: list[float] = []
    received: set = set()
    lock = threading.Lock()

    def on_sample(sample):
        now = time.monotonic_ns()
        p = decode_predictions(sample.payload.to_bytes())
        with lock:
            t0 = sent.get((p.scene, p.tick))
            if t0 is not None:
                latencies.append((now - t0) / 1e6)
                received.add((p.scene, p.tick))

    sub = d.session.declare_subscriber(KEYS.prediction_key(f"{tag}/**"), on_sample)
    pubs = [d.session.declare_publisher(KEYS.detection_key(f"{tag}/s{i}")) for i in range(scenes)]
    # A publisher sends nothing until it knows of a subscriber (through a router that takes a
    # moment): the first frames would be lost and the case judged on them.
    deadline = time.monotonic() + 10.0
    while not all(Demand(pub, 0.0) for pub in pubs) and time.monotonic() < deadline:
        time.sleep(0.01)
    worlds = [WalkerScene(per_scene, seed=i) for i in range(scenes)]
    start = time.monotonic()
    for k in range(ticks):
        for i, (pub, world) in enumerate(zip(pubs, worlds, strict=True)):
            stamp, dets = world.frame(k)
            payload = encode_detections(
                stamp, [t[0] for t in dets], np.array([t[1:] for t in dets])
            )
            with lock:
                sent[(f"{tag}/s{i}", k)] = time.monotonic_ns()
            pub.put(payload)
        delay = start + (k + 1) / rate_hz - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    time.sleep(drain_s)  # the last predictions are still on their way
    sub.undeclare()
    for pub in pubs:
        pub.undeclare()
    expected = scenes * (ticks - 1)  # the first tick of a track has one observation
    arr = np.array(latencies) if latencies else np.array([np.inf])
    return {
        "p50": float(np.percentile(arr, 50)),
        "p99": float(np.percentile(arr, 99)),
        "max": float(arr.max()),
        "received": len(received),
        "expected": expected,
    }


def e2e_latency(threads: int, workers: int = 1, quick: bool = False) -> dict:
    """Detection put -> prediction received, per case, each case on a daemon of its own so
    that its status's stage breakdown (where the daemon's part of the time goes) is that
    case's alone. 100 ticks a case (30 with quick); 300 for the cases issue 16's targets judge
    (10 and 100 tracks), whose p99 over 100 ticks was the second-worst frame: two runs of one
    commit disagreed by 2-4 x there."""
    drain_s = 1.0 if quick else 1.5
    out = {}
    cases = [
        (f"1 scene x {n} tracks", f"lat{n}", 1, n, t)
        for n, t in ((10, 300), (100, 300), (500, 100))
    ]
    cases.append(("20 scenes x 25 tracks", "lat20x25", 20, 25, 100))
    for name, tag, scenes, per_scene, ticks in cases:
        d = DaemonProcess(threads, workers)
        try:
            r = run_case(d, tag, scenes, per_scene, 30 if quick else ticks, drain_s=drain_s)
            r["stages_ms"] = d.status()["stages_ms"]
            out[name] = r
        finally:
            d.close()
    return out


def settings_e2e(
    settings: tuple[str, ...], threads: int, tracks: int, runs: int, ticks: int = 100
) -> list[dict]:
    """One scene of ``tracks`` end to end (the e2e case) on a daemon of its own per setting (a
    top-level TOML line, "" for the defaults), the settings taking turns ``runs`` times, so
    that the machine's drift falls on each alike: -> one row per run."""
    rows = []
    for run in range(runs):
        for setting in settings:
            d = DaemonProcess(threads, 1, (setting,) if setting else ())
            try:
                before = d.status()
                r = run_case(d, f"ab{tracks}", 1, tracks, ticks)
                status = d.status()
            finally:
                d.close()
            faults = status["minor_page_faults"] - before["minor_page_faults"]
            rows.append(
                {
                    "run": run + 1,
                    "setting": setting or "(defaults)",
                    **r,
                    "status": status,
                    "faults_per_tick": faults / max(status["ticks"] - before["ticks"], 1),
                }
            )
    return rows


def format_settings_e2e(rows: list[dict]) -> str:
    lines = [
        "| run | setting | e2e p50 / p99 ms | tick p50 / p99 | e2e − tick p50 | inbox p99 | "
        "page faults / tick | received |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        tick, inbox = r["status"]["stages_ms"]["tick"], r["status"]["stages_ms"]["inbox"]
        if tick["p50"] is None:  # nothing was predicted
            figures = "– | – | – | – | –"
        else:
            figures = (
                f"{r['p50']:.1f} / {r['p99']:.1f} | {tick['p50']:.1f} / {tick['p99']:.1f} | "
                f"{r['p50'] - tick['p50']:+.1f} | {inbox['p99']:.2f} | {r['faults_per_tick']:.0f}"
            )
        lines.append(
            f"| {r['run']} | `{r['setting']}` | {figures} | {r['received']}/{r['expected']} |"
        )
    return "\n".join(lines)


def capacity_tracks(d: DaemonProcess, quick: bool = False, per_scene: int = 100) -> int:
    ticks, drain_s = (6, 1.0) if quick else (15, 1.5)
    best = 0
    # from one scene up: 0 then says that not even one scene of per_scene tracks kept up
    for total in (100, 200, 300, 500, 750, 1000, 1250, 1500, 2000, 2500, 3000, 4000):
        before = d.status()["skipped_decodes"]
        r = run_case(d, f"cap{total}", total // per_scene, per_scene, ticks, drain_s=drain_s)
        skipped = d.status()["skipped_decodes"] - before
        if skipped or r["received"] < r["expected"] or r["p99"] > 400.0:
            break
        best = total
    return best
