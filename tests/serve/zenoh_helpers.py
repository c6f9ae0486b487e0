"""Helpers shared by the tests that talk to a daemon over real Zenoh sessions."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from starnetd.config import ZenohConfig
from starnetd.session import TransportError, open_session

PROJECT = Path(__file__).resolve().parents[2]


def get_status(session: zenoh.Session, instance: str, timeout_s: float = 3.0) -> dict:
    """The status JSON of one daemon (its queryable starnet/status/<instance>)."""
    for r in session.get(f"starnet/status/{instance}", timeout=timeout_s):
        if r.ok:
            return json.loads(r.ok.payload.to_string())
    raise AssertionError(f"no status reply from {instance}")


def start(args: list[str], log: Path) -> subprocess.Popen:
    with log.open("w") as out:  # the child keeps its own descriptor
        return subprocess.Popen(
            [sys.executable, "-m", "starnetd.cli", "--log-level", "info", *args],
            cwd=PROJECT,
            stdout=out,
            stderr=subprocess.STDOUT,
        )


class LogReader:
    """A child's output (text mode, stdout=PIPE), read as it comes on a thread of its own."""

    def __init__(self, proc: subprocess.Popen):
        self.proc, self.lines = proc, []
        self._thread = threading.Thread(target=lambda: self.lines.extend(proc.stdout), daemon=True)
        self._thread.start()

    @property
    def text(self) -> str:
        return "".join(self.lines)

    def wait_for(self, text: str, timeout_s: float = 60.0) -> None:
        """Until a line holds ``text``; an AssertionError at once if the child exited."""
        deadline = time.monotonic() + timeout_s
        while not any(text in line for line in self.lines):
            assert self.proc.poll() is None, f"exited {self.proc.returncode}:\n{self.text}"
            assert time.monotonic() < deadline, f"no {text!r} within {timeout_s} s:\n{self.text}"
            time.sleep(0.05)

    def join(self) -> str:
        """Everything the child wrote, once it has exited."""
        self._thread.join(10)
        return self.text

    def sigterm_once(self, text: str, wait_s: float = 60.0) -> str:
        """SIGTERM the child once a line holds ``text``; it must exit 0 within wait_s (it is
        killed otherwise) -> everything it wrote."""
        try:
            self.wait_for(text)
            self.proc.send_signal(signal.SIGTERM)
            assert self.proc.wait(wait_s) == 0, self.text
        finally:
            stop(self.proc)
        return self.join()


def unanswered_router(tmp_path: Path) -> list[str]:
    """`run` flags for a client of a router that never answers (a free loopback port): its
    session's open waits out a connect timeout of 300 s."""
    from starnetd.tools.loopback import loopback_endpoint

    timeout = tmp_path / "zenoh.json5"
    timeout.write_text('{"connect": {"timeout_ms": 300000}}')
    return ["--mode", "client", "--connect", loopback_endpoint(), "--zenoh-config", str(timeout)]


def open_client(endpoint: str, router: subprocess.Popen, timeout_s: float = 30.0):
    """A client session of the router, once the router accepts connections."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return open_session(ZenohConfig(mode="client", connect=(endpoint,)))
        except TransportError:
            if router.poll() is not None or time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def stop(proc: subprocess.Popen | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
