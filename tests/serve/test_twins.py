"""Two daemons answering for one instance name (twins): Zenoh merges their tokens, so once
both are up neither a fleet nor the start's check tells them apart, and each publishes its
scenes. The younger one must find the elder and leave."""

from __future__ import annotations

import json
import subprocess
import threading
import time

import pytest
import zenoh
from test_daemon import MODEL, start_daemon, wait_alive
from zenoh_helpers import LogReader, get_status, stop  # tests/serve is on sys.path

from starnetd.config import KeysConfig, ZenohConfig
from starnetd.serve.transport import HOLDER_PARAMETER, DaemonTransport, Holder
from starnetd.session import open_session
from starnetd.tools.loopback import loopback_endpoint

INSTANCE = "twin"


def _nothing(*_args):
    return [], None


@pytest.fixture
def ours():
    """Our transport, open as a peer on a port of its own; -> (it, that endpoint)."""
    endpoint = loopback_endpoint()
    transport = DaemonTransport(ZenohConfig(listen=(endpoint,)), KeysConfig(), INSTANCE)
    transport.open(lambda *_: None, _nothing, lambda: b'{"status": "ours"}')
    yield transport, endpoint
    transport.close()


def _answering(session: zenoh.Session, answer: dict) -> zenoh.Queryable:
    """A queryable on our name's status key, answering a holder query with ``answer``."""

    def on_query(query: zenoh.Query) -> None:
        query.reply(f"starnet/status/{INSTANCE}", json.dumps(answer))

    return session.declare_queryable(f"starnet/status/{INSTANCE}", on_query, complete=True)


def _replies(session: zenoh.Session) -> list[zenoh.Reply]:
    """Every holder reply to a query for our name, as elder_twin asks it."""
    return [
        r
        for r in session.get(
            f"starnet/status/{INSTANCE}?{HOLDER_PARAMETER}",
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=2.0,
        )
        if r.ok is not None
    ]


def _until_answered_by(session: zenoh.Session, n: int, timeout_s: float = 30.0) -> list:
    """A queryable is routed to the other sessions a moment after its declaration."""
    deadline = time.monotonic() + timeout_s
    while len(replies := _replies(session)) < n:
        assert time.monotonic() < deadline, f"{len(replies)} of {n} queryables answered"
        time.sleep(0.1)
    return replies


OLD_STARNETD = {"instance": INSTANCE, "uptime_s": 5.0}  # before holders: its whole status


@pytest.mark.parametrize(
    "answers, elder",
    [
        ([(-1, False)], 0),  # started before us: we leave
        ([(+1, False)], None),  # after us: it leaves
        ([(-1, True)], None),  # before us, but stopping: it goes by itself
        ([(-1, None)], 0),  # no "leaving": not stopping
        ([(-1, False), (-2, False)], 1),  # three twins: the eldest is named
        ([OLD_STARNETD], 0),  # a starnetd before holders never leaves: we do
        ([{"instance": "other", "uptime_s": 5.0}], None),  # not one of ours
        ([{"hello": 1}], None),  # something else answering on the key: not a daemon
    ],
)
def test_an_elder_twin_is_found_and_a_younger_or_leaving_one_is_not(ours, answers, elder):
    transport, endpoint = ours
    assert transport.holder is not None and transport.session is not None
    bodies = []
    for n, answer in enumerate(answers):
        if isinstance(answer, tuple):
            started, leaving = answer
            body = {"started_ns": transport.holder.started_ns + started * 10**9, "zid": f"{n}" * 32}
            answer = body if leaving is None else {**body, "leaving": leaving}
        bodies.append(answer)
    others = [open_session(ZenohConfig(connect=(endpoint,))) for _ in bodies]
    try:
        for other, body in zip(others, bodies, strict=True):
            _answering(other, body)
        # all answer us: the default status query (a dashboard's) would keep one reply
        _until_answered_by(transport.session, 1 + len(bodies))
        found = transport.elder_twin()
        if elder is None:
            assert found is None, found
        elif "started_ns" in bodies[elder]:
            assert found == Holder(bodies[elder]["started_ns"], bodies[elder]["zid"]), found
        else:  # the eldest, named by the Zenoh id that replied
            assert found == Holder(0, str(others[elder].zid())), found
    finally:
        for other in others:
            other.close()


