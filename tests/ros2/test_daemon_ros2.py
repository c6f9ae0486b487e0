"""The daemon with [ros2] enabled, against zenoh-ros2-sdk over real Zenoh sessions on loopback:
tracked people in on a ROS 2 topic, predictions out on the MarkerArray and planner topics,
malformed CDR counted and never fatal."""

from __future__ import annotations

import numpy as np
import pytest
from ros2_helpers import Inbox, open_peer, write_msg_dir  # tests/ros2 is on sys.path
from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber
from zenoh_ros2_sdk import message_registry as sdk_registry
from zenoh_ros2_sdk.session import ZenohSession

from starnetd.config import DaemonConfig, FleetConfig, Ros2Config, ZenohConfig
from starnetd.dashboard.metrics import fields_missing
from starnetd.model.checkpoint import load_model
from starnetd.ros2 import cdr, naming
from starnetd.serve.daemon import Daemon
from starnetd.serve.transport import DaemonTransport
from starnetd.tools.loopback import free_port
from starnetd.wire.messages import summarize

pytestmark = pytest.mark.slow
MODEL = "models/starnet-zara1.pt"
T0 = 1_700_000_000.0  # the people's stamps: ROS time, seconds since the epoch
PEOPLE = {"person_1": ((0.0, 0.0), (1.2, 0.0)), "person_2": ((0.0, 3.0), (0.0, -1.0))}


def where(name: str, t: float) -> tuple[float, float]:
    (x, y), (vx, vy) = PEOPLE[name]
    return x + vx * t, y + vy * t


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """A daemon (ROS 2 side on, people from scene "lab") and zenoh-ros2-sdk connected to it."""
    port = free_port()
    model, meta = load_model(MODEL)
    cfg = DaemonConfig(
        model_path=MODEL,
        instance="ros2-test",
        lossless=True,
        zenoh=ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)),
        ros2=Ros2Config(enabled=True, people_scenes=("lab",), frame_id="odom"),
    )
    assert ZenohSession._instance is None, "another test left zenoh-ros2-sdk's session open"
    daemon = Daemon(cfg, model, meta, DaemonTransport(cfg.zenoh, cfg.keys, cfg.instance))
    messages = write_msg_dir(tmp_path_factory.mktemp("msg"), "jazzy")
    saved = sdk_registry._registry
    sdk = None
    try:  # whatever fails below, the daemon and the SDK's session do not outlive the module
        daemon.start()
        sdk_registry._registry = sdk_registry.MessageRegistry(str(messages))
        sdk = ZenohSession.get_instance("127.0.0.1", port)
        yield daemon, sdk, port
    finally:
        if sdk is not None:
            sdk.close()
        sdk_registry._registry = saved
        daemon.stop(2.0)


