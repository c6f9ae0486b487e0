"""One ROS 2 node on a Zenoh session, as rmw_zenoh would declare it.

What a ``ros2`` CLI on rmw_zenoh needs to see a node, a publisher and a subscription is their
liveliness tokens (the graph cache is built from them); what its subscriptions need to take a
sample is the data key, a CDR payload and the attachment. This module declares exactly those,
built by starnetd.ros2.naming and starnetd.ros2.cdr.

Pitfalls it is shaped by (shared/notes/zenoh.md): publishers and tokens are undeclared when their
Python object dies, so they are held here; the input callback only hands bytes over (a slow
callback stalls every subscription of the session); publishers drop under congestion, so a
robot on a slow link never throttles the daemon.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import zenoh

from starnetd.config import Ros2Config
from starnetd.ros2 import cdr, naming
from starnetd.session import Demand
from starnetd.wire.messages import MessageError

log = logging.getLogger(__name__)

NODE_ID = 0  # one node per session: its node id and entity id, as rmw_zenoh numbers them


@dataclass
class Endpoint:
    """A declared publisher or subscription: its names, token and GID."""

    ros_type: str
    topic: str  # fully qualified ROS name, e.g. /starnet/lab/markers
    key: str  # the data key (a subscription's has '*' as its hash)
    token_key: str
    gid: bytes
    declared: list = field(default_factory=list)  # publisher or subscriber, then the token
    sequence_number: int = 0
    demand: Demand | None = None  # a publisher's: whether anyone wants its messages

    @property
    def publisher(self) -> zenoh.Publisher:
        return self.declared[0]

    def undeclare(self) -> None:
        for decl in reversed(self.declared):
            with contextlib.suppress(zenoh.ZError):
                decl.undeclare()
        self.declared.clear()


class Published(NamedTuple):
    """What a tick's ``publish`` did: the topics it put ("markers", "planner"; none if nobody
    wants either) and the encoder's refusal, if one refused its topic."""

    sent: tuple[str, ...]
    refused: MessageError | None


