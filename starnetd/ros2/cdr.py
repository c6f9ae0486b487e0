"""CDR payloads of the three ROS 2 topics, built and read with rosbags' message definitions.

Out, per scene and tick:

* ``visualization_msgs/msg/MarkerArray`` for RViz. Each track has its own namespace
  ``track/<id>`` (RViz lists them; tick one off to hide a person) holding marker 0, a CYLINDER
  at the current position (0.5 m wide, 1.7 m tall, standing on z = 0); marker 1, the id as
  TEXT_VIEW_FACING above it; marker 2, the mean path as a LINE_STRIP 8 cm wide from the current
  position on; and markers 3.. , up to ``samples_drawn`` sampled paths as thin LINE_STRIPs (the
  highest-weighted samples when weights are given, fainter the lower their weight). Every marker
  has a lifetime, so the markers of a track the daemon no longer predicts expire by themselves.
* ``trajectory_msgs/msg/MultiDOFJointTrajectory`` for planners: one "joint" per track,
  ``joint_names[i] = str(id)``; ``points[0]`` holds the current positions at time_from_start 0
  and ``points[j]`` (j >= 1) the mean predicted positions j * dt_s later, one Transform per
  track (translation x, y, z = 0; identity rotation); velocities and accelerations are empty, as
  the message allows. One message carries every track with its id and its whole mean path.

In: ``tf2_msgs/msg/TFMessage``, one TransformStamped per tracked person, the way per-person TF
frames have long been published: ``child_frame_id`` is the track id (a string),
``header.frame_id`` the fixed frame the positions are in (every transform of a message the
same), ``header.stamp`` the time of the frame (every transform the same), and
``transform.translation.x/y`` the position in metres. ``decode_people`` turns it into the same
``Detections`` as a msgpack frame, and every way the bytes can be wrong ends in a
``MessageError`` with a reason from ``REJECT_REASONS``.

Both distros' definitions of these types are the same field for field in rosbags 0.11
(humble's Marker already has the texture and mesh fields); the typestore is still per distro,
so a distro that changes one is encoded right.
"""

from __future__ import annotations

import colorsys
import math
import struct
from typing import ClassVar

import numpy as np
import xxhash
from rosbags.typesys.store import Nodetype

from starnetd.ros2.naming import typestore
from starnetd.wire.messages import (
    MAX_ID_BYTES,
    MAX_NAME_BYTES,
    Detections,
    MessageError,
    name_fits,
)

MARKERS_TYPE = "visualization_msgs/msg/MarkerArray"
PLANNER_TYPE = "trajectory_msgs/msg/MultiDOFJointTrajectory"
PEOPLE_TYPE = "tf2_msgs/msg/TFMessage"

# Marker constants (visualization_msgs/msg/Marker)
CYLINDER, LINE_STRIP, TEXT_VIEW_FACING, ADD = 3, 4, 9, 0
POSITION_ID, LABEL_ID, MEAN_ID, FIRST_SAMPLE_ID = 0, 1, 2, 3
PERSON_HEIGHT_M, PERSON_WIDTH_M = 1.7, 0.5
MEAN_WIDTH_M, SAMPLE_WIDTH_M, LABEL_HEIGHT_M = 0.08, 0.02, 0.3
PATH_Z_M = 0.05  # just above the ground grid, so paths are not hidden in it

# The encapsulation header of CDR (00 00 = big-endian, 00 01 = little-endian), then options.
_CDR_KINDS = (b"\x00\x00", b"\x00\x01")
# The smallest TransformStamped: Time (8), two empty strings (4-byte length and the NUL, 5
# each) and a Transform of 7 float64 (56); alignment only adds to it. A count beyond what the
# bytes could hold is refused before rosbags loops over it.
_MIN_TRANSFORM_BYTES = 8 + 5 + 5 + 56
_INT32_MIN, _INT32_MAX = -(1 << 31), (1 << 31) - 1


# ---- out: MarkerArray and MultiDOFJointTrajectory -----------------------------------------


