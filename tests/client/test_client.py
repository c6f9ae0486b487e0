"""The client library against a daemon over real Zenoh sessions on loopback (multicast off)."""

from __future__ import annotations

import logging
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from starnetd.client import Client
from starnetd.config import DaemonConfig, ZenohConfig
from starnetd.model.checkpoint import load_model
from starnetd.serve.daemon import Daemon
from starnetd.serve.transport import DaemonTransport
from starnetd.tools.loopback import loopback_endpoint

PROJECT = Path(__file__).resolve().parents[2]
MODEL = PROJECT / "models" / "starnet-zara1.pt"
WARMUP_S = 0.5  # the daemon's matching_warmup_s: after it, an unwatched tier goes unencoded


@pytest.fixture(scope="module")
def daemon():
    """An in-process daemon, lossless (every frame decoded), listening on a free port."""
    endpoint = loopback_endpoint()
    model, meta = load_model(MODEL)
    cfg = DaemonConfig(
        model_path=str(MODEL),
        instance="client-test",
        lossless=True,
        scene_idle_s=3600,
        matching_warmup_s=WARMUP_S,
        zenoh=ZenohConfig(listen=(endpoint,)),
    )
    d = Daemon(
        cfg, model, meta, DaemonTransport(cfg.zenoh, cfg.keys, cfg.instance, cfg.matching_warmup_s)
    )
    d.start()
    try:
        yield d, endpoint
    finally:
        d.stop(2.0)


def walkers(k: int, n: int = 5) -> tuple[list[int], np.ndarray]:
    """Frame k of n people walking in parallel lines at 1 m/s."""
    return list(range(n)), np.array([[0.4 * k, 1.5 * i] for i in range(n)])


def prediction_fields(scene: str) -> dict:
    """encode_predictions's fields but tick and stamp_s: one track, K = 2, T = 3."""
    return dict(
        scene=scene,
        dt_s=0.4,
        model_id="m",
        ids=[1],
        history_len=np.array([2]),
        positions=np.zeros((1, 2)),
        samples=np.zeros((2, 3, 1, 2), np.float32),
    )


def feed_until(pub, condition, start: int = 0, timeout_s: float = 60.0) -> int:
    """Publish frame after frame (0.4 s of scene time each, as fast as the condition is not
    met) until condition() holds; -> frames sent. DROP publishers lose frames until the
    daemon's subscription is known, hence the loop instead of a fixed count."""
    deadline = time.monotonic() + timeout_s
    k = start
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        pub.put(0.4 * k, *walkers(k))
        k += 1
        time.sleep(0.02)
    return k


def test_tiers_over_zenoh_match_the_full_message_and_unwanted_tiers_are_not_encoded(daemon):
    _, endpoint = daemon
    with Client(connect=[endpoint]) as client:
        compact = client.subscribe("tiers", tier="compact")
        summary = client.subscribe("tiers", tier="summary")
        got: dict[str, dict[int, object]] = {"compact": {}, "summary": {}}
        lock = threading.Lock()

        def drain() -> bool:
            for tier, sub in (("compact", compact), ("summary", summary)):
                while (p := sub.get(0)) is not None:
                    with lock:
                        got[tier][p.tick] = p
            return len(set(got["compact"]) & set(got["summary"])) >= 3

        pub = client.publisher("tiers")
        with pytest.raises(ValueError, match="wildcard"):  # the daemon's bad_scene
            client.publisher("tiers/*")
        sent = feed_until(pub, drain)
        # Past the warm-up of the scene's publishers, the full tier (nobody subscribes to it)
        # is no longer encoded while the other two go on. With the feed paused, the warm-up
        # over and the daemon idle, its status counts every message it has encoded.
        time.sleep(WARMUP_S)  # not a wait for a result: the daemon's rule is about age
        before = _settled(client)["published"]
        sent = feed_until(pub, lambda: _published(client)["summary"] >= before["summary"] + 3, sent)
        after = _published(client)
        assert after["full"] == before["full"], (before, after)
        assert after["compact"] >= before["compact"] + 3, (before, after)
        # the full message of the latest tick (encoded for the query) against what came
        deadline = time.monotonic() + 30
        while True:
            drain()
            reply = client.latest("tiers", tier="full")
            assert reply.notes == [] and len(reply.predictions) == 1
            full = reply.predictions[0]
            if full.tick in got["compact"] and full.tick in got["summary"]:
                break
            assert time.monotonic() < deadline, (full.tick, sorted(got["compact"]))
        c, s = got["compact"][full.tick], got["summary"][full.tick]
        assert (c.tier, s.tier, full.tier) == ("compact", "summary", "full")
        assert c.ids == s.ids == full.ids == list(range(5)) and s.samples is None
        assert c.instance == "client-test" and c.step_stamps()[0] == pytest.approx(
            (full.tick + 1) * 0.4
        )
        assert np.abs(c.samples - full.samples).max() < 0.01  # float16 offsets: cm kept
        np.testing.assert_allclose(s.mean, full.mean, atol=1e-6)
        np.testing.assert_allclose(s.cov, full.cov, atol=1e-6)
        one = client.latest("tiers", track=3).predictions
        assert len(one) == 1 and one[0].ids == [3] and one[0].tier == "full"
        assert sent > 0


