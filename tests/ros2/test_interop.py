"""Ros2Node against zenoh-ros2-sdk over real Zenoh sessions on loopback.

zenoh-ros2-sdk computes type hashes, builds keys and tokens and (de)serialises CDR in its own
code, from .msg files written by conftest.write_msg_dir: a subscription of its on our topic
only matches if our key (type hash included) is the one it derives itself.
"""

from __future__ import annotations

import numpy as np
import pytest
import zenoh
from ros2_helpers import Inbox, open_peer  # tests/ros2 is on sys.path (prepend mode)
from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber, get_topic_names_and_types
from zenoh_ros2_sdk import message_registry as sdk_registry

from starnetd.config import Ros2Config
from starnetd.ros2 import Ros2Node, cdr, decode_people, naming
from starnetd.wire.messages import REJECT_REASONS, MessageError

RNG = np.random.default_rng(3)
IDS = [3, "alice", 8]
N, K, T = 3, 5, 6
POSITIONS = RNG.normal(size=(N, 2)) * 3
SAMPLES = POSITIONS[None, None] + RNG.normal(size=(K, T, N, 2)).cumsum(axis=1) * 0.3
MEAN = SAMPLES.mean(axis=0).transpose(1, 0, 2)  # [N, T, 2]
DT_S, STAMP_S = 0.4, 1_700_000_123.5


@pytest.fixture
def node(bus, request):
    session, _ = bus
    cfg = Ros2Config(enabled=True, people_scenes=("lab",), **getattr(request, "param", {}))
    n = Ros2Node(session, cfg)
    try:
        yield n
    finally:
        n.close()


def publish(node: Ros2Node, scene: str = "lab"):
    def poke():
        node.publish(scene, IDS, POSITIONS, SAMPLES, MEAN, STAMP_S, DT_S, frame_id="odom")

    return poke


def subscribe(sdk, topic: str, ros_type: str, inbox: Inbox, **kw) -> ROS2Subscriber:
    port = sdk.router_port
    return ROS2Subscriber(topic, ros_type, inbox, router_port=port, node_name="viewer", **kw)


@pytest.mark.parametrize(
    ("node", "hash_kw"),
    [({"distro": "jazzy"}, {}), ({"distro": "humble"}, {"type_hash": "TypeHashNotSupported"})],
    indirect=["node"],
    ids=["jazzy", "humble"],
)
def test_sdk_subscriber_decodes_our_markers_and_planner_topic(sdk, node, hash_kw):
    # jazzy: the SDK derives the RIHS01 hashes from the .msg files itself; humble: it is given
    # Humble's placeholder, as a Humble subscriber would use.
    markers, paths = Inbox(), Inbox()
    subs = [
        subscribe(sdk, "/starnet/lab/markers", cdr.MARKERS_TYPE, markers, **hash_kw),
        subscribe(sdk, "/starnet/lab/predicted_paths", cdr.PLANNER_TYPE, paths, **hash_kw),
    ]
    try:
        assert markers.wait_for(len, poke=publish(node)), "no MarkerArray reached the SDK"
        assert paths.wait_for(len, poke=publish(node)), "no planner message reached the SDK"
    finally:
        for sub in subs:
            sub.close()

    array = markers.items[0]
    by_key = {(m.ns, m.id): m for m in array.markers}
    for i, track_id in enumerate(IDS):  # slots in the order the tracks first came
        body = by_key[("people", i)]
        assert (body.pose.position.x, body.pose.position.y) == pytest.approx(tuple(POSITIONS[i]))
        assert body.header.frame_id == "odom" and body.header.stamp.nanosec == 500_000_000
        assert by_key[("labels", i)].text == str(track_id)
        mean = by_key[("mean", i)]
        np.testing.assert_allclose(
            [(p.x, p.y) for p in mean.points], np.vstack([POSITIONS[i], MEAN[i]])
        )
    planner = paths.items[0]
    assert planner.joint_names == [str(t) for t in IDS]
    assert len(planner.points) == T + 1
    last = planner.points[-1]
    assert last.time_from_start.sec + last.time_from_start.nanosec * 1e-9 == pytest.approx(T * DT_S)
    np.testing.assert_allclose(
        [(t.translation.x, t.translation.y) for t in last.transforms], MEAN[:, -1]
    )


