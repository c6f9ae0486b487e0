"""Security of the deploy configs, enforced with real sessions on loopback.

`starnetd router` and `starnetd run` (client mode) run as subprocesses; trackers, robots and
dashboards are Python Zenoh sessions in this process. One router has all three optional blocks
of the deploy files on (usrpwd, access_control, tls), as a fleet would run it: it listens on a
loopback-bound plain tcp/ endpoint (the README allows that once TLS is on) and on tls/. The
daemon connects over TLS with the starnetd user's credentials and certificate. The ACL tests'
clients use tcp/ with credentials; the TLS tests' clients use tls/ with credentials too, so
that only TLS differs between a refused client and its control. (One daemon, not one per
feature: its start is most of this file's time on a loaded machine.)

Every config is built from deploy/zenoh-router.json5 or deploy/zenoh-client.json5 with the
BEGIN/END OPTIONAL blocks turned on as deploy/README.md tells a user to do it (remove the first
`// ` of each line in the block: ``test_deploy.enable``). Then only what must differ on a test
machine is rewritten:

* file paths: users.txt and the certificates live in a tmp directory, not /etc;
* passwords: each client sets its own ``usrpwd: {user, password}``, as the README says;
* endpoints: loopback and free ports. The router gets ``--listen`` and the daemon ``--mode
  client --connect``, as the compose file passes them; tools get the same through
  ``ZenohConfig`` (what ``starnetd status --connect ... --zenoh-config FILE`` does). The
  router file's own listen list is set to the same endpoints so that nothing binds 0.0.0.0;
* ``connect/timeout_ms``, only for the clients that should be refused: 0 (Zenoh's default for a
  client: one try) instead of the file's 30 s of retries, so that a refusal costs a fraction
  of a second. Each refused client has a control with the same config and the right
  credentials or CA, which must connect.

The deploy router's tls block has ``enable_mtls: true``, so every TLS client here gets a
client certificate from the test's CA (the client file's tls block, turned on, asks for one).
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import trustme
import zenoh
from test_deploy import load_json5  # pytest (prepend mode) puts tests/serve on sys.path
from zenoh_helpers import get_status  # tests/serve is on sys.path (prepend mode)

from starnetd.config import ZenohConfig
from starnetd.session import TransportError, open_session, zenoh_config
from starnetd.tools.loopback import free_port
from starnetd.wire.messages import MessageError, decode_predictions, encode_detections

PROJECT = Path(__file__).resolve().parents[2]
MODEL = PROJECT / "models" / "starnet-zara1.pt"
pytestmark = pytest.mark.slow

USERS = ("tracker", "starnetd", "robot", "dashboard")  # the README's users.txt
DET, PRED = "starnet/det", "starnet/pred"
START_TIMEOUT_S = 60.0  # daemon start on a loaded 2-core machine (torch import + model)
FLOW_TIMEOUT_S = 20.0


# --- configs from the deploy files ------------------------------------------------------------


def write_config(path: Path, conf: dict) -> Path:
    path.write_text(json.dumps(conf, indent=2))  # JSON is JSON5
    path.chmod(0o640)  # it may hold a password: the daemon refuses one every user can read
    zenoh.Config.from_file(str(path))  # Zenoh's own schema check, on what we really pass
    return path


def router_config(
    path: Path, endpoints: list[str], sections: set[str], tls_dir: Path | None = None
) -> Path:
    conf = load_json5("zenoh-router.json5", sections)
    conf["listen"]["endpoints"] = endpoints  # never 0.0.0.0 here; --listen passes them too
    if "usrpwd" in sections:
        conf["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(path.parent / "users.txt")
    if "tls" in sections:
        assert tls_dir is not None
        tls = conf["transport"]["link"]["tls"]
        assert tls["enable_mtls"] is True  # as shipped: clients below carry certificates
        tls["root_ca_certificate"] = str(tls_dir / "ca.pem")
        tls["listen_certificate"] = str(tls_dir / "router.pem")
        tls["listen_private_key"] = str(tls_dir / "router-key.pem")
    return write_config(path, conf)


def client_config(
    path: Path,
    *,
    user: str | None = None,
    password: str | None = None,
    tls_dir: Path | None = None,
    ca: str | None = "ca.pem",
    cert: str | None = None,
    refusable: bool = False,
) -> Path:
    """deploy/zenoh-client.json5 with usrpwd on when a user is given and tls on with tls_dir.

    ca: the root CA file in tls_dir (None: the line removed); cert: the client certificate's
    name in tls_dir (None: the three mTLS lines removed).
    """
    sections = ({"usrpwd"} if user else set()) | ({"tls"} if tls_dir else set())
    conf = load_json5("zenoh-client.json5", sections)
    if user:
        conf["transport"]["auth"]["usrpwd"] = {"user": user, "password": password}
    if tls_dir:
        tls = conf["transport"]["link"]["tls"]
        if ca is None:
            del tls["root_ca_certificate"]
        else:
            tls["root_ca_certificate"] = str(tls_dir / ca)
        if cert is None:
            for key in ("enable_mtls", "connect_certificate", "connect_private_key"):
                del tls[key]
        else:
            tls["connect_certificate"] = str(tls_dir / f"{cert}.pem")
            tls["connect_private_key"] = str(tls_dir / f"{cert}-key.pem")
    if refusable:
        conf["connect"]["timeout_ms"] = 0
    return write_config(path, conf)


def make_certificates(tls_dir: Path, clients: tuple[str, ...]) -> None:
    """A CA, a router certificate for 127.0.0.1/localhost, one client certificate per user
    (CN = user name, usable as cert_common_names), and a second, unrelated CA."""
    tls_dir.mkdir()
    ca, other = trustme.CA(), trustme.CA()
    ca.cert_pem.write_to_path(str(tls_dir / "ca.pem"))
    other.cert_pem.write_to_path(str(tls_dir / "other-ca.pem"))
    for name, leaf in [("router", ca.issue_cert("127.0.0.1", "localhost"))] + [
        (user, ca.issue_cert(user, common_name=user)) for user in clients
    ]:
        leaf.private_key_pem.write_to_path(str(tls_dir / f"{name}-key.pem"))
        (tls_dir / f"{name}-key.pem").chmod(0o600)  # a secret: refused if every user can read it
        (tls_dir / f"{name}.pem").write_bytes(b"".join(p.bytes() for p in leaf.cert_chain_pems))
    for key in tls_dir.glob("*-key.pem"):
        key.chmod(0o600)


# --- processes and sessions -------------------------------------------------------------------


def stop(procs: list[subprocess.Popen]) -> None:
    """SIGTERM to all, then wait for each (10 s in all), then SIGKILL what is left."""
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 10
    for proc in procs:
        try:
            proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


@dataclass
class Stack:
    """A router and a daemon (subprocesses) and the configs of clients for them."""

    tmp: Path
    tcp: str  # tcp/127.0.0.1:P, the plain endpoint (loopback-bound)
    tls: str  # tls/127.0.0.1:P
    instance: str
    tls_dir: Path
    passwords: dict[str, str] = field(default_factory=dict)
    procs: list[subprocess.Popen] = field(default_factory=list)
    logs: dict[str, Path] = field(default_factory=dict)

    def spawn(self, name: str, *argv: str, env: dict | None = None) -> subprocess.Popen:
        self.logs[name] = self.tmp / f"{name}.log"
        with self.logs[name].open("w") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "starnetd.cli", *argv],
                cwd=PROJECT,
                stdout=log,
                stderr=subprocess.STDOUT,
                env={**os.environ, **(env or {})},
            )
        self.procs.append(proc)
        return proc

    def log_tail(self) -> str:
        return "\n".join(
            f"--- {name} ---\n" + "\n".join(path.read_text().splitlines()[-15:])
            for name, path in self.logs.items()
        )

    def config(self, name: str, user: str | None = None, *, tls: bool = False, **kw) -> ZenohConfig:
        """A client of the router as `user` (None: no credentials), over tcp/ or tls/."""
        password = kw.pop("password", self.passwords.get(user or ""))
        path = client_config(
            self.tmp / f"{name}.json5",
            user=user,
            password=password,
            tls_dir=self.tls_dir if tls else None,
            **kw,
        )
        endpoint = self.tls if tls else self.tcp
        return ZenohConfig(mode="client", connect=(endpoint,), config_file=str(path))

    def assert_running(self) -> None:
        for proc in self.procs:
            assert proc.poll() is None, f"exited with {proc.returncode}\n{self.log_tail()}"

    def close(self) -> None:
        stop(list(reversed(self.procs)))


def wait_alive(stack: Stack, session: zenoh.Session) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    key = f"starnet/alive/{stack.instance}"
    while time.monotonic() < deadline:
        stack.assert_running()
        if any(r.ok for r in session.liveliness().get(key, timeout=1.0)):
            return
        time.sleep(0.2)
    raise AssertionError(f"{stack.instance} never became alive\n{stack.log_tail()}")


def settled_frames(session: zenoh.Session, instance: str, timeout_s: float = 10.0) -> int:
    """frames_received once two reads 0.5 s apart agree (the status is at most 0.2 s old)."""
    deadline = time.monotonic() + timeout_s
    last = get_status(session, instance)["frames_received"]
    while time.monotonic() < deadline:
        time.sleep(0.5)
        now = get_status(session, instance)["frames_received"]
        if now == last:
            return now
        last = now
    raise AssertionError("frames_received never settled")


def replies(session: zenoh.Session, selector: str) -> list:
    return [r.ok for r in session.get(selector, timeout=2.0) if r.ok is not None]


FORGED = b"forged prediction"


class Collector:
    """A plain subscriber that keeps every payload it gets, as a robot would, and each one
    decoded as a prediction (None when it isn't one)."""

    def __init__(self, session: zenoh.Session, keyexpr: str):
        self.raw: list[bytes] = []
        self.messages: list[dict | None] = []

        def on_sample(sample):
            payload = sample.payload.to_bytes()
            self.raw.append(payload)
            try:
                self.messages.append(decode_predictions(payload))
            except MessageError:
                self.messages.append(None)

        self.sub = session.declare_subscriber(keyexpr, on_sample)

    def of(self, scene: str) -> list[dict]:
        return [m for m in self.messages if m is not None and m.scene == scene]


def frame(k: int) -> bytes:
    """Frame k of three people walking, stamped on the 0.4 s tick."""
    xy = np.array([[0.4 * k, 0.0], [0.0, 0.3 * k], [5.0 - 0.2 * k, 5.0]])
    return encode_detections(0.4 * k, [1, 2, 3], xy)


def publish_until(
    stack: Stack,
    tracker: zenoh.Session,
    scene: str,
    done: Callable[[], bool],
    *,
    also: Callable[[int], None] = lambda k: None,
    timeout_s: float = FLOW_TIMEOUT_S,
) -> int:
    """Put frames 0, 1, ... on starnet/det/<scene> until done(); returns the frames put.

    A declared Publisher, as `starnetd replay` has: it sends only once the router has told
    the session of the daemon's subscription (the ACL must allow that declaration egress).
    also(k) runs before each of the tracker's puts (the forgers' puts in between).
    Fails at once if the router or the daemon exits.
    """
    pub = tracker.declare_publisher(
        f"{DET}/{scene}", congestion_control=zenoh.CongestionControl.BLOCK
    )
    try:
        deadline = time.monotonic() + timeout_s
        k = 0
        while time.monotonic() < deadline:
            stack.assert_running()
            also(k)
            pub.put(frame(k))
            k += 1
            if done():
                return k
            time.sleep(0.05)
        raise AssertionError(f"{scene}: not done after {k} frames\n{stack.log_tail()}")
    finally:
        pub.undeclare()


def assert_refused(zc: ZenohConfig, what: str) -> None:
    """zenoh.open() raises, or (were it ever to open) no router shows up within 2 s."""
    try:
        session = open_session(zc)
    except TransportError:
        return
    try:
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            assert not session.info.routers_zid(), f"{what}: connected to the router"
            time.sleep(0.1)
    finally:
        session.close()


@pytest.fixture
def sessions() -> Iterator[Callable[[ZenohConfig], zenoh.Session]]:
    """Opens client sessions for one test and closes them all after it."""
    opened: list[zenoh.Session] = []

    def open_(zc: ZenohConfig) -> zenoh.Session:
        opened.append(open_session(zc))
        return opened[-1]

    yield open_
    for s in reversed(opened):
        with contextlib.suppress(Exception):
            s.close()


# --- the stack: usrpwd + access_control + tls -------------------------------------------------


@pytest.fixture(scope="module")
def stack(tmp_path_factory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp("security")
    make_certificates(tmp / "tls", USERS)
    tcp_port = free_port()
    while (tls_port := free_port()) == tcp_port:
        pass
    stack = Stack(
        tmp,
        tcp=f"tcp/127.0.0.1:{tcp_port}",
        tls=f"tls/127.0.0.1:{tls_port}",
        instance="sec",
        tls_dir=tmp / "tls",
        passwords={user: secrets.token_hex(8) for user in USERS},
    )
    users = tmp / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in stack.passwords.items()))
    users.chmod(0o600)
    router_conf = router_config(
        tmp / "router.json5",
        [stack.tcp, stack.tls],
        {"usrpwd", "access_control", "tls"},
        stack.tls_dir,
    )
    daemon_conf = client_config(
        tmp / "starnetd.json5",
        user="starnetd",
        password=stack.passwords["starnetd"],
        tls_dir=stack.tls_dir,
        cert="starnetd",
    )
    try:
        # RUST_LOG=warn: refusals (TLS alerts, failed auth) end up in router.log.
        stack.spawn(
            "router",
            *("router", "--listen", stack.tcp, "--listen", stack.tls),
            *("--zenoh-config", str(router_conf)),
            env={"RUST_LOG": "warn"},
        )
        # As the compose file runs it, with this machine's endpoint (TLS).
        stack.spawn(
            "daemon",
            *("--log-level", "info", "run", "--model", str(MODEL)),
            *("--mode", "client", "--connect", stack.tls, "--zenoh-config", str(daemon_conf)),
            *("--instance", stack.instance),
        )
        # The file's 30 s connect timeout covers the router's start.
        with contextlib.closing(open_session(stack.config("dashboard", "dashboard"))) as s:
            wait_alive(stack, s)
        yield stack
    finally:
        stack.close()