class Ros2Node:
    """starnetd as the ROS 2 node ``<namespace>/<node_name>`` on ``session``.

    The node token is declared at once; a scene's MarkerArray and planner publishers (and their
    MP tokens) on its first ``publish``; the people subscriptions (and MS tokens) by
    ``subscribe_people``. Thread-safe: workers may publish different scenes at once. One
    Ros2Node per session: its node id is fixed, so a second one would repeat its tokens.
    """

    def __init__(self, session: zenoh.Session, cfg: Ros2Config, matching_warmup_s: float = 2.0):
        self.session, self.cfg = session, cfg
        self.matching_warmup_s = matching_warmup_s
        self.zid = str(session.info.zid())
        self._lock = threading.Lock()
        self._next_entity_id = NODE_ID + 1
        self._scenes: dict[str, tuple[Endpoint, Endpoint]] = {}
        self._slots: dict[str, cdr.MarkerSlots] = {}  # each scene's tracks' marker numbers
        self._subscriptions: dict[str, Endpoint] = {}
        # each scene's ROS name, and whose each name is: two scenes whose names come out
        # alike (site-a/cam3, site_a/cam3) must not share a topic
        self._ros_names: dict[str, str] = {}
        self._scene_of: dict[str, str] = {}
        self._reserved = {name: scene for scene, name in cfg.scene_names.items()}
        self.name_clashes = 0
        self.node_token_key = naming.node_token(
            cfg.domain_id,
            self.zid,
            NODE_ID,
            enclave=cfg.enclave,
            namespace=cfg.namespace,
            node_name=cfg.node_name,
        )
        self._node_token: zenoh.LivelinessToken | None = session.liveliness().declare_token(
            self.node_token_key
        )
        log.info("ROS 2 node %s (%s, domain %d)", self.node_fqn, cfg.distro, cfg.domain_id)

    @property
    def node_fqn(self) -> str:
        return naming.fully_qualified(self.cfg.node_name, self.cfg.namespace)

    def topic(self, template: str, scene: str) -> str:
        """A topic template of the config for ``scene`` -> its fully qualified ROS name."""
        with self._lock:
            return self._topic(template, scene)

    def _topic(self, template: str, scene: str) -> str:
        ros_name = self._ros_name(scene)
        return naming.fully_qualified(template.replace("{scene}", ros_name), self.cfg.namespace)

    def _ros_name(self, scene: str) -> str:
        """naming.scene_ros_name, but a name a scene_topics override names (that scene's,
        whenever it comes), or one another scene has already (a scene named as another's
        suffixed name), is given a suffix of this scene's own (naming.with_clash_suffix): the
        clash is logged and counted (status ros2.name_clashes). Holds self._lock."""
        name = self._ros_names.get(scene)
        if name is not None:
            return name
        overrides = self.cfg.scene_names
        name = naming.scene_ros_name(scene, overrides)
        reserved = scene not in overrides and name in self._reserved
        owner = self._scene_of.get(name) or (self._reserved.get(name) if reserved else None)
        if owner is not None:
            clash, name = name, naming.with_clash_suffix(name, scene)
            self.name_clashes += 1
            log.warning(
                "ROS 2: scene %r is %r (it would be %r, as scene %r is)",
                scene,
                name,
                clash,
                owner,
            )
        self._ros_names[scene], self._scene_of[name] = name, scene
        return name

    # ---- out ----------------------------------------------------------------------------

    def publish(
        self,
        scene: str,
        ids,
        positions,
        samples,
        mean,
        stamp_s: float,
        dt_s: float,
        weights=None,
        frame_id: str | None = None,
    ) -> Published:
        """Publish one tick of ``scene`` on its MarkerArray and planner topics.

        ids: [N]; positions: [N, 2]; samples: [K, T, N, 2] (the engine's layout); mean:
        [N, T, 2]; weights: None, [K] or [K, N]; frame_id: the detections' frame (default
        cfg.frame_id). A topic nobody subscribes to is not encoded. Arrays of the wrong shape
        or with non-finite values are refused (a MessageError in ``refused``) by the encoder
        that reads them; the other topic still goes.
        """
        markers, planner = self._scene_endpoints(scene)
        frame_id = frame_id or self.cfg.frame_id
        distro = self.cfg.distro
        sent: list[str] = []
        refused: list[MessageError] = []  # one topic's refusal does not stop the other's
        if self._wanted(markers):
            with _refusal_kept(refused):
                with self._lock:
                    slots = self._slots.setdefault(scene, cdr.MarkerSlots())
                payload = cdr.encode_markers(
                    distro,
                    ids=ids,
                    positions=positions,
                    samples=samples,
                    mean=mean,
                    stamp_s=stamp_s,
                    frame_id=frame_id,
                    lifetime_s=self.cfg.marker_lifetime_s,
                    samples_drawn=self.cfg.samples_drawn,
                    weights=weights,
                    slots=slots.assign(list(ids)),
                )
                self._put(markers, payload)
                sent.append("markers")
        if self._wanted(planner):
            with _refusal_kept(refused):
                payload = cdr.encode_planner(
                    distro,
                    ids=ids,
                    positions=positions,
                    mean=mean,
                    stamp_s=stamp_s,
                    dt_s=dt_s,
                    frame_id=frame_id,
                )
                self._put(planner, payload)
                sent.append("planner")
        return Published(tuple(sent), refused[0] if refused else None)

    def forget_scene(self, scene: str) -> None:
        """Undeclare the scene's publishers and their tokens (its topics leave the graph)."""
        with self._lock:
            endpoints = self._scenes.pop(scene, ())
            self._slots.pop(scene, None)
        for endpoint in endpoints:
            endpoint.undeclare()
        with self._lock:
            if scene not in self._subscriptions and scene not in self._scenes:
                # its name is free once its topics are gone (not before: two publishers on it)
                self._scene_of.pop(self._ros_names.pop(scene, ""), None)

    def endpoints(self, scene: str) -> tuple[Endpoint, Endpoint]:
        """(markers, planner) of a scene, declared if they were not yet."""
        return self._scene_endpoints(scene)

    def _scene_endpoints(self, scene: str) -> tuple[Endpoint, Endpoint]:
        with self._lock:
            pair = self._scenes.get(scene)
            if pair is None:
                pair = (
                    self._declare(
                        naming.PUBLISHER, cdr.MARKERS_TYPE, self.cfg.markers_topic, scene
                    ),
                    self._declare(
                        naming.PUBLISHER, cdr.PLANNER_TYPE, self.cfg.planner_topic, scene
                    ),
                )
                self._scenes[scene] = pair
            return pair

    @staticmethod
    def _wanted(endpoint: Endpoint) -> bool:
        # Skipping the encoding matters: a 100-track MarkerArray costs tens of milliseconds.
        return endpoint.demand is None or bool(endpoint.demand)

    def _put(self, endpoint: Endpoint, payload: bytes) -> None:
        with self._lock:
            endpoint.sequence_number += 1
            sequence_number = endpoint.sequence_number
        encode = naming.legacy_attachment if self.cfg.legacy_attachment else naming.attachment
        endpoint.publisher.put(
            payload, attachment=encode(sequence_number, time.time_ns(), endpoint.gid)
        )

    # ---- in -----------------------------------------------------------------------------

    def subscribe_people(
        self, on_frame: Callable[[str, int, Callable[[], bytes] | None], None]
    ) -> None:
        """Subscribe the people topic of every scene in cfg.people_scenes.

        on_frame(scene, size, read) runs on a Zenoh thread, as DaemonTransport's on_detection
        does: it decides on the size before ``read()`` copies the CDR bytes out (decode them
        with ``starnetd.ros2.decode_people``), and must only enqueue; read is None for a sample
        that is not a PUT. Any type hash is accepted in the key, so a Humble tracker
        (TypeHashNotSupported) reaches a Jazzy-configured daemon and the other way round.
        """
        for scene in self.cfg.people_scenes:
            with self._lock:
                if scene in self._subscriptions:
                    continue
                endpoint = self._declare(
                    naming.SUBSCRIPTION, cdr.PEOPLE_TYPE, self.cfg.people_topic, scene
                )
                self._subscriptions[scene] = endpoint

            def on_sample(sample: zenoh.Sample, scene=scene) -> None:
                if sample.kind == zenoh.SampleKind.PUT:
                    on_frame(scene, len(sample.payload), sample.payload.to_bytes)
                else:
                    on_frame(scene, 0, None)

            subscriber = self.session.declare_subscriber(
                endpoint.key, zenoh.handlers.Callback(on_sample, indirect=False)
            )
            endpoint.declared.insert(0, subscriber)

    # ---- declarations -------------------------------------------------------------------

    def _declare(self, kind: str, ros_type: str, template: str, scene: str) -> Endpoint:
        """An endpoint's key and token; a publisher is declared here, a subscriber by the
        caller. Holds self._lock."""
        cfg = self.cfg
        topic = self._topic(template, scene)
        dds_type = naming.dds_type_name(ros_type)
        hash_field = naming.type_hash(ros_type, cfg.distro)
        entity_id = self._next_entity_id
        self._next_entity_id += 1
        token_key = naming.entity_token(
            kind,
            cfg.domain_id,
            self.zid,
            NODE_ID,
            entity_id,
            enclave=cfg.enclave,
            namespace=cfg.namespace,
            node_name=cfg.node_name,
            topic=topic,
            dds_type=dds_type,
            hash_field=hash_field,
            qos=naming.qos_string(depth=cfg.qos_depth),
        )
        key = naming.topic_key(
            cfg.domain_id, topic, dds_type, hash_field if kind == naming.PUBLISHER else "*"
        )
        endpoint = Endpoint(ros_type, topic, key, token_key, naming.gid(token_key))
        if kind == naming.PUBLISHER:
            publisher = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.DROP
            )
            endpoint.declared.append(publisher)
            endpoint.demand = Demand(publisher, self.matching_warmup_s)
        endpoint.declared.append(self.session.liveliness().declare_token(token_key))
        log.info("ROS 2 %s %s [%s] on %s", kind, topic, ros_type, key)
        return endpoint

    def close(self) -> None:
        """Undeclare everything, the node token last (the session stays the caller's)."""
        with self._lock:
            endpoints = [e for pair in self._scenes.values() for e in pair]
            endpoints += list(self._subscriptions.values())
            self._scenes.clear()
            self._subscriptions.clear()
        for endpoint in endpoints:
            endpoint.undeclare()
        if self._node_token is not None:
            with contextlib.suppress(zenoh.ZError):
                self._node_token.undeclare()
            self._node_token = None


@contextlib.contextmanager
def _refusal_kept(refused: list[MessageError]):
    """An encoder's MessageError kept for the caller, and the other topic sent all the same."""
    try:
        yield
    except MessageError as exc:
        refused.append(exc)
