"""systemd's notify protocol: READY when serving, the watchdog kicked only while healthy."""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from zenoh_helpers import (  # tests/serve is on sys.path (prepend mode)
    LogReader,
    stop,
    unanswered_router,
)

from starnetd.serve.daemon import EXIT_OK, EXIT_WORKER, STOP_MARGIN_S, supervise
from starnetd.serve.lifecycle import EXIT_STOP_HUNG, HUNG_AFTER_S, STACKS_WRITTEN_S
from starnetd.serve.service_manager import ServiceManager
from starnetd.tools.loopback import loopback_endpoint

PROJECT = Path(__file__).resolve().parents[2]
MODEL = PROJECT / "models" / "starnet-zara1.pt"


class NotifySocket:
    """What systemd listens on: a Unix datagram socket, each message kept."""

    def __init__(self, address: str):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.settimeout(0.2)
        self.messages: list[str] = []

    def received(self, timeout_s: float = 0.0) -> list[str]:
        """Every message so far, reading for timeout_s more."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except TimeoutError:
                if time.monotonic() >= deadline:
                    return self.messages

    def wait_for(self, line: str, log: LogReader, count: int = 1, timeout_s: float = 60.0):
        """Until ``count`` messages hold ``line``; at once an AssertionError if the process
        that ``log`` reads exited."""
        deadline = time.monotonic() + timeout_s
        while sum(line in m.splitlines() for m in self.received()) < count:
            assert log.proc.poll() is None, f"exited {log.proc.returncode}:\n{log.text}"
            assert time.monotonic() < deadline, f"{count} x {line!r}: {self.messages}\n{log.text}"

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def notify_socket(tmp_path):
    sock = NotifySocket(str(tmp_path / "notify"))
    yield sock
    sock.close()


def start_notified(notify_socket: NotifySocket, *argv: str, watchdog_usec: int | None = None):
    """`starnetd ARGV` as systemd starts a Type=notify unit (WatchdogSec: watchdog_usec) ->
    a LogReader of it."""
    environ = {"NOTIFY_SOCKET": notify_socket.sock.getsockname()}
    if watchdog_usec is not None:
        environ["WATCHDOG_USEC"] = str(watchdog_usec)
    # faulthandler: a SIGABRT makes it write every thread's stack (serve_until_sigterm)
    environ["PYTHONFAULTHANDLER"] = "1"
    proc = subprocess.Popen(
        [sys.executable, "-m", "starnetd.cli", "--log-level", "info", *argv],
        cwd=PROJECT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, **environ},
    )  # fmt: skip
    return LogReader(proc)


def serve_until_sigterm(notify_socket: NotifySocket, log: LogReader) -> list[str]:
    """READY, the watchdog kicked twice, then SIGTERM: exit 0 -> every message it sent."""
    try:
        notify_socket.wait_for("READY=1", log)
        notify_socket.wait_for("WATCHDOG=1", log, count=2)
        log.proc.send_signal(signal.SIGTERM)
        try:
            code = log.proc.wait(30)
        except subprocess.TimeoutExpired:  # a stop that hangs: where each thread is
            log.proc.send_signal(signal.SIGABRT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                log.proc.wait(10)
            code = None
        assert code == EXIT_OK, log.join()
    finally:
        stop(log.proc)
    return notify_socket.received(0.3)


def test_messages_reach_the_socket_and_the_watchdog_is_kicked_twice_an_interval(notify_socket):
    now = [0.0]
    environ = {"NOTIFY_SOCKET": notify_socket.sock.getsockname(), "WATCHDOG_USEC": "2000000"}
    manager = ServiceManager(environ, clock=lambda: now[0])
    assert manager.watchdog_every_s == 1.0
    manager.ready("serving as a")
    for t in (0.0, 0.5, 0.99, 1.0, 1.5, 2.1):
        now[0] = t
        manager.kick_watchdog()
    manager.stopping("bye")
    assert notify_socket.received(0.3) == [
        "READY=1\nSTATUS=serving as a",
        "WATCHDOG=1",  # 0.0
        "WATCHDOG=1",  # 1.0
        "WATCHDOG=1",  # 2.1
        "STOPPING=1\nSTATUS=bye",
    ]


def test_an_abstract_socket_address_and_another_process_watchdog():
    """'@name' is Linux's abstract namespace; WATCHDOG_PID naming another process (a
    wrapper's) means the watchdog is not ours to kick."""
    name = f"starnetd-test-{time.monotonic_ns()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + name)
        sock.settimeout(5)
        environ = {"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}
        manager = ServiceManager(environ)
        assert manager.watchdog_every_s is None
        manager.kick_watchdog()  # nothing sent
        manager.ready("up")
        assert sock.recv(4096) == b"READY=1\nSTATUS=up"


def test_no_socket_means_nothing_sent_and_a_dead_one_is_counted_not_raised(tmp_path):
    assert ServiceManager({}).notify("READY=1") is False
    manager = ServiceManager({"NOTIFY_SOCKET": str(tmp_path / "gone")})
    assert manager.notify("READY=1") is False and manager.notify("READY=1") is False
    assert manager.failures == 2


class _Sickening:
    """A daemon whose health check fails from its third call on."""

    def __init__(self):
        self.calls, self.aborted = 0, False
        self.cfg = type("Cfg", (), {"shutdown_timeout_s": 1.0})()
        self.twin = None  # no other daemon answers for its name

    def stop_takes_s(self, handover: bool) -> float:
        return 3.0

    def health(self):
        self.calls += 1
        return "worker 0 stalled" if self.calls >= 3 else None

    def abort(self, timeout_s):
        self.aborted = True


def test_the_watchdog_is_not_kicked_once_the_daemon_is_unhealthy(notify_socket):
    """supervise kicks it after each healthy check; the failing check sends STOPPING with the
    problem instead, and the daemon exits 5."""
    environ = {"NOTIFY_SOCKET": notify_socket.sock.getsockname(), "WATCHDOG_USEC": "2000000"}
    daemon = _Sickening()
    seconds = itertools.count()  # a second passes between kicks, whatever the machine's pace
    manager = ServiceManager(environ, clock=lambda: next(seconds))
    code = supervise(daemon, threading.Event(), poll_s=0.0, manager=manager)
    assert code == EXIT_WORKER and daemon.aborted
    assert notify_socket.received(0.3) == [
        "WATCHDOG=1",
        "WATCHDOG=1",
        "STOPPING=1\nSTATUS=worker 0 stalled\nEXTEND_TIMEOUT_USEC=3000000",
    ]


def test_the_daemon_is_ready_when_serving_kicks_its_watchdog_and_says_it_stops(
    notify_socket, tmp_path
):
    """A real `starnetd run` as systemd starts a Type=notify unit with WatchdogSec=1: a fleet
    member whose config lets a stop take longer than the unit's TimeoutStopSec (5 s) asks for
    that long when it begins to stop."""
    config = tmp_path / "c.toml"
    config.write_text("shutdown_timeout_s = 3.0\n[fleet]\nhandover_timeout_s = 8.0\n")
    log = start_notified(
        notify_socket, "run", "--model", str(MODEL), "--listen", loopback_endpoint(),
        "--instance", "notified", "--mode", "peer", "--config", str(config),
        "--fleet", "notify-test", watchdog_usec=1_000_000,
    )  # fmt: skip
    messages = serve_until_sigterm(notify_socket, log)
    assert "running as notified" in log.join()  # logged once declared, before READY
    assert messages[0] == "READY=1\nSTATUS=serving as notified", messages
    takes_s = 8.0 + 0.5 + 3.0 + STOP_MARGIN_S  # Daemon.stop_takes_s, then hung
    within_us = round((takes_s + HUNG_AFTER_S + STACKS_WRITTEN_S) * 1e6)
    assert messages[-1] == (
        f"STOPPING=1\nSTATUS=stopping on a signal\nEXTEND_TIMEOUT_USEC={within_us}"
    ), messages


def test_the_router_is_ready_once_it_listens_and_kicks_its_watchdog(notify_socket):
    """`starnetd router` under a copy of the unit (Type=notify, WatchdogSec): without READY
    systemd failed its start after TimeoutStartSec and restarted it, again and again."""
    endpoint = loopback_endpoint()
    log = start_notified(notify_socket, "router", "--listen", endpoint, watchdog_usec=1_000_000)
    messages = serve_until_sigterm(notify_socket, log)
    assert messages[0] == f"READY=1\nSTATUS=routing on {endpoint}", messages
    assert messages[-1] == "STOPPING=1\nSTATUS=stopping on a signal", messages


def test_a_stop_before_ready_says_stopping(notify_socket, tmp_path):
    """Under Type=notify an exit before READY is a failed start, which Restart=on-failure
    restarts: a SIGTERM while the Zenoh session opens (a router that does not answer) exits
    0 having said STOPPING, and never READY."""
    log = start_notified(
        notify_socket, "run", "--model", str(MODEL), *unanswered_router(tmp_path),
        "--instance", "early",
    )  # fmt: skip
    log.sigterm_once("opening a zenoh session")  # exit 0 (EXIT_OK)
    assert notify_socket.received(0.3) == [
        "STOPPING=1\nSTATUS=stopped while the zenoh session was opening"
    ]


_SUPERVISED = """
import sys, threading, time
from starnetd.serve.daemon import supervise

class Daemon:
    cfg = type("Cfg", (), {"shutdown_timeout_s": 0.1})()
    twin = None

    def stop_takes_s(self, handover):
        return 0.2

    def health(self):
        return None

    def stop(self, timeout_s):
        if sys.argv[1] == "stop":
            time.sleep(600)  # a close that never returns

stop = threading.Event()
stop.set()  # a signal came
code = supervise(Daemon(), stop, poll_s=0.01, hung_after_s=float(sys.argv[2]))
print("supervise returned", code, flush=True)
if sys.argv[1] == "exit":  # the interpreter's exit hangs: it joins a thread that never ends,
    threading.Thread(target=time.sleep, args=(600,)).start()  # as zenoh-python's callbacks'
"""


@pytest.mark.parametrize("hangs_in", ["stop", "exit", "nowhere"])
def test_a_stop_that_hangs_ends_the_process_showing_where(hangs_in):
    """A stop still running hung_after_s past the longest it should take (here 0.2 + 2 s)
    exits EXIT_STOP_HUNG with every thread's stack on stderr, whether it hangs in the daemon's
    stop or after it (the interpreter's exit); a stop that ends exits as it says (given a
    minute: the exit of a process that imported torch takes seconds on a loaded machine)."""
    hung_after_s = "60" if hangs_in == "nowhere" else "2"
    proc = subprocess.run(
        [sys.executable, "-c", _SUPERVISED, hangs_in, hung_after_s],
        cwd=PROJECT, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    if hangs_in == "nowhere":
        assert proc.returncode == EXIT_OK, proc.stderr
        assert "Timeout" not in proc.stderr and "supervise returned 0" in proc.stdout
        return
    assert proc.returncode == EXIT_STOP_HUNG, (proc.stdout, proc.stderr)
    assert "Timeout (0:00:02.200000)!" in proc.stderr, proc.stderr  # faulthandler's header
    if hangs_in == "stop":
        assert "line" in proc.stderr and "in stop" in proc.stderr, proc.stderr
        assert "supervise returned" not in proc.stdout
    else:
        assert "in _shutdown" in proc.stderr and "supervise returned 0" in proc.stdout


_STOP_RAISES = """
import sys, threading
from dataclasses import replace
from starnetd.config import load_daemon_config
from starnetd.serve import daemon, fleet, lifecycle
from starnetd.serve.service_manager import ServiceManager

def close(self):
    raise RuntimeError("a bug in the fleet's close")

fleet.Fleet.close = close
stop = threading.Event()

class Manager(ServiceManager):
    def ready(self, status):
        stop.set()  # a signal as soon as it serves

cfg = replace(load_daemon_config(sys.argv[1]), model_path=sys.argv[2])
code = daemon.serve(cfg, stop, threading.Event(), Manager({}))
print("serve returned", code, flush=True)
lifecycle.exit_without_teardown(code)  # as `run` ends (the teardown is not under test)
"""


def test_a_stop_that_raises_closes_the_session_and_exits_5(tmp_path):
    """A bug in the stop (here the fleet's close) left the Zenoh session open, whose queryables'
    callback threads (zenoh-python's, not daemon threads) then held the process for ever."""
    config = tmp_path / "c.toml"
    config.write_text(
        'instance = "raising"\nshutdown_timeout_s = 1.0\n[fleet]\nname = "raising"\n'
        f'handover_timeout_s = 1.0\n[zenoh]\nmode = "peer"\nlisten = ["{loopback_endpoint()}"]\n'
    )
    proc = subprocess.run(
        [sys.executable, "-c", _STOP_RAISES, str(config), str(MODEL)],
        cwd=PROJECT, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert proc.returncode == EXIT_WORKER, (proc.stdout, proc.stderr)
    assert "serve returned 5" in proc.stdout
    assert "internal error while stopping" in proc.stderr
    assert "a bug in the fleet's close" in proc.stderr  # the traceback, logged