def test_a_slow_reader_gets_the_latest_tick_and_the_skipped_ones_are_counted(daemon):
    _, endpoint = daemon
    with Client(connect=[endpoint]) as client:
        sub = client.subscribe("slow", tier="summary")
        pub = client.publisher("slow")
        # nothing is read while ten predictions arrive
        feed_until(pub, lambda: sub.received >= 10)
        first = sub.get(5.0)
        # ten consecutive ticks (lossless daemon) arrived unread: the one read is the newest of
        # them or later, and every message is either read, dropped (counted) or still waiting
        assert first is not None and first.tick >= 10, first
        with sub._cond:
            assert sub.pending <= 1  # one scene: one slot
            assert sub.received == sub.dropped + 1 + sub.pending
        with pytest.raises(ValueError, match="tier"):
            client.subscribe("slow", tier="f16")


def test_callback_delivery_runs_off_the_zenoh_thread_and_survives_a_failing_callback(daemon):
    _, endpoint = daemon
    seen: list[tuple[int, str]] = []

    def on_prediction(p) -> None:
        seen.append((p.tick, threading.current_thread().name))
        if len(seen) == 1:
            raise RuntimeError("a consumer bug")

    with Client(connect=[endpoint]) as client:
        client.subscribe("callback", tier="summary", callback=on_prediction)
        feed_until(client.publisher("callback"), lambda: len(seen) >= 3)
    assert all(name.startswith("starnetd-client") for _, name in seen)
    ticks = [t for t, _ in seen]
    assert ticks == sorted(ticks)


def test_the_readme_robot_example_runs_as_written(daemon):
    """The README's client example, verbatim, against the daemon while a tracker feeds it."""
    _, endpoint = daemon
    readme = (PROJECT / "README.md").read_text()
    block = re.search(r"<!-- robot-example -->\n```python\n(.*?)```", readme, re.S)
    assert block, "README lost its robot example"
    code = block.group(1)
    assert len(code.strip().splitlines()) <= 12
    env = dict(os.environ, STARNETD_CONNECT=endpoint)
    robot = subprocess.Popen(
        [sys.executable, "-c", code],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=PROJECT,
    )
    try:
        with Client(connect=[endpoint]) as tracker:
            feed_until(tracker.publisher("readme"), lambda: robot.poll() is not None, 0, 120)
        out = robot.communicate(timeout=30)[0]
    finally:
        if robot.poll() is None:
            robot.kill()
    assert robot.returncode == 0, out
    lines = [line for line in out.splitlines() if line.startswith("readme tick")]
    assert len(lines) >= 3, out


def _published(client: Client) -> dict:
    return client.status("client-test")[0]["published"]


def wait_for(predicate, timeout_s: float = 30.0):
    """predicate's first true result, asked again until then (an AssertionError after
    timeout_s)."""
    deadline = time.monotonic() + timeout_s
    while not (result := predicate()):
        assert time.monotonic() < deadline, predicate
        time.sleep(0.05)
    return result


