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

Handover without a gap, and without a tick published twice where both members live:
- A member that joins wins some scenes from live members. Each of those stops at the first
  frame after it sees the newcomer, says up to which frame it served the scene (a small message
  on ``<fleet>/<name>/released/<scene>``) and forgets it. The newcomer waits for that message
  (at most ``handover_timeout_s``), rebuilds the state from its standby frames up to that frame
  and publishes every later frame it has kept at once: a tick or two late, none missing, none
  published by both.
- A member leaving on SIGTERM withdraws its token first and serves until its scenes are taken:
  the others cannot tell a leaver from a dead member, so they take its scenes at once and say
  so (``<fleet>/<name>/took/<scene>``, after their first published tick); a tick may then be
  published by both, none is missing. A dead member's scenes are taken at once.
A member first keeps every scene's frames until each scene's standby window is whole, and only
then declares its token (also when it sees no other member: that may be a slow discovery): a
scene it takes is rebuilt from a full window, never from the few frames it has seen since it
started.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import math
import sys
import threading
import time
from collections import Counter, OrderedDict, deque
from typing import NamedTuple

import zenoh

from starnetd.config import EngineConfig, FleetConfig, KeysConfig, scene_error
from starnetd.engine.streaming import (
    FAR,
    STALE,
    clock_verdict,
    continues_run,
    lead_after,
    validate_detections,
)
from starnetd.wire.messages import Detections

log = logging.getLogger(__name__)

MAX_TAKEOVERS_KEPT = 10_000  # the latest handover messages of this many scenes
HANDOVER_KINDS = ("took", "released")  # key chunks after the fleet name; not member names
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


class Kept(NamedTuple):
    """A standby frame and when it came (monotonic s; None where the engine is given no
    arrival times: lossless mode)."""

    det: Detections
    arrived_s: float | None

    @property
    def stamp_s(self) -> float:
        return self.det.stamp_s


# What a kept frame's Detections costs in memory besides its ids: the objects and arrays of a
# frame, and per track xy (float64) and the list's pointer. With the ids' own sizes it came
# within 1 % of what tracemalloc measured for decoded frames of 1,000 int or str ids (over by
# up to a quarter for frames of a few tracks).
KEPT_FRAME_BYTES, KEPT_TRACK_BYTES = 512, 24


def kept_cost(det: Detections) -> int:
    return KEPT_FRAME_BYTES + KEPT_TRACK_BYTES * len(det.ids) + sum(map(sys.getsizeof, det.ids))