class Tracker:
    """Publishes the people as tf2_msgs/TFMessage, one frame per 0.4 s of ROS time."""

    def __init__(self, sdk: ZenohSession):
        self.pub = ROS2Publisher(
            "/starnet/lab/people", cdr.PEOPLE_TYPE, router_port=sdk.router_port, node_name="tracker"
        )
        cls = sdk_registry.get_message_class
        self.msg = {name: cls(f"{pkg}/msg/{name}") for pkg, name in (
            ("geometry_msgs", "TransformStamped"), ("std_msgs", "Header"),
            ("builtin_interfaces", "Time"), ("geometry_msgs", "Transform"),
            ("geometry_msgs", "Vector3"), ("geometry_msgs", "Quaternion"),
        )}  # fmt: skip
        self.k = 0

    def __call__(self) -> None:
        m, t = self.msg, self.k * 0.4
        stamp = T0 + t
        header = m["Header"](
            stamp=m["Time"](sec=int(stamp), nanosec=round((stamp % 1) * 1e9)), frame_id="odom"
        )
        people = []
        for name in PEOPLE:
            x, y = where(name, t)
            people.append(
                m["TransformStamped"](
                    header=header,
                    child_frame_id=name,
                    transform=m["Transform"](
                        translation=m["Vector3"](x=x, y=y, z=0.0),
                        rotation=m["Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                    ),
                )
            )
        self.pub.publish(transforms=people)
        self.k += 1


def settled(daemon) -> bool:
    status = daemon.status()
    done = status["frames_accepted"] + status["frames_rejected"]
    return status["inbox"]["depth"] == 0 and done == status["frames_received"]


def test_people_in_on_ros2_predictions_out_on_markers_and_planner_topics(stack):
    daemon, sdk, _ = stack
    rejected_before = daemon.status()["frames_rejected"]  # whatever ran before on the stack
    tracker = Tracker(sdk)
    markers, paths = Inbox(), Inbox()
    subs = [
        ROS2Subscriber("/starnet/lab/markers", cdr.MARKERS_TYPE, markers,
                       router_port=sdk.router_port, node_name="rviz"),
        ROS2Subscriber("/starnet/lab/predicted_paths", cdr.PLANNER_TYPE, paths,
                       router_port=sdk.router_port, node_name="planner"),
    ]  # fmt: skip

    def stamp_of(message) -> float:
        return message.header.stamp.sec + message.header.stamp.nanosec * 1e-9

    try:
        assert paths.wait_for(lambda m: len(m) >= 3, 60, poke=tracker), "no planner message"
        assert markers.wait_for(len, 30, poke=tracker), "no MarkerArray"
        # the feed stopped and the daemon idle, its last tick (never skipped: the ROS 2 side
        # drops only ticks that a newer one replaced) reaches the planner topic too
        assert Inbox().wait_for(lambda _: settled(daemon), 30), daemon.status()
        latest = daemon.latest["lab"]
        assert paths.wait_for(
            lambda m: any(abs(stamp_of(x) - latest.pred.stamp_s) < 1e-6 for x in m), 30
        ), "the last tick never reached the planner topic"
    finally:
        for sub in subs:
            sub.close()
        tracker.pub.close()
    planner = next(x for x in paths.items if abs(stamp_of(x) - latest.pred.stamp_s) < 1e-6)
    assert sorted(planner.joint_names) == sorted(PEOPLE)
    assert planner.header.frame_id == "odom"  # the detections' frame, passed through
    t = stamp_of(planner) - T0
    now = planner.points[0].transforms
    for name, transform in zip(planner.joint_names, now, strict=True):
        # the current position is the tracker's at the tick (linear motion: exact resampling)
        x, y = where(name, t)
        assert (transform.translation.x, transform.translation.y) == pytest.approx((x, y), abs=1e-4)
    # the predicted mean is the daemon's (weighted by the hypotheses' weights, where the model
    # has them), for the tick the message carries
    samples = np.asarray(latest.fields["samples"], dtype=np.float64)  # [K, T, N, 2]
    mean = summarize(samples, latest.fields["weights"])[0].transpose(1, 0, 2)  # [T, N, 2]
    ids = [str(i) for i in latest.fields["ids"]]
    for name, transform in zip(planner.joint_names, planner.points[-1].transforms, strict=True):
        i = ids.index(name)
        assert (transform.translation.x, transform.translation.y) == pytest.approx(
            tuple(mean[-1, i]), abs=1e-4
        )
    # person_1 walks +x at 1.2 m/s: its predicted mean path goes the same way
    i = planner.joint_names.index("person_1")
    assert planner.points[-1].transforms[i].translation.x > now[i].translation.x + 2.0
    namespaces = {m.ns for m in markers.items[-1].markers}
    assert namespaces == {"people", "labels", "mean", "samples"}
    labels = {m.text for m in markers.items[-1].markers if m.ns == "labels"}
    assert labels == set(PEOPLE)
    status = daemon.status()
    assert status["ros2"]["published"] >= 3 and status["ros2"]["errors"] == 0
    assert fields_missing(status, "ros2") == []  # what the dashboard's metrics read
    assert status["frames_rejected"] == rejected_before


def test_malformed_cdr_on_the_people_topic_is_counted_and_not_fatal(stack):
    daemon, _, port = stack
    key = naming.topic_key(
        0, "/starnet/lab/people", naming.dds_type_name(cdr.PEOPLE_TYPE),
        naming.type_hash(cdr.PEOPLE_TYPE, "jazzy"),
    )  # fmt: skip
    bad = [b"", b"\x00\x01\x00\x00\xff\xff", b"not CDR at all", b"\x00\x01\x00\x00\x01\x00\x00\x00"]
    before = daemon.status()["frames_rejected"]
    sender = open_peer(connect=f"tcp/127.0.0.1:{port}")
    try:
        done = Inbox()

        def rejected(_items) -> bool:
            return daemon.status()["frames_rejected"] >= before + len(bad)

        # each poke sends all four; the count only has to reach four (some pokes may be lost
        # before the daemon's subscription is known to this session)
        assert done.wait_for(
            rejected, 30, poke=lambda: [sender.put(key, b, attachment=bytes(33)) for b in bad]
        )
    finally:
        sender.close()
    status = daemon.status()
    assert daemon.health() is None and status["internal_errors"] == 0
    reasons = status["rejected_by_reason"]
    assert sum(reasons.values()) == status["frames_rejected"] >= before + len(bad)
    assert set(reasons) <= {"unknown_schema", "bad_length", "wrong_type", "missing_field"}


def test_each_fleet_member_is_a_ros_node_of_its_own():
    """Members under one node name: `ros2 node list` warns, `ros2 node info` merges them."""
    model, meta = load_model(MODEL)
    cfg = DaemonConfig(
        model_path=MODEL,
        instance="m-1",
        zenoh=ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",)),
        ros2=Ros2Config(enabled=True),
        fleet=FleetConfig(name="ros"),
    )
    daemon = Daemon(cfg, model, meta, DaemonTransport(cfg.zenoh, cfg.keys, cfg.instance))
    try:
        daemon.start()
        name = naming.member_node_name("starnetd", "m-1")
        assert daemon.status()["ros2"]["node"] == f"/{name}"
        assert daemon.ros2 is not None and daemon.ros2.node.node_token_key.endswith(f"/{name}")
    finally:
        daemon.stop(2.0)
