"""Client tools sharing the daemon's Zenoh flags: replay, watch, query, status, router."""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time
from dataclasses import replace

import numpy as np

from starnetd.client import Client, Predictions
from starnetd.config import ConfigError, KeysConfig, ZenohConfig
from starnetd.research import data
from starnetd.serve.service_manager import ServiceManager
from starnetd.session import (
    TransportError,
    check_session,
    endpoints,
    open_session,
    security_warnings,
)

log = logging.getLogger(__name__)

DRAIN_S = 0.5


def _stop_event() -> threading.Event:
    stop = threading.Event()

    def on_signal(signum, _frame):
        if stop.is_set():
            sys.exit(128 + signum)
        stop.set()

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    return stop


def wait_for_signal() -> None:
    """Block until SIGINT or SIGTERM (a second one exits at once)."""
    _stop_event().wait()


def replay_frames(rec: data.Recording, rate_hz: float | None = None):
    """Yield (stamp_s, ids, xy [N, 2]) of a recording, upsampled to rate_hz by interpolation."""
    stamps = rec.timestamps_s()
    per_tick = max(1, round((rate_hz or 1 / data.DT_S) * data.DT_S))
    for f in range(len(rec.frames)):
        cols = np.flatnonzero(rec.present[f])
        if per_tick > 1 and f > 0 and rec.frames[f] - rec.frames[f - 1] == data.FRAME_STEP:
            both = np.flatnonzero(rec.present[f - 1] & rec.present[f])
            for i in range(1, per_tick):
                w = i / per_tick
                xy = rec.positions[f - 1, both] + w * (
                    rec.positions[f, both] - rec.positions[f - 1, both]
                )
                yield stamps[f - 1] + w * data.DT_S, rec.ped_ids[both].tolist(), xy
        yield float(stamps[f]), rec.ped_ids[cols].tolist(), rec.positions[f, cols]


def replay(
    zc: ZenohConfig,
    keys: KeysConfig,
    path: str,
    scene: str,
    speed: float | None,
    rate_hz: float | None,
    stop: threading.Event | None = None,
) -> int:
    """Publish a recording as detection frames; speed None = as fast as possible."""
    rec = data.read_recording(path)
    stop = stop or _stop_event()
    with Client(zenoh_config=zc, keys=keys) as client:
        # block: a replay is a recording, so it is paced by the daemon rather than thinned by
        # Zenoh's default DROP (which loses frames in the publisher's queue under load).
        pub = client.publisher(scene, block=True)
        t0_wall, t0_data = time.monotonic(), None
        for stamp, ids, xy in replay_frames(rec, rate_hz):
            if stop.is_set():
                break
            if speed:
                t0_data = stamp if t0_data is None else t0_data
                delay = t0_wall + (stamp - t0_data) / speed - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
            pub.put(stamp, ids, xy)
        # close() drops what is still queued (shared/notes/zenoh.md, E4): let the tail drain.
        time.sleep(DRAIN_S)
        log.info("replayed %d frames of %s as scene %r", pub.sent, path, scene)
        return pub.sent


def query(
    zc: ZenohConfig, keys: KeysConfig, scene: str, track, tier: str | None, timeout_s: float = 2.0
) -> list[Predictions]:
    """Latest predictions of every matching scene, decoded; the daemons' notes are logged."""
    with Client(zenoh_config=zc, keys=keys) as client:
        reply = client.latest(scene, track=track, tier=tier, timeout_s=timeout_s)
    for note in reply.notes:
        log.warning("%s", note)
    return reply.predictions


def status(
    zc: ZenohConfig, keys: KeysConfig, timeout_s: float = 2.0, instance: str | None = None
) -> list[dict]:
    """The status of every live instance, or of those ``instance`` names."""
    with Client(zenoh_config=zc, keys=keys) as client:
        return client.status(instance or "**", timeout_s=timeout_s)


def watch(
    zc: ZenohConfig,
    keys: KeysConfig,
    scene: str,
    tier: str,
    echo,
    stop: threading.Event | None = None,
    duration_s: float | None = None,
) -> None:
    """One line per scene each time it publishes: tick, tracks, mean spread at the horizon."""
    stop = stop or _stop_event()

    def show(p: Predictions) -> None:
        n = len(p.ids)
        spread = float(np.sqrt(p.cov[:, -1, 0] + p.cov[:, -1, 2]).mean()) if n else 0.0
        echo(
            f"{p.scene:<24} tick {p.tick:>7}  tracks {n:>4}  "
            f"horizon {p.pred_len * p.dt_s:.1f} s  spread@end {spread:5.2f} m"
        )

    with Client(zenoh_config=zc, keys=keys) as client:
        sub = client.subscribe(scene, tier=tier, callback=show)
        stop.wait(duration_s)
        if sub.undecodable:
            echo(f"{sub.undecodable} undecodable messages (last: {sub.last_error})")
        if sub.repeated:
            echo(f"{sub.repeated} messages of ticks already shown (a fleet's handover), skipped")


def check_router(zc: ZenohConfig) -> tuple[dict[str, list[str]], list[str]]:
    """A router's config, checked as `run` checks the daemon's: ConfigError (exit 2) for one
    that no open could take, whatever the network; its open would fail with exit 4, which a
    unit or container restarts into the same failure for ever.
    -> ({"listen": [...], "connect": [...]}: the endpoints it opens, its security warnings)."""
    zc = replace(zc, mode="router")
    try:
        check_session(zc)
        return endpoints(zc), security_warnings(zc)
    except TransportError as exc:
        raise ConfigError(str(exc)) from exc


def router(zc: ZenohConfig, stop: threading.Event | None = None) -> None:
    """A Zenoh router in this process (zenohd is not installable here), once check_router
    passes (ConfigError otherwise); a failed open is a TransportError (exit 4)."""
    zc = replace(zc, mode="router")
    opens, warnings = check_router(zc)
    for warning in warnings:
        log.warning("%s", warning)
    stop = stop or _stop_event()
    manager = ServiceManager()  # a systemd unit of Type=notify, as deploy/starnetd.service
    session = open_session(zc)
    listening = ", ".join(opens["listen"])
    log.info("zenoh router %s listening on %s", session.zid(), listening)
    manager.ready(f"routing on {listening}")
    try:
        # WATCHDOG=1 while this thread lives; Zenoh routes on threads of its own
        while not stop.wait(manager.watchdog_every_s):
            manager.kick_watchdog()
    finally:
        manager.stopping("stopping on a signal")
        session.close()
