"""Fleet figures (``starnetd bench --fleet``), through a ``starnetd router`` on loopback with
every daemon in client mode, as deployed (deploy/docker-compose.yml).

* Capacity at 2.5 Hz (scenes of 100 walkers, as bench_zenoh.capacity_tracks judges it: every
  tick predicted, no skipped decode on any member, p99 under 400 ms) of one daemon with two
  torch threads, and of a fleet of two daemons with one thread each, on this machine's cores.
* The failover gap: a fleet of two streams ``scenes`` scenes; one member is killed (SIGKILL),
  and for every scene it served, the time from the kill to that scene's next prediction (from
  the member that takes it over) is measured; the killed member is restarted and rejoins
  before the next kill. p50 and p99 over every affected scene of every kill.
* The router restart: the same fleet of two streams through a router that is killed (SIGKILL)
  and restarted on its port; from the moment the port accepts connections again to the next
  prediction of every scene (issue 13: within 2 s). p50 and p99 over every scene of every
  restart.
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from starnetd.config import KeysConfig, ZenohConfig
from starnetd.session import TransportError, open_session
from starnetd.tools.bench_zenoh import _model_path, daemon_status, run_case, wait_alive
from starnetd.tools.loopback import loopback_endpoint, wait_port
from starnetd.tools.sim import WalkerScene
from starnetd.wire.messages import decode_predictions, encode_detections

PROJECT = Path(__file__).resolve().parents[2]
FLEET = "bench"
KEYS = KeysConfig()  # the daemon's default keys, which the benchmark runs


class _Bus:
    """A router subprocess and a client session of it (what run_case needs: ``session``)."""

    def __init__(self):
        self.endpoint = loopback_endpoint()
        self.router = self._start_router()
        deadline = time.monotonic() + 30
        while True:
            try:
                self.session = open_session(ZenohConfig(mode="client", connect=(self.endpoint,)))
                break
            except TransportError:
                if time.monotonic() > deadline or self.router.poll() is not None:
                    raise
                time.sleep(0.2)
        self.members: dict[str, subprocess.Popen] = {}

    def _start_router(self) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-m", "starnetd.cli", "router", "--listen", self.endpoint],
            cwd=PROJECT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )

    def restart_router(self, timeout_s: float = 30.0) -> float:
        """SIGKILL the router, start it again on its port; -> when the port accepts again."""
        self.router.send_signal(signal.SIGKILL)
        self.router.wait(10)
        self.router = self._start_router()
        return wait_port(int(self.endpoint.rsplit(":", 1)[1]), self.router, timeout_s)

    def start_member(self, name: str, threads: int, fleet: bool = True) -> None:
        config = PROJECT / "runs" / f"bench-fleet-{name}.toml"
        config.parent.mkdir(exist_ok=True)
        config.write_text(f"torch_threads = {threads}\n[engine]\nmax_tracks = 2000\n")
        args = [sys.executable, "-m", "starnetd.cli", "--log-level", "warning", "run"]
        args += ["--model", _model_path(), "--config", str(config), "--instance", name]
        args += ["--mode", "client", "--connect", self.endpoint]
        if fleet:
            args += ["--fleet", FLEET]
        self.members[name] = proc = subprocess.Popen(
            args, cwd=PROJECT, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT
        )
        if not wait_alive(self.session, name, proc):
            raise RuntimeError(f"fleet member {name} did not start")

    def status(self, name: str) -> dict:
        status = daemon_status(self.session, name)
        if status is None:
            raise RuntimeError(f"no status from {name}")
        return status

    def wait_formed(self, names: set[str], timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            seen = [daemon_status(self.session, n) for n in names]
            if all(s and set(s["fleet"]["members"]) == names for s in seen):
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"the fleet did not form as {sorted(names)}")
            time.sleep(0.2)

    def close(self) -> None:
        self.session.close()
        for proc in [*self.members.values(), self.router]:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()


def _capacity(bus: _Bus, names: list[str], quick: bool, per_scene: int = 100) -> int:
    ticks, drain_s = (6, 1.0) if quick else (15, 1.5)
    best = 0
    for total in (500, 750, 1000, 1250, 1500, 2000, 2500, 3000, 4000):
        before = sum(bus.status(n)["skipped_decodes"] for n in names)
        r = run_case(bus, f"cap{total}", total // per_scene, per_scene, ticks, drain_s=drain_s)
        skipped = sum(bus.status(n)["skipped_decodes"] for n in names) - before
        if skipped or r["received"] < r["expected"] or r["p99"] > 400.0:
            break
        best = total
    return best


def capacity_by_layout(threads: int = 2, quick: bool = False) -> dict:
    """{"1 instance x 2 threads": tracks, "2 instances x 1 thread": tracks}."""
    out = {}
    for label, members, per in (
        (f"1 instance x {threads} threads", 1, threads),
        (f"{threads} instances x 1 thread", threads, 1),
    ):
        bus = _Bus()
        try:
            names = [f"cap{i}" for i in range(members)]
            for name in names:
                bus.start_member(name, per, fleet=members > 1)
            if members > 1:
                bus.wait_formed(set(names))
            out[label] = _capacity(bus, names, quick)
        finally:
            bus.close()
    return out


class _Stream:
    """``scenes`` scenes of ``tracks`` walkers at 2.5 Hz; every prediction's arrival kept."""

    def __init__(self, bus: _Bus, scenes: int, tracks: int):
        self.arrivals: dict[str, list[tuple[float, str | None]]] = {}
        self._lock = threading.Lock()
        self.stopped = threading.Event()
        self.names = [f"failover/s{i}" for i in range(scenes)]
        self.worlds = [WalkerScene(tracks, seed=i) for i in range(scenes)]
        self.pubs = [bus.session.declare_publisher(KEYS.detection_key(n)) for n in self.names]

        def on_sample(sample) -> None:
            p = decode_predictions(sample.payload.to_bytes())
            with self._lock:
                self.arrivals.setdefault(p.scene, []).append((time.monotonic(), p.instance))

        self.sub = bus.session.declare_subscriber(KEYS.prediction_key("failover/**"), on_sample)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        start = time.monotonic()
        k = 0
        while not self.stopped.wait(max(0.0, start + k * 0.4 - time.monotonic())):
            for pub, world in zip(self.pubs, self.worlds, strict=True):
                stamp, dets = world.frame(k)
                pub.put(
                    encode_detections(stamp, [t[0] for t in dets], np.array([t[1:] for t in dets]))
                )
            k += 1

    def first_after(self, scene: str, when: float, by: str | None = None) -> float | None:
        """The first arrival of a prediction of scene after ``when`` (by that member only)."""
        with self._lock:
            return next(
                (
                    t
                    for t, i in self.arrivals.get(scene, [])
                    if t > when and (by is None or i == by)
                ),
                None,
            )

    def stop(self) -> None:
        self.stopped.set()
        self.thread.join(5)
        self.sub.undeclare()


