"""The wire format: msgpack maps for detections in and predictions out, as in ``schemas/``.

This module is the daemon's trust boundary. Anything a tracker can put on ``starnet/det/<scene>``
reaches ``decode_detections`` first, and every way the bytes can be wrong ends in one
``MessageError`` whose ``reason`` is a short name the daemon counts (``REJECT_REASONS``) and whose
message names the field and the bad value. Nothing else escapes it, whatever the bytes.

Forward compatibility: decoders ignore keys they do not know, so a v1 reader accepts a v1 message
with extra fields; a change a v1 reader would misread gets a new ``version``.

Integers (version, seq, ids, tick, pred_len, samples, history_len) are msgpack ints or floats of
a whole value: the JSON Schemas' ``integer`` takes 1.0 (JSON has one kind of number), and some
languages' msgpack writers send whole numbers as floats. A whole float reads as its int (track id
17.0 is track 17), within the int's range; 17.5, NaN, inf and booleans are not integers.

Float arrays travel as msgpack bin (little-endian float32, row-major; the compact tier's
offsets float16) because packing 100 tracks
x 20 samples x 12 steps as msgpack floats costs a Python call per number; a flat array of numbers
is accepted everywhere too, for hand-written producers and the JSON examples.

numpy and msgpack only: trackers, tools and tests import this without torch.
"""

from __future__ import annotations

import math
import reprlib
import threading
from dataclasses import dataclass

import msgpack
import numpy as np

DETECTIONS_SCHEMA = "starnet.detections"
PREDICTIONS_SCHEMA = "starnet.predictions"
VERSION = 1
SUPPORTED_VERSIONS = (1,)

# Why a payload was refused; the daemon counts rejections under these names.
REJECT_REASONS = (
    "too_large",
    "not_msgpack",
    "not_a_map",
    "unknown_schema",
    "unknown_version",
    "missing_field",
    "wrong_type",
    "bad_length",
    "non_finite",
    "too_many_tracks",
    "bad_value",
)
# Raised by encode_predictions for a query about a track the tick does not hold.
UNKNOWN_TRACK = "unknown_track"

MAX_ID_BYTES = 64
# a frame's coordinate frame and source names: the ROS 2 side copies the frame into the header
# of every marker of a tick (3 + samples drawn per track), so a 100 kB name made 8 MB of
# markers a tick from 10 tracks
MAX_NAME_BYTES = 256
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1
_UINT64_MAX = (1 << 64) - 1  # with _INT64_MIN, the ints msgpack carries (seq's range)
# A prediction's tick, as exact a float as an int (its steps' stamps are (tick + j + 1) * dt_s)
MAX_ABS_TICK = 1 << 53
# K and T of a prediction message: far above any model's (20 and 12 shipped), low enough that
# a message of no tracks cannot declare shapes no array can have
MAX_SAMPLES, MAX_PRED_LEN = 4096, 4096
# Arrays and maps in one payload: a valid message has a handful (the map, ids, flat float
# arrays), plus what fields a v1 decoder does not know carry (a producer's per-track boxes or
# attributes: CONTAINERS_PER_TRACK of them a track, for up to max_tracks tracks). msgpack
# builds every object before any check, and 1 MiB of empty arrays is a million of them (0.3 s
# and 70 MB to build): the count stops it at the limit.
MAX_CONTAINERS, CONTAINERS_PER_TRACK = 1024, 4
WEIGHT_SUM_TOLERANCE = 1e-3
_F32 = np.dtype("<f4")
_SHOW_CHARS = 48


class MessageError(ValueError):
    """A payload (or an encoder argument) is not a valid message.

    reason: one of REJECT_REASONS (or UNKNOWN_TRACK); field: the offending key, if one is.
    """

    def __init__(self, reason: str, detail: str, *, field: str | None = None):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.field = field