@pytest.fixture
def dashboard(stack, sessions) -> zenoh.Session:
    """The user allowed to read the daemon's status (frames_received)."""
    return sessions(stack.config("dashboard", "dashboard"))


# --- usrpwd + access_control (clients on tcp/) -------------------------------------------------


def test_acl_tracker_with_credentials_feeds_the_daemon_and_the_robot_gets_predictions(
    stack, dashboard, sessions
):
    robot = sessions(stack.config("robot", "robot"))
    tracker = sessions(stack.config("tracker", "tracker"))
    before = get_status(dashboard, stack.instance)["frames_received"]
    got = Collector(robot, f"{PRED}/ok")

    sent = publish_until(stack, tracker, "ok", lambda: len(got.of("ok")) >= 2)

    p = got.of("ok")[-1]
    assert sorted(p.ids) == [1, 2, 3] and p.mean.shape == (3, 12, 2)
    assert {m.tick for m in got.of("ok")} <= set(range(1, sent))
    # The robot may also get the latest prediction, with a get or a Querier (which asks only
    # once the router has told it of the daemon's queryable).
    latest = [decode_predictions(r.payload.to_bytes()) for r in replies(robot, f"{PRED}/ok")]
    assert [m.scene for m in latest] == ["ok"]
    querier = robot.declare_querier(f"{PRED}/ok", timeout=2.0)
    deadline = time.monotonic() + 5
    while not (asked := [r.ok for r in querier.get() if r.ok is not None]):
        assert time.monotonic() < deadline, "the robot's querier got no reply"
        time.sleep(0.2)
    assert decode_predictions(asked[0].payload.to_bytes()).scene == "ok"
    querier.undeclare()
    deadline = time.monotonic() + 5
    while get_status(dashboard, stack.instance)["frames_received"] < before + sent:
        assert time.monotonic() < deadline, "the daemon did not count the tracker's frames"
        time.sleep(0.2)


