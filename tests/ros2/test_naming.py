"""Keys, tokens, QoS strings, GIDs and attachments against rmw_zenoh's own documents.

The literals quoted below come from ros2/rmw_zenoh ``docs/design.md`` (sections "Topic and
Service name mapping to Zenoh key expressions" and "Graph Cache", examples made with the
demo_nodes_cpp package), unless a test says otherwise.
"""

from __future__ import annotations

import re
import struct

import pytest
import xxhash
from zenoh_ros2_sdk.entity import EndpointEntity, EntityKind, NodeEntity
from zenoh_ros2_sdk.keyexpr import endpoint_liveliness_keyexpr, node_liveliness_keyexpr
from zenoh_ros2_sdk.qos import DEFAULT_QOS_PROFILE

from starnetd.config import ConfigError, Ros2Config
from starnetd.ros2 import naming

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ADD_TWO_INTS_HASH = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"
STRING = "std_msgs::msg::dds_::String_"


def test_data_keys_match_design_md():
    # design.md: "chatter topic (with ROS_DOMAIN_ID=0 by default)", "chatter topic, using
    # /robot1 as a namespace" and "add_two_ints service with DOMAIN_ID=2".
    chatter = naming.fully_qualified("chatter", "/")
    assert naming.topic_key(
        0, chatter, naming.dds_type_name("std_msgs/msg/String"), STRING_HASH
    ) == (
        "0/chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    )
    robot1 = naming.fully_qualified("chatter", "/robot1")
    assert naming.topic_key(0, robot1, STRING, STRING_HASH) == (
        "0/robot1/chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    )
    service = naming.dds_type_name("example_interfaces/srv/AddTwoInts")
    assert naming.topic_key(2, "/add_two_ints", service, ADD_TWO_INTS_HASH) == (
        "2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/"
        "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"
    )


def test_type_hash_per_distro():
    # The String hash in design.md's keys is what rosbags computes from Jazzy's definition;
    # Humble's rmw_zenoh writes a placeholder instead.
    assert naming.type_hash("std_msgs/msg/String", "jazzy") == STRING_HASH
    assert naming.type_hash("std_msgs/msg/String", "humble") == "TypeHashNotSupported"
    # Ours, as published (also found, captured from Jazzy installs, in public code):
    assert naming.type_hash("visualization_msgs/msg/MarkerArray", "jazzy") == (
        "RIHS01_86cb8800b6fb05b5eff1abd7a56f62a5641d3ae9a1c29e78e67e704f1d067dcf"
    )
    assert naming.type_hash("trajectory_msgs/msg/MultiDOFJointTrajectory", "jazzy") == (
        "RIHS01_3a18fd095292a65cfde8833c72985a30af981f3ec44494655c6267262b443a4a"
    )
    assert naming.type_hash("tf2_msgs/msg/TFMessage", "jazzy") == (
        "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
    )


def test_tokens_match_design_md():
    listener = dict(enclave="/", namespace="/", node_name="listener")
    zid = "aac3178e146ba6f1fc6e6a4085e77f21"
    # design.md: "listener node (with ROS_DOMAIN_ID=0 by default)" (its domain field says 2)
    assert naming.node_token(2, zid, 0, **listener) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    )
    # design.md: "listener node's subscription on chatter topic"
    assert naming.entity_token(
        naming.SUBSCRIPTION,
        2,
        zid,
        0,
        10,
        **listener,
        topic="/chatter",
        dds_type=STRING,
        hash_field=STRING_HASH,
        qos=naming.qos_string(depth=10),
    ) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
        "std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,10:,:,:,,"
    )
    # design.md: "talker node's publisher on chatter topic"
    assert naming.entity_token(
        naming.PUBLISHER,
        2,
        "8b20917502ee955ac4476e0266340d5c",
        0,
        10,
        enclave="/",
        namespace="/",
        node_name="talker",
        topic="/chatter",
        dds_type=STRING,
        hash_field=STRING_HASH,
        qos=naming.qos_string(depth=7),
    ) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        "std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"
    )
    with pytest.raises(ValueError):
        naming.entity_token(
            "SS",
            0,
            zid,
            0,
            1,
            **listener,
            topic="/a",
            dds_type="t",
            hash_field="h",
            qos="::,:,:,:,,",
        )


def test_qos_string_leaves_rmw_zenoh_defaults_empty():
    # qos.cpp: reliable, volatile, keep_last, depth 42, infinite durations are the defaults.
    assert naming.qos_string(depth=42) == "::,:,:,:,,"
    assert naming.qos_string(depth=10, reliable=False) == "2::,10:,:,:,,"
    assert naming.qos_string(depth=1, transient_local=True) == ":1:,1:,:,:,,"


