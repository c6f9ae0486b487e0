"""A worker's inbox: the frames Zenoh's thread hands over, bounded, in the order they are handled.

Frames are handled in arrival order, but for a heavy scene's: a scene whose frames took more
than HEAVY_SHARE of the worker's time lately (decayed with a half-life of USAGE_HALF_LIFE_S)
waits while any other scene has a frame waiting, and when the inbox is full a frame of another
scene takes the place of the heavy scene's oldest (refused as ``inbox_full_heavy_scene``). One
scene inside every admission limit can cost more than its worker has (1,000 tracks whose stamps
run faster than real time are taken in runs, each frame a tick); without this, every other
scene's frames waited behind its backlog and went stale.

Only a scene that takes most of the worker is demoted, not the one that used least first:
least-used-first put a flood spread over many new scene names, each of which uses little, ahead
of a healthy scene (measured: the soak's good scene missed ticks under load).
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import NamedTuple

# a scene's use of its worker is the time its frames' handling took, halved every this many s
USAGE_HALF_LIFE_S = 5.0
# more than this share of the worker's time (over the decayed window) makes a scene heavy
HEAVY_SHARE = 0.5
# scenes whose use is remembered; past it, the half that used least are forgotten
USAGE_SCENES = 4096


class Frame(NamedTuple):
    scene: str
    payload: bytes
    arrived_ns: int  # Zenoh's callback got it
    queued_ns: int  # admitted and in the inbox
    codec: str


class SceneUsage:
    """How much of one worker's time each scene took lately: seconds charged, decayed with a
    half-life, against the time the worker had over the same decayed window."""

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self._clock = clock
        self._began = clock()
        self._used: dict[str, tuple[float, float]] = {}  # scene -> (decayed s, as of when)
        # the scene that used most: all decay alike, so only a charge can change which it is
        self._top: str | None = None

    def charge(self, scene: str, seconds: float) -> None:
        now = self._clock()
        used = self._decayed(scene, now) + seconds
        self._used[scene] = (used, now)
        if self._top is None or used > self._decayed(self._top, now):
            self._top = scene
        if len(self._used) > USAGE_SCENES:  # (the top is among those kept)
            for gone in sorted(self._used, key=lambda s: self._decayed(s, now))[
                : len(self._used) - USAGE_SCENES // 2
            ]:
                del self._used[gone]

    def share(self, scene: str) -> float:
        """The scene's decayed seconds over the worker's decayed seconds since it began."""
        now = self._clock()
        # the integral of 0.5 ** (age / half-life) over the worker's life so far
        window = (USAGE_HALF_LIFE_S / math.log(2)) * (
            1 - 0.5 ** ((now - self._began) / USAGE_HALF_LIFE_S)
        )
        return self._decayed(scene, now) / window if window > 0 else 0.0

    def heavy(self) -> list[str]:
        """The scenes above HEAVY_SHARE now: the top one, if it is (shares sum to 1 at most)."""
        top = self._top
        return [top] if top is not None and self.share(top) > HEAVY_SHARE else []

    def _decayed(self, scene: str, now: float) -> float:
        used, at = self._used.get(scene, (0.0, now))
        return used * 0.5 ** ((now - at) / USAGE_HALF_LIFE_S)


class Inbox:
    """Bounded queue of frames, in frames and in bytes (see the module's docstring for the
    order).

    ``put`` runs on a Zenoh thread. When full it refuses the frame (counted by reason), or, with
    ``block``, waits for room, which holds Zenoh's delivery and so, through BLOCK congestion
    control, the publisher: backpressure instead of loss (a heavy scene's frames are then not
    displaced: nothing may be lost).
    """

    def __init__(
        self,
        frames: int,
        max_bytes: int,
        block: bool,
        stopping: threading.Event,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.capacity, self.max_bytes, self.block = frames, max_bytes, block
        self._stopping = stopping
        self.queued_bytes = 0
        self.refused: Counter = Counter()
        self.usage = SceneUsage(clock)
        self._items: deque[Frame] = deque()  # arrival order, but heavy scenes' frames
        # a heavy scene's frames, in order; a scene stays here until its queue is empty, so
        # that its frames are never handled out of order
        self._heavy: dict[str, deque[Frame]] = {}
        self._heavy_frames = self._heavy_bytes = 0  # what the heavy queues hold
        # each scene's waiting frames, in the order they are taken
        self._waiting: dict[str, deque[Frame]] = {}
        self._cond = threading.Condition()

    def _full(self, size: int) -> str | None:
        count = len(self)
        if count >= self.capacity:
            return "inbox_full"
        if count and self.queued_bytes + size > self.max_bytes:
            return "inbox_bytes_full"
        return None

    def put(
        self, scene: str, payload: bytes, codec: str = "msgpack", arrived_ns: int | None = None
    ) -> bool:
        """codec: how the worker decodes the payload ("msgpack" detections, "cdr" people);
        arrived_ns: when Zenoh's callback got it (monotonic), for the latency breakdown."""
        size = len(payload)
        with self._cond:
            while (reason := self._full(size)) is not None:
                if self.block and not self._stopping.is_set():
                    self._cond.wait(0.1)
                elif (
                    not self.block and not self._is_heavy(scene) and self._room_by_displacing(size)
                ):
                    self._displace_heavy()
                else:
                    self.refused[reason] += 1
                    return False
            # (after the wait: another put of the scene may have made it heavy meanwhile)
            heavy = self._is_heavy(scene)
            now = time.monotonic_ns()
            frame = Frame(scene, payload, arrived_ns or now, now, codec)
            if heavy:
                self._heavy.setdefault(scene, deque()).append(frame)
                self._heavy_frames += 1
                self._heavy_bytes += size
            else:
                self._items.append(frame)
            self.queued_bytes += size
            self._waiting.setdefault(scene, deque()).append(frame)
            self._cond.notify_all()
            return True

    def _is_heavy(self, scene: str) -> bool:
        """Whether the scene's next frame joins the heavy queue (lock held)."""
        return scene in self._heavy or self.usage.share(scene) > HEAVY_SHARE

    def _room_by_displacing(self, size: int) -> bool:
        """Whether refusing heavy scenes' frames would make room for ``size`` bytes: else
        none is refused for nothing (lock held)."""
        if not self._heavy_frames:
            return False
        left = len(self._items)  # what displacing every heavy frame leaves
        return left < self.capacity and (
            not left or self.queued_bytes - self._heavy_bytes + size <= self.max_bytes
        )

    def _displace_heavy(self) -> None:
        """Refuse the oldest waiting frame of a heavy scene (lock held; one waits)."""
        scene = min(self._heavy, key=lambda s: self._heavy[s][0].queued_ns)
        self._pop_heavy(scene)
        self.refused["inbox_full_heavy_scene"] += 1

    def _pop_heavy(self, scene: str) -> Frame:
        queue = self._heavy[scene]
        frame = queue.popleft()
        if not queue:
            del self._heavy[scene]
        self._heavy_frames -= 1
        self._heavy_bytes -= len(frame.payload)
        self._taken(frame)
        return frame

    def _taken(self, frame: Frame) -> None:
        self.queued_bytes -= len(frame.payload)
        waiting = self._waiting[frame.scene]
        if waiting[0] is frame:
            waiting.popleft()
        else:  # a heavy scene's frame displaced while older ones wait in arrival order
            waiting.remove(frame)
        if not waiting:
            del self._waiting[frame.scene]

    def get(self, timeout_s: float):
        """-> (the next Frame, the frames of its scene still waiting, oldest first) or None
        after timeout."""
        with self._cond:
            if not len(self) and not self._cond.wait(timeout_s):
                return None
            if not len(self):
                return None
            if self._items:
                frame = self._items.popleft()
                self._taken(frame)
            else:  # only heavy scenes wait: the one whose frame came first
                frame = self._pop_heavy(min(self._heavy, key=lambda s: self._heavy[s][0].queued_ns))
            self._cond.notify_all()  # a blocked put may go on
            return frame, tuple(self._waiting.get(frame.scene, ()))

    def charge(self, scene: str, seconds: float) -> None:
        """What handling a frame of ``scene`` took of the worker's time."""
        with self._cond:
            self.usage.charge(scene, seconds)

    def waiting(self, scene: str) -> bool:
        """Whether a frame of the scene waits."""
        with self._cond:
            return scene in self._waiting

    def heavy_scenes(self) -> list[str]:
        """The scenes demoted now: above HEAVY_SHARE, or with frames still in their queue."""
        with self._cond:
            return sorted(set(self._heavy) | set(self.usage.heavy()))

    def __len__(self) -> int:
        return len(self._items) + self._heavy_frames