@dataclass(frozen=True)
class Detections:
    """One tracker frame of one scene.

    ids: [N] int | str track ids; xy: [N, 2] float64 metres in the scene frame.
    """

    stamp_s: float
    ids: list
    xy: np.ndarray
    frame: str | None = None
    seq: int | None = None
    source: str | None = None

    def tracks(self) -> list[tuple]:
        """-> [(track_id, x, y), ...] with Python floats: what SceneEngine.push takes."""
        return [(tid, x, y) for tid, (x, y) in zip(self.ids, self.xy.tolist(), strict=True)]


# ---- detections ---------------------------------------------------------------------------


def encode_detections(stamp_s, ids, xy, *, frame=None, seq=None, source=None, binary=True) -> bytes:
    """ids: [N] int | str; xy: [N, 2] metres -> msgpack bytes.

    binary=True sends xy as float32 bin (8N bytes); False as 2N msgpack floats (float64, exact).
    Shapes and id types are checked here; values are not (NaN goes out and the decoder refuses
    it), so the encoder can also craft the bad messages that tests need.
    """
    ids = _wire_ids(ids)
    xy = _as_rows(xy, len(ids), 2, "xy")
    message = {
        "schema": DETECTIONS_SCHEMA,
        "version": VERSION,
        "stamp_s": _number_arg(stamp_s, "stamp_s"),
        "ids": ids,
        "xy": _f32_bin(xy) if binary else xy.reshape(-1).tolist(),
    }
    for name, value, kind in (("frame", frame, str), ("seq", seq, int), ("source", source, str)):
        if value is not None:
            if not isinstance(value, kind) or isinstance(value, bool):
                raise MessageError(
                    "wrong_type",
                    f"{name}: expected {kind.__name__}, got {_show(value)}",
                    field=name,
                )
            message[name] = value
    return _packb(message)


def decode_detections(
    payload: bytes, *, max_bytes: int = 1 << 20, max_tracks: int = 10_000
) -> Detections:
    """msgpack bytes -> Detections (xy [N, 2] float64); raises MessageError."""
    m = _unpack(payload, max_bytes, DETECTIONS_SCHEMA, max_tracks)
    _require(m, "stamp_s", "ids", "xy")
    stamp_s = _number(m, "stamp_s")
    ids = _ids(m, max_tracks)
    xy = _floats(m, "xy", (len(ids), 2), "2 per id")
    return Detections(
        stamp_s=stamp_s,
        ids=ids,
        xy=xy,
        frame=_name(m, "frame"),
        seq=_seq(m),
        source=_name(m, "source"),
    )


# ---- predictions --------------------------------------------------------------------------

# What a prediction message carries besides ids, positions and the summary (schemas/README.md):
# "full" the samples as float32, "compact" as float16 offsets from each track's last position,
# "summary" none. Each tier is published on a key of its own (config.KeysConfig.tier_key).
TIERS = ("full", "compact", "summary")
_F16 = np.dtype("<f2")


@dataclass(frozen=True)
class Predictions:
    """One tick of one scene, decoded.

    ids: [N]; history_len: [N] int64 observed ticks used; positions: [N, 2] last observed
    position; mean: [N, T, 2]; cov: [N, T, 3] as (xx, xy, yy); samples: [N, K, T, 2] or None
    (a summary); weights: [N, K] (each row sums to 1) or None (equal weights). Step j of track i
    is at (tick + j + 1) * dt_s. Arrays are float64. tier: which tier the message was.
    """

    scene: str
    tick: int
    stamp_s: float
    dt_s: float
    pred_len: int
    num_samples: int
    model: str
    ids: list
    history_len: np.ndarray
    positions: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    samples: np.ndarray | None
    weights: np.ndarray | None
    tier: str
    instance: str | None = None
    version: int = VERSION

    @property
    def summary(self) -> bool:
        return self.samples is None

    def step_stamps(self) -> np.ndarray:
        """[T] the time of each predicted step, on the scene's clock (tick k at k * dt_s)."""
        return (self.tick + 1 + np.arange(self.pred_len)) * self.dt_s

    def index_of(self, track) -> int:
        """The row of a track id; KeyError if this tick does not hold it."""
        for i, tid in enumerate(self.ids):
            if tid == track:
                return i
        raise KeyError(track)