def encode_markers(
    distro: str,
    *,
    ids,
    positions,
    samples,
    mean,
    stamp_s: float,
    frame_id: str,
    lifetime_s: float,
    samples_drawn: int,
    weights=None,
) -> bytes:
    """One scene's tick as a MarkerArray (CDR, with its encapsulation header).

    ids: [N]; positions: [N, 2] current positions; samples: [K, T, N, 2] (the engine's layout);
    mean: [N, T, 2]; weights: None, [K] or [K, N] non-negative sample weights.
    """
    ids, positions, samples, mean = _checked(ids, positions, samples, mean)
    K = samples.shape[0]
    drawn = min(samples_drawn, K)
    w = _weights(weights, K, len(ids))  # [K, N]
    b = _builder(distro)
    header = b.make("std_msgs/msg/Header", stamp=b.time(stamp_s), frame_id=frame_id)
    lifetime = b.duration(lifetime_s)
    identity = b.make("geometry_msgs/msg/Quaternion", w=1.0)
    Point, Color = b.types["geometry_msgs/msg/Point"], b.types["std_msgs/msg/ColorRGBA"]
    Vector3, Pose = b.types["geometry_msgs/msg/Vector3"], b.types["geometry_msgs/msg/Pose"]
    path_pose = Pose(position=Point(x=0.0, y=0.0, z=0.0), orientation=identity)

    def marker(ns, marker_id, kind, pose, scale, color, points=(), text=""):
        return b.make(
            "visualization_msgs/msg/Marker",
            header=header,
            ns=ns,
            id=marker_id,
            type=kind,
            action=ADD,
            pose=pose,
            scale=scale,
            color=color,
            lifetime=lifetime,
            points=list(points),
            text=text,
        )

    markers = []
    pos, mean_l, samples_l = positions.tolist(), mean.tolist(), samples.tolist()
    for i, track_id in enumerate(ids):
        ns, label = f"track/{track_id}", str(track_id)
        x, y = pos[i]
        r, g, bl = _track_rgb(label)
        here = Point(x=x, y=y, z=PATH_Z_M)
        markers.append(
            marker(
                ns,
                POSITION_ID,
                CYLINDER,
                Pose(position=Point(x=x, y=y, z=PERSON_HEIGHT_M / 2), orientation=identity),
                Vector3(x=PERSON_WIDTH_M, y=PERSON_WIDTH_M, z=PERSON_HEIGHT_M),
                Color(r=r, g=g, b=bl, a=0.6),
            )
        )
        markers.append(
            marker(
                ns,
                LABEL_ID,
                TEXT_VIEW_FACING,
                Pose(position=Point(x=x, y=y, z=PERSON_HEIGHT_M + 0.3), orientation=identity),
                Vector3(x=0.0, y=0.0, z=LABEL_HEIGHT_M),
                Color(r=1.0, g=1.0, b=1.0, a=1.0),
                text=label,
            )
        )
        markers.append(
            marker(
                ns,
                MEAN_ID,
                LINE_STRIP,
                path_pose,
                Vector3(x=MEAN_WIDTH_M, y=0.0, z=0.0),
                Color(r=r, g=g, b=bl, a=1.0),
                [here] + [Point(x=px, y=py, z=PATH_Z_M) for px, py in mean_l[i]],
            )
        )
        order = np.argsort(-w[:, i], kind="stable")[:drawn]
        top = w[order[0], i] if drawn else 1.0
        for rank, k in enumerate(order.tolist()):
            alpha = 0.15 + 0.45 * (w[k, i] / top if top > 0 else 1.0)
            markers.append(
                marker(
                    ns,
                    FIRST_SAMPLE_ID + rank,
                    LINE_STRIP,
                    path_pose,
                    Vector3(x=SAMPLE_WIDTH_M, y=0.0, z=0.0),
                    Color(r=r, g=g, b=bl, a=float(alpha)),
                    [here]
                    + [Point(x=step[i][0], y=step[i][1], z=PATH_Z_M) for step in samples_l[k]],
                )
            )
    message = b.make(MARKERS_TYPE, markers=markers)
    return bytes(b.store.serialize_cdr(message, MARKERS_TYPE))


