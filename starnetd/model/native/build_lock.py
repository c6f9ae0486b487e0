"""An exclusive lock on a file that cannot outlive its holder, for one build at a time.

flock(2): the kernel releases it when the holder's file is closed, so when the holder dies,
however it dies (SIGKILL, the OOM killer): a waiter takes over at once, where a lock file
that only exists (torch's FileBaton) stays behind and is waited on forever. A holder that is
alive but never finishes is waited on for ``timeout_s``, then LockTimeout names the lock and
the holder's pid, which the holder writes into the file.

For a local cache directory: over NFS flock is a lease a dead host holds until it expires,
and a pid names nothing across PID namespaces (containers sharing a cache volume).

Standard library only: a test's subprocess loads this file alone to hold the lock, without
the seconds that importing torch with the package would take.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path

log = logging.getLogger(__name__)


class LockTimeout(TimeoutError):
    """The lock was held by a live process for longer than the waiter would wait."""


def _holder(fd: int) -> str:
    text = os.pread(fd, 32, 0).decode(errors="replace").strip()
    return f"pid {text}" if text.isdigit() else "a process that has not written its pid"


@contextlib.contextmanager
def held(path: Path, timeout_s: float, poll_s: float = 0.2) -> Iterator[None]:
    """Hold the exclusive lock on ``path`` (created if missing) for the ``with`` block,
    waiting up to ``timeout_s`` for a live holder; -> LockTimeout after that.

    The file stays behind when released: unlinked, a waiter could lock the old inode while
    a newcomer locks a new file of the same name, and both would hold "the" lock."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = time.monotonic() + timeout_s
        told = False
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                holder = _holder(fd)
                if time.monotonic() >= deadline:
                    raise LockTimeout(
                        f"{path} is still held by {holder} after {timeout_s:.0f} s: a build "
                        f"that does not finish (end that process, or wait for it and retry)"
                    ) from None
                if not told:
                    log.info(
                        "waiting up to %.0f s for the build of %s to finish (%s holds %s)",
                        timeout_s,
                        path.stem,
                        holder,
                        path,
                    )
                    told = True
                time.sleep(poll_s)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        try:
            yield
        finally:
            os.ftruncate(fd, 0)  # no pid of a process that no longer holds it
    finally:
        os.close(fd)  # releases the lock