class StandbyFrames:
    """The recent decoded frames of each scene, for a takeover's replay: those within
    ``window_s`` of the scene's newest frame (at most ``max_frames`` of them), for at most
    ``max_scenes`` scenes and ``max_bytes`` of frames (``kept_bytes``).

    Bounded as the engines are (daemon.py, max_scenes): a scene heard from within
    ``active_s`` (the engine's track_timeout_s: its tracks are alive) is never forgotten for a
    newcomer. A new scene takes the place of the one heard from longest ago if that one is
    idle; else it is not kept (``counters["scenes_refused"]``: a flood of new names wipes no
    live scene's window). Frames beyond max_bytes make room the same way; if every scene is
    active, the scene keeping the most bytes loses its oldest frames (``frames_trimmed``): its
    window is whole again once room allows, and a takeover meanwhile replays what it kept.

    Kept as the engine would take them (streaming.clock_verdict and continues_run: the same
    rule): a stale frame is not kept; frames far from the scene's clock are kept only once
    ``clock.jump_confirm_frames`` of them in a row agree, all of them then (a clock behind
    restarts the window), and a frame on the clock refuses them (one spoofed frame wipes
    nothing). A frame whose detections the engine refuses (streaming.validate_detections, or
    more than max_tracks of them) is skipped, as the engine skips it. Only the engine's limit
    on live tracks plus new ones is not mirrored (it needs the engine's tracks): a frame it
    refuses for that is kept here, and it moves this clock where the engine's stays."""

    def __init__(
        self,
        window_s: float,
        max_scenes: int,
        max_frames: int = 512,
        clock: EngineConfig | None = None,
        arrivals: bool = True,
        history_s: float | None = None,
        max_bytes: int | None = None,
    ):
        """history_s: what one tick's state depends on (window_s by default); a window longer
        than that lets a newcomer publish, exactly, ticks it kept while it waited for a
        release (each needs history_s of frames before it). clock: the engine's config (its
        clock rule, its track_timeout_s); arrivals: whether the engine is given arrival times
        (``now`` of ``add``; not in lossless mode); max_bytes: None, unbounded."""
        self.window_s, self.max_scenes, self.max_frames = window_s, max_scenes, max_frames
        self.max_bytes = math.inf if max_bytes is None else max_bytes
        self.kept_bytes = 0
        self._bytes: dict[str, int] = {}  # each scene's part of kept_bytes
        self.counters: Counter = Counter()  # scenes_evicted, scenes_refused, frames_trimmed
        self._restarted_at: dict[str, float] = {}
        self.history_s = window_s if history_s is None else history_s
        self.clock = clock or EngineConfig()
        self.active_s = self.clock.track_timeout_s
        self.arrivals = arrivals
        # frames far from the clock, not yet confirmed: (frame, when it came, behind)
        self._run: dict[str, list[tuple[Detections, float | None, bool]]] = {}
        self._lead: dict[str, float] = {}  # streaming.lead_after, of the kept frames
        self._frames: OrderedDict[str, deque[Kept]] = OrderedDict()
        self._seen: dict[str, float] = {}
        self._first: dict[str, float] = {}  # the stamp since which a scene is kept whole
        self._owner: dict[str, str | None] = {}  # the owner as of each scene's last frame
        self._previous_owner: dict[str, str | None] = {}  # ... as of the frame before it

    def add(self, scene: str, det: Detections, now: float, owner: str | None = None) -> None:
        """Keep a frame (``now``: when it came); ``owner``: who owned the scene when it came
        (see ``owner_before``)."""
        frames = self._frames.get(scene)
        if frames is None:  # even for a frame refused below: its scene is heard, and bounded
            if len(self._frames) >= self.max_scenes and not self._evict_idle(now, scene):
                self.counters["scenes_refused"] += 1
                return
            frames = self._frames[scene] = deque()
            self._bytes[scene] = 0
        self._frames.move_to_end(scene)
        self._seen[scene] = now
        self._previous_owner[scene] = self._owner.get(scene)
        self._owner[scene] = owner
        frame, bad, _ = validate_detections(self.clock, det.tracks())
        if bad is not None or len(frame) > self.clock.max_tracks:
            return  # the engine refuses it before its clock sees it
        arrived = now if self.arrivals else None
        last = frames[-1].stamp_s if frames else None
        kind, _, _ = clock_verdict(
            self.clock,
            last,
            frames[-1].arrived_s if frames else None,
            self._lead.get(scene, 0.0),
            det.stamp_s,
            arrived,
        )
        if kind == STALE:
            return  # the engine refuses it; a held run goes on
        if kind == FAR:
            assert last is not None
            run = self._run.setdefault(scene, [])
            first = run[0] if run else None
            if first is not None and not continues_run(
                self.clock, first[0].stamp_s, first[1], run[-1][0].stamp_s, det.stamp_s, arrived
            ):
                run.clear()  # the engine refuses the run this frame does not continue
            run.append((det, arrived, det.stamp_s < last))
            if len(run) < self.clock.jump_confirm_frames:
                return  # held by the engine too
            taken = self._run.pop(scene)
            if taken[0][2]:  # behind: the clock restarted, the old frames are another stream
                self._drop_frames(scene)
                self._first[scene] = taken[0][0].stamp_s
                self._restarted_at[scene] = now
            for kept, at, _ in taken:
                self._keep(scene, frames, kept, at, now)
            self._lead[scene] = 0.0  # the run's clock is the scene's now
        else:
            self._run.pop(scene, None)  # a frame on the clock: the engine refuses the run
            self._keep(scene, frames, det, arrived, now)
        while frames and frames[0].stamp_s < frames[-1].stamp_s - self.window_s:
            self._drop_oldest(scene, frames)

    def _keep(
        self, scene: str, frames: deque, det: Detections, arrived: float | None, now: float
    ) -> None:
        cost = kept_cost(det)
        self._make_room(scene, cost, now)
        newest = frames[-1] if frames else None
        if newest is None:  # kept whole since its first frame the engine takes (a refused
            self._first.setdefault(scene, det.stamp_s)  # one, stamped anything, is not state)
        self._lead[scene] = lead_after(
            self._lead.get(scene, 0.0),
            None if newest is None else newest.stamp_s,
            None if newest is None else newest.arrived_s,
            det.stamp_s,
            arrived,
        )
        frames.append(Kept(det, arrived))
        self._bytes[scene] += cost
        self.kept_bytes += cost
        if len(frames) > self.max_frames:
            self._drop_oldest(scene, frames)

    def _drop_oldest(self, scene: str, frames: deque) -> None:
        cost = kept_cost(frames.popleft().det)
        self._bytes[scene] -= cost
        self.kept_bytes -= cost

    def _drop_frames(self, scene: str) -> None:
        """The scene's window starts again (whole once it has a window's frames again)."""
        self._frames[scene].clear()
        self.kept_bytes -= self._bytes[scene]
        self._bytes[scene] = 0
        self._first.pop(scene, None)

    def restarted_at(self, scene: str) -> float | None:
        """When (``add``'s now) the scene's clock last restarted behind, as the engine takes
        it: a confirmed run of frames far behind."""
        return self._restarted_at.get(scene)

    def _evict_idle(self, now: float, keep: str) -> bool:
        """Forget the scene heard from longest ago, unless it is ``keep`` or active (heard
        from within active_s); -> whether one was forgotten."""
        victim = next(iter(self._frames), keep)
        if victim == keep or now - self._seen[victim] <= self.active_s:
            return False
        self.forget(victim)
        self.counters["scenes_evicted"] += 1
        return True

    def _make_room(self, scene: str, cost: int, now: float) -> None:
        """Room in max_bytes for a frame of ``scene`` costing ``cost``: idle scenes go first,
        then the oldest frames of the scene keeping most (this one, maybe). A frame over
        max_bytes on its own is kept all the same."""
        while self.kept_bytes + cost > self.max_bytes:
            if self._evict_idle(now, scene):
                continue
            hog = max(self._bytes, key=self._bytes.__getitem__)
            frames = self._frames[hog]
            if not frames:
                return
            self._drop_oldest(hog, frames)  # (clearing it all made it cycle, never whole)
            self.counters["frames_trimmed"] += 1
            if frames:  # kept whole from its oldest frame now: whole again once room allows
                self._first[hog] = frames[0].stamp_s
            else:
                self._first.pop(hog, None)

    def before(self, scene: str, stamp_s: float) -> list[Kept]:
        """The kept frames older than stamp_s (the frame being handled is not replayed)."""
        return [d for d in self._frames.get(scene, ()) if d.stamp_s < stamp_s]

    def between(self, scene: str, after_s: float, before_s: float) -> list[Kept]:
        """The kept frames with after_s < stamp < before_s."""
        return [d for d in self._frames.get(scene, ()) if after_s < d.stamp_s < before_s]

    def owner_before(self, scene: str) -> str | None:
        """The owner of the scene (as this member saw it) when its previous frame came."""
        return self._previous_owner.get(scene)

    def oldest(self, scene: str) -> float | None:
        frames = self._frames.get(scene)
        return frames[0].stamp_s if frames else None

    def newest(self, scene: str) -> float | None:
        frames = self._frames.get(scene)
        return frames[-1].stamp_s if frames else None

    def forget(self, scene: str) -> None:
        self.kept_bytes -= self._bytes.pop(scene, 0)
        self._restarted_at.pop(scene, None)
        self._owner.pop(scene, None)
        self._previous_owner.pop(scene, None)
        self._frames.pop(scene, None)
        self._seen.pop(scene, None)
        self._first.pop(scene, None)
        self._run.pop(scene, None)
        self._lead.pop(scene, None)

    def whole(self, now: float | None = None, quiet_s: float | None = None) -> bool:
        """Whether every scene's window is complete: kept since at least window_s before its
        newest frame (a member that joined only now has not seen enough of them yet). With
        ``now`` and ``quiet_s``, a scene not heard from for quiet_s does not count (it went
        quiet before its window filled), nor does one whose every frame was refused (it has
        no state to miss). True when nothing is kept."""
        return all(
            frames[-1].stamp_s - self._first[scene] >= self.window_s
            for scene, frames in self._frames.items()
            if frames and (now is None or quiet_s is None or now - self._seen[scene] <= quiet_s)
        )

    def forget_idle(self, now: float, idle_s: float) -> None:
        while self._frames:
            scene = next(iter(self._frames))  # heard from longest ago
            if now - self._seen[scene] <= idle_s:
                return
            self.forget(scene)

    def __len__(self) -> int:
        return len(self._frames)


