"""A fleet of daemons sharing the scenes (``run --fleet NAME``): membership, ownership, handover.

Zenoh does the distributed part. Each member holds a liveliness token
``<fleet>/<name>/<instance>/<weight>`` and watches the others' (a liveliness subscriber with
history), so every member knows the same set of members a moment after it changes, with no
coordinator. A scene's owner is chosen by weighted rendezvous (highest random weight) hashing of
(scene, member): deterministic, and when a member comes or goes only the scenes it wins or held
move (each member's share is about its weight over the total).

Every member receives every scene's frames. A member that does not own a scene only keeps its
recent frames (``StandbyFrames``, no LSTM work); when it becomes the owner it rebuilds the hub
and encoder state by replaying those frames through a fresh engine without decoding, and
publishes from the next tick. Noise is keyed by (seed, track, tick), so its predictions are
those the previous owner would have published.

Handover without a gap: the member that loses a scene keeps serving it until the new owner
says it took it (a small message on ``<fleet>/<name>/took/<scene>`` after its first published
tick) or ``handover_timeout_s`` passed (the new owner never came); at most one tick is then
published by both. A member leaving on SIGTERM withdraws its token first and serves until its
scenes are taken. A member that joins a running fleet first keeps every scene's frames until
each scene's standby window is whole, and only then declares its token: a scene it takes is
rebuilt from a full window, never from the few frames it has seen since it started.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import threading
import time
from collections import OrderedDict, deque

import zenoh

from starnetd.config import FleetConfig, KeysConfig
from starnetd.wire.messages import Detections

log = logging.getLogger(__name__)

MAX_TAKEOVERS_KEPT = 10_000  # the latest takeover message of this many scenes
MAX_NAME_CHARS = 256
MIN_WEIGHT, MAX_WEIGHT = 1e-3, 1e3  # a member's weight, as FleetConfig allows it


def _unit_hash(scene: str, instance: str) -> float:
    """A uniform number in (0, 1) from (scene, instance), the same on every machine."""
    digest = hashlib.blake2b(f"{scene}\x00{instance}".encode(), digest_size=8).digest()
    return (int.from_bytes(digest, "big") + 0.5) / 2**64


def rendezvous_owner(scene: str, members: dict[str, float]) -> str | None:
    """The member with the highest weighted score -w / ln(h(scene, member)) (weighted
    rendezvous hashing: member i wins a share w_i / sum(w) of the scenes); None if none."""
    best, best_score = None, -math.inf
    for instance in sorted(members):
        score = -members[instance] / math.log(_unit_hash(scene, instance))
        if score > best_score:
            best, best_score = instance, score
    return best


def membership_epoch(members: dict[str, float]) -> str:
    """A short name of a membership, equal on every member that sees the same members."""
    text = ",".join(f"{m}={w:g}" for m, w in sorted(members.items()))
    return hashlib.blake2b(text.encode(), digest_size=4).hexdigest()


class StandbyFrames:
    """The recent decoded frames of each scene, for a takeover's replay: those within
    ``window_s`` of the scene's newest frame (at most ``max_frames`` of them), for at most
    ``max_scenes`` scenes (the one heard from longest ago goes first).

    Kept as the engine would take them: a frame not newer than the last, or one jump more than
    ``max_forward_jump_s`` ahead, is not kept; a clock that went back restarts the window only
    after ``confirm`` frames in a row agree (one spoofed frame wipes nothing)."""

    def __init__(
        self,
        window_s: float,
        max_scenes: int,
        max_frames: int = 512,
        max_forward_jump_s: float = 60.0,
        confirm: int = 3,
    ):
        self.window_s, self.max_scenes, self.max_frames = window_s, max_scenes, max_frames
        self.max_forward_jump_s, self.confirm = max_forward_jump_s, confirm
        self._behind: dict[str, list[Detections]] = {}  # frames of a clock that went back
        self._frames: OrderedDict[str, deque[Detections]] = OrderedDict()
        self._seen: dict[str, float] = {}
        self._first: dict[str, float] = {}  # the stamp since which a scene is kept whole

    def add(self, scene: str, det: Detections, now: float) -> None:
        frames = self._frames.get(scene)
        if frames is None:
            frames = self._frames[scene] = deque(maxlen=self.max_frames)
            self._first[scene] = det.stamp_s
            while len(self._frames) > self.max_scenes:
                self.forget(next(iter(self._frames)))
        self._frames.move_to_end(scene)
        self._seen[scene] = now
        if frames and det.stamp_s <= frames[-1].stamp_s:
            behind = self._behind.setdefault(scene, [])
            if behind and det.stamp_s <= behind[-1].stamp_s:
                behind.clear()
            behind.append(det)
            if len(behind) < self.confirm:
                return  # stale, or a restarted clock not yet confirmed
            frames.clear()  # the scene's clock restarted: the old frames are another stream
            frames.extend(behind)
            self._first[scene] = behind[0].stamp_s
            self._behind.pop(scene)
            return
        self._behind.pop(scene, None)
        if frames and det.stamp_s > frames[-1].stamp_s + self.max_forward_jump_s:
            return  # the engine refuses it too (future_timestamp)
        frames.append(det)
        while frames and frames[0].stamp_s < det.stamp_s - self.window_s:
            frames.popleft()

    def before(self, scene: str, stamp_s: float) -> list[Detections]:
        """The kept frames older than stamp_s (the frame being handled is not replayed)."""
        return [d for d in self._frames.get(scene, ()) if d.stamp_s < stamp_s]

    def forget(self, scene: str) -> None:
        self._frames.pop(scene, None)
        self._seen.pop(scene, None)
        self._first.pop(scene, None)
        self._behind.pop(scene, None)

    def whole(self) -> bool:
        """Whether every scene's window is complete: kept since at least window_s before its
        newest frame (a member that joined only now has not seen enough of them yet)."""
        return all(
            frames[-1].stamp_s - self._first[scene] >= self.window_s
            for scene, frames in self._frames.items()
        )

    def forget_idle(self, now: float, idle_s: float) -> None:
        while self._frames:
            scene = next(iter(self._frames))  # heard from longest ago
            if now - self._seen[scene] <= idle_s:
                return
            self.forget(scene)

    def __len__(self) -> int:
        return len(self._frames)


def replay(engine, frames: list[Detections]) -> None:
    """Bring a fresh SceneEngine to the state its scene's owner has: the frames, in order,
    without decoding (the state is a function of the last obs_len ticks and their gaps, which
    StandbyFrames' window covers). The replayed frames were counted when they arrived, so the
    replay's own counters are dropped."""
    for det in frames:
        engine.push(det.stamp_s, det.tracks(), decode="none")
    engine.counters.clear()


class Fleet:
    """This member's view of the fleet; thread-safe (Zenoh threads write, workers read)."""

    def __init__(self, session: zenoh.Session, keys: KeysConfig, cfg: FleetConfig, instance: str):
        self.cfg, self.instance = cfg, instance
        self.prefix = f"{keys.fleet}/{cfg.name}"
        self._session = session
        self._lock = threading.Lock()
        self._members: dict[str, float] = {}
        self._took: dict[str, tuple[str, int, float]] = {}  # scene -> (instance, tick, when)
        self.changes = 0
        self._token: zenoh.LivelinessToken | None = None
        self._left = False
        self._heard: set[str] = set()  # instances the token subscriber has reported
        self._declared: list = []

    # ---- lifecycle -----------------------------------------------------------------------

    def watch(self) -> None:
        """Watch the members' tokens (history: those already there) and the takeovers, and
        wait for the current members. Until ``declare``, this member owns nothing: it only
        keeps every scene's frames."""
        s = self._session
        self._declared.append(
            s.liveliness().declare_subscriber(f"{self.prefix}/*/*", self._on_token, history=True)
        )
        self._declared.append(s.declare_subscriber(f"{self.prefix}/took/**", self._on_took))
        for reply in s.liveliness().get(f"{self.prefix}/*/*", timeout=2.0):
            if reply.ok is not None:
                # a reply may be older than what the subscriber has already said (a member
                # that left meanwhile): it only fills in members the subscriber has not seen
                self._on_token(reply.ok, from_query=True)

    def declare(self) -> None:
        """Become a member: the token (the others hand over our share), seen by us too."""
        with self._lock:
            if self._left:
                return
            self._token = self._session.liveliness().declare_token(self._member_key(self.instance))
        deadline = time.monotonic() + 5.0
        while self.instance not in self.members() and time.monotonic() < deadline:
            time.sleep(0.01)  # our own token, seen through the subscriber
        log.info("fleet %s: joined; members %s", self.cfg.name, self.members())

    def leave(self) -> None:
        """Withdraw the token: the others take our scenes over (we serve until they have)."""
        with self._lock:
            self._left = True
            token, self._token = self._token, None
        if token is not None:
            token.undeclare()
            self._set(self.instance, None)

    def close(self) -> None:
        self.leave()
        for decl in reversed(self._declared):
            with contextlib.suppress(zenoh.ZError):  # gone with the session
                decl.undeclare()
        self._declared.clear()

    # ---- membership ----------------------------------------------------------------------

    def _member_key(self, instance: str) -> str:
        return f"{self.prefix}/{instance}/{self.cfg.weight:g}"

    def _on_token(self, sample: zenoh.Sample, from_query: bool = False) -> None:
        rest = str(sample.key_expr)[len(self.prefix) + 1 :]
        instance, _, weight = rest.rpartition("/")
        if instance == "took" or not instance or len(instance) > MAX_NAME_CHARS:
            return
        with self._lock:
            if from_query and instance in self._heard:
                return
            if not from_query:
                self._heard.add(instance)
        try:
            w = float(weight)
        except ValueError:
            w = math.nan
        if sample.kind == zenoh.SampleKind.DELETE:
            self._set(instance, None)
        elif MIN_WEIGHT <= w <= MAX_WEIGHT:
            self._set(instance, w)
        else:
            log.warning("fleet %s: member token %s: weight out of range", self.cfg.name, rest)

    def _set(self, instance: str, weight: float | None) -> None:
        with self._lock:
            before = dict(self._members)
            if weight is None:
                self._members.pop(instance, None)
            else:
                self._members[instance] = weight
            if self._members != before:
                self.changes += 1
                log.info(
                    "fleet %s: %s %s (epoch %s, %d members)",
                    self.cfg.name,
                    instance,
                    "left" if weight is None else "joined",
                    membership_epoch(self._members),
                    len(self._members),
                )

    def members(self) -> dict[str, float]:
        with self._lock:
            return dict(self._members)

    def owner_of(self, scene: str) -> str | None:
        # Not cached: a hash per member per frame costs microseconds, and a cache keyed by
        # scene names would grow with every name a sender makes up.
        with self._lock:
            members = dict(self._members)
        return rendezvous_owner(scene, members)

    def owns(self, scene: str) -> bool:
        return self.owner_of(scene) == self.instance

    @property
    def epoch(self) -> str:
        with self._lock:
            return membership_epoch(self._members)

    # ---- handover ------------------------------------------------------------------------

    def announce_took(self, scene: str, tick: int) -> None:
        """We published our first tick of a scene that may have had another owner."""
        self._session.put(
            f"{self.prefix}/took/{scene}",
            json.dumps({"scene": scene, "instance": self.instance, "tick": tick}),
        )

    def _on_took(self, sample: zenoh.Sample) -> None:
        scene = str(sample.key_expr)[len(self.prefix) + len("/took/") :]
        try:  # anything goes wrong here stays here: this is a Zenoh thread
            if len(sample.payload) > 1024 or len(scene) > 1024:
                raise ValueError("too large")
            m = json.loads(sample.payload.to_string())
            instance, tick = str(m["instance"]), int(m["tick"])
        except Exception:
            log.warning(
                "fleet %s: malformed takeover message on %s", self.cfg.name, sample.key_expr
            )
            return
        if instance != self.instance:
            with self._lock:
                self._took.pop(scene, None)
                self._took[scene] = (instance, tick, time.monotonic())
                while len(self._took) > MAX_TAKEOVERS_KEPT:  # bounded, whoever sends them
                    del self._took[next(iter(self._took))]

    def taken(self, scene: str, tick: int, recent_ticks: int) -> int | None:
        """The tick from which the scene's current owner said it serves the scene, if that
        tick is within ``recent_ticks`` of ``tick`` either way (an older message is from an
        earlier ownership of the same member, a far newer one is not to be believed); else
        None. A takeover message may arrive before the
        member that loses the scene has noticed, so its time of arrival does not count."""
        owner = self.owner_of(scene)
        with self._lock:
            took = self._took.get(scene)
        if took is None or took[0] != owner or abs(took[1] - tick) > recent_ticks:
            return None
        return took[1]