def _settled(client: Client, timeout_s: float = 30.0) -> dict:
    """The status once every frame received is handled and two polls agree (an idle worker
    refreshes its snapshot every 0.1 s)."""
    deadline = time.monotonic() + timeout_s
    last = None
    while True:
        status = client.status("client-test")[0]
        done = status["frames_accepted"] + status["frames_rejected"]
        idle = status["inbox"]["depth"] == 0 and done == status["frames_received"]
        if idle and last is not None and last == (done, status["published"]):
            return status
        last = (done, status["published"]) if idle else None
        assert time.monotonic() < deadline, status
        time.sleep(0.15)


def test_a_rogue_publisher_or_queryable_is_a_note_not_an_exception(daemon, monkeypatch):
    """Whatever other peers put or reply: latest() and status() give notes and skip what
    they cannot read; a reading thread (a callback's) outlives a message the decoder chokes
    on and delivers the next one."""
    import msgpack

    import starnetd.client as client_module
    from starnetd.wire.messages import MessageError, encode_predictions

    _, endpoint = daemon
    fields = prediction_fields("rogue")
    good = [encode_predictions(tick=k, stamp_s=0.4 * k, **fields) for k in (1, 2)]
    overflow = msgpack.unpackb(good[0], raw=False)
    overflow["history_len"] = [(1 << 64) - 1]  # OverflowError from numpy, before its check
    overflow = msgpack.packb(overflow, use_bin_type=True)
    errors = [b"\xff\xfe", b'{"message": "busy"}', b"[" * 100_000 + b"]" * 100_000]
    with Client(connect=[endpoint]) as rogue, Client(connect=[endpoint]) as client:

        def answer(query):
            for err in errors:
                query.reply_err(err)
            query.reply(query.key_expr, overflow)

        rogue.session.declare_queryable("starnet/pred/rogue", answer)
        rogue.session.declare_queryable(
            "starnet/status/rogue", lambda q: q.reply(q.key_expr, errors[2])
        )
        # The queryables reach the daemon's router a moment after their declaration: asked
        # again until they answer (a query before then finds nothing).
        reply = wait_for(lambda: (r := client.latest("rogue")).notes and r)
        assert reply.predictions == [] and len(reply.notes) == 4, reply.notes
        assert "undecodable reply" in reply.notes[3] and "history_len[0]" in reply.notes[3]
        assert reply.notes[0] == repr(b"\xff\xfe") and reply.notes[1] == '{"message": "busy"}'
        wait_for(  # the rogue's status queryable answers (its reply is not JSON) ...
            lambda: any(
                r.ok is not None for r in client.session.get("starnet/status/rogue", timeout=2.0)
            )
        )
        assert all(s["instance"] != "rogue" for s in client.status())  # ... and is skipped
        # a decoder's bug (none is known: the decoder is stubbed to have one) is counted
        real = client_module.decode_predictions

        def buggy(payload):
            if payload == good[0]:
                raise OverflowError("a bug")
            return real(payload)

        monkeypatch.setattr(client_module, "decode_predictions", buggy)
        seen = []
        sub = client.subscribe("rogue", callback=seen.append)
        pub = rogue.session.declare_publisher("starnet/pred/rogue")
        deadline = time.monotonic() + 30
        while not sub.undecodable:  # the thread that reads has met the bug...
            assert time.monotonic() < deadline, sub.received
            pub.put(good[0])
            time.sleep(0.05)
        while not seen:  # ...and goes on reading
            assert time.monotonic() < deadline, (sub.undecodable, sub.last_error)
            pub.put(good[1])
            time.sleep(0.05)
        assert {p.tick for p in seen} == {2} and isinstance(sub.last_error, OverflowError)
        # the robot's own mistakes are errors at once, not frames the daemon drops
        tracker = client.publisher("rogue-det")
        with pytest.raises(MessageError, match="xy\\[3\\]") as info:
            tracker.put(1.0, [1, 2], np.array([[0.0, 1.0], [2.0, np.nan]]))
        assert info.value.reason == "non_finite" and tracker.sent == 0
        with pytest.raises(ValueError, match="ends a query parameter"):
            client.latest("rogue", track="cart;tier=full")