def replay(engine, frames: list[Kept]) -> None:
    """Bring a fresh SceneEngine to the state its scene's owner has: the frames, in order,
    without decoding (the state is a function of the last obs_len ticks and their gaps, which
    StandbyFrames' window covers), each with when it came, so that the lead of the scene's
    stamps over their arrivals (max_clock_lead_s) is the owner's too. The replayed frames
    were counted when they arrived, so the replay's own counters are dropped."""
    for kept in frames:
        engine.push(kept.stamp_s, kept.det.tracks(), decode="none", arrived_s=kept.arrived_s)
    engine.counters.clear()


class Fleet:
    """This member's view of the fleet; thread-safe (Zenoh threads write, workers read)."""

    def __init__(self, session: zenoh.Session, keys: KeysConfig, cfg: FleetConfig, instance: str):
        self.cfg, self.instance = cfg, instance
        self.prefix = f"{keys.fleet}/{cfg.name}"
        self._session = session
        self._lock = threading.Lock()
        self._members: dict[str, float] = {}
        # the latest message of each kind: scene -> (instance, tick, stamp_s)
        # kind -> scene -> (instance, tick, stamp_s, when it came)
        self._heard_of: dict[str, OrderedDict[str, tuple[str, int | None, float | None, float]]] = {
            kind: OrderedDict() for kind in HANDOVER_KINDS
        }
        self.changes = 0
        self._token: zenoh.LivelinessToken | None = None
        self._left = False
        self._declared_at: float | None = None  # a release older than our token is not ours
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
        for kind in HANDOVER_KINDS:
            self._declared.append(
                s.declare_subscriber(
                    f"{self.prefix}/{kind}/**", functools.partial(self._on_handover, kind)
                )
            )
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
            self._declared_at = time.monotonic()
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
        if instance in HANDOVER_KINDS or not instance or len(instance) > MAX_NAME_CHARS:
            return
        try:
            w = float(weight)
        except ValueError:
            w = math.nan
        gone = sample.kind == zenoh.SampleKind.DELETE
        if not gone and not MIN_WEIGHT <= w <= MAX_WEIGHT:
            log.warning("fleet %s: member token %s: weight out of range", self.cfg.name, rest)
            return
        # One hold of the lock for the check and the change: a subscriber's PUT and DELETE in
        # between would otherwise let the startup query's older PUT bring the member back.
        with self._lock:
            if from_query and instance in self._heard:
                return
            if not from_query:
                self._heard.add(instance)
            self._set_locked(instance, None if gone else w)

    def _set(self, instance: str, weight: float | None) -> None:
        with self._lock:
            self._set_locked(instance, weight)

    def _set_locked(self, instance: str, weight: float | None) -> None:
        """_set, the lock held."""
        before = dict(self._members)
        if weight is None:
            self._members.pop(instance, None)
        else:
            self._members[instance] = weight
        if self._members != before:
            self.changes += 1
            self._drop_releases_served_since_locked()
            log.info(
                "fleet %s: %s %s (epoch %s, %d members)",
                self.cfg.name,
                instance,
                "left" if weight is None else "joined",
                membership_epoch(self._members),
                len(self._members),
            )

    def _drop_releases_served_since_locked(self) -> None:
        """A release to us stands for the ownership it began. Once a third member (neither
        we nor the releaser) owns the scene, that member serves it after the release: a later
        ownership of ours (that member gone) must not replay from the old stamp and publish
        again the ticks it had published. Judged only once our own token is among the
        members: before, our view of who owns what is not yet ours."""
        if self.instance not in self._members:
            return
        released = self._heard_of["released"]
        for scene, (releaser, *_) in list(released.items()):
            if rendezvous_owner(scene, self._members) not in (self.instance, releaser):
                del released[scene]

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

    @property
    def leaving(self) -> bool:
        with self._lock:
            return self._left

    def announce_took(self, scene: str, tick: int) -> None:
        """We published our first tick of a scene that may have had another owner."""
        self._announce("took", scene, tick, None, None)

    def announce_released(self, scene: str, tick: int | None, stamp_s: float, to: str) -> None:
        """We lost the scene to ``to`` (a newcomer) and served it up to the frame at stamp_s."""
        self._announce("released", scene, tick, stamp_s, to)

    def _announce(self, kind: str, scene: str, tick, stamp_s, to) -> None:
        message = {"scene": scene, "instance": self.instance, "tick": tick, "stamp_s": stamp_s}
        if to is not None:
            message["to"] = to
        # BLOCK, not Zenoh's default DROP: a lost handover message costs a scene its ticks
        # until handover_timeout_s
        self._session.put(
            f"{self.prefix}/{kind}/{scene}",
            json.dumps(message),
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
        )

    def _on_handover(self, kind: str, sample: zenoh.Sample) -> None:
        scene = str(sample.key_expr)[len(self.prefix) + len(kind) + 2 :]
        try:  # anything goes wrong here stays here: this is a Zenoh thread
            if len(sample.payload) > 1024 or len(scene) > 1024:
                raise ValueError("too large")
            if (why := scene_error(scene)) is not None:  # admission's rule: no wildcard
                raise ValueError(why)
            m = json.loads(sample.payload.to_string())
            instance = str(m["instance"])
            to = None if m.get("to") is None else str(m["to"])
            tick = None if m["tick"] is None else int(m["tick"])
            stamp_s = None if m.get("stamp_s") is None else float(m["stamp_s"])
            if kind == "took" and tick is None:
                raise ValueError("no tick")
        except Exception:
            log.warning(
                "fleet %s: malformed %s message on %s", self.cfg.name, kind, sample.key_expr
            )
            return
        if kind == "released" and to != self.instance:
            return  # released to another newcomer (two joined at once): not ours to wait for
        if instance != self.instance:
            with self._lock:
                heard = self._heard_of[kind]
                heard.pop(scene, None)
                heard[scene] = (instance, tick, stamp_s, time.monotonic())
                while len(heard) > MAX_TAKEOVERS_KEPT:  # bounded, whoever sends them
                    heard.popitem(last=False)

    def released(self, scene: str) -> float | None:
        """The stamp of the last frame a member served of ``scene`` before releasing it to
        us, or None if none has said so since we declared our token (an older message was
        for an earlier membership). Whichever member: only one that served the scene
        releases it, and it need not be the owner we saw before us (two members joined at
        once, and the other was owner for a moment without serving)."""
        with self._lock:
            message, declared_at = self._heard_of["released"].get(scene), self._declared_at
        if message is None or message[2] is None:
            return None
        if declared_at is None or message[3] < declared_at:
            return None
        return message[2]

    def forget_released(self, scene: str) -> None:
        """A release is used once: a later ownership of the scene waits for its own."""
        with self._lock:
            self._heard_of["released"].pop(scene, None)

    def taken(self, scene: str, tick: int, recent_ticks: int) -> int | None:
        """The tick from which the scene's current owner said it serves the scene, if that
        tick is within ``recent_ticks`` of ``tick`` either way (an older message is from an
        earlier ownership of the same member, a far newer one is not to be believed); else
        None. A takeover message may arrive before the
        member that loses the scene has noticed, so its time of arrival does not count."""
        owner = self.owner_of(scene)
        with self._lock:
            took = self._heard_of["took"].get(scene)
        if took is None or took[0] != owner or took[1] is None:
            return None
        return took[1] if abs(took[1] - tick) <= recent_ticks else None