def test_our_own_reply_is_no_twin(ours):
    transport, endpoint = ours
    watcher = open_session(ZenohConfig(connect=(endpoint,)))
    try:
        replies = _until_answered_by(watcher, 1)
        assert json.loads(replies[0].ok.payload.to_bytes())["zid"] == transport.holder.zid
        assert transport.elder_twin() is None
        transport.leaving = True  # a stop has begun: twins are told to leave us be
        assert json.loads(_replies(watcher)[0].ok.payload.to_bytes())["leaving"] is True
    finally:
        watcher.close()


@pytest.mark.slow
def test_twins_split_by_the_network_meet_and_the_younger_leaves():
    """Two daemons named alike, each started alone (a network split, or two at the same
    moment: both pass the start's check), then joined by a router: the younger one exits 2
    and says why; the elder keeps serving."""
    endpoints = [loopback_endpoint(), loopback_endpoint()]
    procs: list[subprocess.Popen] = []
    logs: list[LogReader] = []
    bridge = None
    try:
        for endpoint in endpoints:  # the elder first: the younger starts once it is alive
            proc = start_daemon(
                "--model", str(MODEL), "--listen", endpoint, "--instance", INSTANCE,
                "--mode", "peer",
            )  # fmt: skip
            procs.append(proc)
            logs.append(LogReader(proc))
            lone = open_session(ZenohConfig(connect=(endpoint,)))
            try:
                wait_alive(lone, INSTANCE, proc)
            finally:
                lone.close()
        (elder, younger), younger_log = procs, logs[1]
        bridge = open_session(ZenohConfig(mode="router", connect=tuple(endpoints)))
        assert younger.wait(60) == 2, younger_log.join()
        out = younger_log.join()
        assert "which started first" in out and "give each daemon its own instance name" in out
        assert elder.poll() is None
        assert get_status(bridge, INSTANCE, timeout_s=10)["instance"] == INSTANCE
    finally:
        if bridge is not None:
            bridge.close()
        for proc in procs:
            stop(proc)


@pytest.mark.parametrize("leaving", [True, False])
def test_a_holder_that_is_stopping_is_waited_for_past_the_lease(tmp_path, leaving):
    """A daemon started while its predecessor of the same name still hands its scenes over
    (it says it is leaving) waited only a lease and a second, then exited 2 for good: a
    handover takes longer (handover_timeout_s + shutdown_timeout_s). Now a stopping holder is
    waited for, up to leaving_grace_s past the lease; a live one still is not."""
    from starnetd.serve.transport import InstanceNameTaken

    endpoint = loopback_endpoint()
    lease = tmp_path / "zenoh.json5"  # a lease of 1 s: a holder waited for 2 s unless leaving
    lease.write_text('{"transport": {"link": {"tx": {"lease": 1000}}}}')
    holder = open_session(ZenohConfig(listen=(endpoint,)))
    token = holder.liveliness().declare_token(f"starnet/alive/{INSTANCE}")
    _answering(holder, {"started_ns": 1, "zid": "e" * 32, "leaving": leaving})
    transport = DaemonTransport(
        ZenohConfig(connect=(endpoint,), config_file=str(lease)), KeysConfig(), INSTANCE
    )
    hold_s = 4.0  # the predecessor's stop, past the 2 s a lease gives
    # a live holder keeps its token (however slowly our session opens, it is still held)
    release = threading.Timer(hold_s, token.undeclare)
    started = time.monotonic()
    try:
        if leaving:
            release.start()
            transport.open(lambda *_: None, _nothing, lambda: b"{}", leaving_grace_s=60.0)
            assert time.monotonic() - started >= hold_s  # it waited for the token to go
            transport.close()
        else:
            with pytest.raises(InstanceNameTaken, match="another daemon holds"):
                transport.open(lambda *_: None, _nothing, lambda: b"{}", leaving_grace_s=60.0)
    finally:
        release.cancel()
        if release.is_alive():
            release.join()
        holder.close()