@contextlib.contextmanager
def _two_members_streaming(scenes: int, tracks: int):
    """A router, a fleet of two members ("a", "b", one thread each) and a _Stream of scenes
    through it, every scene predicted a few ticks; -> (bus, stream), all closed after."""
    bus = _Bus()
    try:
        for name in ("a", "b"):
            bus.start_member(name, 1)
        bus.wait_formed({"a", "b"})
        stream = _Stream(bus, scenes, tracks)
        try:
            time.sleep(3.0)
            yield bus, stream
        finally:
            stream.stop()
    finally:
        bus.close()


def _wait_next(stream: _Stream, scene: str, after: float, by=None, timeout_s=10.0) -> float:
    """-> ms from ``after`` to the first prediction of scene since (by that member only)."""
    deadline = after + timeout_s
    while (t := stream.first_after(scene, after, by)) is None:
        if time.monotonic() > deadline:
            raise RuntimeError(f"{scene} not predicted {timeout_s:.0f} s after the event")
        time.sleep(0.01)
    return 1e3 * (t - after)


def _spread(gaps_ms: list[float]) -> dict:
    arr = np.asarray(gaps_ms)
    return {
        "p50_ms": float(np.percentile(arr, 50)),
        "p99_ms": float(np.percentile(arr, 99)),
        "max_ms": float(arr.max()),
    }


