"""systemd's notify protocol (sd_notify(3)), for a unit of Type=notify with WatchdogSec.

READY=1 once the daemon serves (its subscriptions and token declared), not when the process
starts: systemd orders dependents, and counts the start time, by it. WATCHDOG=1 from the
supervisor's loop, only while the daemon's own health check passes: a main thread that hangs
(a deadlock, the GIL held by a native call that never returns) sends nothing, and systemd
kills and restarts the daemon, where the liveliness token, kept alive by Zenoh's own threads,
would go on saying it is alive. STOPPING=1 when a stop begins, with EXTEND_TIMEOUT_USEC for
as long as the config lets the stop take.

Without $NOTIFY_SOCKET (not started by systemd, or Type=exec) every call does nothing. The
protocol is one datagram of "KEY=value" lines on a Unix socket; written here rather than
depending on a binding (systemd-python needs libsystemd's headers to install).
"""

from __future__ import annotations

import logging
import math
import os
import socket
import time
from collections.abc import Mapping

log = logging.getLogger(__name__)


class ServiceManager:
    def __init__(self, environ: Mapping[str, str] = os.environ, clock=time.monotonic):
        address = environ.get("NOTIFY_SOCKET") or None
        if address is not None and address.startswith("@"):  # Linux's abstract namespace
            address = "\0" + address[1:]
        self.address = address
        self._clock = clock
        # the watchdog is ours unless WATCHDOG_PID names another process (a wrapper's)
        usec, pid = environ.get("WATCHDOG_USEC"), environ.get("WATCHDOG_PID")
        ours = address is not None and usec and (not pid or pid == str(os.getpid()))
        # kicked twice per interval, as sd_watchdog_enabled(3) advises
        self.watchdog_every_s = int(usec) / 2e6 if ours and usec else None
        self._kicked_at = -float("inf")
        self.failures = 0

    def notify(self, *lines: str) -> bool:
        """Send ``lines`` as one message; -> whether it went (False without a socket). A
        failure is logged once and counted, never raised: the daemon serves on without it."""
        if self.address is None:
            return False
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
                s.connect(self.address)
                s.sendall("\n".join(lines).encode())
        except OSError as exc:
            if not self.failures:
                log.warning("NOTIFY_SOCKET %r: %s (systemd is not told)", self.address, exc)
            self.failures += 1
            return False
        return True

    def ready(self, status: str) -> None:
        self.notify("READY=1", f"STATUS={status}")

    def stopping(self, status: str, within_s: float | None = None) -> None:
        """within_s: how long the stop may take. systemd kills a unit whose stop outlasts
        its TimeoutStopSec; EXTEND_TIMEOUT_USEC (systemd 236 and later; never a shortening)
        gives it that long from now, so that a config's longer handover or shutdown timeout
        is not cut short by the unit's."""
        lines = ["STOPPING=1", f"STATUS={status}"]
        if within_s is not None:
            lines.append(f"EXTEND_TIMEOUT_USEC={math.ceil(within_s * 1e6)}")
        self.notify(*lines)

    def kick_watchdog(self) -> None:
        """WATCHDOG=1 if half the interval has passed since the last one (call it often)."""
        if self.watchdog_every_s is None:
            return
        now = self._clock()
        if now - self._kicked_at >= self.watchdog_every_s:
            self._kicked_at = now
            self.notify("WATCHDOG=1")
