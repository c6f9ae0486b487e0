"""rmw_zenoh's conventions as pure functions: data keys, liveliness tokens, QoS strings, GIDs,
attachments, type names and type hashes. No session, no I/O.

Sources (ros2/rmw_zenoh): ``docs/design.md`` ("Topic and Service name mapping to Zenoh key
expressions", "Graph Cache", "Publishers") and ``rmw_zenoh_cpp/src/detail/``:
``liveliness_utils.cpp`` (token grammar, ``mangle_name``, ``qos_to_keyexpr``, the GID as XXH3-128
of the token), ``qos.cpp`` (the defaults that ``qos_to_keyexpr`` leaves out), and
``attachment_helpers.cpp`` (the attachment). tests/ros2/test_naming.py checks these functions
against the literal examples of design.md.
"""

from __future__ import annotations

import hashlib
import struct

import xxhash
from rosbags.typesys import Stores, get_typestore

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
# What Humble's rmw_zenoh writes where later distros write the RIHS01 hash (Humble's rosidl
# generates no type hashes).
TYPE_HASH_NOT_SUPPORTED = "TypeHashNotSupported"
GID_BYTES = 16  # RMW_GID_STORAGE_SIZE
ATTACHMENT_BYTES = 8 + 8 + 1 + GID_BYTES