def test_a_scene_is_read_in_tick_order_across_a_handover_and_a_restarted_clock(daemon):
    """Two publishers of one scene (a fleet member leaving and its successor) may send the
    same ticks, the older last: a tick not after the last one read is skipped and counted; a
    clock restarted further back than restart_s is read."""
    from starnetd.wire.messages import encode_predictions

    _, endpoint = daemon
    fields = prediction_fields("handover")
    arrived: list[bytes] = []
    with Client(connect=[endpoint]) as members, Client(connect=[endpoint]) as client:
        sub = client.subscribe("handover", tap=lambda _key, payload: arrived.append(payload))
        pub = members.session.declare_publisher("starnet/pred/handover")
        deadline = time.monotonic() + 30
        while not pub.matching_status.matching:  # then each put is sent once (reliable)
            assert time.monotonic() < deadline, "the subscription is not known"
            time.sleep(0.05)

        def read(tick: int) -> int | None:
            """tick published once, waited for; -> the tick read (None: none)."""
            n, deadline = len(arrived), time.monotonic() + 30
            pub.put(encode_predictions(tick=tick, stamp_s=0.4 * tick, **fields))
            while len(arrived) == n:
                assert time.monotonic() < deadline, f"tick {tick} did not arrive"
                time.sleep(0.01)
            p = sub.get(0.5)  # it is waiting, or was skipped: the wait ends either way
            return None if p is None else p.tick

        assert read(40) == 40
        assert read(40) is None and read(39) is None  # the leaving member's ticks
        assert sub.repeated == 2 and sub.received == len(arrived) == 3
        assert read(41) == 41
        assert read(30) is None  # 4.4 s of scene time behind: restart_s is 10 s by default
        repeated = sub.repeated
        assert read(5) == 5 and sub.repeated == repeated  # 14.4 s behind: a restarted clock
        assert read(6) == 6
        # restart_s above a tick (below it, any tick passed for a restarted clock, and this
        # could not fail): read again at once, tick 6 repeats ...
        sub.restart_s = 5.0
        assert read(6) is None and sub.repeated == repeated + 1
        time.sleep(5.1)  # ... the scene silent for restart_s: forgotten, it may begin again
        assert read(6) == 6 and sub.repeated == repeated + 1


def test_closed_subscriptions_and_publishers_are_let_go_and_read_nothing(daemon):
    """The client kept every subscription and publisher it ever made, closed or not (10,000
    subscribe and close cycles: 20,000 kept, with their unread messages); a closed
    subscription's get() still gave what was waiting."""
    import gc

    from starnetd.wire.messages import encode_predictions

    _, endpoint = daemon
    with Client(connect=[endpoint]) as client:
        for _ in range(200):
            client.subscribe("cycle").close()
            client.publisher("cycle").close()
        gc.collect()
        assert len(client._closeables) == 0
        kept = client.subscribe("kept", tier="summary")
        assert list(client._closeables) == [kept]  # an open one is closed with the client
        fields = prediction_fields("waiting")
        with client.subscribe("waiting") as sub:
            sub._on_sample(
                _Sample("starnet/pred/waiting", encode_predictions(tick=1, stamp_s=0.4, **fields))
            )
            assert sub.pending == 1
        assert sub.get(0) is None and sub.pending == 0
        with client.subscribe("**") as many:  # a publisher of many names: bounded
            many.max_waiting = 2
            for scene in ("a", "b", "c"):
                payload = encode_predictions(tick=1, stamp_s=0.4, **prediction_fields(scene))
                many._on_sample(_Sample(f"starnet/pred/{scene}", payload))
            assert many.pending == 2 and many.dropped == 1
            assert [many.get(0).scene, many.get(0).scene] == ["b", "c"]  # "a" waited longest
    assert kept._closed


class _Sample:
    """What Zenoh's thread hands a subscription's callback, of a PUT."""

    def __init__(self, key: str, payload: bytes):
        import zenoh

        self.kind, self.key_expr = zenoh.SampleKind.PUT, key
        self.payload = zenoh.ZBytes(payload)


def _wait_matching(publisher: zenoh.Publisher) -> None:
    """Until the publisher knows of a subscriber (then each put reaches it: reliable)."""
    wait_for(lambda: publisher.matching_status.matching)


