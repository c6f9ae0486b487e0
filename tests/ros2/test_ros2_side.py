"""The daemon's ROS 2 side hands each tick to its node with the weights in the node's layout."""

from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np
import pytest

from starnetd.config import Ros2Config
from starnetd.ros2.node import Published
from starnetd.serve.ros2_side import Ros2Side
from starnetd.wire.messages import MessageError, summarize


class RecordingNode:
    """Stands in for starnetd.ros2.Ros2Node: keeps what publish() was given, and says it did
    what ``outcome`` says."""

    node_fqn = "/recording"
    name_clashes = 0

    def __init__(self, outcome: Published | None = None):
        self.published: list[tuple] = []
        self.outcome = outcome or Published(("markers", "planner"), None)

    def publish(self, scene, ids, positions, samples, mean, stamp_s, dt_s, **kw):
        self.published.append((scene, samples, mean, kw))
        return self.outcome

    def forget_scene(self, scene):
        pass

    def close(self):
        pass


def side_with(node: RecordingNode) -> Ros2Side:
    """A Ros2Side whose node is ``node`` (its __init__ opens rmw_zenoh endpoints)."""
    side = Ros2Side.__new__(Ros2Side)
    side.cfg, side.node, side.counters = Ros2Config(), node, Counter()
    side._log = lambda key, emit, msg, *args: emit(msg, *args)
    side._waiting, side._forget, side._stopping = {}, set(), False
    side._cond = threading.Condition()
    side._thread = threading.Thread(target=side._work, daemon=True)
    side._thread.start()
    return side


def test_weighted_samples_reach_the_node_as_k_by_n_with_a_weighted_mean():
    rng = np.random.default_rng(0)
    K, T, N = 5, 12, 3
    samples = rng.normal(size=(K, T, N, 2)).astype(np.float32)
    weights = rng.dirichlet(np.ones(K), size=N)  # [N, K], as on the wire
    fields = dict(ids=[1, 2, 3], positions=np.zeros((N, 2)), samples=samples, weights=weights)
    fields.update(stamp_s=1.2, dt_s=0.4)
    node = RecordingNode()
    side = side_with(node)
    try:
        side.offer("s", fields, None)
        deadline = time.monotonic() + 30
        while not node.published:
            assert time.monotonic() < deadline, side.counters
            time.sleep(0.01)
    finally:
        side.close()
    scene, got_samples, mean, kw = node.published[0]
    assert scene == "s" and got_samples is samples
    np.testing.assert_array_equal(kw["weights"], weights.T)  # [K, N], the node's layout
    np.testing.assert_allclose(mean, summarize(samples, weights)[0], atol=1e-6)
    assert np.abs(mean - summarize(samples)[0]).max() > 1e-3  # the weights did weigh
    assert side.counters["published"] == 1


@pytest.mark.parametrize(
    "outcome, counted",
    [
        (Published(("markers", "planner"), None), "published"),
        (Published(("planner",), None), "published"),
        (Published((), None), "not_wanted"),  # nobody subscribed: counted apart, not published
        (Published(("planner",), MessageError("bad_length", "weights")), "errors"),
    ],
)
def test_a_tick_counts_as_published_only_if_a_topic_went(outcome, counted):
    N = 2
    fields = dict(ids=[1, 2], positions=np.zeros((N, 2)), samples=np.zeros((3, 4, N, 2)))
    fields.update(stamp_s=1.2, dt_s=0.4)
    side = side_with(RecordingNode(outcome))
    try:
        side.offer("s", fields, None)
        deadline = time.monotonic() + 30
        while not side.counters.total():
            assert time.monotonic() < deadline, side.counters
            time.sleep(0.01)
        status = side.status()
    finally:
        side.close()
    others = {"published", "not_wanted", "errors"} - {counted}
    assert status[counted] == 1 and all(status[k] == 0 for k in others), status


class BlockingNode(RecordingNode):
    """A node whose first publish waits until ``go`` is set, saying so by ``busy``."""

    def __init__(self):
        super().__init__()
        self.busy, self.go = threading.Event(), threading.Event()

    def publish(self, *args, **kw):
        self.busy.set()
        assert self.go.wait(60), "never let go"
        return super().publish(*args, **kw)


def test_a_close_waits_for_one_publication_and_counts_the_rest_skipped():
    """The thread looked at its stop only between batches: a close waited for every scene
    waiting to be published (CLOSE_WAIT_S, a stop's allowance, at most)."""
    N = 2
    fields = dict(ids=[1, 2], positions=np.zeros((N, 2)), samples=np.zeros((3, 4, N, 2)))
    fields.update(stamp_s=1.2, dt_s=0.4)
    node = BlockingNode()
    side = side_with(node)
    with side._cond:  # three scenes in one batch
        for scene in ("a", "b", "c"):
            side._waiting[scene] = (fields, None)
        side._cond.notify()
    assert node.busy.wait(60)
    closing = threading.Thread(target=side.close)
    closing.start()
    deadline = time.monotonic() + 60
    while not side._stopping:  # close() has asked
        assert time.monotonic() < deadline
        time.sleep(0.01)
    node.go.set()
    closing.join(60)
    assert not closing.is_alive() and not side._thread.is_alive()
    assert [p[0] for p in node.published] == ["a"]
    assert side.counters["published"] == 1 and side.counters["skipped"] == 2, side.counters
