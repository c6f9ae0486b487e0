"""The streaming engine: frames of one scene in, one batched StarNet step per tick out.

No transport here. A frame is (timestamp in seconds, [(track_id, x, y), ...] in metres).
Timestamps decide everything; the model's tick is the checkpoint's dt.

Ticks. Tick k is at k * dt. It fires when a frame at or past it arrives. Positions at the tick
are the frame's own when the frame is on the tick, else the linear interpolation between the
frames around it (for tracks in both, when they are at most max_gap_ticks + 1 ticks apart).

State, so that a tick costs one batched encoder call and one batched decoder rollout:
* per scene, ``obs_len`` staggered *hub streams* in a ring: the stream in slot ``s % obs_len``
  started at tick s, is centred on the centroid of everyone observed at tick s, and lives
  obs_len ticks (model/starnet.py explains why this is StarNet's causal normalisation);
* per track, one encoder state per live stream (``[obs_len, hidden]``): the row of stream s has
  consumed the track's observations from tick s on. A track whose history at tick T is L ticks
  long (L <= obs_len) is decoded from the row of stream T - L + 1: exactly the batch model's
  window. Every live row advances in the same batched call, so a tick's cost does not depend
  on how long the scene or the track has lived.
* a gap of up to max_gap_ticks is bridged: when the track is seen again, its rows are advanced
  through the missed ticks on positions interpolated between its last and new position, reading
  the hub outputs recorded at those ticks (the hub itself did not see it then: context is what
  was observed). A longer gap restarts its history; track_timeout_s without a sighting frees it.
* host_frame "agent": each row also keeps its host origin, the track's position at the row's
  first tick. agent_feature models also keep max_i W1' p_i of the last obs_len ticks (for
  bridging) and compute each track's feature once per tick, shared by its rows; "local" keeps
  who was observed at each of those ticks instead (a bridged track's neighbours: there, a
  neighbour bridged itself moves by its interpolated step, as it is "observed" there) and
  computes two features per track (its rows of streams begun before now; the row starting
  now, which reads no displacement).

Noise is keyed by (seed, track id, tick) (noise.py), so it does not depend on track order, on
the other tracks, or (beyond a float32 rounding: noise.py) on whether the tick was computed
here or offline. A model with learned
hypotheses reads its K codes instead, and its weights [N, K] come with the samples.
"""

from __future__ import annotations

import functools
import logging
import math
import reprlib
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from starnetd.config import EngineConfig
from starnetd.engine.cpu import resolve_gemm_dtype
from starnetd.engine.noise import decoder_latent, track_key
from starnetd.model import native
from starnetd.model.fused import native_encoder, reference_forced, select_rollout
from starnetd.model.starnet import CrowdLayout, StarNet, and_still, max_by_group

log = logging.getLogger(__name__)

# |timestamp| beyond this (about 3,000 years) is no clock: rejected as bad_timestamp before any
# arithmetic on it can overflow.
MAX_ABS_STAMP_S = 1e11

# Why a frame was rejected; every rejection is counted under one of these.
REJECT_REASONS = (
    "bad_timestamp",
    "stale_timestamp",
    "future_timestamp",
    "bad_track_id",
    "duplicate_id",
    "non_finite",
    "absurd_coordinate",
    "too_many_tracks",
)


@dataclass
class TickPrediction:
    """Predictions of every track with at least min_obs observations at one tick.

    positions:   [N, 2] observed position at the tick
    history_len: [N] observed ticks the prediction used (<= obs_len)
    samples:     [K, pred_len, N, 2] predicted world positions, step j at (tick + j + 1) * dt;
                 where the native kernels run, a view of an [N, K, pred_len, 2] array (each
                 track's samples together, as the full and compact tiers send them), made in
                 the tick while the samples are in cache
    weights:     [N, K] each sample's probability (rows sum to 1) for a model with learned
                 hypotheses (ModelConfig.hypotheses), else None (every sample weighs 1 / K)
    summary:     (mean [N, pred_len, 2], cov [N, pred_len, 3] as xx, xy, yy) of the samples
                 under the weights, what wire.messages.summarize computes (in float64 sums),
                 where the native kernels run: one call in the tick, whose code and data are
                 warm, where numpy's fifteen ops in the encode after it found the CPU cold at
                 2.5 Hz; computed whether or not a tier is wanted (tens of µs at 100 tracks).
                 None on the ATen path (the encode computes it).
    """

    scene_tick: int
    stamp_s: float
    track_ids: list
    positions: np.ndarray
    history_len: np.ndarray
    samples: np.ndarray
    weights: np.ndarray | None = None
    summary: tuple[np.ndarray, np.ndarray] | None = None


@dataclass
class FrameResult:
    accepted: bool
    reason: str | None = None
    detail: str | None = None
    predictions: list[TickPrediction] = field(default_factory=list)


# The share of the time passed by which a scene's stamps may run ahead of their arrivals for
# good (_lead_after): far above clocks' drift (parts per million), and enough that varying
# latencies do not add up (simulated, frames at 2.5 Hz with a latency of standard deviation
# 100 ms: 0.08 s of lead on average, 0.67 s at most in 200,000 frames; 200 ms: 1.13 s), while
# frames running ahead move a clock by max_clock_lead_s at most, and again only after ten
# times as long.
CLOCK_LEAD_LEAK = 0.1

# clock_verdict's kinds: a frame on the scene's clock (taken if valid), one refused as stale,
# one far from it (held until a run of them agrees)
ON_CLOCK, STALE, FAR = "on_clock", "stale", "far"


def lead_after(
    lead: float,
    last_s: float | None,
    last_arrived_s: float | None,
    stamp_s: float,
    arrived_s: float | None,
) -> float:
    """How far a scene's stamps have run ahead of their frames' arrivals once this frame is
    taken (0 without arrival times). Summed over the frames taken, so that a burst of frames
    each a little ahead adds up; CLOCK_LEAD_LEAK of the time passed is forgiven (clocks drift,
    latencies vary); never below 0 (a frame that came late brings it there)."""
    if last_s is None or last_arrived_s is None or arrived_s is None:
        return 0.0
    passed = arrived_s - last_arrived_s
    return max(0.0, max(0.0, lead - CLOCK_LEAD_LEAK * passed) + (stamp_s - last_s) - passed)


