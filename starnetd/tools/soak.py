"""Soak and fuzz as a benchmark (issue 11): hostile detections through a real daemon.

A daemon subprocess listens on a loopback endpoint. Two client sessions connect to it: one
streams a good scene (``good_tracks`` people on circles, frames stamped k * 0.4 s, sent on a
wall-clock schedule) and counts the ticks predicted for it; the other publishes ``messages``
hostile payloads over the categories of ``CATEGORIES`` on other scenes. A few of the hostile
messages go to the good scene's own key, sent by the streamer just after a tick's prediction
came back, of kinds the daemon must refuse without touching the scene (duplicate ids, NaN, a
stale stamp).

Accounting is on the daemon's status counters, not on a list of reasons: every message soak
published (the hostile ones and the good scene's frames) must show up in ``frames_received``,
and each received frame must end as accepted or rejected (``frames_accepted`` +
``frames_rejected``, whatever the reasons are called). Everything is published with BLOCK, so
Zenoh drops nothing on the way. The hostile publisher is paced (``_Pacer``) so that the daemon
has about ``chunk_s`` of its work queued, far less than its inbox holds and than a tick: the
good scene's frames do not wait long behind a backlog. A refusal for a full inbox, or by a
rate limit, would still be counted as a rejection.

The daemon's config is written here (``daemon_toml``) with keys that deploy/starnetd.toml
documents: a bounded scene table (``max_scenes``), a short ``scene_idle_s`` so that the churned
scene names are forgotten, and a small ``max_tracks`` because every scene preallocates its
track table (max_tracks x 4 KiB), which is what bounds the memory the scene churn can take.

RSS is the daemon's VmRSS (/proc/<pid>/status), read when it has processed everything sent so
far: once after the warm-up (the first ``warmup_fraction`` of the messages, which starts by
filling the scene table so the steady state is reached) and once at the end.
"""

from __future__ import annotations

import logging
import math
import os
import random
import signal
import subprocess
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from starnetd.config import KeysConfig, ZenohConfig
from starnetd.session import open_session
from starnetd.tools.bench_zenoh import daemon_status, spawn_daemon, wait_alive
from starnetd.tools.loopback import loopback_endpoint
from starnetd.wire.messages import DETECTIONS_SCHEMA, decode_predictions

log = logging.getLogger(__name__)

PROJECT = Path(__file__).resolve().parents[2]
DT_S = 0.4  # the checkpoints' tick; the good scene's frames are stamped on it
INSTANCE = "soak"
KEYS = KeysConfig()  # the daemon's default keys, which the soak runs against
DET = KEYS.detections_prefix
GOOD_SCENE = "soak/good"
SCENE_NAMES = 10_000  # distinct churned scene names at most (issue 11)
CHURN_IDS_PER_FRAME = 40
# The payloads of a category go to this many scenes, so that each scene gets tens of frames a
# second, not hundreds: the daemon's per-scene rate limit would otherwise refuse most of them
# before its decoder sees them, and the soak would fuzz the rate limiter only.
KEYS_PER_CATEGORY = 8
MAX_SCENES = 64
SCENE_IDLE_S = 2.0  # the daemon forgets a scene silent this long (and so its probe scenes)
# A churn scene holds up to 240 live tracks: the last 5 frames' 40 ids each (a track times out
# after 5 unseen ticks) and the new frame's 40.
MAX_TRACKS = 256

# Share of the hostile messages per category. Per message, id_churn sends 40 fresh track ids
# (1,000,000 ids at N = 1,000,000) and scene_names cycles through up to 10,000 names.
CATEGORIES = {
    "random_bytes": 0.18,
    "truncated": 0.15,
    "deep_nesting": 0.05,
    "huge_arrays": 0.04,
    "oversize": 0.001,  # payloads over max_message_bytes (1 MiB): rare, they are big to send
    "wrong_types": 0.18,
    "bad_schema": 0.093,
    "bad_length": 0.06,
    "non_finite": 0.12,
    "duplicate_ids": 0.06,
    "time_travel": 0.03,
    "scene_names": 0.011,  # 10,000 names at N = 1,000,000 (one in ten gets a second frame)
    "id_churn": 0.025,
}


@dataclass(frozen=True)
class SoakConfig:
    messages: int = 20_000  # hostile messages
    seed: int = 0
    model_path: str = "models/best.pt"
    good_tracks: int = 20
    good_frame_s: float = DT_S  # wall-clock seconds between two good frames (real time: dt)
    chunk_s: float = 0.05  # the daemon's work queued from the hostile publisher, seconds
    warmup_fraction: float = 0.1
    drain_timeout_s: float = 60.0  # for the daemon to process what it was sent
    # the good scene streams on after the hostile messages until it has sent this many frames:
    # a fast CPU got through 20,000 of them within 7 good frames (2.8 s), too few ticks to judge
    min_good_frames: int = 0