@pytest.mark.parametrize(
    "hash_kw", [{}, {"type_hash": "TypeHashNotSupported"}], ids=["jazzy", "humble"]
)
def test_people_from_an_sdk_publisher_arrive_as_detections(sdk, node, hash_kw):
    # Either publisher reaches a jazzy-configured node: the subscription takes any type hash.
    frames = Inbox()
    node.subscribe_people(frames)
    pub = ROS2Publisher(
        "/starnet/lab/people",
        cdr.PEOPLE_TYPE,
        router_port=sdk.router_port,
        node_name="tracker",
        **hash_kw,
    )
    TransformStamped = sdk_registry.get_message_class("geometry_msgs/msg/TransformStamped")
    Header = sdk_registry.get_message_class("std_msgs/msg/Header")
    Time = sdk_registry.get_message_class("builtin_interfaces/msg/Time")
    Transform = sdk_registry.get_message_class("geometry_msgs/msg/Transform")
    Vector3 = sdk_registry.get_message_class("geometry_msgs/msg/Vector3")
    Quaternion = sdk_registry.get_message_class("geometry_msgs/msg/Quaternion")
    header = Header(stamp=Time(sec=1_700_000_000, nanosec=250_000_000), frame_id="map")
    people = [
        TransformStamped(
            header=header,
            child_frame_id=name,
            transform=Transform(
                translation=Vector3(x=x, y=y, z=0.0), rotation=Quaternion(x=0, y=0, z=0, w=1.0)
            ),
        )
        for name, x, y in (("person_1", 1.0, 2.0), ("person_2", -0.5, 4.25))
    ]
    try:
        assert frames.wait_for(len, poke=lambda: pub.publish(transforms=people))
    finally:
        pub.close()
    scene, size, read = frames.items[0]
    payload = read()
    assert (scene, size) == ("lab", len(payload))
    detections = decode_people(payload)
    assert detections.ids == ["person_1", "person_2"]
    np.testing.assert_array_equal(detections.xy, [[1.0, 2.0], [-0.5, 4.25]])
    assert (detections.stamp_s, detections.frame) == (1_700_000_000.25, "map")


def test_malformed_cdr_on_the_input_topic_raises_message_error(bus, node):
    frames = Inbox()
    node.subscribe_people(frames)
    (endpoint,) = node._subscriptions.values()
    key = endpoint.key.replace("/*", "/" + naming.type_hash(cdr.PEOPLE_TYPE, "jazzy"))
    bad = [b"", b"\x00\x01\x00\x00\xff\xff", b"not CDR at all", b"\x00\x01\x00\x00\x01\x00\x00\x00"]
    with open_sender(bus) as sender:
        assert frames.wait_for(  # each of them, not any four (a poke repeats them all)
            lambda items: {read() for _, _, read in items} >= set(bad),
            poke=lambda: [sender.put(key, b, attachment=bytes(33)) for b in bad],
        )
    for _, _, read in frames.items:
        with pytest.raises(MessageError) as info:
            decode_people(read())
        assert info.value.reason in REJECT_REASONS


def open_sender(bus) -> zenoh.Session:
    return open_peer(connect=f"tcp/127.0.0.1:{bus[1]}")


def test_ros2_graph_sees_our_node_and_topics(sdk, node):
    # What `ros2 topic list -t` would print, through the SDK's own token parser.
    node.subscribe_people(lambda *a: None)
    node.endpoints("lab")
    want = {
        ("/starnet/lab/markers", cdr.MARKERS_TYPE),
        ("/starnet/lab/predicted_paths", cdr.PLANNER_TYPE),
        ("/starnet/lab/people", cdr.PEOPLE_TYPE),
    }
    seen: set = set()

    def listed(_items):
        for name, types in get_topic_names_and_types(router_port=sdk.router_port, timeout=0.5):
            seen.update((name, t) for t in types)
        return want <= seen

    assert Inbox().wait_for(listed), f"missing from the graph: {want - seen}"
    tokens = {str(r.ok.key_expr) for r in sdk.liveliness.get("@ros2_lv/0/**", timeout=2.0) if r.ok}
    assert node.node_token_key in tokens
    assert node.node_token_key.endswith(f"/{node.zid}/0/0/NN/%/%/starnetd")
    for endpoint in node.endpoints("lab"):
        assert endpoint.token_key in tokens
        assert f"/MP/%/%/starnetd/{naming.mangle(endpoint.topic)}/" in endpoint.token_key