def test_get_returns_within_its_timeout_while_skipped_messages_keep_coming(daemon, monkeypatch):
    """get(timeout_s) went on as long as messages it skips (undecodable, as a rogue
    publisher's; repeated ticks of many scenes in a handover) kept the queue from emptying:
    40 waiting at 50 ms of decode each held get(0.2) for 2 s."""
    import starnetd.client as client_module
    from starnetd.wire.messages import MessageError

    _, endpoint = daemon

    def slow_and_undecodable(payload):
        time.sleep(0.05)  # the decode's cost, not a wait for a result
        raise MessageError("not_msgpack", "junk")

    with Client(connect=[endpoint]) as rogue, Client(connect=[endpoint]) as client:
        sub = client.subscribe("skipped/**")
        _wait_matching(rogue.session.declare_publisher("starnet/pred/skipped/probe"))
        for i in range(40):
            rogue.session.put(f"starnet/pred/skipped/{i}", b"junk")
        wait_for(lambda: sub.pending == 40)
        monkeypatch.setattr(client_module, "decode_predictions", slow_and_undecodable)
        started = time.monotonic()
        assert sub.get(0.2) is None
        # 40 decodes take 2 s at the least: a get that went on until the queue emptied
        # leaves none pending, whatever the machine's pace (no bound on the time it took)
        assert sub.pending > 0, (time.monotonic() - started, sub.undecodable)


def test_undecodable_messages_are_each_counted_and_logged_once_in_a_while(daemon, caplog):
    """A warning per undecodable message: a daemon of a newer version, 20 scenes at 2.5 Hz,
    was 50 lines a second in a robot's log."""
    _, endpoint = daemon
    with Client(connect=[endpoint]) as rogue, Client(connect=[endpoint]) as client:
        sub = client.subscribe("junk/**")
        _wait_matching(rogue.session.declare_publisher("starnet/pred/junk/probe"))
        for i in range(20):
            rogue.session.put(f"starnet/pred/junk/{i}", b"junk")
        wait_for(lambda: sub.pending == 20)
        with caplog.at_level(logging.WARNING, logger="starnetd.client"):
            while sub.pending:
                assert sub.get(0) is None
        lines = [r for r in caplog.records if "undecodable prediction" in r.getMessage()]
        assert sub.undecodable == 20 and len(lines) == 1, (sub.undecodable, len(lines))


def test_a_publisher_refuses_at_once_what_the_daemon_refuses_whatever_its_config(daemon):
    """Each frame here went out and the daemon dropped it (its decoder, or its engine's
    check that no config changes), the tracker none the wiser: a coordinate beyond float32
    (the wire's: it arrives infinite), an id twice, epoch milliseconds for seconds, a frame
    or source name over 256 bytes; a seq past 2^64 was msgpack's OverflowError."""
    import starnetd.client as client_module
    from starnetd.config import EngineConfig
    from starnetd.engine.streaming import MAX_ABS_STAMP_S, is_stamp, validate_detections
    from starnetd.wire.messages import MessageError, decode_detections, encode_detections

    def daemon_refuses(stamp_s, ids, xy, **named) -> str | None:
        """Why the daemon drops this frame as the client used to send it."""
        try:
            det = decode_detections(encode_detections(stamp_s, ids, xy, **named))
        except MessageError as exc:
            return exc.reason
        if not is_stamp(det.stamp_s):
            return "bad_timestamp"
        return validate_detections(EngineConfig(), det.tracks())[1]

    frame = (1.0, [1], [[0.0, 0.0]])
    cases = [
        ((1.0, [1, 2], [[0.0, 1.0], [1e39, 0.0]]), {}, "non_finite"),
        ((1.0, [17, np.int64(17)], [[0.0, 0.0], [1.0, 1.0]]), {}, "duplicate_id"),
        ((1.7e12, [1], [[0.0, 0.0]]), {}, "bad_timestamp"),
        (frame, {"frame": "f" * 257}, "bad_value"),
        (frame, {"source": "é" * 129}, "bad_value"),
    ]
    _, endpoint = daemon
    with Client(connect=[endpoint]) as client:
        tracker = client.publisher("refused")
        for args, named, reason in cases:
            assert daemon_refuses(*args, **named) == reason, (args, named)
            with pytest.raises(MessageError) as info:
                tracker.put(*args, **named)
            assert info.value.reason == reason, (args, named, info.value)
        with pytest.raises(MessageError, match="seq") as info:
            tracker.put(*frame, seq=1 << 64)
        assert info.value.reason == "bad_value" and tracker.sent == 0
        # the edges go: 1e11 s, 256 bytes, seq 2^64 - 1, numpy ids; float32's largest (the
        # daemon's max_abs_coord_m, a config, is its own to apply)
        args = (1e11, np.array([1, 2]), [[0.0, 0.0], [1.0, 1.0]])
        assert daemon_refuses(*args, frame="f" * 256) is None
        tracker.put(*args, frame="f" * 256, seq=(1 << 64) - 1)
        edge = float(np.finfo(np.float32).max)
        tracker.put(1.0, [1], [[edge, -edge]])
        assert tracker.sent == 2
        with client.publisher("refused") as scoped:  # a publisher is a context manager too
            scoped.put(*frame)
        with pytest.raises(zenoh.ZError, match="Undeclared"):
            scoped.put(*frame)
    assert client_module.MAX_ABS_STAMP_S == MAX_ABS_STAMP_S  # the client's copy (no torch)