def daemon_toml() -> str:
    """The daemon's config for the soak: only keys of deploy/starnetd.toml."""
    return (
        f'instance = "{INSTANCE}"\n'
        "max_message_bytes = 1048576\n"
        f"max_scenes = {MAX_SCENES}\n"
        "inbox_frames = 4096\n"
        f"scene_idle_s = {SCENE_IDLE_S}\n"
        "log_every_s = 10.0\n"
        "torch_threads = 1\n"
        "workers = 1\n"
        "[engine]\n"
        f"max_tracks = {MAX_TRACKS}\n"
        "min_obs = 2\n"
        "track_timeout_s = 2.0\n"
    )


# ---- the daemon -------------------------------------------------------------------------------


class SoakDaemon:
    """``starnetd run`` as a subprocess on a fresh loopback endpoint, with the soak's config
    (tools/bench_zenoh.DaemonProcess starts its own with a fixed config file)."""

    def __init__(self, model_path: str, workdir: Path):
        self.endpoint = loopback_endpoint()
        config = workdir / "soak-daemon.toml"
        config.write_text(daemon_toml())
        self.log_path = workdir / "daemon.log"
        self._log = self.log_path.open("w")
        self.proc = spawn_daemon(model_path, self.endpoint, config, stdout=self._log)

    def connect(self) -> zenoh.Session:
        return open_session(ZenohConfig(connect=(self.endpoint,), listen=("tcp/127.0.0.1:0",)))

    def wait_alive(self, session: zenoh.Session, timeout_s: float = 90.0) -> None:
        if not wait_alive(session, INSTANCE, self.proc, timeout_s):
            raise RuntimeError(f"the soak daemon did not start:\n{self.log_tail()}")

    def status(self, session: zenoh.Session, timeout_s: float = 3.0) -> dict | None:
        """The daemon's status, or None if it does not answer."""
        return daemon_status(session, INSTANCE, timeout_s)

    def rss_mb(self) -> dict:
        """VmRSS and VmHWM (peak) of the daemon process, MiB."""
        out = {}
        with open(f"/proc/{self.proc.pid}/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in ("VmRSS", "VmHWM"):
                    out[key] = int(value.split()[0]) / 1024  # kB
        return out

    def cpu_s(self) -> float:
        """CPU seconds (user + system) the daemon has used."""
        with open(f"/proc/{self.proc.pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_errors(self, most: int = 5) -> dict[str, int]:
        """The exceptions in the daemon's log (a traceback's last line), most frequent first."""
        self._log.flush()
        found: Counter = Counter()
        for line in self.log_path.read_text(errors="replace").splitlines():
            head = line.split(":", 1)[0]
            if head.endswith(("Error", "Exception")) and head.isidentifier():
                found[line[:160]] += 1
        return dict(found.most_common(most))

    def log_tail(self, lines: int = 20) -> str:
        self._log.flush()
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()


# ---- hostile payloads -------------------------------------------------------------------------


def _pack(m) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


def _det(stamp_s=0.0, ids=(1, 2), xy=None, **extra) -> dict:
    """A detections map; xy defaults to a float32 bin of 2 numbers per id."""
    if xy is None:
        xy = np.arange(2 * len(ids), dtype="<f4").tobytes()
    m = {"schema": DETECTIONS_SCHEMA, "version": 1, "stamp_s": stamp_s, "ids": list(ids), "xy": xy}
    m.update(extra)
    return m


def _raw_map(**raw: bytes) -> bytes:
    """A msgpack map whose values are given as raw msgpack bytes (to nest what packb won't)."""
    assert len(raw) <= 15
    return bytes([0x80 | len(raw)]) + b"".join(_pack(k) + v for k, v in raw.items())


def _f32(values) -> bytes:
    return np.asarray(values, dtype="<f4").tobytes()


def _stateless_pools(rng: random.Random) -> dict[str, list[bytes]]:
    """Payloads whose effect does not depend on what the daemon saw before."""
    good = [_pack(_det(0.4 * i, range(n))) for i, n in enumerate((0, 1, 5, 20, 100))]
    header = {k: _pack(v) for k, v in _det().items()}
    deep = []
    for depth in (64, 511, 1023, 1024, 1025, 4096, 100_000):
        deep.append(b"\x91" * depth + b"\xc0")  # arrays in arrays
        deep.append(b"\x81\xa1k" * depth + b"\xc0")  # maps in maps
        deep.append(_raw_map(**{**header, "ids": b"\x91" * depth + b"\x01"}))
        deep.append(_raw_map(**{**header, "xy": b"\x81\xa1k" * depth + b"\xc0"}))
    forged = [b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff"]
    forged += [b"\xdb\xff\xff\xff\xff", b"\xdc\xff\xff"]
    huge = forged + [_raw_map(**{**header, "ids": f}) for f in forged]
    huge += [_raw_map(**{**header, "xy": f}) for f in forged]
    for n in (MAX_TRACKS + 1, 1000, 20_000, 100_000):
        huge.append(_pack(_det(ids=range(n))))  # more ids than max_tracks
    huge.append(_pack(_det(ids=[1], xy=_f32(np.zeros(200_000)))))
    huge.append(_pack(_det(ids=[1], xy=[0.0] * 100_000)))
    huge.append(_pack(_det(ids=[1], xy=[0.0, 0.0], pad=[0] * 200_000)))  # unknown key, accepted
    oversize = [_pack(_det(pad=b"\x00" * (1 << 20))), b"\x00" * ((1 << 20) + 1)]
    wrong = [
        _pack(m)
        for m in (
            [1, 2, 3],
            "a string",
            None,
            1.5,
            b"bin",
            True,
            {1: 2},
            _det(stamp_s="noon"),
            _det(stamp_s=None),
            _det(stamp_s=True),
            _det(stamp_s=[1.0]),
            _det(stamp_s={"s": 1}),
            {**_det(), "ids": {"a": 1}},
            {**_det(), "ids": "abc"},
            {**_det(), "ids": 5},
            _det(ids=[1.5, 2.5]),
            _det(ids=[True, False]),
            _det(ids=[None, 1]),
            _det(ids=[[1], [2]]),
            _det(ids=["", "x"]),
            _det(ids=["x" * 65, "y"]),
            _det(ids=[2**64 - 1, 1]),
            _det(ids=[b"id", 1]),
            {**_det(), "xy": "0,0,1,1"},
            {**_det(), "xy": 5},
            {**_det(), "xy": {"x": 1}},
            {**_det(), "xy": [1, "a", 2, 3]},
            {**_det(), "xy": [None, None, None, None]},
            {**_det(), "xy": [True, 1, 2, 3]},
            {**_det(), "version": "1"},
            {**_det(), "version": 1.0},
            {**_det(), "version": True},
            {**_det(), "frame": 5},
            {**_det(), "seq": "x"},
            {**_det(), "source": 7},
        )
    ]
    schema = [
        _pack(m)
        for m in (
            {**_det(), "schema": "starnet.predictions"},
            {**_det(), "schema": ""},
            {**_det(), "schema": 5},
            {**_det(), "schema": None},
            {**_det(), "schema": b"starnet.detections"},
            {**_det(), "version": 2},
            {**_det(), "version": 0},
            {**_det(), "version": -1},
            {**_det(), "version": 2**63 - 1},
            {k: v for k, v in _det().items() if k != "schema"},
            {k: v for k, v in _det().items() if k != "version"},
            {k: v for k, v in _det().items() if k != "stamp_s"},
            {k: v for k, v in _det().items() if k != "ids"},
            {k: v for k, v in _det().items() if k != "xy"},
            {},
        )
    ]
    length = [
        _pack(m)
        for m in (
            _det(xy=[0.0, 1.0, 2.0]),
            _det(xy=b"\x00" * 7),
            _det(xy=b""),
            _det(xy=[]),
            _det(ids=[], xy=[0.0, 0.0]),
            _det(ids=range(3), xy=_f32(np.zeros(4))),
        )
    ]
    nan, inf = float("nan"), float("inf")
    non_finite = [
        _pack(m)
        for m in (
            _det(xy=_f32([nan, 0, 1, 1])),
            _det(xy=_f32([0, inf, 1, 1])),
            _det(xy=_f32([0, 0, 1, -inf])),
            _det(xy=[nan, 0.0, 1.0, 1.0]),
            _det(xy=[0.0, inf, 1.0, 1.0]),
            _det(xy=[0.0, 0.0, -inf, 1.0]),
            _det(stamp_s=nan),
            _det(stamp_s=inf),
            _det(stamp_s=-inf),
            _det(xy=[1e6, 0.0, 1.0, 1.0]),  # finite but absurd: the engine's check
            _det(xy=[0.0, -1e300, 1.0, 1.0]),
            _det(xy=_f32([3e38, 0, 1, 1])),
        )
    ]
    duplicate = [
        _pack(m)
        for m in (
            _det(ids=[1, 1]),
            _det(ids=[1, 2, 3, 2]),
            _det(ids=["a", "a"]),
            _det(ids=[5] * 50),
            _det(ids=[7, "7", 7]),
        )
    ]
    random_bytes = [
        rng.randbytes(rng.choice((0, 1, 2, 3, 8, 64, 512, rng.randrange(4096)))) for _ in range(256)
    ]
    truncated = []
    for _ in range(256):
        whole = rng.choice(good[1:])
        truncated.append(whole[: rng.randrange(1, len(whole))])
    return {
        "random_bytes": random_bytes,
        "truncated": truncated,
        "deep_nesting": deep,
        "huge_arrays": huge,
        "oversize": oversize,
        "wrong_types": wrong,
        "bad_schema": schema,
        "bad_length": length,
        "non_finite": non_finite,
        "duplicate_ids": duplicate,
    }


# Time travel: what happens to a scene's clock, and how often.
_TIME_EVENTS = (
    ("forward", 0.5),
    ("stale", 0.1),
    ("same", 0.1),
    ("far_back", 0.1),  # beyond reset_backward_s: the scene restarts
    ("far_forward", 0.1),
    ("extreme", 0.1),
)
_EXTREME_STAMPS = (
    1e300,
    -1e300,
    1e18,
    -1e18,
    1.7976931348623157e308,
    -1.7976931348623157e308,
    5e-324,
    -0.0,
    2.0**53,
)


class Fuzzer:
    """Hostile (key, payload) pairs, deterministic for a seed."""

    def __init__(self, seed: int, messages: int):
        self.rng = random.Random(seed)
        self.pools = _stateless_pools(self.rng)
        self.names = min(SCENE_NAMES, max(1, round(messages * CATEGORIES["scene_names"])))
        self._name_visits = 0
        self._second_visit: int | None = None  # a name to send its second frame to
        self._churn_stamp = [0.0] * 4
        self._next_id = 0
        self.track_ids_churned = 0
        self._tt_stamp = [0.0] * 8
        self._tt_ids = 10
        self._names, self._weights = zip(*CATEGORIES.items(), strict=True)

    def categories(self, n: int) -> list[str]:
        return self.rng.choices(self._names, self._weights, k=n)

    def fill_scene_table(self) -> list[tuple[str, str, bytes]]:
        """The warm-up's first messages: a valid frame on each scene key of the stateless
        categories whose payloads can reach an engine, one on each churn and time-travel
        scene, then max_scenes scene names: the scene table's steady state. (Sent the other
        way round, the names would fill the table and the engines' own checks would never see
        a duplicate id or an absurd coordinate.)"""
        early = -1.0  # before the pools' stamps (0 s on), so that those are not refused as stale
        out = [
            ("scene_fill", f"{DET}/soak/{category}/{i}", _pack(_det(early, [1], _f32([0, 0]))))
            for category in ("duplicate_ids", "non_finite", "huge_arrays")
            for i in range(KEYS_PER_CATEGORY)
        ]
        out += [("id_churn", *self._id_churn(c)) for c in range(len(self._churn_stamp))]
        out += [("time_travel", *self._time_travel(s, "forward")) for s in range(8)]
        return out + [self.message("scene_names") for _ in range(MAX_SCENES)]

    def message(self, category: str) -> tuple[str, str, bytes]:
        """-> (category, key, payload)."""
        pool = self.pools.get(category)
        if pool is not None:
            key = f"{DET}/soak/{category}/{self.rng.randrange(KEYS_PER_CATEGORY)}"
            return category, key, self.rng.choice(pool)
        return category, *getattr(self, f"_{category}")()

    def _scene_names(self) -> tuple[str, bytes]:
        # Every tenth name gets a second frame one tick later: that one is predicted, so the
        # daemon declares a publisher for the scene too, and must let it go when it forgets it.
        if self._second_visit is not None:
            i, self._second_visit = self._second_visit, None
            epoch, second = self._name_visits // self.names, True
        else:
            i = self._name_visits % self.names
            epoch, second = self._name_visits // self.names, False
            self._name_visits += 1
            if i % 10 == 0:
                self._second_visit = i
        stamp = 100.0 * epoch + (DT_S if second else 0.0)
        xy = _f32([1.0 + 0.1 * second, 2.0])
        return f"{DET}/soak/names/{i}", _pack(_det(stamp, [1], xy))

    def _id_churn(self, c: int | None = None) -> tuple[str, bytes]:
        if c is None:
            c = self.rng.randrange(len(self._churn_stamp))
        self._churn_stamp[c] += DT_S
        first = self._next_id
        self._next_id += CHURN_IDS_PER_FRAME
        self.track_ids_churned += CHURN_IDS_PER_FRAME
        ids: list = list(range(first, first + CHURN_IDS_PER_FRAME))
        if c == 3:
            ids = [f"person-{i}" for i in ids]
        xy = _f32([self.rng.uniform(-20.0, 20.0) for _ in range(2 * len(ids))])
        return f"{DET}/soak/churn/{c}", _pack(_det(self._churn_stamp[c], ids, xy))

    def _time_travel(self, s: int | None = None, event: str | None = None) -> tuple[str, bytes]:
        if s is None:
            s = self.rng.randrange(len(self._tt_stamp))
        if event is None:
            event = self.rng.choices(*zip(*_TIME_EVENTS, strict=True))[0]
        last = self._tt_stamp[s]
        stamp = {
            "forward": last + DT_S,
            "stale": last - 0.2,
            "same": last,
            "far_back": last - 1000.0,
            "far_forward": last + 1e5,
            "extreme": self.rng.choice(_EXTREME_STAMPS),
        }[event]
        if math.isfinite(stamp) and abs(stamp) < 1e12:
            self._tt_stamp[s] = stamp
        # Scene 0 keeps its ids, so its clock jumps reach the decoder; the others change
        # theirs every frame (cheap: a track with one observation is not decoded).
        if s == 0:
            ids = [1, 2]
        else:
            ids = [self._tt_ids, self._tt_ids + 1]
            self._tt_ids += 2
        return f"{DET}/soak/time/{s}", _pack(_det(stamp, ids, _f32([0.0, 0.0, 1.0, 1.0])))


# ---- the good scene ---------------------------------------------------------------------------


def good_frame(k: int, tracks: int) -> bytes:
    """Frame k of the good scene: ``tracks`` people walking circles at about 1.2 m/s."""
    i = np.arange(tracks)
    radius = 3.0 + 0.5 * i
    angle = 1.2 * k * DT_S / radius + i
    xy = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
    return _pack(_det(k * DT_S, range(tracks), _f32(xy)))


def good_key_hostile(k: int, tracks: int) -> bytes:
    """A message on the good scene's key that must be refused without touching the scene:
    duplicate ids (stamped after the last frame), NaN, or a stamp from the past."""
    kind = k % 3
    if kind == 0:
        return _pack(_det(k * DT_S + 0.1, [0, 1, 0], _f32(np.zeros(6))))
    if kind == 1:
        xy = np.zeros((tracks, 2))
        xy[tracks // 2, 0] = np.nan
        return _pack(_det(k * DT_S + 0.1, range(tracks), _f32(xy)))
    return _pack(_det(k * DT_S - 0.2, range(tracks), _f32(np.zeros((tracks, 2)))))


class _Budget:
    """The N hostile messages, claimed by two threads; counts every message published."""

    def __init__(self, hostile: int):
        self.hostile = hostile
        self.claimed = 0
        self.sent = 0  # everything published to the daemon: hostile and good
        self.by_category: Counter = Counter()
        self._lock = threading.Lock()

    def claim(self, n: int) -> int:
        with self._lock:
            n = min(n, self.hostile - self.claimed)
            self.claimed += n
            return n

    def count(self, category: str | None, n: int = 1) -> None:
        with self._lock:
            self.sent += n
            if category:
                self.by_category[category] += n


class GoodStream:
    """Streams the good scene on a wall-clock schedule and collects its predicted ticks."""

    def __init__(self, session: zenoh.Session, cfg: SoakConfig, budget: _Budget):
        self.cfg, self.budget = cfg, budget
        self.pub = session.declare_publisher(
            f"{DET}/{GOOD_SCENE}", congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.frames = 0
        self.sent_ns: dict[int, int] = {}
        self.latency_ms: list[float] = []
        self.ticks: set[int] = set()
        self.bad_predictions = 0
        self._cond = threading.Condition()
        self.stop = threading.Event()
        self.sub = session.declare_subscriber(KEYS.prediction_key(GOOD_SCENE), self._on_prediction)
        self.thread = threading.Thread(target=self._run, name="soak-good", daemon=True)

    def _on_prediction(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        try:
            tick = decode_predictions(sample.payload.to_bytes()).tick
        except Exception:
            self.bad_predictions += 1
            return
        with self._cond:
            if tick in self.sent_ns and tick not in self.ticks:
                self.latency_ms.append((now - self.sent_ns[tick]) / 1e6)
            self.ticks.add(tick)
            self._cond.notify_all()

    def _run(self) -> None:
        start = time.monotonic()
        k = 0
        while not self.stop.is_set():
            with self._cond:
                self.sent_ns[k] = time.monotonic_ns()
            self.pub.put(good_frame(k, self.cfg.good_tracks))
            self.budget.count(None)
            self.frames = k + 1
            due = start + (k + 1) * self.cfg.good_frame_s
            # Once tick k is predicted (tick 0 has one observation), one hostile message on
            # this key, ahead of frame k + 1 in the daemon's queue so that it cannot make the
            # daemon skip a decode of this scene.
            ready = k > 0 and self.wait_tick(k, due - 0.05 * self.cfg.good_frame_s)
            if ready and self.budget.claim(1):
                self.pub.put(good_key_hostile(k, self.cfg.good_tracks))
                self.budget.count("good_scene_key")
            delay = due - time.monotonic()
            if delay > 0:
                self.stop.wait(delay)
            k += 1

    def wait_tick(self, tick: int, until: float) -> bool:
        """Until ``tick`` is predicted (True) or the monotonic time ``until`` (False)."""
        with self._cond:
            while tick not in self.ticks:
                left = until - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def wait_last(self, timeout_s: float) -> None:
        """Until the last frame's tick is predicted, or timeout_s."""
        self.wait_tick(self.frames - 1, time.monotonic() + timeout_s)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(30)
        self.sub.undeclare()
        self.pub.undeclare()


# ---- the run ----------------------------------------------------------------------------------


class DaemonGone(RuntimeError):
    pass


class _Pacer:
    """Keeps the daemon's backlog of soak's messages short, in time rather than in messages.

    After each chunk of hostile messages comes a probe: a frame on one of the probe scenes that
    the daemon predicts (one track, consecutive ticks). Its prediction means the daemon has
    processed everything sent before it, at once (the status is refreshed only every 0.2 s
    under load). At most ``depth`` chunks are in flight, and the chunk size follows the probes'
    round trip so that a chunk takes about ``chunk_s`` to process, whatever the machine's speed:
    the good scene's frames then wait about depth x chunk_s at most behind hostile ones.

    The probe scenes take turns, and one takes a frame at most every DT_S of wall clock, so
    that its stamps, a tick apart, run no faster than real time: faster, the daemon holds them
    (max_clock_lead_s), and each probe waited for in vain stalled the soak for a second (about
    1,000 messages/s). Eight of them: a chunk takes about chunk_s, so each comes round every
    0.4 to 0.8 s, well within SCENE_IDLE_S. One silent longer (a stall) may be forgotten by the
    daemon, and its next frame, a first observation, is not predicted. Where a probe is not
    predicted (that, or the daemon rate-limits it), the status counters decide instead.
    """

    PROBES = tuple(f"soak/probe/{i}" for i in range(8))
    COLD_S = 0.75 * SCENE_IDLE_S  # a probe scene silent this long may be forgotten

    def __init__(self, daemon, session, hostile_session, budget, chunk_s=0.05, depth=1):
        self.daemon, self.session, self.budget = daemon, session, budget
        self.chunk_s, self.depth = chunk_s, depth
        self.chunk = 5  # grown from the probes' round trips (the warm-up's first ones are heavy)
        self.chunks: list[int] = []
        self.fallbacks = 0  # probes not predicted: the status decided
        self.base = self.status()
        n = len(self.PROBES)
        self._ticks = [-1] * n  # each probe scene's latest tick predicted
        self._arrived = [0.0] * n  # when each probe scene's latest prediction came
        self._sent_tick = [-1] * n  # each probe scene's latest tick sent
        self._put_at = [-math.inf] * n  # when it was sent
        self._cond = threading.Condition()
        self._pubs = [
            hostile_session.declare_publisher(
                f"{DET}/{scene}", congestion_control=zenoh.CongestionControl.BLOCK
            )
            for scene in self.PROBES
        ]
        self._sub = session.declare_subscriber(
            KEYS.prediction_key("soak/probe/*"), self._on_prediction
        )
        self._turn = 0  # the probe scene whose turn it is
        # (probe scene, its tick, messages sent, at, whether a prediction is expected)
        self._in_flight: list[tuple[int, int, int, float, bool]] = []
        for _ in self.PROBES:  # before the scene table fills: tick 0, one observation each
            self._put_probe()
        self._in_flight.clear()

    def _on_prediction(self, sample: zenoh.Sample) -> None:
        scene = KEYS.scene_of_prediction(str(sample.key_expr))
        try:
            tick = decode_predictions(sample.payload.to_bytes()).tick
        except Exception:
            return
        with self._cond:
            i = self.PROBES.index(scene)
            if tick > self._ticks[i]:
                self._ticks[i], self._arrived[i] = tick, time.monotonic()
            self._cond.notify_all()

    def _put_probe(self) -> None:
        scene = self._turn
        self._turn = (scene + 1) % len(self.PROBES)
        wait = self._put_at[scene] + DT_S - time.monotonic()
        if wait > 0:  # chunks faster than DT_S / len(PROBES)
            time.sleep(wait)
        now = time.monotonic()
        warm = now - self._put_at[scene] < self.COLD_S
        tick = self._sent_tick[scene] = self._sent_tick[scene] + 1
        self._put_at[scene] = now
        self._pubs[scene].put(_pack(_det(tick * DT_S, [1], _f32([0.1 * tick, 0.0]))))
        self.budget.count("probe")
        self._in_flight.append((scene, tick, self.budget.sent, now, warm))

    def status(self) -> dict:
        status = self.daemon.status(self.session) if self.daemon.alive() else None
        if status is None:
            raise DaemonGone("the daemon stopped answering status queries")
        return status

    def delta(self, status: dict, key: str) -> int:
        return status.get(key, 0) - self.base.get(key, 0)

    def done(self, status: dict) -> int:
        """Messages the daemon has finished with since the start: accepted, rejected, held
        (far from their scene's clock: a later frame takes or refuses them), or lost to an
        internal error (which the figures then show as unaccounted)."""
        return sum(
            self.delta(status, k)
            for k in ("frames_accepted", "frames_rejected", "frames_held", "internal_errors")
        )

    def after_chunk(self, timeout_s: float) -> None:
        """Send a probe; wait until at most ``depth - 1`` chunks are in flight; adapt the
        chunk size to the probes' round trip."""
        self._put_probe()
        while len(self._in_flight) >= self.depth:
            scene, tick, sent, at, expected = self._in_flight.pop(0)
            deadline = time.monotonic() + timeout_s
            with self._cond:
                if expected:  # (a first observation is not predicted)
                    self._cond.wait_for(lambda: self._ticks[scene] >= tick, 1.0)  # noqa: B023
                predicted = self._ticks[scene] >= tick
                arrived = self._arrived[scene]
            if not predicted:
                self.fallbacks += 1
            while not predicted:
                if self.done(self.status()) >= sent:
                    break
                if time.monotonic() > deadline:
                    raise DaemonGone(f"the daemon processed nothing for {timeout_s:.0f} s")
                time.sleep(0.1)
            else:
                rtt = arrived - at  # the work queued ahead of the probe: ~depth chunks
                target = self.depth * self.chunk_s
                factor = min(2.0, target / max(rtt, 1e-3))
                self.chunk = int(min(500, max(5, self.chunk * factor)))
        self.chunks.append(self.chunk)

    def drain(self, timeout_s: float) -> dict:
        """Until the daemon has received and finished everything sent; -> its status. Stops
        early when nothing moves for 2 s with the inbox empty (a frame lost inside the daemon:
        the figures show it)."""
        deadline = time.monotonic() + timeout_s
        last, still_since = None, time.monotonic()
        while True:
            status = self.status()
            received = self.delta(status, "frames_received")
            now = (received, self.done(status))
            if received >= self.budget.sent and now[1] >= received:
                return status
            if now != last:
                last, still_since = now, time.monotonic()
            idle = status.get("inbox", {}).get("depth", 1) == 0
            if (idle and time.monotonic() - still_since > 2.0) or time.monotonic() > deadline:
                return status
            time.sleep(0.05)

    def close(self) -> None:
        self._sub.undeclare()
        for pub in self._pubs:
            pub.undeclare()


def run_soak(cfg: SoakConfig, progress: Callable[[str], None] = log.info) -> dict:
    """Start a daemon, stream the good scene, send cfg.messages hostile messages; -> figures."""
    model = Path(cfg.model_path)
    if not model.is_absolute():
        model = PROJECT / model
    if not model.exists():
        raise FileNotFoundError(f"model {model} not found")
    with tempfile.TemporaryDirectory(prefix="starnetd-soak-") as tmp:
        daemon = SoakDaemon(str(model), Path(tmp))
        sessions: list[zenoh.Session] = []
        good = None
        try:
            sessions.append(daemon.connect())
            daemon.wait_alive(sessions[0])
            sessions.append(daemon.connect())  # the hostile publisher's own session
            budget = _Budget(cfg.messages)
            good = GoodStream(sessions[0], cfg, budget)
            return _soak(cfg, daemon, sessions[0], sessions[1], good, budget, progress)
        finally:
            if good is not None:
                good.close()
            for s in sessions:
                s.close()
            daemon.close()


def _soak(cfg, daemon, good_session, hostile_session, good, budget, progress) -> dict:
    fuzzer = Fuzzer(cfg.seed, cfg.messages)
    pacer = _Pacer(daemon, good_session, hostile_session, budget, chunk_s=cfg.chunk_s)
    publishers: dict[str, zenoh.Publisher] = {}

    def publish(key: str, payload: bytes) -> None:
        if key.startswith(f"{DET}/soak/names/"):  # 10,000 names: one-shot puts
            hostile_session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            return
        pub = publishers.get(key)
        if pub is None:
            pub = publishers[key] = hostile_session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        pub.put(payload)

    started, cpu_start = time.monotonic(), daemon.cpu_s()
    good.thread.start()
    if not good.wait_tick(1, time.monotonic() + 60.0):  # the good scene holds its table slot
        raise DaemonGone(f"the good scene was not predicted:\n{daemon.log_tail()}")
    warmup = max(MAX_SCENES, int(cfg.messages * cfg.warmup_fraction))
    rss_warm = None
    pending = fuzzer.fill_scene_table()  # the warm-up starts by filling the scene table
    status, died = None, None
    next_report = 0.1
    try:
        while n := budget.claim(pacer.chunk):
            batch, pending = pending[:n], pending[n:]
            batch += [fuzzer.message(c) for c in fuzzer.categories(n - len(batch))]
            for category, key, payload in batch:
                publish(key, payload)
                budget.count(category)
            pacer.after_chunk(cfg.drain_timeout_s)
            if rss_warm is None and budget.claimed >= warmup:
                pacer.drain(cfg.drain_timeout_s)
                rss_warm = daemon.rss_mb()
                progress(f"warm-up: {budget.claimed} messages, RSS {rss_warm['VmRSS']:.1f} MB")
            if budget.claimed >= next_report * cfg.messages:
                progress(f"{budget.claimed} / {cfg.messages} hostile messages sent")
                next_report += 0.1
        deadline = time.monotonic() + cfg.min_good_frames * cfg.good_frame_s + 30.0
        while good.frames < cfg.min_good_frames and time.monotonic() < deadline:
            if good.stop.wait(cfg.good_frame_s / 4):
                break
        good.stop.set()
        good.thread.join(30)
        good.wait_last(10.0)
        status = pacer.drain(cfg.drain_timeout_s)
    except DaemonGone as exc:
        died = str(exc)
        good.stop.set()
    finally:
        pacer.close()
    elapsed = time.monotonic() - started
    alive = daemon.alive() and daemon.status(good_session) is not None
    rss_end = daemon.rss_mb() if daemon.alive() else None
    out = _figures(fuzzer, budget, good, pacer.base, status, alive, rss_warm, rss_end, elapsed)
    if daemon.alive():
        out["daemon_cpu_s"] = round(daemon.cpu_s() - cpu_start, 1)
    out["chunk_mean"] = round(float(np.mean(pacer.chunks)), 1) if pacer.chunks else None
    out["probe_fallbacks"] = pacer.fallbacks
    out["config"] = asdict(cfg) | {"daemon_toml": daemon_toml()}
    out["daemon_exceptions"] = daemon.log_errors()
    if died or not alive:
        out.update(died=died, daemon_log=daemon.log_tail())
    return out


def _figures(fuzzer, budget, good, base, status, alive, rss_warm, rss_end, elapsed) -> dict:
    out: dict = {
        "messages": budget.sent,
        "hostile": budget.claimed,
        "good_frames": good.frames,
        "sent_by_category": dict(sorted(budget.by_category.items())),
        "scene_names": fuzzer.names,
        "track_ids_churned": fuzzer.track_ids_churned,
    }
    if status is not None:
        rejected = Counter(status["rejected_by_reason"])
        rejected.subtract(base["rejected_by_reason"])
        out.update(
            frames_received=status["frames_received"] - base["frames_received"],
            accepted=status["frames_accepted"] - base["frames_accepted"],
            rejected={k: v for k, v in sorted(rejected.items()) if v},
            rejected_total=status["frames_rejected"] - base["frames_rejected"],
            internal_errors=status.get("internal_errors", 0) - base.get("internal_errors", 0),
            skipped_decodes=status["skipped_decodes"] - base["skipped_decodes"],
            # far from their scene's clock, neither taken nor refused yet
            held=status["frames_held"] - base["frames_held"],
        )
        out["unaccounted"] = out["messages"] - out["accepted"] - out["rejected_total"] - out["held"]
    expected = range(1, good.frames)  # tick 0: one observation, nothing to predict
    predicted = sum(1 for t in expected if t in good.ticks)
    missed = [t for t in expected if t not in good.ticks]
    lat = np.array(good.latency_ms) if good.latency_ms else np.array([np.nan])
    out.update(
        good_ticks_expected=len(expected),
        good_ticks_predicted=predicted,
        good_ticks_predicted_ratio=predicted / max(1, len(expected)),
        good_ticks_missed=missed[:20],
        good_predictions_undecodable=good.bad_predictions,
        good_latency_ms={
            "p50": float(np.percentile(lat, 50)),
            "p99": float(np.percentile(lat, 99)),
            "max": float(np.max(lat)),
        },
        rss_warm_mb=rss_warm and round(rss_warm["VmRSS"], 1),
        rss_end_mb=rss_end and round(rss_end["VmRSS"], 1),
        rss_peak_mb=rss_end and round(rss_end["VmHWM"], 1),
        rss_growth_mb=(
            round(rss_end["VmRSS"] - rss_warm["VmRSS"], 1) if rss_end and rss_warm else None
        ),
        alive=bool(alive),
        elapsed_s=round(elapsed, 1),
        hostile_per_s=round(budget.claimed / max(elapsed, 1e-9)),
    )
    out["targets"] = targets(out)
    return out


def targets(r: dict) -> dict:
    """Issue 11's targets (set at N = 1,000,000) against this run's figures."""
    return {
        "alive": r["alive"],
        "accepted + rejected + held = messages": r.get("unaccounted") == 0
        and r.get("frames_received") == r["messages"],
        "good ticks >= 99.9 % predicted": r["good_ticks_predicted_ratio"] >= 0.999,
        "RSS growth <= 20 MB": r["rss_growth_mb"] is not None and r["rss_growth_mb"] <= 20.0,
    }


def format_summary(r: dict) -> str:
    lines = [
        f"messages {r['messages']} ({r['hostile']} hostile, {r['good_frames']} good frames) "
        f"in {r['elapsed_s']} s ({r['hostile_per_s']} hostile/s)",
        f"received {r.get('frames_received')}, accepted {r.get('accepted')}, "
        f"rejected {r.get('rejected_total')}, held {r.get('held')}, "
        f"unaccounted {r.get('unaccounted')}, "
        f"internal errors {r.get('internal_errors')}",
        "rejected by reason: "
        + ", ".join(f"{k} {v}" for k, v in (r.get("rejected") or {}).items()),
        f"good scene: {r['good_ticks_predicted']} / {r['good_ticks_expected']} ticks predicted "
        f"({100 * r['good_ticks_predicted_ratio']:.2f} %), latency p50 "
        f"{r['good_latency_ms']['p50']:.1f} ms, p99 {r['good_latency_ms']['p99']:.1f} ms",
        f"RSS {r['rss_warm_mb']} MB after warm-up, {r['rss_end_mb']} MB at the end "
        f"(growth {r['rss_growth_mb']} MB, peak {r['rss_peak_mb']} MB); alive {r['alive']}",
    ]
    if r["good_ticks_missed"]:
        lines.append(f"good ticks not predicted: {r['good_ticks_missed']}")
    lines += [f"daemon log: {n} x {line}" for line, n in r.get("daemon_exceptions", {}).items()]
    lines.append("targets (issue 11, set at N = 1,000,000):")
    lines += [f"- {name}: {'met' if ok else 'not met'}" for name, ok in r["targets"].items()]
    return "\n".join(lines)
