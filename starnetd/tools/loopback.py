"""Loopback endpoints for the demo, the benchmarks and the tests (never another address)."""

from __future__ import annotations

import socket


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (the OS picks it; a race with another binder is
    possible but rare, and the session that then fails to listen says so)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_endpoint() -> str:
    """``tcp/127.0.0.1:<free port>``: a Zenoh endpoint to listen on."""
    return f"tcp/127.0.0.1:{free_port()}"


def wait_port(port: int, proc, timeout_s: float = 30.0) -> float:
    """-> when 127.0.0.1:port first accepted a connection (a restarted router is back).
    Raises RuntimeError if ``proc`` (the process that should listen) exits or time runs out."""
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return time.monotonic()
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"nothing listens on 127.0.0.1:{port}") from None
            time.sleep(0.02)