def summarize(
    samples: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """samples [K, T, N, 2], weights [N, K] or None (1/K each) -> mean [N, T, 2], cov [N, T, 3]
    as (xx, xy, yy): the (weighted) mean and the covariance about it, normalised by the weights'
    sum (by K without weights).

    float32 samples (the engine's) are summarised in float32, as offsets from the first sample:
    offsets of a few metres keep digits that sums of positions 200 m from the origin lose
    (measured: mean within 8e-6 m and covariance within 6e-7 m^2 of float64 there, against
    4e-5 m for float32 sums of positions), in a third of the time of float64 (the encode of a
    tick is on the latency path)."""
    s = np.asarray(samples)
    dtype = np.float32 if s.dtype == np.float32 else np.float64
    s = s.astype(dtype, copy=False)
    ref = s[0]  # [T, N, 2]
    d = s - ref  # [K, T, N, 2]
    if weights is None:
        # sums scaled in place rather than ndarray.mean, whose Python-level wrapper was a
        # third of this function's time at 10 tracks
        share = 1.0 / max(len(s), 1)
        offset = np.add.reduce(d, axis=0)  # [T, N, 2]
        offset *= share
        d -= offset
        squares = np.add.reduce(np.square(d), axis=0)  # [T, N, 2]: xx, yy
        squares *= share
        cross = np.add.reduce(d[..., 0] * d[..., 1], axis=0)  # [T, N]
        cross *= share
    else:
        w = np.asarray(weights, dtype=np.float64)  # [N, K]
        w = (w / w.sum(axis=1, keepdims=True)).astype(dtype)  # each track's sum 1
        # [K, 1, N, 2], each weight for x and y: contiguous, so numpy's loops run over N * 2
        # (a [K, 1, N, 1] operand took about 6 times as long)
        w = np.repeat(w.T, 2, axis=1).reshape(s.shape[0], 1, s.shape[2], 2)
        offset = (w * d).sum(axis=0)
        d -= offset
        weighted = w * d
        squares = (weighted * d).sum(axis=0)
        cross = (weighted[..., 0] * d[..., 1]).sum(axis=0)
    cov = np.empty((*offset.shape[:2], 3), dtype=dtype)  # [T, N, 3]
    cov[..., 0], cov[..., 1], cov[..., 2] = squares[..., 0], cross, squares[..., 1]
    return (ref + offset).transpose(1, 0, 2), cov.transpose(1, 0, 2)


def encode_predictions(*, tier: str = "full", track=None, **fields) -> bytes:
    """One tick of one scene -> msgpack bytes of one tier.

    fields (keywords): scene, tick, stamp_s, dt_s, model_id; ids: [N]; history_len: [N]
    observed ticks used; positions: [N, 2] last observed position; samples: [K, T, N, 2], the
    engine's layout, sent as trajectories [N, K, T, 2] (one track's samples contiguous);
    optional weights: [N, K] and instance; optional summary: (mean [N, T, 2], cov [N, T, 3]),
    summarize(samples, weights) computed by the caller (the engine, with its tick), else here.
    track: keep only the track with this id (compared with ==, so the caller turns a
    selector's "7" into 7 where the ids are ints); absent -> MessageError("unknown_track").
    """
    message, samples = _prediction_message(track=track, **fields)
    return _pack_prediction(message, samples, tier)


def encode_tiers(tiers, **fields) -> dict[str, bytes]:
    """-> {tier: bytes} for each of ``tiers`` (fields as encode_predictions'), the mean and
    covariance computed once."""
    message, samples = _prediction_message(**fields)
    return {tier: _pack_prediction(message, samples, tier) for tier in tiers}


def _prediction_message(
    *,
    scene,
    tick,
    stamp_s,
    dt_s,
    model_id,
    ids,
    history_len,
    positions,
    samples,
    weights=None,
    instance=None,
    track=None,
    summary=None,
) -> tuple[dict, np.ndarray]:
    """Checked fields of a predictions message but ``summary`` and the samples."""
    ids = _wire_ids(ids)
    samples = np.asarray(samples)
    if samples.ndim != 4 or samples.shape[2] != len(ids) or samples.shape[3] != 2:
        raise MessageError(
            "bad_length",
            f"samples: expected shape [K, T, {len(ids)}, 2], got {list(samples.shape)}",
            field="samples",
        )
    positions = _as_rows(positions, len(ids), 2, "positions")
    history_len = np.asarray(history_len).reshape(-1)
    if len(history_len) != len(ids):
        raise MessageError(
            "bad_length",
            f"history_len: {len(history_len)} values for {len(ids)} ids",
            field="history_len",
        )
    if weights is not None:
        weights = _as_rows(weights, len(ids), samples.shape[0], "weights")
    if summary is not None:
        summary = _given_summary(summary, len(ids), samples.shape[1])
    if track is not None:
        index = next((i for i, tid in enumerate(ids) if tid == track), None)
        if index is None:
            raise MessageError(
                UNKNOWN_TRACK,
                f"track: {_show(track)} is not predicted at tick {tick} of scene {_show(scene)}",
                field="track",
            )
        keep = slice(index, index + 1)
        ids, positions, history_len = ids[keep], positions[keep], history_len[keep]
        samples = samples[:, :, keep]
        weights = None if weights is None else weights[keep]
        summary = None if summary is None else (summary[0][keep], summary[1][keep])
    mean, cov = summarize(samples, weights) if summary is None else summary
    K, T = samples.shape[:2]
    message = {
        "schema": PREDICTIONS_SCHEMA,
        "version": VERSION,
        "scene": str(scene),
        "tick": int(tick),
        "stamp_s": _number_arg(stamp_s, "stamp_s"),
        "dt_s": _number_arg(dt_s, "dt_s"),
        "pred_len": int(T),
        "samples": int(K),
        "model": str(model_id),
        "ids": ids,
        "history_len": [int(h) for h in history_len.tolist()],
        "position": _f32_bin(positions),
        "mean": _f32_bin(mean),
        "cov": _f32_bin(cov),
    }
    if weights is not None:
        message["weights"] = _f32_bin(weights)
    if instance is not None:
        message["instance"] = str(instance)
    message["_positions"] = positions
    return message, samples


def _pack_prediction(message: dict, samples: np.ndarray, tier: str) -> bytes:
    """A v1 reader takes a compact message for a summary (summary is true, and it ignores
    ``trajectories_f16``); a reader that knows the compact tier gets the samples back."""
    if tier not in TIERS:
        raise ValueError(f"tier must be one of {TIERS}, got {tier!r}")
    positions = message["_positions"]
    message = {k: v for k, v in message.items() if k != "_positions"}
    message["summary"] = tier != "full"
    if tier == "full":
        message["trajectories"] = _bin(_track_major(samples))
    elif tier == "compact":
        # [N, K, T, 2] offsets from each track's last position, in float32 before float16
        offsets = _track_major(samples) - positions.astype(_F32)[:, None, None, :]
        with np.errstate(over="ignore"):  # beyond 65504 m: inf
            f16 = offsets.astype(_F16)
        if np.isfinite(f16).all():
            message["trajectories_f16"] = f16.tobytes()
        else:
            # One track predicted tens of km from its last position (a teleport the input
            # checks let through) would make the whole tick's message one that decoders
            # refuse, every other track's samples with it: this tick goes as the full tier's
            # message instead, which every reader reads (tier "full" on the compact key).
            message["summary"] = False
            message["trajectories"] = _bin(_track_major(samples))
    return _packb(message)


def decode_predictions(
    payload: bytes, *, max_bytes: int = 1 << 26, max_tracks: int = 10_000
) -> Predictions:
    """msgpack bytes of any tier -> Predictions (float64 arrays); raises MessageError."""
    m = _unpack(payload, max_bytes, PREDICTIONS_SCHEMA, max_tracks)
    _require(
        m,
        "scene",
        "tick",
        "stamp_s",
        "dt_s",
        "pred_len",
        "samples",
        "model",
        "ids",
        "history_len",
        "position",
        "mean",
        "cov",
    )
    scene, tick = _typed(m, "scene", str), _int(m, "tick")
    if abs(tick) > MAX_ABS_TICK:
        raise MessageError(
            "bad_value", f"tick: must be within ±2^53, got {_show(tick)}", field="tick"
        )
    stamp_s, dt_s = _number(m, "stamp_s"), _number(m, "dt_s")
    model = _typed(m, "model", str)
    if dt_s <= 0:
        raise MessageError("bad_value", f"dt_s: must be > 0, got {_show(m['dt_s'])}", field="dt_s")
    T, K = _count(m, "pred_len", MAX_PRED_LEN), _count(m, "samples", MAX_SAMPLES)
    ids = _ids(m, max_tracks)
    history = m["history_len"]
    if not isinstance(history, list):
        raise MessageError(
            "wrong_type",
            f"history_len: expected an array of ints, got {_show(history)}",
            field="history_len",
        )
    if len(history) != len(ids):
        raise MessageError(
            "bad_length",
            f"history_len: {len(history)} values for {len(ids)} ids",
            field="history_len",
        )
    history = [_integer(h, f"history_len[{i}]", "history_len") for i, h in enumerate(history)]
    for i, h in enumerate(history):
        if not 1 <= h <= _INT64_MAX:
            raise MessageError(
                "bad_value",
                f"history_len[{i}]: must be >= 1 (an int64), got {_show(h)}",
                field="history_len",
            )
    summary = _optional(m, "summary", bool) or False
    N = len(ids)
    positions = _floats(m, "position", (N, 2), "2 per id")
    samples, tier = None, "summary"
    if not summary:
        _require(m, "trajectories")
        samples = _floats(m, "trajectories", (N, K, T, 2), "2 per id, sample and step")
        tier = "full"
    elif m.get("trajectories_f16") is not None:
        offsets = _floats(
            m, "trajectories_f16", (N, K, T, 2), "2 per id, sample and step", dtype=_F16
        )
        samples, tier = positions[:, None, None, :] + offsets, "compact"
    weights = None
    if m.get("weights") is not None:
        weights = _floats(m, "weights", (N, K), "K per id")
        if (weights < 0).any():
            raise MessageError("bad_value", "weights: must be >= 0", field="weights")
        sums = weights.sum(axis=1)  # [N]; float32 on the wire: a row sums to 1 within 1e-6
        if len(bad := np.flatnonzero(np.abs(sums - 1) > WEIGHT_SUM_TOLERANCE)):
            raise MessageError(
                "bad_value",
                f"weights: row {bad[0]} sums to {sums[bad[0]]:.6g}, not 1",
                field="weights",
            )
    return Predictions(
        scene=scene,
        tick=tick,
        stamp_s=stamp_s,
        dt_s=dt_s,
        pred_len=T,
        num_samples=K,
        model=model,
        ids=ids,
        history_len=np.array(history, dtype=np.int64),
        positions=positions,
        mean=_floats(m, "mean", (N, T, 2), "2 per id and step"),
        cov=_floats(m, "cov", (N, T, 3), "3 per id and step"),
        samples=samples,
        weights=weights,
        tier=tier,
        instance=_optional(m, "instance", str),
        version=m["version"],
    )


# ---- decoding helpers ---------------------------------------------------------------------


def _unpack(payload, max_bytes: int, schema: str, max_tracks: int) -> dict:
    """Size limit, msgpack, map, schema and version checks common to both messages."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
    size = memoryview(payload).nbytes
    if size > max_bytes:
        raise MessageError("too_large", f"payload: {size} bytes exceeds max_bytes={max_bytes}")
    containers = _ContainerCount(MAX_CONTAINERS + CONTAINERS_PER_TRACK * max_tracks)
    try:
        # Limits default to the payload size, so a forged length cannot make it allocate more.
        m = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=False,
            list_hook=containers.array,
            object_hook=containers.map,
        )
    except _TooManyContainers:
        raise MessageError(
            "wrong_type",
            f"payload: more than {containers.most} arrays and maps (a message has a few; "
            f"track ids and numbers are no arrays)",
        ) from None
    except Exception as exc:
        why = type(exc).__name__ + (f": {_truncate(str(exc))}" if str(exc) else "")
        head = f"; it starts {bytes(memoryview(payload)[:8]).hex(' ')}" if size else ""
        raise MessageError(
            "not_msgpack", f"payload of {size} bytes is not msgpack ({why}){head}"
        ) from None
    if not isinstance(m, dict):
        raise MessageError(
            "not_a_map", f"payload: expected a msgpack map, got {type(m).__name__} {_show(m)}"
        )
    if type(m.get("schema")) is not str or m["schema"] != schema:
        raise MessageError(
            "unknown_schema",
            f"schema: expected {schema!r}, got {_show(m.get('schema'))}",
            field="schema",
        )
    _require(m, "version")
    m["version"] = version = _int(m, "version")  # 1.0 read as 1 for the caller too
    if version not in SUPPORTED_VERSIONS:
        supported = ", ".join(str(v) for v in SUPPORTED_VERSIONS)
        raise MessageError(
            "unknown_version",
            f"version: {_show(version)} of {schema} is not "
            f"supported; this decoder reads version(s) {supported}",
            field="version",
        )
    return m


class _TooManyContainers(Exception):
    pass


class _ContainerCount:
    """msgpack's hooks, called as each array and map is built: past ``most`` of them the
    unpacking stops."""

    def __init__(self, most: int):
        self.most = self.left = most

    def _one(self, value):
        self.left -= 1
        if self.left < 0:
            raise _TooManyContainers
        return value

    array = map = _one


def _require(m: dict, *names: str) -> None:
    for name in names:
        if name not in m:
            raise MessageError("missing_field", f"{name}: required field is missing", field=name)


def _typed(m: dict, name: str, kind: type):
    value = m[name]
    if type(value) is not kind:  # exact: a msgpack bool is not an int here
        raise MessageError(
            "wrong_type", f"{name}: expected {kind.__name__}, got {_show(value)}", field=name
        )
    return value


def _optional(m: dict, name: str, kind: type):
    return None if m.get(name) is None else _typed(m, name, kind)


def _whole(value) -> int | None:
    """A wire integer's int: a msgpack int, or a float of a whole value (17.0 -> 17); None for
    anything else (17.5, NaN, inf, a bool, a str). The caller checks the range."""
    if type(value) is int:  # exact: a msgpack bool is not an int here
        return value
    if type(value) is float and value.is_integer():  # False for NaN and inf
        return int(value)
    return None


def _integer(value, name: str, field: str) -> int:
    whole = _whole(value)
    if whole is None:
        raise MessageError(
            "wrong_type", f"{name}: expected an integer, got {_show(value)}", field=field
        )
    return whole


def _int(m: dict, name: str) -> int:
    return _integer(m[name], name, name)


def _seq(m: dict) -> int | None:
    """The optional frame counter: any int msgpack carries (int64 or uint64)."""
    if m.get("seq") is None:
        return None
    seq = _int(m, "seq")
    if not _INT64_MIN <= seq <= _UINT64_MAX:  # a whole float can be any size
        raise MessageError(
            "bad_value", f"seq: must be within -2^63..2^64-1, got {_show(m['seq'])}", field="seq"
        )
    return seq


def _name(m: dict, name: str) -> str | None:
    """An optional informational string of at most MAX_NAME_BYTES (UTF-8)."""
    value = _optional(m, name, str)
    if value is not None and not name_fits(value):
        raise MessageError(
            "bad_value",
            f"{name}: at most {MAX_NAME_BYTES} UTF-8 bytes, got {_show(value)}",
            field=name,
        )
    return value


def name_fits(value: str) -> bool:
    return len(value.encode("utf-8", "surrogatepass")) <= MAX_NAME_BYTES


def _number(m: dict, name: str) -> float:
    value = m[name]
    if type(value) not in (int, float):
        raise MessageError(
            "wrong_type", f"{name}: expected a number, got {_show(value)}", field=name
        )
    value = float(value)
    if not math.isfinite(value):
        raise MessageError("non_finite", f"{name}: must be finite, got {value}", field=name)
    return value


def _count(m: dict, name: str, most: int) -> int:
    value = _int(m, name)
    if not 1 <= value <= most:
        raise MessageError(
            "bad_value", f"{name}: must be within 1..{most}, got {_show(value)}", field=name
        )
    return value


def _ids(m: dict, max_tracks: int) -> list:
    ids = m["ids"]
    if not isinstance(ids, list):
        raise MessageError(
            "wrong_type", f"ids: expected an array of track ids, got {_show(ids)}", field="ids"
        )
    if len(ids) > max_tracks:
        raise MessageError(
            "too_many_tracks",
            f"ids: {len(ids)} tracks exceeds max_tracks={max_tracks}",
            field="ids",
        )
    if _all_int64(ids):
        return ids
    out = []
    for i, tid in enumerate(ids):
        # a whole float is its int: 17.0 and 17 are one track, to the engine's dicts as here
        as_id = _whole(tid) if type(tid) is float else tid
        if not _valid_id(as_id):
            raise MessageError(
                "wrong_type",
                f"ids[{i}]: a track id is an int64 or a non-empty "
                f"str of <= {MAX_ID_BYTES} utf-8 bytes, got {_show(tid)}",
                field="ids",
            )
        out.append(as_id)
    return out


def _all_int64(ids: list) -> bool:
    """Whether every id is a Python int within int64: the common case, checked by builtins
    that loop in C: 12 µs for 100 ids where a Python loop over _valid_id took 42, on the
    latency path twice (the detections' decode and the predictions' encode)."""
    return (
        bool(ids)
        and set(map(type, ids)) == {int}
        and min(ids) >= _INT64_MIN
        and max(ids) <= _INT64_MAX
    )


def _valid_id(tid) -> bool:
    if type(tid) is int:
        return _INT64_MIN <= tid <= _INT64_MAX
    return type(tid) is str and 0 < len(tid.encode("utf-8", "surrogatepass")) <= MAX_ID_BYTES


def _floats(m: dict, name: str, shape: tuple, per: str, dtype: np.dtype = _F32) -> np.ndarray:
    """A bin of little-endian floats (float32, or dtype) or a flat array of numbers -> float64
    array of shape."""
    value, count = m[name], math.prod(shape)
    if isinstance(value, bytes):
        size = dtype.itemsize
        if len(value) != size * count:
            raise MessageError(
                "bad_length",
                f"{name}: {len(value)} bytes, expected {size * count} (float{8 * size}, {per})",
                field=name,
            )
        array = np.frombuffer(value, dtype=dtype).astype(np.float64)
    elif isinstance(value, list):
        if len(value) != count:
            raise MessageError(
                "bad_length", f"{name}: {len(value)} numbers, expected {count} ({per})", field=name
            )
        for i, v in enumerate(value):
            if type(v) not in (int, float):
                raise MessageError(
                    "wrong_type", f"{name}[{i}]: expected a number, got {_show(v)}", field=name
                )
        array = np.array(value, dtype=np.float64)
    else:
        raise MessageError(
            "wrong_type",
            f"{name}: expected float32 bin or an array of numbers, got {_show(value)}",
            field=name,
        )
    bad = np.flatnonzero(~np.isfinite(array))
    if len(bad):
        raise MessageError(
            "non_finite", f"{name}[{bad[0]}]: must be finite, got {array[bad[0]]}", field=name
        )
    return array.reshape(shape)


# ---- encoding helpers ---------------------------------------------------------------------


def _wire_ids(ids) -> list:
    """Track ids as msgpack-ready Python ints and strs (numpy scalars converted)."""
    if isinstance(ids, list) and _all_int64(ids):
        return list(ids)
    out = []
    for i, tid in enumerate(ids):
        if isinstance(tid, np.integer):
            tid = int(tid)
        elif isinstance(tid, str):
            tid = str(tid)
        if not _valid_id(tid):
            raise MessageError(
                "wrong_type",
                f"ids[{i}]: a track id is an int64 or a non-empty "
                f"str of <= {MAX_ID_BYTES} utf-8 bytes, got {_show(tid)}",
                field="ids",
            )
        out.append(tid)
    return out


def _as_rows(values, n: int, width: int, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.size == 0 and n == 0:
        return array.reshape(0, width)
    if array.shape != (n, width):
        raise MessageError(
            "bad_length",
            f"{name}: expected shape [{n}, {width}], got {list(array.shape)}",
            field=name,
        )
    return array


def _given_summary(summary, n: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """A caller's (mean [N, T, 2], cov [N, T, 3]), checked as the fields it stands for."""
    if not isinstance(summary, (tuple, list)) or len(summary) != 2:
        raise MessageError(
            "wrong_type", "summary: expected (mean, cov), got " + _show(summary), field="summary"
        )
    checked = []
    for name, values, width in (("mean", summary[0], 2), ("cov", summary[1], 3)):
        array = np.asarray(values)
        if array.shape != (n, steps, width):
            raise MessageError(
                "bad_length",
                f"summary: {name} expected shape [{n}, {steps}, {width}], got {list(array.shape)}",
                field="summary",
            )
        checked.append(array)
    return checked[0], checked[1]


def _track_major(samples: np.ndarray) -> np.ndarray:
    """[K, T, N, 2] -> float32 [N, K, T, 2], C-contiguous (one track's samples together): the
    samples' own array where they are a view of one (the engine's, with native kernels), else a
    copy. An (x, y) pair moves as one 8-byte item: numpy's copy of that [K*T, N] transpose took
    16 µs against 180 µs for the 4-D float transpose (K = 20, T = 12, N = 100)."""
    by_track = samples.transpose(2, 0, 1, 3)
    if by_track.dtype == _F32 and by_track.flags.c_contiguous:
        return by_track
    with np.errstate(over="ignore"):  # a value beyond float32 becomes inf; decoders refuse it
        s = np.ascontiguousarray(samples, dtype=_F32)
    k, t, n, _ = s.shape
    pairs = s.view(np.int64).reshape(k * t, n)  # [K*T, N] of (x, y)
    return pairs.T.copy().view(_F32).reshape(n, k, t, 2)


# One msgpack Packer per thread, kept: a new one (msgpack.packb) grows its buffer from a few
# KiB to the message's size by reallocation, measured 440 us for the 200 KB full tier of 100
# tracks against 46 us with a kept Packer, whose buffer keeps its size between messages.
# Per thread because a Packer is one buffer: the daemon's workers encode at once.
_PACKERS = threading.local()


def _packb(message: dict) -> bytes:
    packer = getattr(_PACKERS, "packer", None)
    if packer is None:
        packer = _PACKERS.packer = msgpack.Packer(use_bin_type=True)
    return packer.pack(message)


def _bin(array: np.ndarray) -> memoryview | bytes:
    """A C-contiguous array's bytes for msgpack's bin: its buffer, not a copy (msgpack packs the
    two alike); an empty array's b"" (a memoryview of one cannot be cast)."""
    return array.data.cast("B") if array.size else b""


def _f32_bin(array: np.ndarray) -> bytes:
    array = np.asarray(array)
    if array.dtype == _F32:  # nothing to convert (the summaries of float32 samples)
        return array.tobytes()  # C order, also when transposed
    with np.errstate(over="ignore"):  # a value beyond float32 becomes inf; decoders refuse it
        return array.astype(_F32).tobytes()


def _number_arg(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise MessageError(
            "wrong_type", f"{name}: expected a number, got {_show(value)}", field=name
        )
    return float(value)


# Depth- and size-limited: a payload nested a thousand levels deep gets past msgpack (its limit
# is on bytes), and a plain repr of it would raise RecursionError instead of a MessageError.
_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 3, 8, 8, 40, 40


def _show(value) -> str:
    return _truncate(_REPR.repr(value))


def _truncate(text: str) -> str:
    return text if len(text) <= _SHOW_CHARS else text[: _SHOW_CHARS - 3] + "..."