def clock_verdict(
    cfg: EngineConfig,
    last_s: float | None,
    last_arrived_s: float | None,
    lead: float,
    stamp_s: float,
    arrived_s: float | None,
) -> tuple[str, str | None, str | None]:
    """-> (ON_CLOCK, None, None), (STALE, reason, detail) or (FAR, reason, detail): a frame
    stamped stamp_s (arrived at arrived_s, None: not known) against a scene whose last taken
    frame was last_s (None: no clock yet). FAR: more than max_forward_jump_s ahead, or running
    more than max_clock_lead_s ahead of the time passed (arrival times given), or more than
    reset_backward_s behind; its reason is what it is refused as if no run takes it. The
    engine's rule; a fleet's standby frames (serve/fleet.py) keep frames by it too."""
    if last_s is None:
        return ON_CLOCK, None, None
    if stamp_s - last_s > cfg.max_forward_jump_s:
        return (
            FAR,
            "future_timestamp",
            f"timestamp {stamp_s} is more than max_forward_jump_s={cfg.max_forward_jump_s} "
            f"after the scene's clock ({last_s})",
        )
    if arrived_s is not None and last_arrived_s is not None and stamp_s > last_s:
        ahead = lead_after(lead, last_s, last_arrived_s, stamp_s, arrived_s)  # were it taken
        if ahead > cfg.max_clock_lead_s + cfg.tick_tolerance_s:
            return (
                FAR,
                "future_timestamp",
                f"timestamp {stamp_s} is {stamp_s - last_s:.3f} s after the scene's clock "
                f"({last_s}), {arrived_s - last_arrived_s:.3f} s after its last frame came: "
                f"its stamps ran {ahead:.3f} s ahead, more than max_clock_lead_s="
                f"{cfg.max_clock_lead_s}",
            )
    if stamp_s <= last_s:
        if last_s - stamp_s > cfg.reset_backward_s:
            return (
                FAR,
                "stale_timestamp",
                f"timestamp {stamp_s} is more than reset_backward_s={cfg.reset_backward_s} "
                f"before the scene's clock ({last_s})",
            )
        return (
            STALE,
            "stale_timestamp",
            f"timestamp {stamp_s} is not after the last accepted one ({last_s})",
        )
    return ON_CLOCK, None, None


def continues_run(
    cfg: EngineConfig,
    first_s: float,
    first_arrived_s: float | None,
    newest_s: float,
    stamp_s: float,
    arrived_s: float | None,
) -> bool:
    """Whether a FAR frame agrees with a held run (its first and newest frames): a little
    after the newest, and (arrival times given) not running ahead of the time since the first
    came (a burst of frames each a little ahead of the one before is no run)."""
    if not 0 < stamp_s - newest_s <= cfg.max_forward_jump_s:
        return False
    if arrived_s is None or first_arrived_s is None:
        return True
    lead = (stamp_s - first_s) - (arrived_s - first_arrived_s)
    return lead <= cfg.max_clock_lead_s + cfg.tick_tolerance_s


def is_stamp(stamp_s) -> bool:
    """Whether the engine takes stamp_s as a time at all (else: bad_timestamp)."""
    # the bound alone, not math.isfinite first: it is False for NaN and infinities too, and
    # compares an int exactly where isfinite raised OverflowError on one past float's range
    return (
        isinstance(stamp_s, (int, float))
        and not isinstance(stamp_s, bool)
        and abs(stamp_s) <= MAX_ABS_STAMP_S
    )


def last_tick(cfg: EngineConfig, stamp_s: float) -> int:
    """The newest tick a frame stamped stamp_s completes (ticks are at k * dt_s)."""
    return math.floor((stamp_s + cfg.tick_tolerance_s) / cfg.dt_s)


def supersedes(cfg: EngineConfig, stamp_s: float, newer_s: float) -> bool:
    """Whether a newer frame of the scene, already waiting, makes a frame's predictions stale
    on arrival: it completes a later tick, not more than max_forward_jump_s ahead (further, it
    is held for sure: the frame before it is the newest the scene has). A newer frame within
    the same tick completes none, so the frame's tick is the newest there is. A stamp that is
    no time (is_stamp) supersedes nothing and is superseded by nothing."""
    return (
        is_stamp(stamp_s)
        and is_stamp(newer_s)
        and last_tick(cfg, newer_s) > last_tick(cfg, stamp_s)
        and newer_s - stamp_s <= cfg.max_forward_jump_s
    )


_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1
# float() parses "1.5" and b"2" and takes True for 1: none is a coordinate
_NOT_NUMBERS = (str, bytes, bytearray, bool)


class _Brief(reprlib.Repr):
    """A bad value's repr for a rejection's detail, bounded in size and depth; an int past
    int64 by its size (repr of 10**5000 raises ValueError, past Python's int-to-str limit)."""

    def repr_int(self, x, level):
        if not _INT64_MIN <= x <= _INT64_MAX:
            return f"<an int of {x.bit_length()} bits>"
        return super().repr_int(x, level)


_BRIEF = _Brief()
# maxstring: a 64-byte id (the wire's longest) shown whole
_BRIEF.maxlevel, _BRIEF.maxlist, _BRIEF.maxtuple, _BRIEF.maxstring = 2, 4, 4, 80