def test_latest_gives_the_newest_tick_of_a_scene_answered_twice(daemon):
    """Two daemons answering for a scene (a fleet's handover; daemons fed alike): Zenoh's
    default consolidation kept one reply per key, and with no timestamps on the replies
    the last to come, here the older tick."""
    from starnetd.wire.messages import encode_predictions

    _, endpoint = daemon
    fields = prediction_fields("twice")
    newer, older = (encode_predictions(tick=t, stamp_s=0.4 * t, **fields) for t in (12, 10))

    def answer(query):  # one replier for two: the replies of one link come in order
        query.reply("starnet/pred/twice", newer)
        query.reply("starnet/pred/twice", older)

    with Client(connect=[endpoint]) as members, Client(connect=[endpoint]) as client:
        members.session.declare_queryable("starnet/pred/**", answer, complete=False)
        # the queryable reaches the router a moment after its declaration
        reply = wait_for(lambda: (r := client.latest("twice")).predictions and r)
        assert [p.tick for p in reply.predictions] == [12] and reply.notes == [], reply
        assert [p.tick for p in client.latest("twi$*").predictions] == [12]  # a wildcard


def test_a_scene_that_is_no_key_expression_is_a_value_error_and_one_endpoint_a_str(daemon):
    """subscribe, latest and status passed Zenoh's ZError on (its message naming Rust
    source files), where publisher() gives a ValueError; a "?" in latest's scene became
    query parameters. Client(connect="tcp/...") took each letter for an endpoint."""
    _, endpoint = daemon
    with Client(connect=[endpoint]) as client:
        calls = {
            "a//b": lambda: client.subscribe("a//b"),
            "site?tier=full": lambda: client.latest("site?tier=full"),
            "x/": lambda: client.status("x/"),
        }
        for name, call in calls.items():
            with pytest.raises(ValueError, match="Invalid Key Expr") as info:
                call()
            assert repr(name) in str(info.value) and ".rs:" not in str(info.value)
    with Client(connect=endpoint) as client:
        assert client.latest("nothing-here").predictions == []