_STORES = {"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY}
_typestores: dict = {}

# rmw_zenoh's defaults (qos.cpp): qos_to_keyexpr leaves a field empty when it equals these.
_RELIABLE, _BEST_EFFORT = 1, 2  # rmw_qos_reliability_policy_e
_TRANSIENT_LOCAL, _VOLATILE = 1, 2  # rmw_qos_durability_policy_e
_KEEP_LAST = 1  # rmw_qos_history_policy_e
_DEFAULT_DEPTH = 42


def typestore(distro: str):
    """rosbags' message definitions of ``distro`` ("humble" | "jazzy"), built once."""
    if distro not in _STORES:
        raise ValueError(f"distro {distro!r}: expected one of {', '.join(_STORES)}")
    store = _typestores.get(distro)
    if store is None:
        store = _typestores[distro] = get_typestore(_STORES[distro])
    return store


def dds_type_name(ros_type: str) -> str:
    """``std_msgs/msg/String`` -> ``std_msgs::msg::dds_::String_`` (the name CDR typesupport
    gives it, used in keys and tokens)."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def type_hash(ros_type: str, distro: str) -> str:
    """The type hash field of keys and tokens: RIHS01_<sha256 hex> (REP 2016) from jazzy on,
    ``TypeHashNotSupported`` on humble."""
    if distro == "humble":
        return TYPE_HASH_NOT_SUPPORTED
    return typestore(distro).hash_rihs01(ros_type)


def mangle(name: str) -> str:
    """A name inside one key chunk: every '/' becomes '%' (so "/" -> "%", "/a/b" -> "%a%b")."""
    return name.replace("/", "%")


def fully_qualified(name: str, namespace: str = "/") -> str:
    """A relative ROS name resolved against a namespace; an absolute one is kept."""
    if name.startswith("/"):
        return name
    return namespace.rstrip("/") + "/" + name


def scene_ros_name(scene: str, overrides: dict[str, str] | None = None) -> str:
    """A scene as a relative ROS name: an override if one is given; the scene itself if it is
    one already; else each '/'-separated part with characters ROS names refuse turned into
    '_', runs of '_' collapsed, a leading digit prefixed with 's', and a suffix of the scene's
    own (``with_clash_suffix``: ``site-a/cam3`` -> ``site_a/cam3_<8 hex>``, ``7`` ->
    ``s7_<8 hex>``). The suffix keeps a name the same whichever scenes come and in what order:
    without it, site-a/cam3 and site_a/cam3 would share a name that the first to arrive got,
    and a planner subscribed to it could get another camera's people after a restart."""
    if overrides and scene in overrides:
        return overrides[scene]
    tokens = []
    for part in scene.split("/"):
        token = "".join(c if c.isascii() and (c.isalnum() or c == "_") else "_" for c in part)
        while "__" in token:
            token = token.replace("__", "_")
        if not token or token == "_":
            continue
        if token[0].isdigit():
            token = "s" + token
        tokens.append(token)
    name = "/".join(tokens) or "scene"
    return name if name == scene else with_clash_suffix(name, scene)


def member_node_name(node_name: str, instance: str) -> str:
    """A fleet member's node name, ``<node_name>_<instance>`` (the instance made a ROS token
    by scene_ros_name's rules: ``m1`` -> ``starnetd_m1``, ``host-1`` -> ``starnetd_host_1_<8
    hex>``): under one name, `ros2 node list` warns of nodes that share it and `ros2 node
    info` shows the members' topics as one node's."""
    return f"{node_name}_{scene_ros_name(instance)}"


def with_clash_suffix(name: str, scene: str) -> str:
    """A scene's ROS name when it had to be changed, or another scene's came out the same:
    ``_`` and 8 hex digits of the scene's own name after it (a ROS token: letters, digits,
    '_'; a '_' it ends with is dropped first, since ROS names refuse '__')."""
    return name.rstrip("_") + "_" + hashlib.blake2b(scene.encode(), digest_size=4).hexdigest()


def topic_key(domain_id: int, topic: str, dds_type: str, hash_field: str) -> str:
    """The data key: ``<domain_id>/<topic without leading/trailing '/'>/<dds type>/<hash>``."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type}/{hash_field}"


def qos_string(*, depth: int = 10, reliable: bool = True, transient_local: bool = False) -> str:
    """rmw_zenoh's compact QoS field: ``reliability:durability:history,depth:deadline_s,ns:
    lifespan_s,ns:liveliness,lease_s,ns``, each left empty where it equals rmw_zenoh's default
    (reliable, volatile, keep_last, depth 42, infinite durations, automatic liveliness). Our
    publishers and subscriptions are keep_last with infinite deadline, lifespan and lease."""
    reliability = "" if reliable else str(_BEST_EFFORT)
    durability = str(_TRANSIENT_LOCAL) if transient_local else ""
    depth_field = "" if depth == _DEFAULT_DEPTH else str(depth)
    return f"{reliability}:{durability}:,{depth_field}:,:,:,,"


def node_token(
    domain_id: int, zid: str, node_id: int, *, enclave: str, namespace: str, node_name: str
) -> str:
    """A node's liveliness token: ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<ns>/<node>``
    (a node's entity id is its node id)."""
    return "/".join(
        [
            ADMIN_SPACE,
            str(domain_id),
            zid,
            str(node_id),
            str(node_id),
            NODE,
            mangle(enclave),
            mangle(namespace),
            mangle(node_name),
        ]
    )


def entity_token(
    kind: str,
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    *,
    enclave: str,
    namespace: str,
    node_name: str,
    topic: str,
    dds_type: str,
    hash_field: str,
    qos: str,
) -> str:
    """A publisher's (MP) or subscription's (MS) token: the node's fields, then the mangled fully
    qualified topic, the DDS type, the type hash and the QoS string."""
    if kind not in (PUBLISHER, SUBSCRIPTION):
        raise ValueError(f"kind {kind!r}: expected {PUBLISHER!r} or {SUBSCRIPTION!r}")
    return "/".join(
        [
            ADMIN_SPACE,
            str(domain_id),
            zid,
            str(node_id),
            str(entity_id),
            kind,
            mangle(enclave),
            mangle(namespace),
            mangle(node_name),
            mangle(topic),
            mangle(dds_type),
            mangle(hash_field),
            qos,
        ]
    )


def gid(token: str) -> bytes:
    """An entity's 16-byte GID: the XXH3-128 of its liveliness token, low 64 bits then high 64
    bits, each little-endian (liveliness_utils.cpp copies the two halves in that order)."""
    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(GID_BYTES, "little")


def attachment(sequence_number: int, source_timestamp_ns: int, source_gid: bytes) -> bytes:
    """The attachment every sample carries (subscribers drop samples without one): int64
    sequence number, int64 source timestamp (ns since the Unix epoch), the GID's length as one
    byte (16) and the GID, little-endian; 33 bytes. rmw_zenoh PR #601: Rolling 0.6.0, Jazzy
    0.2.4 and Humble 0.1.2 on."""
    if len(source_gid) != GID_BYTES:
        raise ValueError(f"source_gid: {len(source_gid)} bytes, expected {GID_BYTES}")
    return struct.pack("<qqB", sequence_number, source_timestamp_ns, GID_BYTES) + source_gid


def legacy_attachment(sequence_number: int, source_timestamp_ns: int, source_gid: bytes) -> bytes:
    """The attachment of Jazzy <= 0.2.3 and Humble <= 0.1.1: zenoh-ext serialisation of the
    labels and values in turn (a string or a byte sequence is a LEB128 length and the bytes),
    the GID's bytes in reverse order as those releases wrote them."""
    if len(source_gid) != GID_BYTES:
        raise ValueError(f"source_gid: {len(source_gid)} bytes, expected {GID_BYTES}")

    def text(s: str) -> bytes:
        return bytes([len(s)]) + s.encode()  # labels are < 128 bytes: one LEB128 byte

    return (
        text("sequence_number")
        + struct.pack("<q", sequence_number)
        + text("source_timestamp")
        + struct.pack("<q", source_timestamp_ns)
        + text("source_gid")
        + bytes([GID_BYTES])
        + source_gid[::-1]
    )


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """33 attachment bytes -> (sequence number, source timestamp ns, GID); ValueError if the
    bytes are not one."""
    if len(data) != ATTACHMENT_BYTES or data[16] != GID_BYTES:
        raise ValueError(f"not an rmw_zenoh attachment: {len(data)} bytes")
    sequence_number, stamp_ns = struct.unpack_from("<qq", data)
    return sequence_number, stamp_ns, bytes(data[17:])