def _is_track_id(tid) -> bool:
    """An int64 or a non-empty str that UTF-8 can encode: what the wire carries, and what a
    tick takes. Its noise key hashes str(tid) as UTF-8: a lone surrogate, or an int past
    Python's int-to-str limit, raised there, half-way through the tick, and reset the scene."""
    if isinstance(tid, bool):
        return False
    if isinstance(tid, int):
        return _INT64_MIN <= tid <= _INT64_MAX
    if not isinstance(tid, str) or not tid:
        return False
    if tid.isascii():  # O(1), and most ids are
        return True
    try:
        tid.encode()
    except UnicodeEncodeError:
        return False
    return True


def validate_detections(cfg: EngineConfig, detections):
    """-> (the frame {track id: (x, y)}, None, None), or (None, reason, detail) for detections
    the engine refuses whatever its state: ids, coordinates, duplicates. The engine's check; a
    fleet's standby frames (serve/fleet.py) skip such frames as it does."""
    frame: dict[object, tuple[float, float]] = {}
    limit = cfg.max_abs_coord_m
    brief = _BRIEF.repr
    try:
        detections = iter(detections)
    except TypeError:
        return None, "bad_track_id", f"detections {brief(detections)} are not a list"
    for det in detections:
        try:
            tid, x, y = det
        except (TypeError, ValueError):
            return None, "bad_track_id", f"detection {brief(det)} is not (track_id, x, y)"
        # exact types first: the common cases (the decoder's ints, ASCII strs, floats) at
        # their old cost, no call per id
        if type(tid) is int:
            valid = _INT64_MIN <= tid <= _INT64_MAX
        elif type(tid) is str and tid and tid.isascii():
            valid = True
        else:
            valid = _is_track_id(tid)
        if not valid:
            return (
                None,
                "bad_track_id",
                f"track id {brief(tid)} is not an int64 or a non-empty str UTF-8 can encode",
            )
        if type(x) is not float or type(y) is not float:
            try:
                if isinstance(x, _NOT_NUMBERS) or isinstance(y, _NOT_NUMBERS):
                    raise TypeError
                x, y = float(x), float(y)
            except OverflowError:  # an int past float's range
                return (
                    None,
                    "absurd_coordinate",
                    f"track {brief(tid)}: ({brief(x)}, {brief(y)}) is beyond "
                    f"max_abs_coord_m={limit}",
                )
            except (TypeError, ValueError):
                return (
                    None,
                    "non_finite",
                    f"track {brief(tid)}: coordinates {brief(x)}, {brief(y)} are not numbers",
                )
        if not (math.isfinite(x) and math.isfinite(y)):
            return None, "non_finite", f"track {brief(tid)}: coordinates ({x}, {y}) are not finite"
        if abs(x) > limit or abs(y) > limit:
            return (
                None,
                "absurd_coordinate",
                f"track {brief(tid)}: ({x}, {y}) is beyond max_abs_coord_m={limit}",
            )
        if tid in frame:
            return None, "duplicate_id", f"track id {brief(tid)} appears twice in one frame"
        frame[tid] = (x, y)
    return frame, None, None


# push's reason for a frame held in a run far from the scene's clock (neither taken nor
# refused yet: SceneEngine.held counts them)
HELD = "held"
_CONFIRMED: dict = {}  # _validate's frame for the newest of a confirmed run (push takes the run)


@dataclass
class _Held:
    stamp_s: float
    frame: dict
    reason: str  # its rejection if the run is refused: future_timestamp or stale_timestamp
    behind: bool  # behind the scene's clock: a restarted one
    arrived_s: float | None


@dataclass
class _Track:
    track_id: object
    key: int
    slot: int
    first_tick: int  # first tick of the current run of observations
    last_tick: int  # last tick it was observed (or bridged)
    last_pos: np.ndarray  # [2] float32 position at last_tick


def _rows_of(x: torch.Tensor, rows: list[int]) -> torch.Tensor:
    """x[rows] for ascending distinct rows: a view where they are one run (every track decoded
    from one stream, or from adjacent ones: the common case), else index_select's copy. For
    the rollouts, which read their hub state and origins and write their own copies."""
    if rows and rows[-1] - rows[0] + 1 == len(rows):
        return x[rows[0] : rows[-1] + 1]
    return x.index_select(0, torch.tensor(rows, dtype=torch.long))


@functools.lru_cache(maxsize=256)
def _one_crowd(members: int, streams: int) -> tuple[CrowdLayout, torch.Tensor]:
    """One scene's crowd layout of ``members`` and its ``streams`` streams' crowd index (all
    0), made once per size: read only, and 50 us a tick to build."""
    return CrowdLayout.single(members), torch.zeros(streams, dtype=torch.long)