def test_namespaced_tokens_and_an_independent_implementation_agree():
    # zenoh-ros2-sdk builds the same strings in its own code (keyexpr.py).
    node = NodeEntity(
        domain_id=3, session_id="ab12", node_id=0, node_name="starnetd", namespace="/robot1"
    )
    ours = naming.node_token(3, "ab12", 0, enclave="/", namespace="/robot1", node_name="starnetd")
    assert ours == node_liveliness_keyexpr(node) == "@ros2_lv/3/ab12/0/0/NN/%/%robot1/starnetd"
    dds = naming.dds_type_name("visualization_msgs/msg/MarkerArray")
    endpoint = EndpointEntity(
        node=node,
        entity_id=4,
        kind=EntityKind.PUBLISHER,
        name="/robot1/starnet/lab/markers",
        dds_type_name=dds,
        type_hash="TypeHashNotSupported",
        qos=DEFAULT_QOS_PROFILE.encode(),
    )
    assert naming.entity_token(
        naming.PUBLISHER,
        3,
        "ab12",
        0,
        4,
        enclave="/",
        namespace="/robot1",
        node_name="starnetd",
        topic="/robot1/starnet/lab/markers",
        dds_type=dds,
        hash_field="TypeHashNotSupported",
        qos=naming.qos_string(depth=10),
    ) == endpoint_liveliness_keyexpr(endpoint)


def test_gid_is_xxh3_128_of_the_token_low_half_first():
    token = "@ros2_lv/0/ab12/0/0/NN/%/%/starnetd"
    canonical = xxhash.xxh3_128_digest(token.encode())  # big-endian: high 64 bits, then low
    high, low = canonical[:8], canonical[8:]
    assert naming.gid(token) == low[::-1] + high[::-1]
    assert len(naming.gid(token)) == 16 and naming.gid(token) != naming.gid(token + "x")


def test_attachment_layouts():
    gid = bytes(range(16))
    data = naming.attachment(7, 1_700_000_000_123_456_789, gid)
    # design.md "Publishers": int64 sequence number, int64 timestamp, 1 byte GID length (16),
    # then the 16 GID bytes, little-endian.
    assert len(data) == 33
    assert (
        data == struct.pack("<q", 7) + struct.pack("<q", 1_700_000_000_123_456_789) + b"\x10" + gid
    )
    assert naming.parse_attachment(data) == (7, 1_700_000_000_123_456_789, gid)
    with pytest.raises(ValueError):
        naming.parse_attachment(data[:-1])
    with pytest.raises(ValueError):
        naming.attachment(1, 2, gid[:8])
    legacy = naming.legacy_attachment(7, 9, gid)
    assert legacy.startswith(
        b"\x0fsequence_number" + struct.pack("<q", 7) + b"\x10source_timestamp"
    )
    assert legacy.endswith(b"\x0asource_gid\x10" + gid[::-1])


@pytest.mark.parametrize(
    ("scene", "ros_name"),
    [
        ("lab", "lab"),
        ("site_a/cam3", "site_a/cam3"),
        ("site-a/cam3", "site_a/cam3_*"),
        ("7", "s7_*"),
        ("a--b//c", "a_b/c_*"),
        ("-", "scene_*"),
    ],
)
def test_scene_ros_names(scene, ros_name):
    """A scene that is a ROS name keeps it; one that had to be changed gets a suffix of its
    own, the same every time (so on every run, whichever scenes come first)."""
    name = naming.scene_ros_name(scene)
    if ros_name.endswith("_*"):
        assert name == naming.with_clash_suffix(ros_name[:-2], scene)
        assert re.fullmatch(re.escape(ros_name[:-1]) + "[0-9a-f]{8}", name), name
    else:
        assert name == ros_name
    assert Ros2Config(scene_topics=(f"{scene}=x",)).scene_names == {scene: "x"}
    assert naming.scene_ros_name(scene, {scene: "override"}) == "override"


@pytest.mark.parametrize(
    ("instance", "node"),
    [("m1", "starnetd_m1"), ("host-1", "starnetd_host_1_*"), ("1", "starnetd_s1_*")],
)
def test_fleet_members_are_nodes_of_their_own_with_names_ros_takes(instance, node):
    name = naming.member_node_name("starnetd", instance)
    if node.endswith("_*"):
        assert re.fullmatch(re.escape(node[:-1]) + "[0-9a-f]{8}", name), name
    else:
        assert name == node
    assert Ros2Config(node_name=name).node_name == name  # a ROS token: the config takes it
    assert naming.member_node_name("starnetd", "host_1") != naming.member_node_name(
        "starnetd", "host-1"
    )


def test_fully_qualified_names():
    assert naming.fully_qualified("starnet/lab/markers", "/") == "/starnet/lab/markers"
    assert naming.fully_qualified("starnet/lab/markers", "/robot1") == "/robot1/starnet/lab/markers"
    assert naming.fully_qualified("/abs/markers", "/robot1") == "/abs/markers"
    assert naming.mangle("/robot1/x") == "%robot1%x"


@pytest.mark.parametrize(
    "bad",
    [
        dict(distro="iron"),
        dict(domain_id=233),
        dict(namespace="robot1"),
        dict(node_name="star-netd"),
        dict(markers_topic="starnet/markers"),
        dict(planner_topic="starnet/{scene}/{scene}"),
        dict(people_topic="2people/{scene}"),
        dict(scene_topics=("lab",)),
        dict(scene_topics=("lab=a//b",)),
        dict(marker_lifetime_s=0),
    ],
)
def test_config_refuses_what_ros_or_we_cannot_use(bad):
    with pytest.raises(ConfigError):
        Ros2Config(**bad)