def test_samples_carry_the_attachment_and_forget_scene_leaves_the_graph(bus, node):
    received = Inbox()
    markers, _ = node.endpoints("lab")
    with open_sender(bus) as robot:
        sub = robot.declare_subscriber(
            markers.key, lambda s: received(bytes(s.attachment.to_bytes()))
        )
        assert received.wait_for(lambda items: len(items) >= 2, poke=publish(node))
        sub.undeclare()
        sequence_numbers = []
        for data in received.items:
            sequence_number, stamp_ns, gid = naming.parse_attachment(data)
            assert gid == naming.gid(markers.token_key)
            assert stamp_ns > 1_600_000_000 * 10**9  # wall clock, ns since the epoch
            sequence_numbers.append(sequence_number)
        assert sequence_numbers == sorted(set(sequence_numbers))

        def gone(_items):
            live = {
                str(r.ok.key_expr)
                for r in robot.liveliness().get("@ros2_lv/**", timeout=1.0)
                if r.ok
            }
            return markers.token_key not in live and node.node_token_key in live

        node.forget_scene("lab")
        assert Inbox().wait_for(gone)


def test_scenes_whose_ros_names_come_out_alike_get_topics_of_their_own(bus):
    """site-a/cam3 and site_a/cam3 are both site_a/cam3 as ROS names: they published on one
    topic, their markers' namespaces interleaved; then the first to come kept the name, so
    after a restart the topic could carry the other camera. Now each scene's name is the
    same whichever comes first: the one that had to be changed has a suffix of its own."""
    session, _ = bus
    topics = []
    for order in (["site-a/cam3", "site_a/cam3"], ["site_a/cam3", "site-a/cam3"]):
        node = Ros2Node(session, Ros2Config(enabled=True))  # one at a time on the session
        try:
            topics.append({scene: node.endpoints(scene)[0].topic for scene in order})
            assert node.name_clashes == 0
        finally:
            node.close()
    assert topics[0] == topics[1]
    renamed = naming.with_clash_suffix("site_a/cam3", "site-a/cam3")
    assert topics[0] == {
        "site_a/cam3": "/starnet/site_a/cam3/markers",
        "site-a/cam3": f"/starnet/{renamed}/markers",
    }


def test_a_refused_marker_array_does_not_stop_the_planner_message(bus, node):
    """Weights of the wrong shape are refused by the markers' encoder (the planner does not
    read them): the planner message still goes, and the refusal is returned beside it. Nobody
    subscribes to the markers: they are encoded while the publisher is young, so it is kept
    young for as long as the test may take (a 2 s warmup failed it on a slow machine)."""
    received = Inbox()
    node.matching_warmup_s = 3600.0
    _, planner = node.endpoints("lab")
    with open_sender(bus) as robot:
        robot.declare_subscriber(planner.key, lambda s: received(bytes(s.payload.to_bytes())))

        def poke():
            published = node.publish(
                "lab", IDS, POSITIONS, SAMPLES, MEAN, STAMP_S, DT_S, weights=np.ones(2)
            )
            assert published.sent == ("planner",), published
            assert published.refused is not None and "weights" in str(published.refused)

        assert received.wait_for(lambda items: len(items) >= 1, poke=poke)


@pytest.mark.parametrize("node", [{"scene_topics": ("site-a/cam3=lab",)}], indirect=True)
def test_a_clash_suffix_makes_a_ros_name_and_an_override_keeps_its_name(node):
    """cam- and cam. are both cam_ as ROS names: each gets a suffix of its own, and neither
    is cam__<hash>, which ROS names refuse. A scene named lab, whichever comes first, does
    not take the name that scene_topics gives site-a/cam3."""
    from starnetd.config import _ros_name_error

    topics = {node.endpoints(scene)[0].topic for scene in ("cam-", "cam.")}
    assert len(topics) == 2 and node.name_clashes == 0
    for topic in topics:
        assert "__" not in topic
        assert _ros_name_error(topic, absolute_ok=True, relative_ok=False) is None
    plain = node.endpoints("lab")[0].topic
    assert plain != "/starnet/lab/markers"  # reserved for the override
    assert node.endpoints("site-a/cam3")[0].topic == "/starnet/lab/markers"
    assert node.name_clashes == 1
