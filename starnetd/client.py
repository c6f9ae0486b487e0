"""The client library: what a robot, a tracker or a dashboard needs to talk to starnetd.

    from starnetd.client import Client

    with Client(connect=["tcp/10.0.0.5:7447"]) as client:
        for p in client.subscribe("site-a/cam3", tier="summary"):
            print(p.tick, p.ids, p.mean[:, -1])  # each track's mean position at the horizon

Predictions arrive as ``Predictions`` (starnetd.wire.messages: numpy arrays, one decoder for
the whole project). A subscription keeps the latest message of each scene until it is read:
a consumer that falls behind skips stale ticks (counted in ``dropped``) instead of reading
older and older ones, and the Zenoh thread never waits for it. Imports no torch.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import threading
import time
import weakref
from collections import OrderedDict
from collections.abc import Callable, Iterator
from typing import NamedTuple

import numpy as np
import zenoh

from starnetd.config import (
    PREDICTION_TIERS,
    EngineConfig,
    KeysConfig,
    ZenohConfig,
    scene_error,
)
from starnetd.session import JSON, MSGPACK, TransportError, open_session, zenoh_error
from starnetd.wire.messages import (
    MessageError,
    Predictions,
    decode_predictions,
    encode_detections,
    name_fits,
)

__all__ = [
    "Client",
    "DetectionPublisher",
    "LatestReply",
    "MessageError",
    "Predictions",
    "Subscription",
    "TransportError",
]

log = logging.getLogger(__name__)

# The engine's MAX_ABS_STAMP_S (starnetd/engine/streaming.py, which imports torch): a stamp
# beyond it is no clock to the daemon (bad_timestamp), such as epoch milli- or nanoseconds.
MAX_ABS_STAMP_S = 1e11
# seq's range: the ints msgpack carries
_SEQ_MIN, _SEQ_MAX = -(1 << 63), (1 << 64) - 1
# At most one "undecodable prediction" line per subscription this often: a daemon of a newer
# version publishing 20 scenes at 2.5 Hz would otherwise log 50 lines a second.
LOG_EVERY_S = 10.0


def _key(key: str, what: str, name: str) -> str:
    """``key`` if it is a key expression, else ValueError naming ``what`` (Zenoh's ZError, a
    Rust source path in its message, would reach the caller)."""
    try:
        zenoh.KeyExpr(key)
    except zenoh.ZError as exc:
        raise ValueError(f"{what} {name!r}: {zenoh_error(exc)}") from None
    return key


class LatestReply(NamedTuple):
    """What a query for the latest predictions got: the scenes, and the daemons' notes (e.g.
    that a reply was cut to its size limit)."""

    predictions: list[Predictions]
    notes: list[str]


class Subscription:
    """Predictions of the scenes a key expression matches, latest wins per scene.

    Iterate it (blocks until the next message or ``close()``) or call ``get(timeout_s)``.
    A scene's ticks are read in order: a message whose tick is not after the last one read of
    its scene, in the last ``restart_s`` seconds, is skipped (``repeated``). A fleet member
    that leaves serves on until its scenes are taken, so for a moment two members publish the
    same ticks, and the one to arrive last may be the older. A tick more than ``restart_s``
    less a tick of scene time behind is a tracker that restarted its clock (the daemon resets
    a scene only for a frame more than its ``reset_backward_s`` behind; ticks are on the dt
    grid, frames anywhere between) and is read; so is any tick of a scene not read for
    ``restart_s`` seconds (the subscription forgets what it read of it). Give ``restart_s``
    the daemon's ``reset_backward_s`` where that is not the default. Counters: ``received``
    samples, ``dropped`` (replaced by a later message of the same scene before they were
    read: the newer to arrive wins the slot, so in a handover an older tick may replace the
    newest, which is then dropped and the older skipped; or, with ``max_waiting`` scenes
    waiting, the one waiting longest, for a new scene's), ``repeated``, ``undecodable``
    (``last_error`` says why; logged at most once per ``LOG_EVERY_S``).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keyexpr: str,
        tap: Callable[[str, bytes], None] | None = None,
        restart_s: float = EngineConfig().reset_backward_s,
        max_waiting: int = 4096,
    ):
        self.keyexpr = keyexpr
        self.restart_s = restart_s
        self.max_waiting = max_waiting  # scenes waiting to be read, at most
        self._tap = tap
        self.received = self.dropped = self.repeated = self.undecodable = 0
        self.last_error: Exception | None = None
        self._waiting: OrderedDict[str, bytes] = OrderedDict()  # key -> payload, oldest first
        # key -> (tick, stamp_s, time.monotonic()) of the last message read, oldest first
        self._last_read: OrderedDict[str, tuple[int, float, float]] = OrderedDict()
        self._cond = threading.Condition()
        self._closed = False
        self._delivery: threading.Thread | None = None  # the callback's thread, if any
        self._logged_at: float | None = None  # when an undecodable message was last logged
        self._unlogged = 0  # undecodable messages since
        self._sub = session.declare_subscriber(
            keyexpr, zenoh.handlers.Callback(self._on_sample, indirect=False)
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:  # a Zenoh thread: hand over only
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        if self._tap is not None:
            try:
                self._tap(key, payload)
            except Exception:  # the caller's bug must not escape into Zenoh's thread
                log.exception("subscription tap failed on %s", key)
        with self._cond:
            if self._closed:
                return
            self.received += 1
            if key in self._waiting:
                self.dropped += 1
                del self._waiting[key]  # re-queued at the end: other scenes go first
            elif len(self._waiting) >= self.max_waiting:  # a publisher of many names
                self.dropped += 1
                self._waiting.popitem(last=False)  # the scene waiting longest
            self._waiting[key] = payload
            self._cond.notify()

    @property
    def pending(self) -> int:
        """Scenes with a message waiting to be read."""
        return len(self._waiting)

    def get(self, timeout_s: float | None = None) -> Predictions | None:
        """The oldest waiting scene's latest message; None on timeout or once closed (what
        was waiting then is let go). It returns within timeout_s (and one decode), however
        many messages it skips (repeated, undecodable): once its time is up, a skip ends it
        with None though others may wait (``pending``), so get(0) skips one at most."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        skipped = False
        while True:
            with self._cond:
                while not self._waiting and not self._closed:
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        return None
                    self._cond.wait(left)
                if self._closed:
                    return None
                # a stream of skipped messages (a rogue publisher, many scenes repeating in a
                # handover) never leaves the queue empty: without this, the wait never ends
                if skipped and deadline is not None and time.monotonic() >= deadline:
                    return None
                key, payload = self._waiting.popitem(last=False)
            skipped = True
            try:
                p = decode_predictions(payload)
            except Exception as exc:  # MessageError; anything else is the decoder's bug, and
                # must not end the thread that reads (a callback's, the dashboard's feed)
                with self._cond:
                    self.undecodable += 1
                    self.last_error = exc
                self._log_undecodable(exc)
                continue
            with self._cond:
                if self._repeats(key, p):
                    self.repeated += 1
                    continue
            return p

    def _log_undecodable(self, exc: Exception) -> None:
        now = time.monotonic()
        with self._cond:
            if self._logged_at is not None and now - self._logged_at < LOG_EVERY_S:
                self._unlogged += 1
                return
            since, self._logged_at, self._unlogged = self._unlogged, now, 0
        more = f" ({since} more since the last line)" if since else ""
        log.warning("undecodable prediction on %s: %r%s", self.keyexpr, exc, more)

    def _repeats(self, key: str, p: Predictions) -> bool:
        """Whether p is a tick of key's scene already read (or older); if not, p is the last
        read. Called with the lock held."""
        now = time.monotonic()
        while self._last_read:  # forget the scenes read longer ago than restart_s
            oldest = next(iter(self._last_read))
            if now - self._last_read[oldest][2] <= self.restart_s:
                break
            del self._last_read[oldest]
        last = self._last_read.get(key)
        behind_s = 0.0 if last is None else last[1] - p.stamp_s
        if last is not None and p.tick <= last[0] and behind_s <= self.restart_s - p.dt_s:
            return True
        self._last_read[key] = (p.tick, p.stamp_s, now)
        self._last_read.move_to_end(key)  # the newest read last
        return False

    def __iter__(self) -> Iterator[Predictions]:
        while (p := self.get()) is not None:
            yield p

    def close(self) -> None:
        """Stops the reading; with a callback, returns once the callback in progress (if
        any) has returned, so none runs after close(). Called from a callback (of any
        subscription: two callbacks closing each other's would each wait for the other), at
        once; a callback must not wait on a thread that closes its subscription."""
        with self._cond:
            closed, self._closed = self._closed, True
            self._waiting.clear()
            self._cond.notify_all()
        if not closed:
            with contextlib.suppress(zenoh.ZError):  # the session may be closed already
                self._sub.undeclare()
        delivery = self._delivery
        if delivery is not None and not getattr(_in_callback, "active", False):
            delivery.join()

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DetectionPublisher:
    """Tracker frames of one scene on ``starnet/det/<scene>``, with the QoS the daemon expects
    (schemas/README.md): reliable, congestion control DROP, so a slow daemon loses frames
    instead of stalling the tracker. ``block=True`` for replays, which the daemon paces."""

    def __init__(self, session: zenoh.Session, key: str, block: bool = False):
        self.key = key
        self.sent = 0
        self._pub = session.declare_publisher(
            key,
            encoding=MSGPACK,
            reliability=zenoh.Reliability.RELIABLE,
            congestion_control=(
                zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
            ),
        )

    def put(
        self,
        stamp_s: float,
        ids,
        xy,
        *,
        frame: str | None = None,
        seq: int | None = None,
        source: str | None = None,
    ) -> bytes:
        """ids: [N] int | str; xy: [N, 2] metres in the scene frame; seq defaults to a count.
        -> the payload sent. MessageError for a frame the daemon would refuse whatever its
        config, where the tracker would not hear of it, its reason the daemon's count:
        non_finite (a NaN or infinite stamp or position, or one beyond float32's range,
        which the wire carries: it would arrive infinite), bad_timestamp (|stamp_s| over
        MAX_ABS_STAMP_S: epoch milli- or nanoseconds), duplicate_id (an id twice), bad_value
        (frame or source over 256 UTF-8 bytes, seq beyond -2^63..2^64-1), and the encoder's
        (wrong_type, bad_length). Not checked: what the daemon's config bounds
        (max_abs_coord_m, max_tracks, allowed_scenes)."""
        try:
            xy = np.asarray(xy, dtype=np.float64)  # once: the encoder takes the array as it is
            with np.errstate(over="ignore", invalid="ignore"):
                finite = np.isfinite(xy.astype(np.float32))  # as on the wire
            stamp = float(stamp_s)
        except (TypeError, ValueError) as exc:
            raise MessageError("wrong_type", f"stamp_s or xy: not numbers ({exc})") from None
        if not math.isfinite(stamp):
            raise MessageError("non_finite", "stamp_s: must be finite", field="stamp_s")
        if not finite.all():
            i = int(np.flatnonzero(~finite.ravel())[0])
            value = xy.ravel()[i]
            beyond = " (beyond float32, which the wire carries)" if np.isfinite(value) else ""
            raise MessageError(
                "non_finite", f"xy[{i}]: must be finite, got {value}{beyond}", field="xy"
            )
        if abs(stamp) > MAX_ABS_STAMP_S:
            raise MessageError(
                "bad_timestamp",
                f"stamp_s: {stamp} is beyond ±{MAX_ABS_STAMP_S:g} s (milli- or nanoseconds?)",
                field="stamp_s",
            )
        for name, value in (("frame", frame), ("source", source)):
            if isinstance(value, str) and not name_fits(value):
                raise MessageError(
                    "bad_value", f"{name}: over 256 UTF-8 bytes ({value[:40]!r}...)", field=name
                )
        seq = self.sent if seq is None else seq
        if type(seq) is int and not _SEQ_MIN <= seq <= _SEQ_MAX:  # msgpack: OverflowError
            raise MessageError("bad_value", f"seq: {seq} is beyond -2^63..2^64-1", field="seq")
        ids = list(ids)  # once: an iterator would be spent by the encoder
        payload = encode_detections(stamp_s, ids, xy, frame=frame, seq=seq, source=source)
        if len(set(ids)) < len(ids):  # the encoder took them: ints (numpy's too) and strs
            seen: set = set()
            for tid in ids:
                if tid in seen:
                    why = f"ids: track id {tid!r} appears twice in one frame"
                    raise MessageError("duplicate_id", why, field="ids")
                seen.add(tid)
        self._pub.put(payload)
        self.sent += 1
        return payload

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._pub.undeclare()

    def __enter__(self) -> DetectionPublisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Client:
    """One Zenoh session and the keys of a starnetd deployment.

    Client(connect=[...]) opens a client-mode session to a router or a daemon listening there;
    Client(zenoh=ZenohConfig(...)) takes the tools' flags; Client(session=s) borrows an open
    session (and leaves it open on close). TransportError (from starnetd.session, exported
    here) when the session cannot open: in client mode, at once if nothing answers there.
    A scene or instance that is no key expression is a ValueError.
    """

    def __init__(
        self,
        connect: str | tuple[str, ...] | list[str] = (),
        *,
        zenoh_config: ZenohConfig | None = None,
        keys: KeysConfig | None = None,
        session: zenoh.Session | None = None,
    ):
        self.keys = keys or KeysConfig()
        self._owned = session is None
        if isinstance(connect, str):  # one endpoint, not a sequence of one-letter ones
            connect = (connect,)
        if session is None:
            zc = zenoh_config or ZenohConfig(mode="client" if connect else None)
            if connect:
                zc = ZenohConfig(**{**zc.__dict__, "connect": tuple(connect)})
            session = open_session(zc)
        self.session = session
        # what close() closes: those still alive (a closed one the caller let go is gone)
        self._closeables: weakref.WeakSet[Subscription | DetectionPublisher] = weakref.WeakSet()

    # ---- predictions -------------------------------------------------------------------

    def subscribe(
        self,
        scene: str = "**",
        *,
        tier: str = "full",
        callback: Callable[[Predictions], None] | None = None,
        tap: Callable[[str, bytes], None] | None = None,
        restart_s: float = EngineConfig().reset_backward_s,
    ) -> Subscription:
        """Predictions of ``scene`` (a name or a key expression such as ``site-a/**``).

        tier: "full" (float32 samples), "compact" (float16 offsets, ~half the bytes) or
        "summary" (mean and covariance only, no samples). With a callback, a thread of this
        client calls it for each message (never a Zenoh thread: a slow callback skips ticks,
        it does not stall the session); without one, iterate the subscription. tap(key,
        payload) sees every sample's bytes on Zenoh's thread, before the queue: it must only
        store (the demo's recording). restart_s: the daemon's reset_backward_s
        (Subscription: a scene's ticks are read in order). Close it (or use ``with``): one
        let go unclosed goes on receiving, its latest messages kept, until the client closes.
        """
        if tier not in PREDICTION_TIERS:
            raise ValueError(f"tier must be one of {PREDICTION_TIERS}, got {tier!r}")
        key = _key(self.keys.tier_key(tier, scene), "scene", scene)
        sub = Subscription(self.session, key, tap, restart_s)
        self._closeables.add(sub)
        if callback is not None:
            sub._delivery = threading.Thread(
                target=_deliver, args=(sub, callback), name=f"starnetd-client {scene}", daemon=True
            )
            sub._delivery.start()
        return sub

    def latest(
        self,
        scene: str = "**",
        *,
        track=None,
        tier: str | None = None,
        timeout_s: float = 2.0,
    ) -> LatestReply:
        """The latest predictions of each matching scene (the daemons' queryable), one per
        scene: where two daemons answer for a scene (a fleet's handover, daemons not in a
        fleet fed alike), the reply of the newest tick.

        tier None: the daemon's default (summaries for a wildcard, the full message for one
        scene); track: that track only (ValueError for a string id with a ";", which would
        end the query's parameter).
        """
        params = {}
        if tier is not None:
            if tier not in PREDICTION_TIERS:
                raise ValueError(f"tier must be one of {PREDICTION_TIERS}, got {tier!r}")
            params["tier"] = tier
        if track is not None:
            if ";" in str(track):
                raise ValueError(f"track {track!r}: a ';' ends a query parameter")
            params["track"] = str(track)
        selector = _key(self.keys.prediction_key(scene), "scene", scene)  # no "?" of its own
        if params:
            selector += "?" + ";".join(f"{k}={v}" for k, v in params.items())
        newest: dict[str, Predictions] = {}
        notes: list[str] = []
        no_track: list[str] = []  # notes of daemons without the track: moot if one had it
        # Every reply: Zenoh's default consolidation keeps one per key, and with no timestamps
        # on the replies, whichever came first, an older tick as readily as the newest.
        replies = self.session.get(
            selector, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE
        )
        for reply in replies:
            if reply.ok is None:
                if reply.err is None:
                    continue
                text, reason = _error_text(reply.err.payload.to_bytes())
                if reason == "no_track":
                    no_track.append(text)
                    continue
                if text == "Timeout" and reply.err.encoding != JSON:
                    # Zenoh's own (a daemon's notes are JSON), from this session or a router
                    # on the way (zenoh/string or zenoh/bytes), once or more: said once
                    text = (
                        f"Timeout: a daemon matching {scene!r} did not answer within "
                        f"{timeout_s:g} s (the replies that came are kept)"
                    )
                    if text in notes:
                        continue
                notes.append(text)
                continue
            try:
                p = decode_predictions(reply.ok.payload.to_bytes())
            except Exception as exc:  # MessageError, or the decoder's bug: a note either way
                notes.append(f"undecodable reply on {reply.ok.key_expr}: {exc!r}")
                continue
            if p.scene not in newest or p.tick > newest[p.scene].tick:
                newest[p.scene] = p
        if not newest:  # no daemon had the track: each one's note says where it looked
            notes += no_track
        return LatestReply(sorted(newest.values(), key=lambda p: p.scene), notes)

    # ---- detections --------------------------------------------------------------------

    def publisher(self, scene: str, *, block: bool = False) -> DetectionPublisher:
        """ValueError for a scene the daemon would refuse as ``bad_scene`` (a wildcard)."""
        if (why := scene_error(scene)) is not None:
            raise ValueError(f"scene {scene!r}: {why}")
        pub = DetectionPublisher(self.session, self.keys.detection_key(scene), block=block)
        self._closeables.add(pub)
        return pub

    # ---- the fleet ---------------------------------------------------------------------

    def connected(self) -> bool:
        """Whether the session has a router or a peer now: else every query finds nothing,
        which reads like a fleet with no daemon."""
        info = self.session.info
        return bool(list(info.routers_zid()) or list(info.peers_zid()))

    def instances(self, timeout_s: float = 2.0) -> list[str]:
        """Live daemons, from their liveliness tokens."""
        return sorted(
            self.keys.instance_of_alive(str(r.ok.key_expr))
            for r in self.session.liveliness().get(f"{self.keys.alive}/**", timeout=timeout_s)
            if r.ok is not None
        )

    def status(self, instance: str = "**", timeout_s: float = 2.0) -> list[dict]:
        """The status (JSON, README "Status") of each live daemon, or of one."""
        out = []
        key = _key(self.keys.status_key(instance), "instance", instance)
        for reply in self.session.get(key, timeout=timeout_s):
            if reply.ok is not None:
                # not UTF-8, not JSON, nested past the parser's depth: not a status
                with contextlib.suppress(ValueError, RecursionError):
                    status = json.loads(reply.ok.payload.to_bytes())
                    if isinstance(status, dict):
                        out.append(status)
        return sorted(out, key=lambda s: str(s.get("instance")))

    # ---- lifecycle ---------------------------------------------------------------------

    def close(self) -> None:
        """Closes its subscriptions (each once its callback in progress has returned: none
        runs after close) and publishers, then its session if it opened it."""
        for closeable in list(self._closeables):
            closeable.close()
        self._closeables.clear()
        if self._owned:
            self.session.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_in_callback = threading.local()  # .active on a delivery thread (Subscription.close)


def _deliver(sub: Subscription, callback: Callable[[Predictions], None]) -> None:
    _in_callback.active = True
    for p in sub:
        try:
            callback(p)
        except Exception:  # the consumer's bug: log it, keep delivering
            log.exception("prediction callback failed on %s", p.scene)


def _error_text(payload: bytes) -> tuple[str, str | None]:
    """An error reply's (text, reason): its JSON's "error" and "reason" (None for a daemon
    from before reasons), else the payload as text (not UTF-8: its first bytes, shown)."""
    with contextlib.suppress(ValueError, TypeError, KeyError, AttributeError, RecursionError):
        note = json.loads(payload)
        reason = note.get("reason")
        return str(note["error"]), reason if isinstance(reason, str) else None
    with contextlib.suppress(UnicodeDecodeError):
        return payload.decode()[:500], None
    return repr(payload[:200]), None
