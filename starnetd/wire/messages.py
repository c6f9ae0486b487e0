"""The wire format: msgpack maps for detections in and predictions out, as in ``schemas/``.

This module is the daemon's trust boundary. Anything a tracker can put on ``starnet/det/<scene>``
reaches ``decode_detections`` first, and every way the bytes can be wrong ends in one
``MessageError`` whose ``reason`` is a short name the daemon counts (``REJECT_REASONS``) and whose
message names the field and the bad value. Nothing else escapes it, whatever the bytes.

Forward compatibility: decoders ignore keys they do not know, so a v1 reader accepts a v1 message
with extra fields; a change a v1 reader would misread gets a new ``version``.

Float arrays travel as msgpack bin (little-endian float32, row-major) because packing 100 tracks
x 20 samples x 12 steps as msgpack floats costs a Python call per number; a flat array of numbers
is accepted everywhere too, for hand-written producers and the JSON examples.

numpy and msgpack only: trackers, tools and tests import this without torch.
"""

from __future__ import annotations

import math
import reprlib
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
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1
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
    return msgpack.packb(message, use_bin_type=True)


def decode_detections(
    payload: bytes, *, max_bytes: int = 1 << 20, max_tracks: int = 10_000
) -> Detections:
    """msgpack bytes -> Detections (xy [N, 2] float64); raises MessageError."""
    m = _unpack(payload, max_bytes, DETECTIONS_SCHEMA)
    _require(m, "stamp_s", "ids", "xy")
    stamp_s = _number(m, "stamp_s")
    ids = _ids(m, max_tracks)
    xy = _floats(m, "xy", (len(ids), 2), "2 per id")
    return Detections(
        stamp_s=stamp_s,
        ids=ids,
        xy=xy,
        frame=_optional(m, "frame", str),
        seq=_optional(m, "seq", int),
        source=_optional(m, "source", str),
    )


# ---- predictions --------------------------------------------------------------------------


