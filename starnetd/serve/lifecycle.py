"""The daemon's process: its exit codes, and how a signal stops it at every stage.

Standard library only, so that `starnetd run` sets its signal handlers before it imports the
daemon: torch and the model take seconds to import and load, and a SIGTERM meanwhile (a
service manager's stop, a `docker stop` right after a start) would kill the process with the
signal's default action (exit 143) instead of the clean exit 0 of every later stage.
"""

from __future__ import annotations

import contextlib
import faulthandler
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable

from starnetd.serve.service_manager import ServiceManager

log = logging.getLogger(__name__)

# Exit codes (README "Commands"; deploy/starnetd.service restarts on 4 and 5, not on 2 or 3:
# those repeat on every restart)
EXIT_OK, EXIT_CONFIG, EXIT_MODEL, EXIT_TRANSPORT, EXIT_WORKER = 0, 2, 3, 4, 5
EXIT_STOP_HUNG = 1  # faulthandler's exit code (exit_if_still_running)

# A stop still running this long after the longest it should take (Daemon.stop_takes_s, whose
# own margin covers closing the session and the interpreter's exit: measured under `stress`,
# up to 1.7 s) hangs. Kept small: compose's stop_grace_period (10 s) must outlast deploy/'s
# stop (6.5 s) and this, or its SIGKILL comes first and says nothing.
HUNG_AFTER_S = 3.0
# from the stacks' writing to the service manager's kill (ServiceManager.stopping's within_s)
STACKS_WRITTEN_S = 0.5


class LoadingInterrupted(BaseException):
    """A stop asked for (a signal) while the daemon imports, loads the model and the kernels,
    raised by the signal handler where the main thread is. A BaseException, as
    KeyboardInterrupt is, so that no ``except Exception`` on the way turns it into a failed
    load: a kernel build's wait ends (subprocess kills the build) and the daemon exits 0."""


def exit_if_still_running(after_s: float) -> float:
    """From now on, a process still running after_s later writes every thread's stack to
    stderr and exits EXIT_STOP_HUNG: a stop that hangs (a Zenoh close that never returns, a
    thread holding the GIL, the interpreter's exit) then ends by itself, showing where it hung,
    rather than by the service manager's SIGKILL, which shows nothing. faulthandler's timer is
    a C thread: it needs no GIL. The interpreter's exit cancels it once its modules are torn
    down. -> how long the service manager should give the stop (ServiceManager.stopping)."""
    stream, why = sys.stderr or sys.__stderr__, "no stderr"
    if stream is not None:
        try:
            faulthandler.dump_traceback_later(after_s, exit=True, file=stream)
            return after_s + STACKS_WRITTEN_S
        except (AttributeError, ValueError, RuntimeError, OSError) as exc:  # stderr has no fd
            why = str(exc)
    log.warning("a stop that hangs will not end by itself: %s", why)
    return after_s


# body(stop, loaded, manager) -> exit code: ``stop`` is set by a signal; the body sets
# ``loaded`` once it has loaded (till then a signal raises LoadingInterrupted in it)
Body = Callable[[threading.Event, threading.Event, ServiceManager], int]


def run_until_signalled(body: Body) -> int:
    """Run ``body`` with SIGINT and SIGTERM asking for a stop (-> EXIT_OK at any stage; a
    second signal exits at once) and SIGHUP logged and ignored: the config is read once (its
    default action would end the daemon, which systemd counts as a clean exit and does not
    restart)."""
    stop = threading.Event()
    loaded = threading.Event()  # till then, a stop asked for ends the loading where it is

    def on_signal(signum, _frame):
        if signum == signal.SIGHUP:
            log.warning("SIGHUP: ignored (the config is read at start: restart to change it)")
            return
        if stop.is_set():
            log.warning("second signal: exiting now")
            os._exit(128 + signum)
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()
        if not loaded.is_set():
            raise LoadingInterrupted(signal.Signals(signum).name)

    # A clean stop before READY says STOPPING: under Type=notify, an exit before READY is
    # otherwise a failed start, which Restart=on-failure restarts.
    manager = ServiceManager()
    previous: dict = {}
    try:
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # inside the try: a signal
            previous[s] = signal.signal(s, on_signal)  # as soon as one is set is caught
        log.info("starting, pid %d", os.getpid())  # a signal from here on stops it cleanly
        return body(stop, loaded, manager)
    except LoadingInterrupted as exc:  # nothing declared yet
        log.info("stopped by %s while loading", exc)
        manager.stopping(f"stopped by {exc} while loading")
        return EXIT_OK
    finally:
        loaded.set()  # first: a signal from here on must not raise in this finally
        for s, handler in previous.items():
            signal.signal(s, handler)


def exit_without_teardown(code: int) -> None:
    """End the process with ``code`` once the daemon has stopped (its session closed, its token
    withdrawn): the logs and standard streams flushed, then os._exit, skipping the
    interpreter's teardown. That teardown frees torch, numpy and Zenoh object by object, which
    took 2.4 s after a 20 s replay on a loaded 2-core machine (the log said "stopped" 12 ms
    after the signal), and it first joins every non-daemon thread: zenoh-python runs callbacks
    in such threads, and one whose entity outlives the session would hold the exit for ever."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            with contextlib.suppress(OSError, ValueError):  # a closed or broken pipe
                stream.flush()
    os._exit(code)
