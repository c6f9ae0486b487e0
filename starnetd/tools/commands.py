"""Client tools sharing the daemon's Zenoh flags: replay, watch, query, status, router."""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
import time

import numpy as np
import zenoh

from starnetd.config import KeysConfig, ZenohConfig
from starnetd.research import data
from starnetd.serve.transport import open_session
from starnetd.wire.messages import MessageError, decode_predictions, encode_detections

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
    session = open_session(zc)
    sent = 0
    try:
        # BLOCK: a replay is a recording, so it is paced by the daemon rather than thinned by
        # Zenoh's default DROP (which loses frames in the publisher's queue under load).
        pub = session.declare_publisher(
            keys.detection_key(scene),
            encoding=zenoh.Encoding("application/msgpack"),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        t0_wall, t0_data = time.monotonic(), None
        for stamp, ids, xy in replay_frames(rec, rate_hz):
            if stop.is_set():
                break
            if speed:
                t0_data = stamp if t0_data is None else t0_data
                delay = t0_wall + (stamp - t0_data) / speed - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
            pub.put(encode_detections(stamp, ids, xy, seq=sent))
            sent += 1
        # close() drops what is still queued (shared/notes/zenoh.md, E4): let the tail drain.
        time.sleep(DRAIN_S)
        log.info("replayed %d frames of %s as scene %r", sent, path, scene)
    finally:
        session.close()
    return sent


def query(zc: ZenohConfig, keyexpr: str, timeout_s: float = 2.0) -> list[dict]:
    """Latest predictions of every matching scene, decoded."""
    session = open_session(zc)
    out = []
    try:
        for reply in session.get(keyexpr, timeout=timeout_s):
            if reply.ok is None:
                log.warning("error reply: %s", reply.err.payload.to_string())
                continue
            try:
                out.append(decode_predictions(reply.ok.payload.to_bytes()))
            except MessageError as exc:
                log.warning("undecodable reply on %s: %s", reply.ok.key_expr, exc)
    finally:
        session.close()
    return out


def status(zc: ZenohConfig, keys: KeysConfig, timeout_s: float = 2.0) -> list[dict]:
    """The status of every live instance (found through liveliness tokens)."""
    session = open_session(zc)
    out = []
    try:
        alive = [
            str(r.ok.key_expr)
            for r in session.liveliness().get(f"{keys.alive}/**", timeout=timeout_s)
            if r.ok
        ]
        for key in alive:
            instance = keys.instance_of_alive(key)
            for reply in session.get(keys.status_key(instance), timeout=timeout_s):
                if reply.ok is not None:
                    out.append(json.loads(reply.ok.payload.to_string()))
    finally:
        session.close()
    return out


def watch(
    zc: ZenohConfig,
    keyexpr: str,
    echo,
    stop: threading.Event | None = None,
    duration_s: float | None = None,
) -> None:
    """One line per scene each time it publishes: tick, tracks, mean spread at the horizon."""
    stop = stop or _stop_event()
    session = open_session(zc)
    try:

        def on_sample(sample):
            try:
                p = decode_predictions(sample.payload.to_bytes())
            except MessageError as exc:
                echo(f"{sample.key_expr}: undecodable ({exc.reason})")
                return
            n = len(p["ids"])
            spread = float(np.sqrt(p["cov"][:, -1, 0] + p["cov"][:, -1, 2]).mean()) if n else 0.0
            echo(
                f"{p['scene']:<24} tick {p['tick']:>7}  tracks {n:>4}  "
                f"horizon {p['pred_len'] * p['dt_s']:.1f} s  spread@end {spread:5.2f} m"
            )

        sub = session.declare_subscriber(keyexpr, on_sample)
        stop.wait(duration_s)
        sub.undeclare()
    finally:
        session.close()


def router(zc: ZenohConfig, stop: threading.Event | None = None) -> None:
    """A Zenoh router in this process (zenohd is not installable here)."""
    stop = stop or _stop_event()
    session = open_session(ZenohConfig(**{**zc.__dict__, "mode": "router"}))
    log.info("zenoh router %s listening on %s", session.zid(), ", ".join(zc.listen) or "default")
    try:
        stop.wait()
    finally:
        session.close()