def encode_planner(
    distro: str, *, ids, positions, mean, stamp_s: float, dt_s: float, frame_id: str
) -> bytes:
    """One scene's tick as a MultiDOFJointTrajectory (CDR): the current positions, then the mean
    path, one joint per track (joint_names = the ids as strings).

    ids: [N]; positions: [N, 2]; mean: [N, T, 2]; step j of the mean is (j + 1) * dt_s ahead.
    """
    ids = list(ids)
    positions = _rows(positions, (len(ids), 2), "positions")
    mean = np.asarray(mean, dtype=np.float64)
    if mean.ndim != 3 or mean.shape[0] != len(ids) or mean.shape[2] != 2:
        raise MessageError(
            "bad_length",
            f"mean: expected shape [{len(ids)}, T, 2], got {list(mean.shape)}",
            field="mean",
        )
    _finite(mean, "mean")
    if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
        raise MessageError("bad_value", f"dt_s: must be > 0, got {dt_s!r}", field="dt_s")
    b = _builder(distro)
    Transform, Vector3 = (
        b.types["geometry_msgs/msg/Transform"],
        b.types["geometry_msgs/msg/Vector3"],
    )
    identity = b.make("geometry_msgs/msg/Quaternion", w=1.0)
    steps = [positions.tolist(), *mean.transpose(1, 0, 2).tolist()]  # [T + 1][N][2]
    points = [
        b.make(
            "trajectory_msgs/msg/MultiDOFJointTrajectoryPoint",
            transforms=[
                Transform(translation=Vector3(x=x, y=y, z=0.0), rotation=identity) for x, y in step
            ],
            time_from_start=b.duration(j * dt_s),
        )
        for j, step in enumerate(steps)
    ]
    message = b.make(
        PLANNER_TYPE,
        header=b.make("std_msgs/msg/Header", stamp=b.time(stamp_s), frame_id=frame_id),
        joint_names=[str(tid) for tid in ids],
        points=points,
    )
    return bytes(b.store.serialize_cdr(message, PLANNER_TYPE))


# ---- in: TFMessage -> Detections ----------------------------------------------------------


def decode_people(
    payload: bytes, *, max_bytes: int = 1 << 20, max_tracks: int = 10_000, distro: str = "jazzy"
) -> Detections:
    """A ``tf2_msgs/msg/TFMessage`` (CDR) -> Detections (ids: the child_frame_ids; xy [N, 2]
    float64: the translations' x and y; frame: the header.frame_id); raises MessageError.

    Reasons (REJECT_REASONS has no CDR-specific one; see the module's report): too_large;
    unknown_schema (not a CDR encapsulation header); bad_length (truncated, or a count the bytes
    cannot hold); wrong_type (a string that is not UTF-8, an id that is empty or too long);
    too_many_tracks; missing_field (no transforms: no stamp); bad_value (frames or stamps that
    differ between transforms, nanosec >= 1e9); non_finite.
    """
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
    data = bytes(payload)
    if len(data) > max_bytes:
        raise MessageError("too_large", f"payload: {len(data)} bytes exceeds max_bytes={max_bytes}")
    if len(data) < 8 or data[:2] not in _CDR_KINDS:
        raise MessageError(
            "unknown_schema",
            f"payload: expected CDR (00 00 or 00 01, then 2 option bytes, then the message), "
            f"got {len(data)} bytes starting {data[:4].hex(' ') or 'with nothing'}",
        )
    count = struct.unpack_from("<I" if data[1] else ">I", data, 4)[0]
    if count > max_tracks:
        raise MessageError(
            "too_many_tracks",
            f"transforms: {count} tracks exceeds max_tracks={max_tracks}",
            field="transforms",
        )
    if count * _MIN_TRANSFORM_BYTES > len(data) - 8:
        raise MessageError(
            "bad_length",
            f"transforms: {count} transforms cannot fit in {len(data) - 8} bytes",
            field="transforms",
        )
    try:
        message = typestore(distro).deserialize_cdr(data, PEOPLE_TYPE)
    except Exception as exc:  # rosbags' SerdeError, around struct.error, IndexError, ...
        cause = exc.__cause__ or exc.__context__ or exc
        if isinstance(cause, UnicodeDecodeError):
            raise MessageError(
                "wrong_type", f"payload: a string is not UTF-8 ({cause.reason})"
            ) from None
        raise MessageError(
            "bad_length",
            f"payload: not a {PEOPLE_TYPE} ({type(cause).__name__}: {cause})"[:160],
        ) from None
    transforms = message.transforms
    if not transforms:
        raise MessageError(
            "missing_field",
            "transforms: empty; a TFMessage carries its stamp in its transforms",
            field="transforms",
        )
    first = transforms[0].header
    if not name_fits(first.frame_id):
        raise MessageError(
            "bad_value",
            f"header.frame_id: at most {MAX_NAME_BYTES} UTF-8 bytes, got {first.frame_id[:40]!r}",
            field="frame",
        )
    ids, xy = [], np.empty((len(transforms), 2), dtype=np.float64)
    for i, t in enumerate(transforms):
        h = t.header
        if h.frame_id != first.frame_id:
            raise MessageError(
                "bad_value",
                f"transforms[{i}].header.frame_id: {h.frame_id[:40]!r} differs from "
                f"transforms[0]'s {first.frame_id[:40]!r}",
                field="transforms",
            )
        if (h.stamp.sec, h.stamp.nanosec) != (first.stamp.sec, first.stamp.nanosec):
            raise MessageError(
                "bad_value",
                f"transforms[{i}].header.stamp: {h.stamp.sec}.{h.stamp.nanosec:09d} differs "
                f"from transforms[0]'s {first.stamp.sec}.{first.stamp.nanosec:09d}",
                field="transforms",
            )
        track_id = t.child_frame_id
        if not 0 < len(track_id.encode("utf-8", "surrogatepass")) <= MAX_ID_BYTES:
            raise MessageError(
                "wrong_type",
                f"transforms[{i}].child_frame_id: a track id is a non-empty string of <= "
                f"{MAX_ID_BYTES} UTF-8 bytes, got {track_id[:40]!r}",
                field="ids",
            )
        ids.append(track_id)
        xy[i] = t.transform.translation.x, t.transform.translation.y
    if first.stamp.nanosec >= 1_000_000_000:
        raise MessageError(
            "bad_value", f"header.stamp.nanosec: {first.stamp.nanosec} >= 1e9", field="stamp_s"
        )
    bad = np.flatnonzero(~np.isfinite(xy).all(axis=1))
    if len(bad):
        raise MessageError(
            "non_finite",
            f"transforms[{bad[0]}].transform.translation: must be finite, "
            f"got {xy[bad[0]].tolist()}",
            field="xy",
        )
    return Detections(
        stamp_s=first.stamp.sec + first.stamp.nanosec * 1e-9,
        ids=ids,
        xy=xy,
        frame=first.frame_id or None,
    )