def test_acl_publishers_without_the_trackers_credentials_cannot_put_detections(
    stack, dashboard, sessions
):
    # No credentials, a wrong password, an unknown user: the router refuses the session.
    for what, user, password in [
        ("no credentials", None, None),
        ("wrong password", "tracker", "not-" + stack.passwords["tracker"]),
        ("unknown user", "mallory", "x"),
    ]:
        assert_refused(stack.config("refused", user, password=password, refusable=True), what)
    sessions(stack.config("refused", "tracker", refusable=True))  # control: same config, right

    # Authenticated, but not trackers: robot and dashboard credentials. Their sessions open,
    # and the ACL drops their puts on starnet/det/** at the router.
    forgers = [sessions(stack.config(f"forger-{u}", u)) for u in ("robot", "dashboard")]
    tracker = sessions(stack.config("tracker", "tracker"))
    robot = sessions(stack.config("robot", "robot"))
    got = Collector(robot, f"{PRED}/**")
    before = settled_frames(dashboard, stack.instance)
    forged = 0

    def forge(k: int) -> None:
        nonlocal forged
        for s in forgers:
            # session.put, not a Publisher (which would wait to hear of a subscriber), and
            # BLOCK: the put leaves this session for sure; only the router can stop it.
            s.put(f"{DET}/forged", frame(k), congestion_control=zenoh.CongestionControl.BLOCK)
            forged += 1

    # Forged frames go out before each tracker frame, so by the time the daemon has counted
    # the tracker's frames, any forged frame that got through would have been counted too.
    sent = publish_until(stack, tracker, "ok2", lambda: len(got.of("ok2")) >= 2, also=forge)
    assert forged >= 2 * sent
    deadline = time.monotonic() + 5
    while (received := get_status(dashboard, stack.instance)["frames_received"]) < before + sent:
        assert time.monotonic() < deadline, (before, sent, received)
        time.sleep(0.2)
    assert received == before + sent, f"{received - before - sent} forged frames reached starnetd"
    assert not got.of("forged") and not replies(robot, f"{PRED}/forged")
    assert len(replies(robot, f"{PRED}/ok2")) == 1


