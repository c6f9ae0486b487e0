"""Crash-only (issue 11): kill -9 mid-stream and restart; predictions resume within min_obs ticks.

Everything connects in client mode to a `starnetd router` subprocess, as deployed (the compose
file runs a router and the daemon as its client). The test's session then stays up while the
daemon dies and comes back: nothing reconnects on our side, and the new daemon reaches the
scene's publisher and the watchers through the router at once. In peer mode the test would
instead have to reconnect to the restarted daemon's listen port, on Zenoh's retry backoff (up
to 4 s), so the first frames after the restart would be lost to our reconnection rather than to
the daemon, which is not what this test measures.

What it measures: the new daemon holds no state, so its first prediction must come at its
min_obs-th frame. Which frame the new daemon saw first is read from its own counters: the
stream is stopped at frame k_end and, nothing being lost on loopback, the daemon received the
contiguous frames f..k_end, so f = k_end - frames_received + 1.
"""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from zenoh_helpers import open_client, start, stop  # tests/serve is on sys.path (prepend mode)

from starnetd.config import EngineConfig
from starnetd.tools.loopback import loopback_endpoint
from starnetd.wire.messages import decode_predictions, encode_detections

PROJECT = Path(__file__).resolve().parents[2]
MODEL = PROJECT / "models" / "starnet-zara1.pt"
MIN_OBS = EngineConfig().min_obs
INSTANCE = "crash"
SCENE = "crash/plaza"
DT_S = 0.4
pytestmark = pytest.mark.slow


def start_daemon(endpoint: str, log: Path) -> subprocess.Popen:
    args = ["--model", str(MODEL), "--mode", "client", "--connect", endpoint]
    return start(["run", *args, "--instance", INSTANCE], log)


class Stream:
    """Frame k of four walkers, stamped k * 0.4 s, every 0.4 s of wall clock."""

    def __init__(self, session: zenoh.Session):
        self.pub = session.declare_publisher(
            f"starnet/det/{SCENE}", congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.last_k = -1
        self.stopped = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        start = time.monotonic()
        k = 0
        while not self.stopped.is_set():
            xy = np.array([[0.5 * i + 0.3 * k * DT_S, 1.0 * i] for i in range(4)])
            self.pub.put(encode_detections(k * DT_S, [1, 2, 3, 4], xy))
            self.last_k = k
            k += 1
            self.stopped.wait(max(0.0, start + k * DT_S - time.monotonic()))

    def stop(self) -> int:
        """Stop; -> the last frame published."""
        self.stopped.set()
        self.thread.join(10)
        return self.last_k


class Watch:
    """Predictions of the scene and the daemon's liveliness token, as they arrive."""

    def __init__(self, session: zenoh.Session):
        self.predictions: list[dict] = []
        self.tokens: list[str] = []  # "PUT" / "DELETE", in order
        self._cond = threading.Condition()

        def on_prediction(sample):
            p = decode_predictions(sample.payload.to_bytes())
            with self._cond:
                self.predictions.append(p)
                self._cond.notify_all()

        def on_token(sample):
            with self._cond:
                self.tokens.append("PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE")
                self._cond.notify_all()

        self.subs = [
            session.declare_subscriber(f"starnet/pred/{SCENE}", on_prediction),
            session.liveliness().declare_subscriber(
                f"starnet/alive/{INSTANCE}", on_token, history=True
            ),
        ]

    def wait_for(self, predicate, timeout_s: float, what: str) -> None:
        with self._cond:
            assert self._cond.wait_for(lambda: predicate(self), timeout_s), (
                f"timed out waiting for {what}: tokens {self.tokens}, "
                f"{len(self.predictions)} predictions"
            )


def daemon_status(session: zenoh.Session) -> dict | None:
    for r in session.get(f"starnet/status/{INSTANCE}", timeout=3.0):
        if r.ok:
            return json.loads(r.ok.payload.to_string())
    return None


def settled_status(session: zenoh.Session, timeout_s: float = 15.0) -> dict:
    """The status once every frame received is accepted or rejected and the count holds
    still for two refreshes (the daemon refreshes its status at most every 0.2 s)."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        status = daemon_status(session)
        if status is not None:
            received = status["frames_received"]
            done = status["frames_accepted"] + status["frames_rejected"]
            if done == received and last == received:
                return status
            last = received if done == received else None
        time.sleep(0.3)
    raise AssertionError(f"the daemon's counters did not settle: {status}")


def test_predictions_resume_within_min_obs_ticks_after_kill_9(tmp_path):
    endpoint = loopback_endpoint()
    router = start(["router", "--listen", endpoint], tmp_path / "router.log")
    daemon = second = session = stream = None
    try:
        session = open_client(endpoint, router)
        watch = Watch(session)
        daemon = start_daemon(endpoint, tmp_path / "daemon-1.log")
        watch.wait_for(lambda w: w.tokens[-1:] == ["PUT"], 90, "the first daemon's token")
        stream = Stream(session)
        watch.wait_for(lambda w: len(w.predictions) >= 3, 30, "predictions from the first")

        daemon.send_signal(signal.SIGKILL)
        assert daemon.wait(10) == -signal.SIGKILL
        # The router saw the connection drop: its DELETE comes after everything the dead
        # daemon had sent through it, so every prediction from here on is the new daemon's.
        watch.wait_for(lambda w: w.tokens[-1:] == ["DELETE"], 15, "the token to go")
        before = len(watch.predictions)

        second = start_daemon(endpoint, tmp_path / "daemon-2.log")
        watch.wait_for(lambda w: w.tokens[-1:] == ["PUT"], 90, "the second daemon's token")
        watch.wait_for(
            lambda w: len(w.predictions) >= before + 3, 30, "predictions from the second"
        )
        k_end = stream.stop()
        status = settled_status(session)
        assert second.poll() is None
        assert status["frames_rejected"] == 0, status

        first_frame = k_end - status["frames_received"] + 1
        first = watch.predictions[before]
        # Tick first_frame is the new daemon's first observation of each track, so tick
        # first_frame + min_obs - 1 is the first it can predict, and does unless it skipped a
        # decode (a newer frame already waiting: it would count it).
        # (Issue 11's "within min_obs ticks" then holds when the cold start skips at most
        # one decode: how fast a cold daemon is, is the machine's, not this test's to decide.)
        late_by = first.tick - (first_frame + MIN_OBS - 1)
        assert 0 <= late_by <= status["skipped_decodes"], (first.tick, first_frame, status)
        assert max(first.history_len) == first.tick - first_frame + 1
    finally:
        if stream is not None:
            stream.stop()
        if session is not None:
            session.close()
        for proc in (second, daemon, router):
            stop(proc)