def test_no_callback_runs_once_close_has_returned(daemon):
    """close() returned while a callback ran on (or was about to be handed a message already
    taken): a robot's with-block that closes its log file after the client had its callback
    write to a closed file. A callback that closes its own subscription is not waited for."""
    from starnetd.wire.messages import encode_predictions

    _, endpoint = daemon
    payload = encode_predictions(tick=1, stamp_s=0.4, **prediction_fields("closing"))
    in_callback, closed = threading.Event(), threading.Event()
    after_close: list[bool] = []

    def slow(_p) -> None:
        in_callback.set()
        time.sleep(0.3)  # the callback's own work, not a wait for a result
        after_close.append(closed.is_set())

    with Client(connect=[endpoint]) as members:
        pub = members.session.declare_publisher("starnet/pred/closing")
        client = Client(connect=[endpoint])
        sub = client.subscribe("closing", callback=slow)
        _wait_matching(pub)
        pub.put(payload)
        assert in_callback.wait(30)
        client.close()
        closed.set()
        assert after_close == [False]
        assert sub._delivery is not None and not sub._delivery.is_alive()

        done = threading.Event()

        def closes_itself(_p) -> None:
            own.close()  # returns: its own thread is not joined
            done.set()

        with Client(connect=[endpoint]) as client:
            own = client.subscribe("closing", callback=closes_itself)
            deadline = time.monotonic() + 30
            while not done.wait(0.05):  # the new subscription is known a moment later
                assert time.monotonic() < deadline, own.received
                pub.put(payload)
            assert own._delivery is not None
            own._delivery.join(30)
            assert not own._delivery.is_alive()

        # two callbacks that each close the client, at once: each close() waited for the
        # other's callback, which waited in its own close(): neither returned
        both_in = threading.Barrier(2, timeout=30)
        client = Client(connect=[endpoint])

        def closes_the_client(_p) -> None:
            both_in.wait()
            client.close()

        subs = [client.subscribe(s, callback=closes_the_client) for s in ("twice/a", "twice/b")]
        pubs = [
            members.session.declare_publisher(f"starnet/pred/{s}") for s in ("twice/a", "twice/b")
        ]
        for s, p in zip(("twice/a", "twice/b"), pubs, strict=True):
            _wait_matching(p)
            p.put(encode_predictions(tick=1, stamp_s=0.4, **prediction_fields(s)))
        for sub in subs:
            assert sub._delivery is not None
            sub._delivery.join(30)
            assert not sub._delivery.is_alive(), "two callbacks closing the client deadlocked"


def test_a_daemon_that_does_not_answer_is_a_note_that_says_so(daemon):
    """latest()'s note for a queryable that never answered was Zenoh's bare "Timeout" (what
    `starnetd query` logged); the replies that came are kept beside it."""
    from starnetd.wire.messages import encode_predictions

    _, endpoint = daemon
    payload = encode_predictions(tick=3, stamp_s=1.2, **prediction_fields("hung"))
    held: list = []  # queries kept unanswered (a hung daemon's)
    with Client(connect=[endpoint]) as members, Client(connect=[endpoint]) as client:
        members.session.declare_queryable(
            "starnet/pred/hung", lambda q: q.reply("starnet/pred/hung", payload), complete=False
        )
        members.session.declare_queryable("starnet/pred/**", held.append, complete=False)
        try:
            reply = wait_for(
                lambda: (r := client.latest("hung", timeout_s=0.5)).notes and r.predictions and r
            )
            assert [p.tick for p in reply.predictions] == [3]
            assert reply.notes == [
                "Timeout: a daemon matching 'hung' did not answer within 0.5 s (the replies "
                "that came are kept)"
            ]
        finally:
            for query in held:
                query.drop()


def test_a_track_one_daemon_has_is_no_note_from_those_that_do_not(daemon):
    """A query for one track across daemons (a fleet: each serves some scenes) got the track
    from the daemon that has it and, from each of the others with matching scenes, a note
    that it was not there: read as a failure beside the answer. A daemon's note now says
    its reason, and no_track notes are kept only when no daemon had the track."""
    import json

    from starnetd.wire.messages import encode_predictions

    _, endpoint = daemon
    has_it = {"on": True}
    note = {"error": "track='1': not in the latest tick of the 1 matching scene(s) of m2",
            "reason": "no_track"}  # fmt: skip
    with Client(connect=[endpoint]) as members, Client(connect=[endpoint]) as client:

        def first(query):
            if has_it["on"]:
                payload = encode_predictions(tick=3, stamp_s=1.2, **prediction_fields("split/a"))
                query.reply("starnet/pred/split/a", payload)

        def second(query):
            query.reply_err(json.dumps(note), encoding=zenoh.Encoding.APPLICATION_JSON)

        # declared in this order, the note's queryable is known wherever the track's is
        members.session.declare_queryable("starnet/pred/split/b", second)
        members.session.declare_queryable("starnet/pred/split/a", first)
        reply = wait_for(  # both queryables answer (declared a moment ago)
            lambda: (r := client.latest("split/**", track=1)).predictions and r
        )
        assert [p.scene for p in reply.predictions] == ["split/a"] and reply.notes == [], reply
        has_it["on"] = False
        reply = wait_for(lambda: (r := client.latest("split/**", track=1)).notes and r)
        assert reply.predictions == [] and reply.notes == [note["error"]], reply
