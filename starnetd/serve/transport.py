"""Zenoh plumbing: bytes in, bytes out. Knows keys and QoS, never an LSTM.

Pitfalls this module is shaped by (shared/notes/zenoh.md): callbacks only hand bytes over
(a slow callback stalls every subscription of the session); publishers and liveliness tokens are
undeclared when their Python object dies, so they are kept referenced here; every session is
closed; queryables declared on ``starnet/pred/**`` receive every daemon's questions, so we reply
only on keys we own and never with errors for keys we don't.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import zenoh

from starnetd.config import PREDICTION_TIERS, KeysConfig, ZenohConfig
from starnetd.session import (
    JSON,
    MSGPACK,
    Demand,
    TransportError,
    open_session,
    zenoh_config,
    zenoh_error,
)

log = logging.getLogger(__name__)

# The selector parameters a prediction query may carry (schemas/README.md); others are ignored.
QUERY_PARAMETERS = ("summary", "full", "track", "tier")
# A status query with this parameter is answered with who answers (Holder's fields), not the
# status: asked by a daemon of the daemons that answer for its own instance name.
HOLDER_PARAMETER = "holder"


class InstanceNameTaken(TransportError):
    """Another live daemon holds our instance name's token: Zenoh would merge the two tokens
    into one, so a fleet would count the two as one member, both serving its share."""


@dataclass(frozen=True, order=True)
class Holder:
    """A daemon answering for an instance name, ordered by seniority: the first started
    (wall clock at its session's open; a tie, the smaller Zenoh id) is the elder."""

    started_ns: int
    zid: str
    leaving: bool = field(default=False, compare=False)  # stopping: it goes by itself


class StartInterrupted(TransportError):
    """Asked to stop (SIGTERM) before the daemon had started: nothing was declared."""


class DaemonTransport:
    """The daemon's session and declarations.

    on_detection(scene, size, read) is called on a Zenoh thread: it decides on the payload's
    size before ``read()`` copies it out of Zenoh's buffer, and must only enqueue; read is None
    for a sample that is not a PUT.
    answer_predictions(scene_filter, params, wildcard) -> ([(scene, payload)], note) answers
    `get`; a note ({"error": text, "reason": ...}: the reply was cut, say) goes back as a JSON
    error reply beside the data.
    status() -> bytes (JSON) answers the status queryable.
    """

    def __init__(
        self, zc: ZenohConfig, keys: KeysConfig, instance: str, matching_warmup_s: float = 2.0
    ):
        self.zc, self.keys, self.instance = zc, keys, instance
        self.matching_warmup_s = matching_warmup_s
        self._demand: dict[tuple[str, str], Demand] = {}
        self.session: zenoh.Session | None = None
        self._publishers: dict[tuple[str, str], zenoh.Publisher] = {}  # (tier, scene)
        self._declared: list = []  # subscribers, queryables, the token: kept alive here
        self.holder: Holder | None = None  # ours, once the session is open
        self.leaving = False  # set when the daemon begins to stop: twins then leave us be

    def open(
        self,
        on_detection: Callable[[str, int, Callable[[], bytes] | None], None],
        answer_predictions: Callable[
            [Callable[[str], bool], dict, bool], tuple[list[tuple[str, bytes]], dict | None]
        ],
        status: Callable[[], bytes],
        interrupted: threading.Event | None = None,
        leaving_grace_s: float = 0.0,
    ) -> None:
        """interrupted: set (a signal) while the session opens or the name is waited for ->
        StartInterrupted. leaving_grace_s: how much longer than a lease a daemon that holds
        our name and says it is stopping is waited for (_wait_for_our_name)."""
        interrupted = interrupted or threading.Event()
        self.session = self._open_session(interrupted)
        self.holder = Holder(time.time_ns(), str(self.session.zid()))
        keys = self.keys
        self._wait_for_our_name(interrupted, leaving_grace_s)

        def on_sample(sample: zenoh.Sample) -> None:
            scene = keys.scene_of_detection(str(sample.key_expr))
            if sample.kind == zenoh.SampleKind.PUT:
                on_detection(scene, len(sample.payload), sample.payload.to_bytes)
            else:  # a DELETE carries no frame: counted, never silently dropped
                on_detection(scene, 0, None)

        pred_prefix = self.keys.predictions

        def on_prediction_query(query: zenoh.Query) -> None:
            asked = query.key_expr

            def wanted(scene: str) -> bool:
                return asked.intersects(zenoh.KeyExpr(keys.prediction_key(scene)))

            try:
                params = {
                    k: v for k in QUERY_PARAMETERS if (v := query.parameters.get(k)) is not None
                }
                replies, note = answer_predictions(wanted, params, "*" in str(asked))
                for scene, payload in replies:
                    query.reply(keys.prediction_key(scene), payload, encoding=MSGPACK)
                if note is not None:
                    query.reply_err(json.dumps(note), encoding=JSON)
            except Exception:  # zenoh would swallow it and the asker would see no reply
                log.exception("answering prediction query %s", query.selector)

        status_key = keys.status_key(self.instance)

        def on_status_query(query: zenoh.Query) -> None:
            if HOLDER_PARAMETER in query.parameters:
                assert self.holder is not None  # set before the declaration
                holder = asdict(replace(self.holder, leaving=self.leaving))
                query.reply(status_key, json.dumps(holder), encoding=JSON)
            else:
                query.reply(status_key, status(), encoding=JSON)

        s = self.session
        try:
            self._declared += [
                s.declare_subscriber(
                    self.keys.detections, zenoh.handlers.Callback(on_sample, indirect=False)
                ),
                s.declare_queryable(f"{pred_prefix}/**", on_prediction_query, complete=False),
                s.declare_queryable(status_key, on_status_query, complete=True),
                s.liveliness().declare_token(keys.alive_key(self.instance)),
            ]
        except zenoh.ZError as exc:
            self.close()
            raise TransportError(f"zenoh declaration failed: {zenoh_error(exc)}") from exc
        log.info(
            "zenoh %s session %s; subscribed %s; predictions on %s/<scene>; alive %s/%s",
            self.zc.mode or "configured",
            s.zid(),
            self.keys.detections,
            pred_prefix,
            self.keys.alive,
            self.instance,
        )

    def _open_session(self, interrupted: threading.Event) -> zenoh.Session:
        """open_session on a thread of its own. zenoh.open blocks in Zenoh's code, where no
        signal handler runs, for as long as the config's connect timeout when the router does
        not answer (30 s in deploy/): a stop asked for meanwhile ends the wait at once
        (StartInterrupted), and a session that opens after all is closed."""
        log.info(
            "opening a zenoh session: mode %s, connect %s, listen %s",
            self.zc.mode or ("from the config file" if self.zc.config_file else "peer"),
            ", ".join(self.zc.connect) or "-",
            ", ".join(self.zc.listen) or "-",
        )
        lock, done = threading.Lock(), threading.Event()
        outcome: list[zenoh.Session | Exception] = []
        abandoned = False

        def opener() -> None:
            try:
                result: zenoh.Session | Exception = open_session(self.zc)
            except Exception as exc:  # the caller's to raise
                result = exc
            with lock:
                outcome.append(result)
                if abandoned and isinstance(result, zenoh.Session):
                    result.close()
            done.set()

        threading.Thread(target=opener, name="starnetd-zenoh-open", daemon=True).start()
        while not done.wait(0.1):
            if interrupted.is_set():
                with lock:  # whichever of the two sees the session closes it
                    abandoned = True
                    if outcome and isinstance(outcome[0], zenoh.Session):
                        outcome[0].close()
                raise StartInterrupted("stopped while the zenoh session was opening")
        if isinstance(outcome[0], Exception):
            raise outcome[0]
        return outcome[0]

    def _wait_for_our_name(self, interrupted: threading.Event, leaving_grace_s: float) -> None:
        """InstanceNameTaken if another daemon's token holds our name for longer than a
        session's lease (plus a second): a token of a predecessor that died without closing
        (a restart after a crash) lasts until the lease ends, a live daemon's for ever.

        A holder that says it is stopping (a fleet member handing its scenes over, which
        takes its handover and shutdown timeouts: more than a lease with deploy/'s config) is
        a predecessor, not a twin: it is waited for while it says so, up to leaving_grace_s
        past the lease, and a lease after it last said so (it may be killed meanwhile)."""
        assert self.session is not None
        alive = self.keys.alive_key(self.instance)
        lease_s = json.loads(zenoh_config(self.zc).get_json("transport/link/tx/lease")) / 1000
        started = time.monotonic()
        deadline = started + lease_s + 1.0
        latest, logged = deadline + leaving_grace_s, set()
        while any(r.ok is not None for r in self.session.liveliness().get(alive, timeout=1.0)):
            holders = self.holders()
            if holders and all(h.leaving for h in holders):
                deadline = min(max(deadline, time.monotonic() + lease_s + 1.0), latest)
                why = "is held by a daemon that is stopping"
            else:
                why = "is held"
            if why not in logged:
                log.warning("instance %r: %s %s; waiting for it to go", self.instance, alive, why)
                logged.add(why)
            if time.monotonic() > deadline:
                self.close()
                said = any("stopping" in w for w in logged)
                stopping = " (it said it was stopping)" if said else ""
                raise InstanceNameTaken(
                    f"instance {self.instance!r}: another daemon holds {alive} (waited "
                    f"{time.monotonic() - started:.0f} s for it to go{stopping}): give each "
                    "daemon its own instance name"
                )
            if interrupted.wait(0.5):
                self.close()
                raise StartInterrupted(f"stopped while waiting for {alive} to go")

    def elder_twin(self, timeout_s: float = 1.0) -> Holder | None:
        """Another daemon answering for our instance name that is our elder and not leaving,
        or None. Zenoh merges the tokens of two daemons named alike, so neither a fleet nor
        the start's check (_wait_for_our_name) tells them apart once both are up: two that
        started at the same moment, or on two sides of a network split that has healed.
        Each asks, and the younger one leaves; their status queryables are asked of all
        (QueryTarget.ALL) and their replies kept apart (a status query by default gets one
        reply per key: the other twin's is never seen)."""
        ours = self.holder
        if ours is None:
            raise TransportError("elder_twin before open() or after close()")
        elders = [
            h for h in self.holders(timeout_s) if h.zid != ours.zid and not h.leaving and h < ours
        ]
        return min(elders, default=None)

    def holders(self, timeout_s: float = 1.0) -> list[Holder]:
        """Every daemon that answers for our instance name, ours too once it is declared."""
        session = self.session
        if session is None:
            raise TransportError("holders before open() or after close()")
        try:
            replies = list(
                session.get(
                    f"{self.keys.status_key(self.instance)}?{HOLDER_PARAMETER}",
                    target=zenoh.QueryTarget.ALL,
                    consolidation=zenoh.ConsolidationMode.NONE,
                    timeout=timeout_s,
                )
            )
        except zenoh.ZError as exc:  # the session closed meanwhile
            raise TransportError(f"asking who holds our name: {zenoh_error(exc)}") from exc
        found = (
            self._holder_of(reply.ok.payload.to_bytes(), reply.replier_id)
            for reply in replies
            if reply.ok is not None
        )
        return [h for h in found if h is not None]

    def _holder_of(self, payload: bytes, replier: zenoh.EntityGlobalId | None) -> Holder | None:
        """The holder a reply to elder_twin's query names; a starnetd before holders answers
        its whole status, and ranks as the eldest (it never leaves); anything else, None."""
        try:
            answer = json.loads(payload)
        except (ValueError, RecursionError):
            return None
        if not isinstance(answer, dict):
            return None
        if "started_ns" not in answer and answer.get("instance") == self.instance:
            return Holder(0, str(replier.zid) if replier is not None else "unknown")
        try:
            started_ns, zid = int(answer["started_ns"]), str(answer["zid"])
        except (KeyError, TypeError, ValueError):
            return None
        return Holder(started_ns, zid, answer.get("leaving", False) is True)

    def _publisher(self, tier: str, scene: str) -> zenoh.Publisher:
        pub = self._publishers.get((tier, scene))
        if pub is None:
            if self.session is None:
                raise TransportError("publish before open() or after close()")
            # DROP: a slow or hung robot must not throttle the daemon or the other robots.
            pub = self.session.declare_publisher(
                self.keys.tier_key(tier, scene),
                encoding=MSGPACK,
                congestion_control=zenoh.CongestionControl.DROP,
            )
            self._publishers[(tier, scene)] = pub
            self._demand[(tier, scene)] = Demand(pub, self.matching_warmup_s)
        return pub

    def wanted_tiers(self, scene: str, tiers: tuple[str, ...]) -> tuple[str, ...]:
        """The tiers of a scene that someone wants now (session.Demand): the others go
        unencoded."""
        for tier in tiers:
            self._publisher(tier, scene)
        return tuple(t for t in tiers if self._demand[(t, scene)])

    def publish(self, scene: str, payload: bytes, tier: str = "full") -> None:
        self._publisher(tier, scene).put(payload)

    def forget_scene(self, scene: str) -> None:
        # the tiers by name: other workers add publishers to the dict meanwhile
        for tier in PREDICTION_TIERS:
            pub = self._publishers.pop((tier, scene), None)
            self._demand.pop((tier, scene), None)
            if pub is not None:
                pub.undeclare()

    def close(self) -> None:
        """Withdraw the token first (watchers see us gone at once), then close the session."""
        for decl in reversed(self._declared):
            with contextlib.suppress(zenoh.ZError):  # already gone with the session
                decl.undeclare()
        self._declared.clear()
        self._publishers.clear()
        if self.session is not None:
            self.session.close()
            self.session = None
