"""The daemon's ROS 2 side (config ``[ros2]``, the optional ``ros2`` extra): predictions out as
rmw_zenoh topics, tracked people in from a ROS 2 topic.

Out: the workers hand each tick over (``offer``) and go on; a thread of its own encodes and
publishes it (starnetd.ros2: MarkerArray for RViz, the planner topic), the newest tick of each
scene only: milliseconds to tens of them for a 100-track scene (README's ros2 table), so no
worker waits for an encode, though the interpreter is shared with them while it runs. A tick
replaced before the thread got to it is counted (``skipped``), not queued.

In: the people topics' samples go through the daemon's own admission and inbox, tagged as CDR,
and are decoded by the worker (starnetd.ros2.decode_people) into the same ``Detections`` as a
msgpack frame, with the same rejection counters.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter

import zenoh

from starnetd.config import Ros2Config
from starnetd.wire.messages import summarize

log = logging.getLogger(__name__)
# the longest close() waits for the publishing thread (it ends its tick's topics first)
CLOSE_WAIT_S = 5.0


class Ros2Side:
    def __init__(
        self, session: zenoh.Session, cfg: Ros2Config, matching_warmup_s: float, log_limited=None
    ):
        """log_limited(key, emit, msg, *args): the daemon's rate-limited log (a failing scene
        would log a traceback every tick); None: every line."""
        # Imported here: rosbags and xxhash are the optional extra, needed only when enabled.
        from starnetd.ros2 import Ros2Node

        self.cfg = cfg
        self._log = log_limited or (lambda key, emit, msg, *args: emit(msg, *args))
        self.node = Ros2Node(session, cfg, matching_warmup_s)
        self.counters: Counter = Counter()  # published, not_wanted, skipped, errors (_cond)
        self._waiting: dict[str, tuple[dict, str | None]] = {}  # scene -> (fields, frame)
        self._forget: set[str] = set()
        self._cond = threading.Condition()
        self._stopping = False
        self._thread = threading.Thread(target=self._work, name="starnetd-ros2", daemon=True)

    def start(self, on_people) -> None:
        """on_people(scene, size, read): a people sample, as Zenoh's thread hands it over."""
        self._thread.start()
        self.node.subscribe_people(on_people)

    def offer(self, scene: str, fields: dict, frame: str | None) -> None:
        """A worker's tick (the message fields, the engine's sample layout): latest wins."""
        with self._cond:
            if scene in self._waiting:
                self.counters["skipped"] += 1
            self._waiting[scene] = (fields, frame)
            self._cond.notify()

    def forget_scene(self, scene: str) -> None:
        with self._cond:
            self._waiting.pop(scene, None)
            self._forget.add(scene)
            self._cond.notify()

    def _work(self) -> None:
        while True:
            with self._cond:
                while not (self._waiting or self._forget or self._stopping):
                    self._cond.wait()
                if self._stopping:
                    return
                forget, self._forget = self._forget, set()
                work = list(self._waiting.items())
                self._waiting.clear()
            for scene in forget:
                self.node.forget_scene(scene)
            for n, (scene, (fields, frame)) in enumerate(work):
                if self._stopping:  # a stop waits for one publication at most (CLOSE_WAIT_S)
                    with self._cond:
                        self.counters["skipped"] += len(work) - n
                    return
                try:
                    weights = fields.get("weights")  # [N, K] or None
                    given = fields.get("summary")  # the engine's, where it has one
                    mean = summarize(fields["samples"], weights)[0] if given is None else given[0]
                    published = self.node.publish(
                        scene,
                        fields["ids"],
                        fields["positions"],
                        fields["samples"],
                        mean,
                        fields["stamp_s"],
                        fields["dt_s"],
                        weights=None if weights is None else weights.T,  # [K, N]
                        frame_id=frame,
                    )
                    if published.refused is not None:
                        self._log(
                            "ros2_refused",
                            log.error,
                            "ROS 2: scene %r: a topic refused its tick (%s sent): %s",
                            scene,
                            ", ".join(published.sent) or "nothing",
                            published.refused,
                        )
                        outcome = "errors"
                    else:
                        outcome = "published" if published.sent else "not_wanted"
                except Exception:  # a bug here must not end the ROS 2 side: counted, logged
                    self._log(
                        "ros2_publish", log.exception, "ROS 2 publication of scene %r failed", scene
                    )
                    outcome = "errors"
                with self._cond:
                    self.counters[outcome] += 1

    def status(self) -> dict:
        with self._cond:
            counts = dict(self.counters)
        return {
            "node": self.node.node_fqn,
            "distro": self.cfg.distro,
            "domain_id": self.cfg.domain_id,
            "people_scenes": list(self.cfg.people_scenes),
            # ticks: put on a topic at least; not encoded, as nobody subscribed to either;
            # replaced by a newer one before their turn; refused by an encoder or failed
            "published": counts.get("published", 0),
            "not_wanted": counts.get("not_wanted", 0),
            "skipped": counts.get("skipped", 0),
            "errors": counts.get("errors", 0),
            # scenes whose ROS name another scene had: theirs got a suffix (Ros2Node._ros_name)
            "name_clashes": self.node.name_clashes,
        }

    def close(self) -> None:
        """The thread, then the node's publishers, subscriptions and tokens."""
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join(CLOSE_WAIT_S)
        self.node.close()
