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
