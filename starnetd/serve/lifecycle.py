"""The daemon's process: its exit codes, and how a signal stops it at every stage.

Standard library only, so that `starnetd run` sets its signal handlers before it imports the
daemon: torch and the model take seconds to import and load, and a SIGTERM meanwhile (a
service manager's stop, a `docker stop` right after a start) would kill the process with the
signal's default action (exit 143) instead of the clean exit 0 of every later stage.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from collections.abc import Callable

from starnetd.serve.service_manager import ServiceManager

log = logging.getLogger(__name__)

# Exit codes (README "Commands"; deploy/starnetd.service restarts on 4 and 5, not on 2 or 3:
# those repeat on every restart)
EXIT_OK, EXIT_CONFIG, EXIT_MODEL, EXIT_TRANSPORT, EXIT_WORKER = 0, 2, 3, 4, 5


class LoadingInterrupted(BaseException):
    """A stop asked for (a signal) while the daemon imports, loads the model and the kernels,
    raised by the signal handler where the main thread is. A BaseException, as
    KeyboardInterrupt is, so that no ``except Exception`` on the way turns it into a failed
    load: a kernel build's wait ends (subprocess kills the build) and the daemon exits 0."""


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
