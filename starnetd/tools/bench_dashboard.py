"""Does the dashboard keep up? ``starnetd bench --dashboard``.

A publisher in this process puts compact-tier predictions of ``scenes`` x ``tracks`` (K = 20,
T = 12, random walks) at ``rate_hz`` on a loopback router's bus; ``starnetd dashboard`` runs as
a subprocess on it; ``browsers`` Server-Sent-Event readers follow one scene each (the busiest
and named ones). Each message's stamp_s is the wall time it was published, so every event a
browser gets says how old its tick is. Printed: messages published and taken by the hub, the
events per second each browser got, their age (p50 / p99 ms), and the dashboard's CPU.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np

from starnetd.client import Client
from starnetd.config import ZenohConfig
from starnetd.session import MSGPACK
from starnetd.tools.loopback import loopback_endpoint
from starnetd.wire.messages import encode_predictions


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Reader(threading.Thread):
    """One browser: reads the event stream, keeps each scene event's age."""

    def __init__(self, url: str):
        super().__init__(daemon=True)
        self.url, self.ages_ms, self.events = url, [], 0
        self.stopping = threading.Event()

    def run(self) -> None:
        with urllib.request.urlopen(self.url, timeout=30) as stream:
            event = None
            for raw in stream:
                if self.stopping.is_set():
                    return
                line = raw.decode().rstrip("\n")
                if line.startswith("event: "):
                    event = line[7:]
                elif line.startswith("data: ") and event == "scene":
                    view = json.loads(line[6:])
                    self.ages_ms.append(1e3 * (time.time() - view["stamp_s"]))
                    self.events += 1


def dashboard_figures(
    scenes: int = 20,
    tracks: int = 50,
    rate_hz: float = 2.5,
    duration_s: float = 20.0,
    browsers: int = 3,
) -> dict:
    endpoint = loopback_endpoint()
    router = subprocess.Popen(
        [sys.executable, "-m", "starnetd.cli", "router", "--listen", endpoint],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    board = publisher = None
    try:
        zc = ZenohConfig(mode="client", connect=(endpoint,))
        publisher = _connect(zc)
        board = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "starnetd.cli",
                "dashboard",
                "--http",
                "127.0.0.1:0",
                "--mode",
                "client",
                "--connect",
                endpoint,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        assert board.stdout is not None
        url = re.search(r"(http://\S+)", board.stdout.readline()).group(1)  # type: ignore[union-attr]
        rng = np.random.default_rng(0)
        names = [f"bench/{i:02d}" for i in range(scenes)]
        pubs = [
            publisher.session.declare_publisher(
                publisher.keys.tier_key("compact", n), encoding=MSGPACK
            )
            for n in names
        ]
        start = [rng.uniform(0, 30, (tracks, 2)) for _ in names]
        steps = rng.normal(0, 0.4, (20, 12, tracks, 2)).cumsum(axis=1)  # [K, T, N, 2]
        readers = [_Reader(url + "events")] + [
            _Reader(url + f"events?scene={names[i % scenes]}") for i in range(1, browsers)
        ]
        for r in readers:
            r.start()
        cpu0, t0 = _cpu_s(board.pid), time.monotonic()
        published, k = 0, 0
        while time.monotonic() - t0 < duration_s:
            for i, pub in enumerate(pubs):
                positions = start[i] + 0.5 * k
                samples = positions[None, None] + steps  # [K, T, N, 2]
                pub.put(
                    encode_predictions(
                        scene=names[i],
                        tick=k,
                        stamp_s=time.time(),
                        dt_s=1 / rate_hz,
                        model_id="bench",
                        ids=list(range(tracks)),
                        history_len=np.full(tracks, 8),
                        positions=positions,
                        samples=samples.astype(np.float32),
                        tier="compact",
                    )
                )
                published += 1
            k += 1
            time.sleep(max(0.0, t0 + k / rate_hz - time.monotonic()))
        elapsed = time.monotonic() - t0
        cpu = _cpu_s(board.pid) - cpu0
        with urllib.request.urlopen(url + "api/fleet", timeout=10) as r:
            fleet = json.load(r)
        for r in readers:
            r.stopping.set()
        ages = np.concatenate([np.asarray(r.ages_ms) for r in readers if r.ages_ms] or [[]])
        return {
            "scenes": scenes,
            "tracks": tracks,
            "rate_hz": rate_hz,
            "duration_s": round(elapsed, 1),
            "published": published,
            "scenes_listed": len(fleet["scenes"]),
            "hub_drew": fleet["hub"]["received"],  # turned into views
            "hub_skipped": fleet["hub"]["skipped"],  # replaced by a newer tick first
            "browsers": browsers,
            "events_per_s": [round(r.events / elapsed, 2) for r in readers],
            "age_ms": {
                "p50": float(np.percentile(ages, 50)) if len(ages) else None,
                "p99": float(np.percentile(ages, 99)) if len(ages) else None,
            },
            "dashboard_cpu_percent": round(100 * cpu / elapsed, 1),
        }
    finally:
        if publisher is not None:  # before the router goes
            publisher.close()
        if board is not None:
            board.terminate()
            board.wait(10)
        router.terminate()
        router.wait(10)


def _connect(zc: ZenohConfig) -> Client:
    deadline = time.monotonic() + 30
    while True:  # the router subprocess may not listen yet
        try:
            return Client(zenoh_config=zc)
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def format_dashboard(r: dict) -> str:
    from starnetd.engine.cpu import cpu_info
    from starnetd.tools.bench import cpu_line

    return (
        f"{r['scenes']} scenes x {r['tracks']} tracks at {r['rate_hz']} Hz for {r['duration_s']} s "
        f"({r['published']} compact messages), {r['browsers']} browsers; {cpu_line(cpu_info())}\n\n"
        f"| scenes listed | ticks viewed / skipped by the hub | events/s per browser | "
        f"age of the tick drawn p50 / p99 ms | dashboard CPU |\n|---|---|---|---|---|\n"
        f"| {r['scenes_listed']} | {r['hub_drew']} / {r['hub_skipped']} | "
        f"{', '.join(str(e) for e in r['events_per_s'])} | "
        f"{r['age_ms']['p50']:.0f} / {r['age_ms']['p99']:.0f} | "
        f"{r['dashboard_cpu_percent']:.0f} % of a core |"
    )