def test_acl_subscribers_without_credentials_receive_no_predictions(stack, sessions):
    assert_refused(stack.config("refused", None, refusable=True), "no credentials")
    assert_refused(
        stack.config("refused", "robot", password="wrong", refusable=True), "wrong password"
    )
    sessions(stack.config("refused", "robot", refusable=True))  # control: same config, right

    # Authenticated as a tracker (not a consumer): its subscription is refused at the router.
    # A session of its own: inside one session traffic never reaches the router.
    sneak = sessions(stack.config("sneak", "tracker"))
    robot = sessions(stack.config("robot", "robot"))
    tracker = sessions(stack.config("tracker", "tracker"))
    sneaked = Collector(sneak, f"{PRED}/**")
    got = Collector(robot, f"{PRED}/**")

    # The authorised robot receives 3 predictions in the same window: had the sneak's
    # subscription (declared before the robot's) been let through, it would have them too.
    publish_until(stack, tracker, "ok3", lambda: len(got.of("ok3")) >= 3)
    assert sneaked.raw == []
    assert replies(sneak, f"{PRED}/ok3") == []  # nor may it get the latest one
    assert len(replies(robot, f"{PRED}/ok3")) == 1


def test_acl_consumers_cannot_forge_predictions_or_read_status(stack, dashboard, sessions):
    robot = sessions(stack.config("robot", "robot"))
    assert replies(robot, f"starnet/status/{stack.instance}") == []  # a dashboard's right
    assert replies(dashboard, f"starnet/status/{stack.instance}")

    forger = sessions(stack.config("forger", "robot"))
    tracker = sessions(stack.config("tracker", "tracker"))
    got = Collector(robot, f"{PRED}/**")
    forged = 0

    def forge(k: int) -> None:
        nonlocal forged
        if got.of("ok4"):  # once starnetd publishes the scene: the robot listens to it
            forger.put(f"{PRED}/ok4", FORGED, congestion_control=zenoh.CongestionControl.BLOCK)
            forged += 1

    # The robot goes on receiving starnetd's predictions after the forger's puts on the same
    # key began: none of the forger's arrive.
    publish_until(
        stack, tracker, "ok4", lambda: forged >= 2 and len(got.of("ok4")) >= 4, also=forge
    )
    assert FORGED not in got.raw, f"{got.raw.count(FORGED)} forged predictions reached the robot"
    assert None not in got.messages