def summarize(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """samples [K, T, N, 2] -> mean [N, T, 2], cov [N, T, 3] as (xx, xy, yy), divided by K."""
    s = np.asarray(samples, dtype=np.float64)
    mean = s.mean(axis=0)  # [T, N, 2]
    d = s - mean  # [K, T, N, 2]
    cov = np.stack(
        [
            (d[..., 0] * d[..., 0]).mean(axis=0),
            (d[..., 0] * d[..., 1]).mean(axis=0),
            (d[..., 1] * d[..., 1]).mean(axis=0),
        ],
        axis=-1,
    )  # [T, N, 3]
    return mean.transpose(1, 0, 2), cov.transpose(1, 0, 2)


def encode_predictions(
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
    summary=False,
    track=None,
) -> bytes:
    """One tick of one scene -> msgpack bytes.

    ids: [N]; history_len: [N] observed ticks used; positions: [N, 2] last observed position;
    samples: [K, T, N, 2], the engine's layout, sent as trajectories [N, K, T, 2] (one track's
    samples contiguous) unless summary. track: keep only the track with this id (compared with
    ==, so the caller turns a selector's "7" into 7 where the ids are ints); absent ->
    MessageError("unknown_track").
    """
    message, samples = _prediction_message(
        scene, tick, stamp_s, dt_s, model_id, ids, history_len, positions, samples, track
    )
    return _pack_prediction(message, samples, summary)


def encode_full_and_summary(
    *, scene, tick, stamp_s, dt_s, model_id, ids, history_len, positions, samples
) -> tuple[bytes, bytes]:
    """Both forms of one tick's message, the mean and covariance computed once."""
    message, samples = _prediction_message(
        scene, tick, stamp_s, dt_s, model_id, ids, history_len, positions, samples, None
    )
    return _pack_prediction(message, samples, False), _pack_prediction(message, samples, True)


def _prediction_message(
    scene, tick, stamp_s, dt_s, model_id, ids, history_len, positions, samples, track
) -> tuple[dict, np.ndarray]:
    """Checked fields of a predictions message but ``summary`` and ``trajectories``."""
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
    mean, cov = summarize(samples)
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
    return message, samples


def _pack_prediction(message: dict, samples: np.ndarray, summary: bool) -> bytes:
    message = dict(message, summary=bool(summary))
    if not summary:
        message["trajectories"] = _f32_bin(samples.transpose(2, 0, 1, 3))
    return msgpack.packb(message, use_bin_type=True)


def decode_predictions(
    payload: bytes, *, max_bytes: int = 1 << 26, max_tracks: int = 10_000
) -> dict:
    """msgpack bytes -> dict of the message's fields; raises MessageError.

    Arrays are float64 numpy: position [N, 2], mean [N, T, 2], cov [N, T, 3], trajectories
    [N, K, T, 2] (None in a summary); history_len is an int64 array [N]. Step j of track i is at
    (tick + j + 1) * dt_s.
    """
    m = _unpack(payload, max_bytes, PREDICTIONS_SCHEMA)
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
    out = {
        "schema": PREDICTIONS_SCHEMA,
        "version": m["version"],
        "scene": _typed(m, "scene", str),
        "tick": _typed(m, "tick", int),
        "stamp_s": _number(m, "stamp_s"),
        "dt_s": _number(m, "dt_s"),
        "model": _typed(m, "model", str),
    }
    if out["dt_s"] <= 0:
        raise MessageError("bad_value", f"dt_s: must be > 0, got {_show(m['dt_s'])}", field="dt_s")
    T, K = _count(m, "pred_len"), _count(m, "samples")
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
    for i, h in enumerate(history):
        if type(h) is not int:
            raise MessageError(
                "wrong_type",
                f"history_len[{i}]: expected an int, got {_show(h)}",
                field="history_len",
            )
    summary = _optional(m, "summary", bool) or False
    N = len(ids)
    out.update(
        pred_len=T,
        samples=K,
        ids=ids,
        history_len=np.array(history, dtype=np.int64),
        position=_floats(m, "position", (N, 2), "2 per id"),
        mean=_floats(m, "mean", (N, T, 2), "2 per id and step"),
        cov=_floats(m, "cov", (N, T, 3), "3 per id and step"),
        trajectories=None,
        summary=summary,
    )
    if not summary:
        _require(m, "trajectories")
        out["trajectories"] = _floats(m, "trajectories", (N, K, T, 2), "2 per id, sample and step")
    return out


# ---- decoding helpers ---------------------------------------------------------------------


def _unpack(payload, max_bytes: int, schema: str) -> dict:
    """Size limit, msgpack, map, schema and version checks common to both messages."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
    size = memoryview(payload).nbytes
    if size > max_bytes:
        raise MessageError("too_large", f"payload: {size} bytes exceeds max_bytes={max_bytes}")
    try:
        # Limits default to the payload size, so a forged length cannot make it allocate more.
        m = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as exc:
        raise MessageError(
            "not_msgpack", f"payload: {type(exc).__name__}: {_truncate(str(exc))}"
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
    version = _typed(m, "version", int)
    if version not in SUPPORTED_VERSIONS:
        supported = ", ".join(str(v) for v in SUPPORTED_VERSIONS)
        raise MessageError(
            "unknown_version",
            f"version: {version} of {schema} is not "
            f"supported; this decoder reads version(s) {supported}",
            field="version",
        )
    return m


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


def _count(m: dict, name: str) -> int:
    value = _typed(m, name, int)
    if value < 1:
        raise MessageError("bad_value", f"{name}: must be >= 1, got {value}", field=name)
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
    for i, tid in enumerate(ids):
        if not _valid_id(tid):
            raise MessageError(
                "wrong_type",
                f"ids[{i}]: a track id is an int64 or a non-empty "
                f"str of <= {MAX_ID_BYTES} utf-8 bytes, got {_show(tid)}",
                field="ids",
            )
    return ids


def _valid_id(tid) -> bool:
    if type(tid) is int:
        return _INT64_MIN <= tid <= _INT64_MAX
    return type(tid) is str and 0 < len(tid.encode("utf-8", "surrogatepass")) <= MAX_ID_BYTES


def _floats(m: dict, name: str, shape: tuple, per: str) -> np.ndarray:
    """A bin of little-endian float32 or a flat array of numbers -> float64 array of shape."""
    value, count = m[name], math.prod(shape)
    if isinstance(value, bytes):
        if len(value) != 4 * count:
            raise MessageError(
                "bad_length",
                f"{name}: {len(value)} bytes, expected {4 * count} (float32, {per})",
                field=name,
            )
        array = np.frombuffer(value, dtype=_F32).astype(np.float64)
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


def _f32_bin(array: np.ndarray) -> bytes:
    with np.errstate(over="ignore"):  # a value beyond float32 becomes inf; decoders refuse it
        return np.asarray(array).astype(_F32).tobytes()  # C order, also when transposed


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