def failover_gaps(kills: int = 10, scenes: int = 8, tracks: int = 20) -> dict:
    """Kill -> the next prediction of each scene the killed member served, in ms."""
    gaps_ms: list[float] = []
    with _two_members_streaming(scenes, tracks) as (bus, stream):
        for k in range(kills):
            victim, survivor = ("a", "b") if k % 2 == 0 else ("b", "a")
            served = list(bus.status(victim)["fleet"]["served_scenes"])
            killed_at = time.monotonic()
            bus.members[victim].send_signal(signal.SIGKILL)
            bus.members[victim].wait(10)
            gaps_ms += [_wait_next(stream, scene, killed_at, survivor) for scene in served]
            bus.start_member(victim, 1)
            bus.wait_formed({"a", "b"})
            time.sleep(1.0)
    return {
        "kills": kills,
        "scenes": scenes,
        "tracks_per_scene": tracks,
        "affected": len(gaps_ms),
        **_spread(gaps_ms),
    }


def router_restart_gaps(restarts: int = 5, scenes: int = 8, tracks: int = 20) -> dict:
    """Router back (its port accepts) -> the next prediction of every scene, in ms."""
    gaps_ms: list[float] = []
    with _two_members_streaming(scenes, tracks) as (bus, stream):
        for _ in range(restarts):
            back_at = bus.restart_router()
            gaps_ms += [_wait_next(stream, s, back_at, timeout_s=30.0) for s in stream.names]
            bus.wait_formed({"a", "b"})
            time.sleep(2.0)
    return {"restarts": restarts, "scenes": scenes, **_spread(gaps_ms)}


def fleet_figures(threads: int = 2, quick: bool = False) -> dict:
    return {
        "capacity_tracks": capacity_by_layout(threads, quick),
        "failover": failover_gaps(kills=4 if quick else 10),
        "router_restart": router_restart_gaps(restarts=2 if quick else 5),
    }


def format_fleet(r: dict) -> str:
    from starnetd.engine.cpu import cpu_info
    from starnetd.tools.bench import cpu_line

    cap, f = r["capacity_tracks"], r["failover"]
    lines = [
        cpu_line(cpu_info()) + "; every daemon a client of one `starnetd router`",
        "",
        "| layout | tracks kept current at 2.5 Hz (scenes of 100) |",
        "|---|---|",
        *(f"| {layout} | {tracks} |" for layout, tracks in cap.items()),
        "",
        f"Failover: {f['kills']} kills (SIGKILL) of one of two members, {f['scenes']} scenes of "
        f"{f['tracks_per_scene']} walkers at 2.5 Hz; kill -> next prediction of each of the "
        f"killed member's scenes ({f['affected']} in all): p50 {f['p50_ms']:.0f} ms, "
        f"p99 {f['p99_ms']:.0f} ms, max {f['max_ms']:.0f} ms (a tick is 400 ms).",
    ]
    if (rr := r.get("router_restart")) is not None:
        lines += [
            "",
            f"Router restart: the router killed (SIGKILL) and restarted {rr['restarts']} times "
            f"under the same fleet and scenes; router back (its port accepts) -> next "
            f"prediction of each of the {rr['scenes']} scenes: p50 {rr['p50_ms']:.0f} ms, "
            f"p99 {rr['p99_ms']:.0f} ms, max {rr['max_ms']:.0f} ms (issue 13: within 2 s: "
            f"{'met' if rr['max_ms'] <= 2000 else 'not met'}).",
        ]
    return "\n".join(lines)