class SceneEngine:
    """Incremental StarNet for one scene. Not thread-safe: one caller per scene."""

    def __init__(self, model: StarNet, cfg: EngineConfig, fused: bool = True):
        """fused: decode through the fused inference path (model/fused.py), else the
        reference step functions."""
        if not model.cfg.interaction:
            raise ValueError("the streaming engine runs StarNet with its hub (interaction=True)")
        self.model = model.eval()
        self.cfg = cfg
        if not fused and cfg.decoder_gemm == "bfloat16":
            raise ValueError("decoder_gemm = 'bfloat16' is an option of the fused decoder")
        if not fused and cfg.decoder_kernels == "native":
            raise ValueError("decoder_kernels = 'native' is an option of the fused decoder")
        # the environment's debugging switch: the reference, with none of the fused options
        self.fused = fused and not reference_forced()
        self.step_dtype = resolve_gemm_dtype(cfg.decoder_gemm) if self.fused else torch.float32
        self.kernels = native.resolve(cfg.decoder_kernels) if self.fused else None
        # the hub's and the encoder's tick in one native call where the kernels run
        self.native_tick = self.kernels is not None
        self.counters: Counter = Counter()
        self._dim = model.cfg
        self._timeout_ticks = max(1, math.ceil(cfg.track_timeout_s / cfg.dt_s - 1e-9))
        cap, L = cfg.max_tracks, cfg.obs_len
        self._enc_h = torch.zeros(cap, L, model.cfg.host_hidden)
        self._enc_c = torch.zeros(cap, L, model.cfg.host_hidden)
        # host_frame "agent": each row's host origin (the track's position at the row's start)
        self._agent_frame = model.cfg.host_frame == "agent"
        self._local = model.cfg.agent_feature == "local"
        self._enc_o = torch.zeros(cap if self._agent_frame else 0, L, 2)
        self._free_slots = list(range(cap - 1, -1, -1))
        # frames far from the scene's clock, held until enough in a row agree (_clock_jump)
        self._held: list[_Held] = []
        self.reset()

    # ---- public --------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the scene (tracks, hub, clock); counters are kept."""
        cfg, dim = self.cfg, self._dim
        L = cfg.obs_len
        self.tracks: dict[object, _Track] = {}
        self._free_slots = list(range(cfg.max_tracks - 1, -1, -1))
        self._hub_h = torch.zeros(L, dim.hub_hidden)
        self._hub_c = torch.zeros(L, dim.hub_hidden)
        self._origin = torch.zeros(L, 2)
        self._stream_start = np.full(L, -(10**12), dtype=np.int64)  # each stream's first tick
        width = dim.agent_embed if self.model.per_agent else dim.crowd_embed
        self._r_hist = torch.zeros(L, L, width)  # [tick slot, stream slot, E (F: r')]
        # agent_feature: max_i W1' p_i at each of the last L ticks, for bridged tracks
        bump_width = dim.agent_embed if self.model.per_agent and not self._local else 0
        self._agent_crowd = torch.zeros(L, bump_width)
        # agent_feature "local": who was observed at each of the last L ticks (position,
        # displacement into it: [n, 4]), the neighbours of a track bridged through that tick
        self._observed_hist = [torch.zeros(0, 4)] * L
        self._next_tick: int | None = None
        self._last_stamp: float | None = None
        self._last_arrival: float | None = None  # when the last accepted frame came (push)
        self._lead = 0.0  # how far its stamps ran ahead of their arrivals (_lead_after)
        self._prev_frame: dict[object, tuple[float, float]] = {}
        self.drop_held("the scene was reset")

    @property
    def next_tick(self) -> int | None:
        return self._next_tick

    @property
    def last_stamp_s(self) -> float | None:
        """The stamp of the last accepted frame."""
        return self._last_stamp

    def push(
        self, stamp_s: float, detections, decode: str = "all", arrived_s: float | None = None
    ) -> FrameResult:
        """Take one frame; returns whether it was accepted and the predictions it triggered.

        decode: "all" decodes every tick the frame completes; "last" only the newest of them
        (older ones are stale on arrival); "none" advances the encoder state only (a backlog:
        a newer frame of this scene is already waiting). Skipped decodes are counted.
        arrived_s: when the frame came, on a monotonic clock (the daemon's), so that a frame
        whose stamp ran ahead of the time that passed is held (max_clock_lead_s); None (a
        replay as fast as it goes) leaves that check out. A held frame (reason HELD) is neither
        accepted nor refused yet: a later push takes it, or refuses it.
        """
        if decode not in ("all", "last", "none"):
            raise ValueError(f"decode must be 'all', 'last' or 'none', got {decode!r}")
        self.counters["frames"] += 1
        frame, reason, detail = self._validate(stamp_s, detections, arrived_s)
        if reason == HELD:
            self.counters["held"] += 1
            return FrameResult(False, HELD, detail)
        if reason is not None:
            self.counters[f"rejected_{reason}"] += 1
            self.counters["rejected"] += 1
            return FrameResult(False, reason, detail)
        if frame is _CONFIRMED:
            predictions, refused = self._take_confirmed_run(decode)
            if refused is not None:  # counted; the run's earlier frames were taken
                return FrameResult(False, "too_many_tracks", refused, predictions)
            return FrameResult(True, predictions=predictions)
        self.drop_held("the scene's clock went on")
        return FrameResult(True, predictions=self._accept(stamp_s, frame, decode, arrived_s))

    def takes_next(
        self,
        stamp_s: float,
        ids: Iterable,
        arrived_s: float | None,
        run: Iterable[tuple[float, dict | None, float | None]],
    ) -> bool:
        """Whether the frames waiting after the frame stamped stamp_s (track ids ``ids``,
        arrived at arrived_s) would each be taken on the scene's clock once it is: run, in
        order, (stamp_s, frame, arrived_s), frame validate_detections's {track id: (x, y)} or
        None where it refused the detections. Each on the clock of the one before (the lead
        summed as the engine sums it), every track live now or in any of them counted as live
        (expiry aside: the check errs towards no). A frame's decode may be skipped for newer
        ones only then: one the engine would hold or refuse (a spoofed stamp, an absurd
        coordinate, one track too many) leaves the frame's tick the newest the scene gets."""
        cfg = self.cfg
        if not is_stamp(stamp_s):
            return False
        lead = lead_after(self._lead, self._last_stamp, self._last_arrival, stamp_s, arrived_s)
        last_s, last_arrived_s = stamp_s, arrived_s
        live = set(self.tracks).union(ids)
        for newer_s, frame, newer_arrived_s in run:
            if frame is None or not is_stamp(newer_s):
                return False
            kind, _, _ = clock_verdict(cfg, last_s, last_arrived_s, lead, newer_s, newer_arrived_s)
            if kind != ON_CLOCK:
                return False
            live.update(frame)
            if len(frame) > cfg.max_tracks or len(live) > cfg.max_tracks:
                return False
            lead = lead_after(lead, last_s, last_arrived_s, newer_s, newer_arrived_s)
            last_s, last_arrived_s = newer_s, newer_arrived_s
        return True

    @property
    def held(self) -> int:
        """Frames held now: far from the scene's clock, not yet confirmed nor refused."""
        return len(self._held)

    def drop_held(self, why: str) -> None:
        """Refuse the held frames (their reason: future or stale timestamp), e.g. when a frame
        on the scene's clock is accepted, or the scene is forgotten."""
        for held in self._held:
            self.counters[f"rejected_{held.reason}"] += 1
            self.counters["rejected"] += 1
            self.counters["held_resolved"] += 1
        if self._held:
            log.info("%d held frame(s) refused: %s", len(self._held), why)
        self._held = []

    def _take_confirmed_run(self, decode: str) -> tuple[list[TickPrediction], str | None]:
        """The held run is a clock that restarted (behind) or jumped (ahead): reset to a clock
        behind, then take the run's frames in order, the newest last, each one that the tracks
        it would add leave within max_tracks (checked as it is taken: the run's frames add
        tracks one after the other). -> (the predictions, why the newest was refused or
        None)."""
        run, self._held = self._held, []
        first = run[0]
        if first.behind:
            assert self._last_stamp is not None
            log.info(
                "scene reset: timestamp %.3f s, the last one was %.3f s",
                first.stamp_s,
                self._last_stamp,
            )
            self.counters["scene_resets"] += 1
            self.reset()
        else:
            self.counters["clock_jumps_taken"] += 1
        predictions, refused = [], None
        for k, held in enumerate(run):
            newest = k == len(run) - 1
            if (over := self._over_capacity(held.stamp_s, held.frame)) is not None:
                self.counters["rejected_too_many_tracks"] += 1
                self.counters["rejected"] += 1
                if newest:
                    refused = over
                else:
                    self.counters["held_resolved"] += 1
                continue
            try:
                predictions += self._accept(
                    held.stamp_s,
                    held.frame,
                    decode if newest or decode == "all" else "none",
                    held.arrived_s,
                )
            except Exception:  # the scene was reset (_accept); the newest is the caller's
                self._held = [replace(h, reason="internal_error") for h in run[k:-1]]
                self.drop_held("a tick failed")
                raise
            if not newest:  # counted held when it came; the newest is this push's frame
                self.counters["held_resolved"] += 1
        self._lead = 0.0  # the run's clock is the scene's now
        return predictions, refused

    def _accept(
        self, stamp_s: float, frame: dict, decode: str, arrived_s: float | None
    ) -> list[TickPrediction]:
        """Run the ticks a valid frame completes -> their predictions (counted accepted)."""
        # before the ticks: a long silence resets the scene's state in them, not its clock
        lead = lead_after(self._lead, self._last_stamp, self._last_arrival, stamp_s, arrived_s)
        predictions = []
        try:
            with torch.inference_mode():
                last = last_tick(self.cfg, stamp_s)
                for tick, observed in self._ticks_due(stamp_s, frame):
                    wanted = decode == "all" or (decode == "last" and tick == last)
                    pred = self._tick(tick, observed, wanted)
                    self.counters["ticks"] += 1
                    if pred is not None:
                        predictions.append(pred)
        except Exception:
            # A tick that failed half-way leaves the tracks, their slots and the LSTM state
            # disagreeing: the scene starts afresh rather than predicting from that. The
            # caller counts the frame (the daemon: rejected_internal_error), not accepted.
            self.counters["resets_after_error"] += 1
            self.reset()
            raise
        self.counters["accepted"] += 1
        self._prev_frame = frame
        self._lead, self._last_stamp, self._last_arrival = lead, stamp_s, arrived_s
        return predictions

    # ---- input checks --------------------------------------------------------------------

    def _validate(self, stamp_s, detections, arrived_s: float | None):
        cfg = self.cfg
        if not is_stamp(stamp_s):
            return (
                None,
                "bad_timestamp",
                f"timestamp {_BRIEF.repr(stamp_s)} is not a finite number of s",
            )
        kind, reason, detail = clock_verdict(
            cfg, self._last_stamp, self._last_arrival, self._lead, stamp_s, arrived_s
        )
        if kind == FAR:
            assert reason is not None and detail is not None
            return self._clock_jump(stamp_s, detections, reason, detail, arrived_s)
        if kind == STALE:
            return None, reason, detail
        frame, reason, detail = self._validate_detections(detections)
        if reason is None and (over := self._over_capacity(stamp_s, frame)) is not None:
            return None, "too_many_tracks", over
        return frame, reason, detail

    def _over_capacity(self, stamp_s: float, frame: dict) -> str | None:
        """Why taking the frame now would exceed max_tracks, or None."""
        cap = self.cfg.max_tracks
        # a track that times out at this frame's tick and is in it again takes a new slot
        expiring = self._expiring(stamp_s)
        new = sum(1 for tid in frame if tid not in self.tracks or tid in expiring)
        live = len(self.tracks) - len(expiring)
        if len(frame) > cap or live + new > cap:
            return f"{len(frame)} detections, {new} new, would exceed max_tracks={cap}"
        return None

    def _clock_jump(
        self, stamp_s: float, detections, reason: str, detail: str, arrived_s: float | None
    ):
        """A frame far ahead of or behind the scene's clock (or running ahead of the time that
        passed) is held, not taken: a run of jump_confirm_frames such frames that agree with
        each other (_continues) is a tracker whose clock jumped (ahead) or one restarted with a
        new clock (behind), and then the run is taken, its frames in order (behind: the scene
        resets to it first). A frame on the scene's clock refuses the run (``reason``), as
        does one that does not agree with it (and starts its own). So one spoofed frame, or
        scattered ones, neither move a scene's clock nor black it out, and a confirmed jump
        costs no frames."""
        cfg = self.cfg
        frame, bad, bad_detail = self._validate_detections(detections)
        if bad is not None:
            return None, bad, bad_detail
        if len(frame) > cfg.max_tracks:
            return None, "too_many_tracks", f"{len(frame)} detections > max_tracks={cfg.max_tracks}"
        run = self._held
        if run and not continues_run(
            cfg, run[0].stamp_s, run[0].arrived_s, run[-1].stamp_s, stamp_s, arrived_s
        ):
            self.drop_held(f"timestamp {stamp_s} does not continue their run")
        assert self._last_stamp is not None  # a jump is from the scene's clock
        behind = stamp_s < self._last_stamp
        self._held.append(_Held(stamp_s, frame, reason, behind, arrived_s))
        if len(self._held) < cfg.jump_confirm_frames:
            return (
                None,
                HELD,
                f"{detail}: held until {cfg.jump_confirm_frames} frames in a row agree "
                f"({len(self._held)} so far)",
            )
        return _CONFIRMED, None, None

    def _validate_detections(self, detections):
        return validate_detections(self.cfg, detections)

    def _expiring(self, stamp_s: float) -> set:
        """The ids of the tracks that time out by the newest tick this frame completes
        (_expire at that tick)."""
        if self._next_tick is None:
            return set()
        newest = last_tick(self.cfg, stamp_s)
        return {tid for tid, t in self.tracks.items() if newest - t.last_tick > self._timeout_ticks}

    # ---- time ----------------------------------------------------------------------------

    def _ticks_due(self, stamp_s: float, frame: dict):
        """Yield (tick, {track_id: (x, y)}) for every tick this frame completes."""
        cfg = self.cfg
        tol, dt = cfg.tick_tolerance_s, cfg.dt_s
        last = last_tick(cfg, stamp_s)
        if self._next_tick is None:
            self._next_tick = math.ceil((stamp_s - tol) / dt)
        elif last - self._next_tick > self._timeout_ticks + cfg.obs_len:
            # A long silence: everyone timed out; fire from the present instead of replaying
            # hundreds of empty ticks.
            self.counters["tracks_timed_out"] += len(self.tracks)
            self.reset()
            self._next_tick = math.ceil((stamp_s - tol) / dt)
        prev, prev_stamp = self._prev_frame, self._last_stamp
        bridge_s = (cfg.max_gap_ticks + 1) * dt
        while self._next_tick <= last:
            tick = self._next_tick
            tick_s = tick * dt
            if abs(stamp_s - tick_s) <= tol:
                observed = frame
            elif prev_stamp is not None and stamp_s - prev_stamp <= bridge_s + tol:
                w = (tick_s - prev_stamp) / (stamp_s - prev_stamp)
                observed = {
                    tid: (px + w * (frame[tid][0] - px), py + w * (frame[tid][1] - py))
                    for tid, (px, py) in prev.items()
                    if tid in frame
                }
            else:
                observed = {}
            self._next_tick += 1
            yield tick, observed

    # ---- one tick ------------------------------------------------------------------------

    def _tick(self, T: int, observed: dict, decode: bool = True) -> TickPrediction | None:
        cfg, model = self.cfg, self.model
        L = cfg.obs_len
        self._expire(T)
        ids = list(observed)
        # numpy builds small arrays from lists in a third of torch.tensor's time
        pos_np = np.array([observed[i] for i in ids], dtype=np.float32).reshape(-1, 2)  # [N, 2]
        pos = torch.from_numpy(pos_np)
        tracks = [self._resolve(tid, T, p) for tid, p in zip(ids, pos_np, strict=True)]
        # each bridged track and its positions from its last tick through the ones it missed
        bridged = [
            (track, self._bridge(track, pos[i], T))
            for i, track in enumerate(tracks)
            if T - track.last_tick > 1
        ]
        # agent_feature "local": every bridged track's feature at each missed tick, one
        # neighbour search per tick for all of them
        features = self._bridged_local_features(bridged, T) if self._local else None
        for k, (track, path) in enumerate(bridged):
            self._catch_up(track, path, T, None if features is None else features[k])

        # A new hub stream starts in the slot of the one retired after the previous tick.
        j_new = T % L
        self._stream_start[j_new] = T
        slots = torch.from_numpy(np.array([t.slot for t in tracks], dtype=np.int64))
        last_pos = torch.from_numpy(
            np.array([t.last_pos for t in tracks], dtype=np.float32).reshape(-1, 2)
        )  # [N, 2]
        if self._local:  # who is observed now, and how each moved into now: [N, 4]
            self._observed_hist[T % L] = torch.cat([pos, pos - last_pos], 1)
        started = torch.from_numpy(self._stream_start < T)  # [L]
        # A track with L <= obs_len ticks of history is decoded from the row of the stream
        # that started L - 1 ticks ago; only those rows come back from the step. Index lists
        # in Python, not numpy: each numpy call costs microseconds whatever its size, more
        # after a rollout has evicted its code from the caches, and these are a dozen.
        history = [min(T - t.first_tick + 1, L) for t in tracks]
        decodable = [i for i, length in enumerate(history) if length >= cfg.min_obs]
        decoded = decodable if decode else []
        stream = [(T - history[i] + 1) % L for i in decoded]  # [D] the slot each starts in
        rows = torch.from_numpy(  # [D] into the N*L (track, stream) rows
            np.array([i * L + j for i, j in zip(decoded, stream, strict=True)], dtype=np.int64)
        )
        weigh: Callable[[torch.Tensor], torch.Tensor | None]
        if self.native_tick:
            assert self.kernels is not None
            # looked up each tick, as the decoder's layout is: it follows the model's weights
            encoder = native_encoder(model, self.kernels)
            q, dp, h, c, o = self._step_native(encoder, T, pos, slots, last_pos, started, rows)
            weigh = encoder.hypothesis_weights
        else:
            q, dp, h, c, o = self._step_functions(T, pos, slots, last_pos, started, rows)
            weigh = model.hypothesis_weights if model.cfg.hypotheses else lambda _h: None
        for track, p in zip(tracks, pos_np, strict=True):
            track.last_tick = T
            track.last_pos = p  # a row of this tick's pos_np, which nothing writes
        if not decodable:
            return None
        if not decode:
            self.counters["skipped_decodes"] += 1
            return None
        self.counters["decodes"] += 1
        used = sorted(set(stream))  # the streams decoded from, and each track's among them
        rank = {j: k for k, j in enumerate(used)}
        agent_stream = np.array([rank[j] for j in stream], dtype=np.int64)  # [D]
        keys = np.array([tracks[i].key for i in decoded], dtype=np.uint64)
        z = decoder_latent(
            model, cfg.seed, keys, np.full(len(decoded), T), cfg.samples, cfg.noise, self.kernels
        )
        crowd, stream_group = _one_crowd(len(decoded), len(used))
        # [D, 2], a copy (TickPrediction's own: the tracks keep rows of pos_np); a copy of
        # the whole where every track is decoded, a third of the fancy index's time
        positions = pos_np.copy() if len(decoded) == len(ids) else pos_np[decoded]
        samples = select_rollout(model, self.fused, self.step_dtype, self.kernels)(
            (h, c),
            q,
            dp,
            torch.from_numpy(positions),
            (_rows_of(self._hub_h, used), _rows_of(self._hub_c, used)),
            _rows_of(self._origin, used),
            torch.from_numpy(agent_stream),
            stream_group,
            crowd,
            z,
            cfg.pred_len,
            host_origin=o if self._agent_frame else None,
        )
        weights = weigh(h)  # [A, K] or None
        summary = None
        if self.kernels is not None:
            mean, cov = self.kernels.summarize(samples, weights)  # samples: a strided view
            summary = (mean.numpy(), cov.numpy())
            # [K, T, N, 2], a view of the [N, K, T, 2] copy the tiers send (TickPrediction)
            samples = self.kernels.track_major(samples).permute(1, 2, 0, 3)
        return TickPrediction(
            scene_tick=T,
            stamp_s=T * cfg.dt_s,
            track_ids=[ids[i] for i in decoded],
            positions=positions,
            history_len=np.array([history[i] for i in decoded], dtype=np.int64),
            samples=samples.numpy(),
            weights=None if weights is None else weights.numpy(),
            summary=summary,
        )

    def _step_native(self, encoder, T, pos, slots, last_pos, started, rows):
        """The hub's and the encoder's step of tick T as one native call (``encoder``, the
        model's NativeEncoder): the same as ``_step_functions``, on the same buffers."""
        L = self.cfg.obs_len
        return encoder.tick(
            pos,
            slots,
            last_pos,
            T % L,
            started,
            (self._hub_h, self._hub_c),
            self._origin,
            self._r_hist[T % L],
            self._agent_crowd[T % L],
            (self._enc_h, self._enc_c),
            self._enc_o,
            rows,
        )

    def _step_functions(self, T, pos, slots, last_pos, started, rows):
        """The hub's and the encoder's step of tick T through the model's step functions:
        pos [N, 2] (N may be 0), slots [N] their encoder rows, last_pos [N, 2], started [L]
        (streams begun before T), rows [D] the (track, stream) rows a * L + l to return. ->
        q [D, E], dp [D, 2], h, c [D, Hd] (every row's also written to the slots), o [D, 2]
        the rows' host origins."""
        model, L = self.model, self.cfg.obs_len
        j_new, n = T % L, pos.shape[0]
        self._hub_h[j_new] = 0
        self._hub_c[j_new] = 0
        self._origin[j_new] = pos.sum(0) / max(n, 1)
        crowd = model.crowd_max(pos, CrowdLayout.single(n))  # [1, E]
        pooled = model.centre_pooled(crowd, torch.zeros(L, dtype=torch.long), self._origin)
        r, (self._hub_h, self._hub_c) = model.hub_step(pooled, (self._hub_h, self._hub_c))
        self._r_hist[T % L] = r  # [L, E]
        if (
            model.per_agent and not self._local
        ):  # max_i W1' p_i, -inf at a tick where nobody was observed
            agent_crowd = max_by_group(model.agent_embed(pos), CrowdLayout.single(n))  # [1, F]
            self._agent_crowd[T % L] = agent_crowd[0]
        if n == 0:
            none = pos.new_empty(0)
            return none, none, none, none, none
        h, c = self._enc_h[slots], self._enc_c[slots]  # [N, L, Hd]
        h[:, j_new] = 0
        c[:, j_new] = 0
        if self._agent_frame:
            o = self._enc_o[slots]  # [N, L, 2]
            o[:, j_new] = pos
            self._enc_o[slots] = o
        else:
            o = self._origin.unsqueeze(0).expand(n, L, 2)
        dp = torch.where(
            started.view(1, L, 1), (pos - last_pos).unsqueeze(1), torch.zeros(1, 1, 2)
        )  # [N, L, 2]
        rel = pos.unsqueeze(1) - o  # [N, L, 2]
        feature = None
        if self._local:  # [N*L, F]
            feature = self._local_rows(
                self._observed_hist[T % L], self._observed_hist[T % L], started, torch.arange(n)
            )
        elif model.per_agent:  # once per track, the same for all its rows: [N*L, F]
            feature = model.agent_feature(
                self._agent_crowd[T % L].unsqueeze(0), torch.zeros(n, dtype=torch.long), pos
            )
            feature = feature.unsqueeze(1).expand(n, L, -1).reshape(n * L, -1)
        q = model.host_input(
            r.unsqueeze(0).expand(n, L, -1).reshape(n * L, -1), rel.reshape(n * L, 2), feature
        )  # [N*L, E]
        dp = dp.expand(n, L, 2).reshape(n * L, 2)
        h, c = model.encode_step(q, dp, (h.reshape(n * L, -1), c.reshape(n * L, -1)))
        self._enc_h[slots] = h.view(n, L, -1)
        self._enc_c[slots] = c.view(n, L, -1)
        return q[rows], dp[rows], h[rows], c[rows], o.reshape(n * L, 2)[rows]

    def _local_rows(
        self, members: torch.Tensor, agents: torch.Tensor, started: torch.Tensor, own
    ) -> torch.Tensor:
        """agent_feature "local" of each (track, stream) row: members [M, 4] the neighbours
        and agents [N, 4] the tracks (position, displacement), started [L] the streams begun
        before now, own [N] each track's member row or None -> [N*L, F]. A row whose stream
        starts now reads every displacement as 0, the neighbours' too (StarNet.encode: none
        is in its history yet)."""
        n, L = agents.shape[0], self.cfg.obs_len
        layout, in_the_scene = _one_crowd(members.shape[0], n)  # in_the_scene [N]: crowd 0
        feature = self.model.local_feature(
            and_still(members), layout, None, in_the_scene, own, and_still(agents)
        )  # [2, N, F]: as observed, and for the row starting now
        return torch.where(
            started.view(1, L, 1), feature[0].unsqueeze(1), feature[1].unsqueeze(1)
        ).reshape(n * L, -1)

    # ---- track table ---------------------------------------------------------------------

    def _resolve(self, tid, T: int, p: np.ndarray) -> _Track:
        """The track of ``tid`` at tick T: admitted, continued, bridged or restarted."""
        track = self.tracks.get(tid)
        if track is None:
            track = _Track(tid, track_key(tid), self._free_slots.pop(), T, T - 1, p)
            self.tracks[tid] = track
            self.counters["tracks_started"] += 1
        elif T - track.last_tick - 1 > self.cfg.max_gap_ticks:
            track.first_tick, track.last_tick, track.last_pos = T, T - 1, p
            self.counters["tracks_restarted"] += 1
        # A fresh run has last_pos = p: its displacement into its first tick is 0 (eq. 7).
        return track

    def _expire(self, T: int) -> None:
        gone = [tid for tid, t in self.tracks.items() if T - t.last_tick > self._timeout_ticks]
        for tid in gone:
            self._free_slots.append(self.tracks.pop(tid).slot)
        self.counters["tracks_timed_out"] += len(gone)

    @staticmethod
    def _bridge(track: _Track, p_new: torch.Tensor, T: int) -> list[torch.Tensor]:
        """A bridged track's positions [2] at its last tick and at each tick it missed before
        T, interpolated towards p_new at T."""
        p_old = torch.from_numpy(track.last_pos)
        t0, span = track.last_tick, T - track.last_tick
        return [p_old] + [p_old + (p_new - p_old) * ((t - t0) / span) for t in range(t0 + 1, T)]

    def _bridged_local_features(self, bridged: list, T: int) -> list[dict[int, torch.Tensor]]:
        """agent_feature "local" of each bridged (track, path: ``_bridge``) at each tick t it
        missed: the people observed at t are its neighbours. One neighbour search per missed
        tick for all the tracks bridged through it. -> per track {t: [L, F]}."""
        L = self.cfg.obs_len
        out: list[dict[int, torch.Tensor]] = [{} for _ in bridged]
        first = min((track.last_tick for track, _ in bridged), default=T)
        for t in range(first + 1, T):
            through = [k for k, (track, _) in enumerate(bridged) if track.last_tick < t]
            rows = []
            for k in through:
                path, t0 = bridged[k][1], bridged[k][0].last_tick
                rows.append(torch.cat([path[t - t0], path[t - t0] - path[t - t0 - 1]]))
            members = self._observed_hist[t % L]
            started = self._stream_starts(t) < t
            feature = self._local_rows(members, torch.stack(rows), started, None)
            for k, rows_k in zip(through, feature.view(len(through), L, -1), strict=True):
                out[k][t] = rows_k  # [L, F]
        return out

    def _catch_up(
        self,
        track: _Track,
        path: list[torch.Tensor],
        T: int,
        local_features: dict[int, torch.Tensor] | None = None,
    ) -> None:
        """Advance a bridged track's rows through its missed ticks, at the positions of its
        path (``_bridge``). local_features: agent_feature "local"'s at each tick missed
        (``_bridged_local_features``)."""
        model, L = self.model, self.cfg.obs_len
        t0, span = track.last_tick, T - track.last_tick
        h, c = self._enc_h[track.slot], self._enc_c[track.slot]  # [L, Hd]
        o = self._enc_o[track.slot] if self._agent_frame else None  # [L, 2]
        prev = path[0]
        for t in range(t0 + 1, T):
            p = path[t - t0]
            h[t % L] = 0
            c[t % L] = 0
            starts = self._stream_starts(t)
            dp = torch.where((starts < t).unsqueeze(1), (p - prev).unsqueeze(0), torch.zeros(1, 2))
            if o is not None:
                o[t % L] = p  # the row starting at t
                origin = o
            else:
                origin = self._origin_at(starts)
            feature = None
            if self._local:  # its neighbours: who was observed at t
                assert local_features is not None, "a local model's bridged features come first"
                feature = local_features[t]
            elif model.per_agent:
                # the bridged track counts in its own crowd, as an observed one does: alone at
                # t (or beyond everyone) it reads 0, the lone-agent feature
                crowd = torch.maximum(self._agent_crowd[t % L], model.agent_embed(p))  # [F]
                feature = model.agent_feature(
                    crowd.unsqueeze(0), torch.zeros(1, dtype=torch.long), p.unsqueeze(0)
                ).expand(L, -1)  # [L, F]
            q = model.host_input(self._r_hist[t % L], p.unsqueeze(0) - origin, feature)
            h, c = model.encode_step(q, dp, (h, c))
            prev = p
        self._enc_h[track.slot], self._enc_c[track.slot] = h, c
        if o is not None:
            self._enc_o[track.slot] = o
        track.last_pos = prev.numpy().copy()
        track.last_tick = T - 1
        self.counters["ticks_bridged"] += span - 1

    def _stream_starts(self, t: int) -> torch.Tensor:
        """The tick each stream slot's stream started at, as of tick t: [L]."""
        L = self.cfg.obs_len
        return torch.tensor([t - ((t - j) % L) for j in range(L)])

    def _origin_at(self, starts: torch.Tensor) -> torch.Tensor:
        """Origins of the streams that started at ``starts`` (all still in the ring)."""
        return self._origin[starts % self.cfg.obs_len]