def test_acl_a_daemon_can_ask_who_answers_for_its_name(stack, sessions):
    """Twins (two daemons named alike) find each other by asking who answers for their name
    (DaemonTransport.elder_twin): the ACL must let one starnetd's query reach the other and
    the reply come back, or twins behind the deploy router never see each other. At start a
    daemon first looks for its name's liveliness token (_wait_for_our_name): an ACL that
    denied starnetd the liveliness query let a second daemon of the name serve until the
    status check found it, 2 s later."""
    from starnetd.serve.transport import HOLDER_PARAMETER

    twin = sessions(stack.config("twin", "starnetd"))
    selector = f"starnet/status/{stack.instance}?{HOLDER_PARAMETER}"
    deadline = time.monotonic() + 10
    while not (got := replies(twin, selector)):  # the ACL'd route comes a moment after open
        assert time.monotonic() < deadline, f"no holder reply\n{stack.log_tail()}"
        time.sleep(0.2)
    assert set(json.loads(got[0].payload.to_bytes())) == {"started_ns", "zid", "leaving"}
    alive = f"starnet/alive/{stack.instance}"
    while not [r for r in twin.liveliness().get(alive, timeout=2.0) if r.ok is not None]:
        assert time.monotonic() < deadline, f"the daemon's token is not seen\n{stack.log_tail()}"
        time.sleep(0.2)


# --- TLS with mTLS, as the deploy router file ships it (clients on tls/) ------------------------