def encode_people(distro: str, *, ids, xy, stamp_s: float, frame_id: str) -> bytes:
    """The inverse of decode_people (for tests, replays and simulated trackers)."""
    ids = [str(tid) for tid in ids]
    xy = _rows(xy, (len(ids), 2), "xy")
    b = _builder(distro)
    header = b.make("std_msgs/msg/Header", stamp=b.time(stamp_s), frame_id=frame_id)
    identity = b.make("geometry_msgs/msg/Quaternion", w=1.0)
    Vector3 = b.types["geometry_msgs/msg/Vector3"]
    transforms = [
        b.make(
            "geometry_msgs/msg/TransformStamped",
            header=header,
            child_frame_id=tid,
            transform=b.make(
                "geometry_msgs/msg/Transform",
                translation=Vector3(x=x, y=y, z=0.0),
                rotation=identity,
            ),
        )
        for tid, (x, y) in zip(ids, xy.tolist(), strict=True)
    ]
    message = b.make(PEOPLE_TYPE, transforms=transforms)
    return bytes(b.store.serialize_cdr(message, PEOPLE_TYPE))


# ---- helpers ------------------------------------------------------------------------------


class _Builder:
    """Messages of one typestore with every field we do not set at its zero value."""

    _DTYPES: ClassVar[dict] = {
        "byte": np.uint8,
        "octet": np.uint8,
        "char": np.uint8,
        "bool": np.bool_,
    }

    def __init__(self, store):
        self.store, self.types = store, store.types
        self._defaults: dict[str, dict] = {}

    def make(self, typename: str, **values):
        for name, default in self._defaults_of(typename).items():
            values.setdefault(name, default)
        return self.types[typename](**values)

    def _defaults_of(self, typename: str) -> dict:
        # Shared default sub-messages are safe: messages are built once and only serialised.
        defaults = self._defaults.get(typename)
        if defaults is None:
            defaults = {}
            for name, (kind, spec) in self.store.fielddefs[typename][1]:
                defaults[name] = self._zero(kind, spec)
            self._defaults[typename] = defaults
        return defaults

    def _zero(self, kind, spec):
        if kind == Nodetype.NAME:
            return self.make(spec)
        if kind == Nodetype.BASE:
            base = spec[0]
            if base == "string":
                return ""
            if base == "bool":
                return False
            return 0.0 if base.startswith("float") else 0
        (inner_kind, inner), length = spec
        if inner_kind == Nodetype.BASE and inner[0] != "string":
            dtype = self._DTYPES.get(inner[0], inner[0])
            return np.zeros(length if kind == Nodetype.ARRAY else 0, dtype=dtype)
        if kind == Nodetype.ARRAY:
            return [self._zero(inner_kind, inner) for _ in range(length)]
        return []

    def time(self, stamp_s: float):
        sec, nanosec = _split_seconds(stamp_s, "stamp_s")
        return self.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)

    def duration(self, seconds: float):
        sec, nanosec = _split_seconds(seconds, "duration")
        return self.types["builtin_interfaces/msg/Duration"](sec=sec, nanosec=nanosec)


