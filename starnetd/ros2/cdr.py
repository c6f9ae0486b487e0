"""CDR payloads of the three ROS 2 topics, built and read with rosbags' message definitions.

Out, per scene and tick:

* ``visualization_msgs/msg/MarkerArray`` for RViz, in four namespaces (RViz lists them; tick
  one off to hide that layer): ``people``, a CYLINDER at each track's current position (0.5 m
  wide, 1.7 m tall, standing on z = 0); ``labels``, its id as TEXT_VIEW_FACING above it;
  ``mean``, its mean path as a LINE_STRIP 8 cm wide from the current position on; ``samples``,
  up to ``samples_drawn`` sampled paths as thin LINE_STRIPs (the highest-weighted samples when
  weights are given, fainter the lower their weight). A track's markers are numbered by its
  slot in the scene (``MarkerSlots``), the same while it lasts. Every marker has a lifetime, so
  the markers of a track the daemon no longer predicts expire by themselves.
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
import heapq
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
    slots=None,
) -> bytes:
    """One scene's tick as a MarkerArray (CDR, with its encapsulation header).

    ids: [N]; positions: [N, 2] current positions; samples: [K, T, N, 2] (the engine's layout);
    mean: [N, T, 2]; weights: None, [K] or [K, N] non-negative sample weights; slots: [N]
    distinct small ints, each track's marker number (``MarkerSlots``: the same for a track
    from tick to tick; default 0..N-1). In namespace ``people`` marker ``slot`` is the track,
    in ``labels`` its id, in ``mean`` its mean path, in ``samples`` markers ``slot * drawn``
    on its sampled paths. Written field by field (``_MarkerWriter``): through rosbags' objects
    a 100-track MarkerArray took some 75 ms; rosbags reads it back the same
    (tests/ros2/test_cdr.py).
    """
    ids, positions, samples, mean = _checked(ids, positions, samples, mean)
    K, N = samples.shape[0], samples.shape[2]
    drawn = min(samples_drawn, K)
    w = _weights(weights, K, N)  # [K, N]
    slots = list(range(N)) if slots is None else [int(s) for s in slots]
    if len(slots) != N or len(set(slots)) != N or min(slots, default=0) < 0:
        raise MessageError("bad_value", f"slots: expected {N} distinct ints >= 0", field="slots")
    if (max(slots, default=0) + 1) * max(drawn, 1) > _INT32_MAX:
        raise MessageError("bad_value", "slots: a marker id past int32", field="slots")
    out = _MarkerWriter(stamp_s, frame_id, lifetime_s, count=N * (3 + drawn))
    # each path from the current position on, at PATH_Z_M, every point [x, y, z] float64
    here = positions[:, None, :]  # [N, 1, 2]
    mean_paths = _at_path_height(np.concatenate([here, mean], axis=1))  # [N, T + 1, 3]
    by_track = samples.transpose(2, 0, 1, 3)  # [N, K, T, 2]
    starts = np.broadcast_to(here[:, None], (N, K, 1, 2))
    sample_paths = _at_path_height(np.concatenate([starts, by_track], axis=2))  # [N,K,T+1,3]
    order = np.argsort(-w, axis=0, kind="stable")[:drawn]  # [drawn, N]: heaviest first
    for i, (track_id, slot) in enumerate(zip(ids, slots, strict=True)):
        label = str(track_id)
        r, g, b = _track_rgb(label)
        x, y = float(positions[i, 0]), float(positions[i, 1])
        out.marker(
            "people",
            slot,
            CYLINDER,
            (x, y, PERSON_HEIGHT_M / 2),
            (PERSON_WIDTH_M, PERSON_WIDTH_M, PERSON_HEIGHT_M),
            (r, g, b, 0.6),
        )
        out.marker(
            "labels",
            slot,
            TEXT_VIEW_FACING,
            (x, y, PERSON_HEIGHT_M + 0.3),
            (0.0, 0.0, LABEL_HEIGHT_M),
            (1.0, 1.0, 1.0, 1.0),
            text=label,
        )
        out.marker("mean", slot, LINE_STRIP, (0.0, 0.0, 0.0), (MEAN_WIDTH_M, 0.0, 0.0),
                   (r, g, b, 1.0), points=mean_paths[i])  # fmt: skip
        top = w[order[0, i], i] if drawn else 1.0
        for rank, k in enumerate(order[:, i].tolist()):
            alpha = 0.15 + 0.45 * (w[k, i] / top if top > 0 else 1.0)
            out.marker(
                "samples",
                slot * drawn + rank,
                LINE_STRIP,
                (0.0, 0.0, 0.0),
                (SAMPLE_WIDTH_M, 0.0, 0.0),
                (r, g, b, float(alpha)),
                points=sample_paths[i, k],
            )
    del distro  # both distros' Marker is the same field for field (the module's docstring)
    return out.payload()


def _at_path_height(xy: np.ndarray) -> np.ndarray:
    """[..., 2] -> [..., 3] float64, little-endian, C order, with z = PATH_Z_M."""
    out = np.empty((*xy.shape[:-1], 3), dtype="<f8")
    out[..., :2], out[..., 2] = xy, PATH_Z_M
    return out


class MarkerSlots:
    """Each track's marker number in a scene, the same from tick to tick while the track
    lasts; a track that is gone frees its number for the next newcomer (the lowest free one
    first), so numbers stay as few as the tracks seen at once. With a namespace per track
    instead, RViz added a namespace to its display tree for every track id ever seen and never
    removed one."""

    def __init__(self):
        self._of: dict[object, int] = {}
        self._free: list[int] = []  # a heap
        self._next = 0

    def assign(self, ids) -> list[int]:
        """The slots of ``ids`` (this tick's tracks); those of tracks not among them are freed."""
        present = set(ids)
        for gone in [t for t in self._of if t not in present]:
            heapq.heappush(self._free, self._of.pop(gone))
        slots = []
        for track_id in ids:
            slot = self._of.get(track_id)
            if slot is None:
                if self._free:
                    slot = heapq.heappop(self._free)
                else:
                    slot, self._next = self._next, self._next + 1
                self._of[track_id] = slot
            slots.append(slot)
        return slots


class _MarkerWriter:
    """visualization_msgs/msg/MarkerArray in little-endian CDR, as rmw_zenoh's Fast CDR writes
    it: each primitive aligned to its own size from the start of the message (after the
    4-byte encapsulation header), a string as its length with the NUL, the bytes and the NUL,
    a sequence as its count and its elements.

    Only three places in a marker need 8-byte alignment or depend on it (its start, the pose,
    the points); every stretch between them needs 4 at most and starts 4-aligned, so it is
    the same bytes in every marker of a tick and is made once (``_run``): the header and the
    namespace before the id, and the empty fields around the text."""

    def __init__(self, stamp_s: float, frame_id: str, lifetime_s: float, count: int):
        sec, nanosec = _split_seconds(stamp_s, "stamp_s")
        self._stamped = struct.pack("<iI", sec, nanosec) + _run(
            _string(frame_id.encode("utf-8", "surrogatepass"))
        )
        self._lifetime = struct.pack("<iI", *_split_seconds(lifetime_s, "lifetime_s"))
        self._before_id: dict[str, bytes] = {}
        self.buf = bytearray(b"\x00\x01\x00\x00")
        self.buf += struct.pack("<I", count)

    def payload(self) -> bytes:
        return bytes(self.buf)

    def _pad(self, size: int) -> None:
        self.buf += _ZEROS[-(len(self.buf) - 4) % size]

    def marker(self, ns, marker_id, kind, position, scale, rgba, points=None, text="") -> None:
        buf = self.buf
        before_id = self._before_id.get(ns)
        if before_id is None:  # header, ns: from a 4-aligned start to the 4-aligned id
            before_id = self._before_id[ns] = self._stamped + _run(_string(ns.encode()))
        self._pad(4)
        buf += before_id
        buf += struct.pack("<iii", marker_id, kind, ADD)
        self._pad(8)
        # pose (position, identity rotation), scale: float64; color: float32; lifetime;
        # frame_locked
        buf += struct.pack("<10d4f", *position, 0.0, 0.0, 0.0, 1.0, *scale, *rgba)
        buf += self._lifetime + b"\x00"
        self._pad(4)
        if points is None or not len(points):
            buf += b"\x00\x00\x00\x00"
        else:  # [P, 3] little-endian float64
            buf += struct.pack("<I", len(points))
            self._pad(8)
            buf += points.tobytes()  # C order: a slice of _at_path_height's
        label = _string(text.encode("utf-8", "surrogatepass"))
        buf += _BEFORE_TEXT + label + _AFTER_TEXT[len(label) % 4]


_ZEROS = [b"\x00" * n for n in range(8)]


def _string(text: bytes) -> bytes:
    """A CDR string from a 4-aligned offset: its length with the NUL, the bytes, the NUL."""
    return struct.pack("<I", len(text) + 1) + text + b"\x00"


def _run(*parts: bytes) -> bytes:
    """``parts`` written one after the other from a 4-aligned offset, each part (a string or
    a uint32: 4-byte alignment at most) padded to 4 first, and the whole to 4 after."""
    out = bytearray()
    for part in parts:
        out += _ZEROS[-len(out) % 4] + part
    return bytes(out + _ZEROS[-len(out) % 4])


_EMPTY, _NONE = _string(b""), struct.pack("<I", 0)  # an empty string, an empty sequence
# after the points (4-aligned): colors, texture_resource, texture (header's stamp and
# frame_id, format, data), uv_coordinates
_BEFORE_TEXT = _run(_NONE, _EMPTY, _NONE + _NONE, _EMPTY, _EMPTY, _NONE, _NONE)
# after the text (4 cases: its length mod 4): mesh_resource, mesh_file (filename, data),
# mesh_use_embedded_materials (a bool, not padded after)
_AFTER_TEXT = [_ZEROS[-n % 4] + _run(_EMPTY, _EMPTY, _NONE) + b"\x00" for n in range(4)]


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