def test_tls_daemon_gets_detections_and_serves_predictions_over_tls(stack, dashboard, sessions):
    robot = sessions(stack.config("robot-tls", "robot", tls=True, cert="robot"))
    tracker = sessions(stack.config("tracker-tls", "tracker", tls=True, cert="tracker"))
    for s in (robot, tracker):
        links = s.info.links()
        assert links and all(link.dst == stack.tls for link in links), links
    before = get_status(dashboard, stack.instance)["frames_received"]
    got = Collector(robot, f"{PRED}/tls")
    sent = publish_until(stack, tracker, "tls", lambda: len(got.of("tls")) >= 2)
    assert sorted(got.of("tls")[-1].ids) == [1, 2, 3]
    deadline = time.monotonic() + 5
    while get_status(dashboard, stack.instance)["frames_received"] < before + sent:
        assert time.monotonic() < deadline, "the daemon did not count the tracker's frames"
        time.sleep(0.2)
    # The daemon is on TLS too: what it was started with leaves it no other endpoint.
    daemon = ZenohConfig(
        mode="client", connect=(stack.tls,), config_file=str(stack.tmp / "starnetd.json5")
    )
    assert json.loads(zenoh_config(daemon).get_json("connect/endpoints")) == [stack.tls]


def test_tls_client_without_the_ca_cannot_connect(stack, sessions):
    for what, kw in [
        ("another CA", {"ca": "other-ca.pem", "cert": "robot"}),
        ("no CA (system roots)", {"ca": None, "cert": "robot"}),
        ("the CA but no client certificate (mTLS)", {"ca": "ca.pem", "cert": None}),
    ]:
        zc = stack.config("refused-tls", "robot", tls=True, refusable=True, **kw)
        assert_refused(zc, what)
    # control: the same config with the CA and a certificate connects to the router
    zc = stack.config("refused-tls", "robot", tls=True, refusable=True, ca="ca.pem", cert="robot")
    assert sessions(zc).info.routers_zid()


# --- a fleet behind the ACL router ------------------------------------------------------------


def test_acl_fleet_members_find_each_other_and_hand_scenes_over(stack, dashboard, sessions):
    """Two members as the starnetd user (TLS): the fleet rules let their tokens, liveliness
    watches and handover messages through. The second joins the running first and takes its
    share by release (none timed out), so each scene ends up served by exactly one member."""
    from starnetd.serve.fleet import rendezvous_owner

    scenes = [f"scene{i}" for i in range(6)]
    owners = {s: rendezvous_owner(s, {"f1": 1.0, "f2": 1.0}) for s in scenes}
    assert set(owners.values()) == {"f1", "f2"}  # the hash is fixed: both win some
    member = [
        *("--log-level", "info", "run", "--model", str(MODEL), "--mode", "client"),
        *("--connect", stack.tls, "--zenoh-config", str(stack.tmp / "starnetd.json5")),
        *("--fleet", "acl"),
    ]
    tracker = sessions(stack.config("tracker", "tracker"))
    pubs = {s: tracker.declare_publisher(f"{DET}/{s}") for s in scenes}
    k = 0

    def feed_until(done: Callable[[], bool], what: str) -> None:
        nonlocal k
        deadline = time.monotonic() + START_TIMEOUT_S
        while not done():
            assert time.monotonic() < deadline, f"{what}\n{stack.log_tail()}"
            stack.assert_running()
            for pub in pubs.values():
                pub.put(frame(k))
            k += 1
            time.sleep(0.1)

    def fleet_of(instance: str) -> dict | None:
        with contextlib.suppress(AssertionError):
            return get_status(dashboard, instance, timeout_s=1.0)["fleet"]
        return None

    def serves(instance: str, wanted: set[str]):
        return lambda: (f := fleet_of(instance)) is not None and set(f["served_scenes"]) == wanted

    stack.spawn("f1", *member, "--instance", "f1")
    feed_until(serves("f1", set(scenes)), "f1 never served every scene")
    stack.spawn("f2", *member, "--instance", "f2")
    mine = {s for s, o in owners.items() if o == "f2"}
    feed_until(
        lambda: serves("f2", mine)() and serves("f1", set(scenes) - mine)(),
        "the scenes were not shared out",
    )
    joined = fleet_of("f2")
    assert joined is not None and set(joined["members"]) == {"f1", "f2"}, joined
    assert joined["release_timeouts"] == 0 and joined["scenes_taken_over"] == len(mine), joined
    for pub in pubs.values():
        pub.undeclare()
