"""What a detection must pass on Zenoh's thread, before it is copied or queued.

A payload's size is known before its bytes are copied out of Zenoh's buffer, so an oversized
one costs nothing; a scene outside ``allowed_scenes`` or over its frame rate is refused here
too, so a flood never reaches an inbox. Every refusal is counted under its reason; the worker
threads count everything after the inbox.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, OrderedDict

import zenoh

from starnetd.config import ConfigError, DaemonConfig, scene_error
from starnetd.session import zenoh_error

# Why a frame was refused before it was queued.
ADMISSION_REASONS = ("bad_scene", "too_large", "scene_not_allowed", "rate_limited", "not_a_put")


class Admission:
    """Thread-safe: Zenoh may call from several threads."""

    def __init__(self, cfg: DaemonConfig, clock=time.monotonic):
        self.max_bytes = cfg.max_message_bytes
        try:
            self._allowed = [zenoh.KeyExpr(p) for p in cfg.allowed_scenes]
        except zenoh.ZError as exc:
            raise ConfigError(f"allowed_scenes: {zenoh_error(exc)}") from exc
        self.rate_hz = 0.0 if cfg.lossless else cfg.max_scene_rate_hz
        self.burst = max(1.0, self.rate_hz)  # one second's worth of frames
        # Buckets of recently seen scenes only: a flood of names must not grow this forever.
        self._max_buckets = max(1024, 4 * cfg.max_scenes)
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()  # tokens, at
        self._clock = clock
        self._lock = threading.Lock()
        self.arrived = 0
        self.rejected: Counter = Counter()

    def check(self, scene: str, size: int) -> str | None:
        """-> None to queue the frame, else the reason it is refused (counted)."""
        reason = self._reason(scene, size)
        with self._lock:
            self.arrived += 1
            if reason is None and self.rate_hz and not self._take_token(scene):
                reason = "rate_limited"
            if reason is not None:
                self.rejected[reason] += 1
        return reason

    def refuse(self, reason: str) -> str:
        """Count a sample refused for a reason of the caller's (e.g. not_a_put)."""
        with self._lock:
            self.arrived += 1
            self.rejected[reason] += 1
        return reason

    def _reason(self, scene: str, size: int) -> str | None:
        if scene_error(scene) is not None:  # empty, or a wildcard that other scenes match
            return "bad_scene"
        if size > self.max_bytes:
            return "too_large"
        if self._allowed:
            try:
                key = zenoh.KeyExpr(scene)
            except zenoh.ZError:
                return "bad_scene"
            if not any(pattern.includes(key) for pattern in self._allowed):
                return "scene_not_allowed"
        return None

    def _take_token(self, scene: str) -> bool:
        """Token bucket per scene: rate_hz tokens a second, at most burst held (lock held)."""
        now = self._clock()
        tokens, at = self._buckets.pop(scene, (self.burst, now))
        tokens = min(self.burst, tokens + (now - at) * self.rate_hz)
        ok = tokens >= 1.0
        self._buckets[scene] = (tokens - 1.0 if ok else tokens, now)
        while len(self._buckets) > self._max_buckets:
            self._buckets.popitem(last=False)  # the scene heard from longest ago: a full bucket
        return ok

    def snapshot(self) -> tuple[int, Counter]:
        with self._lock:
            return self.arrived, Counter(self.rejected)