_builders: dict[str, _Builder] = {}


def _builder(distro: str) -> _Builder:
    b = _builders.get(distro)
    if b is None:
        b = _builders[distro] = _Builder(typestore(distro))
    return b


def _split_seconds(seconds, name: str) -> tuple[int, int]:
    """Seconds -> (int32 sec, uint32 nanosec < 1e9), as builtin_interfaces counts them."""
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float, np.integer, np.floating)):
        raise MessageError("wrong_type", f"{name}: expected a number, got {seconds!r}", field=name)
    if not math.isfinite(seconds):
        raise MessageError("non_finite", f"{name}: must be finite, got {seconds}", field=name)
    sec = math.floor(seconds)  # split before scaling: 1.7e9 s x 1e9 would lose ~256 ns
    nanosec = round((float(seconds) - sec) * 1e9)
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise MessageError(
            "bad_value", f"{name}: {seconds} s does not fit int32 seconds", field=name
        )
    return int(sec), int(nanosec)


def _checked(ids, positions, samples, mean):
    ids = list(ids)
    N = len(ids)
    positions = _rows(positions, (N, 2), "positions")
    samples = np.asarray(samples, dtype=np.float64)
    if samples.ndim != 4 or samples.shape[2] != N or samples.shape[3] != 2:
        raise MessageError(
            "bad_length",
            f"samples: expected shape [K, T, {N}, 2], got {list(samples.shape)}",
            field="samples",
        )
    mean = _rows(mean, (N, samples.shape[1], 2), "mean")
    _finite(samples, "samples")
    return ids, positions, samples, mean


def _rows(values, shape: tuple, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.size == 0 and math.prod(shape) == 0:
        return array.reshape(shape)
    if array.shape != shape:
        raise MessageError(
            "bad_length",
            f"{name}: expected shape {list(shape)}, got {list(array.shape)}",
            field=name,
        )
    _finite(array, name)
    return array


def _finite(array: np.ndarray, name: str) -> None:
    if not np.isfinite(array).all():
        raise MessageError("non_finite", f"{name}: holds NaN or infinity", field=name)


def _weights(weights, K: int, N: int) -> np.ndarray:
    """None | [K] | [K, N] -> [K, N] float64 >= 0."""
    if weights is None:
        return np.ones((K, N))
    w = np.asarray(weights, dtype=np.float64)
    if w.shape == (K,):
        w = np.repeat(w[:, None], N, axis=1)
    if w.shape != (K, N):
        raise MessageError(
            "bad_length", f"weights: expected shape [{K}] or [{K}, {N}], got {list(w.shape)}"
        )
    if not (np.isfinite(w).all() and (w >= 0).all()):
        raise MessageError("bad_value", "weights: must be finite and >= 0", field="weights")
    return w


def _track_rgb(label: str) -> tuple[float, float, float]:
    """A colour per track that stays the same from tick to tick (hue from a hash of the id)."""
    hue = (xxhash.xxh32_intdigest(label.encode()) % 3600) / 3600.0
    return colorsys.hsv_to_rgb(hue, 0.75, 0.95)
