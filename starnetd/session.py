"""Zenoh sessions from our flags, for the daemon, the client library and the tools alike."""

from __future__ import annotations

import ipaddress
import json
import os
import re
import time

import zenoh

from starnetd.config import ZenohConfig

MSGPACK = zenoh.Encoding("application/msgpack")
JSON = zenoh.Encoding("application/json")


class TransportError(RuntimeError):
    """The Zenoh session could not be configured or opened (bad endpoint, port in use...)."""


# A lost router is retried every 0.25 s, growing to 1 s (Zenoh's default: 1 s doubling to 4 s):
# measured under `stress`, a fleet's predictions came back 2.75 s after its router did with
# the default, against the 2 s that a fleet promises (tests/serve/test_fleet_processes.py).
RECONNECT = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 1.5}


_SOURCE_LOCATION = re.compile(r" at \S+\.rs:\d+\.?")  # " at /root/.cargo/.../usrpwd.rs:76."


def zenoh_error(exc: zenoh.ZError) -> str:
    """Zenoh's message less the Rust source locations it names (of no use to an operator)."""
    return _SOURCE_LOCATION.sub("", str(exc))


def zenoh_config(zc: ZenohConfig) -> zenoh.Config:
    """A zenoh.Config from our flags; a --zenoh-config file is the base, flags override it."""
    if zc.config_file and not os.path.isfile(zc.config_file):
        raise TransportError(f"zenoh config_file {zc.config_file!r}: no such file")
    try:
        conf = zenoh.Config.from_file(zc.config_file) if zc.config_file else zenoh.Config()
        if zc.mode is not None or not zc.config_file:
            conf.insert_json5("mode", json.dumps(zc.mode or "peer"))
        if zc.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(zc.connect)))
        if zc.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(zc.listen)))
        if not zc.config_file or not zc.multicast_scouting:
            conf.insert_json5("scouting/multicast/enabled", json.dumps(zc.multicast_scouting))
        if not zc.config_file:  # a file says its own (deploy/zenoh-client.json5: the same)
            conf.insert_json5("connect/retry", json.dumps(RECONNECT))
    except zenoh.ZError as exc:
        why = zenoh_error(exc)
        raise TransportError(f"zenoh configuration{_source(zc)} rejected: {why}") from exc
    return conf


def _source(zc: ZenohConfig) -> str:
    return f" ({zc.config_file!r} and the flags)" if zc.config_file else ""


# Links whose address is host:port. Their host is not looked up here: a name that does not
# resolve yet (DNS, a container still starting) may on the next start, where a malformed
# address or a port out of range never will.
PORTED_LINKS = frozenset({"tcp", "udp", "tls", "quic", "ws"})


def _address(endpoint: str) -> str:
    """An endpoint's address: what follows <protocol>/, less ?metadata and #config."""
    return endpoint.partition("/")[2].split("?", 1)[0].split("#", 1)[0]


def endpoint_problem(endpoint: str) -> str | None:
    """Why a Zenoh endpoint could never open (None if it may): for a ported link, an address
    that is not host:port or a port out of 0..65535 (ASCII digits)."""
    protocol, slash, _ = endpoint.partition("/")
    if not slash or not protocol:
        return "expected <protocol>/<address>"
    if protocol not in PORTED_LINKS:
        return None
    address = _address(endpoint)
    host, colon, port = address.rpartition(":")
    if not colon or not host or address.endswith("]"):  # "[::1]": an IPv6 host, no port
        return f"expected host:port, got {address!r}"
    if not (port.isascii() and port.isdigit()) or int(port) > 65535:
        return f"port {port!r}: expected 0 to 65535"
    return None


def _endpoints(conf: zenoh.Config, section: str) -> list[str]:
    """The endpoints a session from ``conf`` opens: ``section`` "listen" or "connect"."""
    mode = json.loads(conf.get_json("mode")) or "peer"  # Zenoh's default
    endpoints = json.loads(conf.get_json(f"{section}/endpoints"))
    if isinstance(endpoints, dict):  # per mode: {"router": [...], "peer": [...]}
        endpoints = endpoints.get(mode, [])
    return list(endpoints)


def endpoints(zc: ZenohConfig) -> dict[str, list[str]]:
    """{"listen": [...], "connect": [...]}: the endpoints a session from ``zc`` opens."""
    conf = zenoh_config(zc)
    return {section: _endpoints(conf, section) for section in ("listen", "connect")}


def check_endpoints(zc: ZenohConfig) -> None:
    """TransportError for what would make every open of a session from ``zc`` fail: a config
    (file and flags) Zenoh refuses, or an endpoint of its mode with an ``endpoint_problem``."""
    conf = zenoh_config(zc)
    for section in ("listen", "connect"):
        for endpoint in _endpoints(conf, section):
            problem = endpoint_problem(endpoint)
            if problem is not None:
                raise TransportError(f"zenoh {section} endpoint {endpoint!r}: {problem}")


# The files a Zenoh config may name for TLS and authentication, and which of them are secrets.
# One that is missing or unreadable fails the session's open as a router that does not answer
# would (exit 4, restarted for good), its cause only in Zenoh's own log.
TLS_FILES = (
    "root_ca_certificate",
    "listen_certificate",
    "listen_private_key",
    "connect_certificate",
    "connect_private_key",
)
AUTH_FILES = (
    "usrpwd/dictionary_file",
    "pubkey/public_key_file",
    "pubkey/private_key_file",
    "pubkey/known_keys_file",
)
SECRET_FILES = frozenset(
    {
        "transport/link/tls/listen_private_key",
        "transport/link/tls/connect_private_key",
        "transport/auth/usrpwd/dictionary_file",
        "transport/auth/pubkey/private_key_file",
    }
)
# Links that carry TLS; a plain one beside them is allowed where it stays on this host.
SECURE_LINKS = ("tls/", "quic/")
LOCAL_LINKS = ("unixsock-stream/", "unixpipe/")


def is_local(endpoint: str) -> bool:
    """Whether traffic on ``endpoint`` stays on this host: a Unix socket or pipe, or a ported
    link on a loopback address (127.0.0.0/8, ::1, localhost)."""
    if endpoint.startswith(LOCAL_LINKS):
        return True
    address = _address(endpoint)
    host = address.rpartition(":")[0].removeprefix("[").removesuffix("]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a name: it may resolve anywhere
        return False


def _readable_by_others(path: str) -> bool:
    return bool(os.stat(path).st_mode & 0o004)


def _security(zc: ZenohConfig) -> tuple[zenoh.Config, dict, dict, list[tuple[str, str]]]:
    """-> (the config, its tls section, its auth section, [(key, path)] of the files named)."""
    conf = zenoh_config(zc)
    tls = json.loads(conf.get_json("transport/link/tls"))
    auth = json.loads(conf.get_json("transport/auth"))
    named = [(f"transport/link/tls/{key}", tls.get(key)) for key in TLS_FILES]
    for key in AUTH_FILES:
        group, item = key.split("/")
        named.append((f"transport/auth/{key}", (auth.get(group) or {}).get(item)))
    return conf, tls, auth, [(key, path) for key, path in named if path]


def check_security(zc: ZenohConfig) -> None:
    """TransportError for a security setup that cannot work or would not hold: a TLS or
    authentication file that is missing or unreadable (the open fails as if the router were
    down: exit 4, restarted for good), or TLS configured where every endpoint of a section
    is plain and one leaves this host (the flags and [zenoh] connect/listen replace the
    file's endpoints: its tls/ ones are easily lost to them). A plain endpoint beside tls/
    ones is let be, with a warning (security_warnings): trackers on a private network, say."""
    conf, tls, _, named = _security(zc)
    for key, path in named:
        if not os.path.isfile(path) or not os.access(path, os.R_OK):
            raise TransportError(
                f"zenoh {key} {path!r}: no such file, or not readable by this user"
            )
    for section, plain, secure in _plain_beside_tls(zc, conf, tls):
        if not secure:
            default = " (Zenoh's default listen)" if not zc.listen and section == "listen" else ""
            raise TransportError(
                f"zenoh {section} endpoint {plain[0]!r}{default} is plain while TLS is "
                "configured (transport/link/tls) and no tls/ endpoint is left: it would "
                f"carry the session unencrypted. Set [zenoh] {section} (or --{section}) to "
                "tls/ or loopback endpoints: they replace the config file's"
            )


def _plain_beside_tls(
    zc: ZenohConfig, conf: zenoh.Config, tls: dict
) -> list[tuple[str, list[str], list[str]]]:
    """With TLS configured: [(section, its plain endpoints off this host, its secure ones)]
    for each section that has plain ones."""
    if not (any(tls.get(key) for key in TLS_FILES) or tls.get("enable_mtls")):
        return []
    found = []
    for section in ("listen", "connect"):
        opened = _endpoints(conf, section)
        plain = [e for e in opened if not e.startswith(SECURE_LINKS) and not is_local(e)]
        if plain:
            found.append((section, plain, [e for e in opened if e.startswith(SECURE_LINKS)]))
    return found


def security_warnings(zc: ZenohConfig) -> list[str]:
    """What makes a session from ``zc`` weaker than it looks, said at start (not refused: in
    a container, a mounted secret's mode is the host's): a secret or a password-holding
    config file that every user can read, plain endpoints off this host beside TLS ones,
    and a listener off this host with neither TLS nor authentication (Zenoh's peer default,
    tcp/[::]:0, is every interface; the router's access control does not cover a peer's own
    listener)."""
    conf, tls, auth, named = _security(zc)
    warnings = [
        f"zenoh {key} {path!r}: a secret every user can read (chmod o-rwx)"
        for key, path in named
        if key in SECRET_FILES and os.path.isfile(path) and _readable_by_others(path)
    ]
    password = (auth.get("usrpwd") or {}).get("password")
    if password and zc.config_file and _readable_by_others(zc.config_file):
        warnings.append(
            f"zenoh config_file {zc.config_file!r} holds a password every user can read "
            "(chmod o-rwx)"
        )
    authenticated = any(tls.get(key) for key in TLS_FILES) or any(
        any(value for value in (auth.get(group) or {}).values()) for group in ("usrpwd", "pubkey")
    )
    warnings += [
        f"zenoh {section} endpoints {', '.join(plain)} are plain beside {', '.join(secure)}: "
        "what goes over them is not encrypted"
        for section, plain, secure in _plain_beside_tls(zc, conf, tls)
        if secure
    ]
    exposed = [e for e in _endpoints(conf, "listen") if not is_local(e)]
    if exposed and not authenticated:
        warnings.append(
            f"listening on {', '.join(exposed)} with neither TLS nor authentication: anyone who "
            "reaches it can publish detections and predictions and query (deploy/README.md: "
            "a client of a router with usrpwd, TLS and access control)"
        )
    return warnings


# What check_open sets on its copy of a config. A router sleeps scouting/delay (500 ms by
# default) at every open, whatever it connects to (zenoh's runtime/orchestrator.rs,
# start_router); with no scouting and no endpoint there is nothing to wait for.
OFFLINE = {
    "connect/endpoints": [],
    "scouting/multicast/enabled": False,
    "scouting/delay": 0,
}


def _on_loopback(endpoint: str) -> str:
    """``endpoint`` on 127.0.0.1 port 0, its protocol, ?metadata and #config kept."""
    protocol, _, rest = endpoint.partition("/")
    return f"{protocol}/127.0.0.1:0{rest[len(_address(endpoint)) :]}"


def check_open(zc: ZenohConfig) -> None:
    """TransportError for what fails every open of a session from ``zc`` whatever the network:
    Zenoh reads some sections only in zenoh.open, and fails it as it fails for a router that
    does not answer (exit 4, restarted for good). So a session from the same config is opened
    and closed with no connect endpoint, no scouting and no start delay, listening only on
    its tls/ and quic/ listeners moved to 127.0.0.1 port 0 (to load their certificate and
    key); a client is opened as a peer (a client with nothing to connect to fails). Medians
    on a 2-core VM: 0.4 ms for a bare peer, 3 ms for the shipped router, 5 to 6 ms with its
    usrpwd, TLS and ACL on.
    Found: access control that does not hold together (a policy naming a subject or a rule
    that does not exist, a rule id given twice), a usrpwd dictionary or pubkey key file that
    is missing or malformed, a TLS listener's certificate or key that is not one. Not found:
    what only a connection tries, such as a client's CA, certificate or password."""
    conf = zenoh_config(zc)
    mode = json.loads(conf.get_json("mode")) or "peer"
    secure = [e for e in _endpoints(conf, "listen") if e.startswith(SECURE_LINKS)]
    listen = [_on_loopback(e) for e in secure] if mode != "client" else []
    offline = {**OFFLINE, "mode": "peer" if mode == "client" else mode, "listen/endpoints": listen}
    try:
        for key, value in offline.items():
            conf.insert_json5(key, json.dumps(value))
        with zenoh.open(conf):
            pass
    except zenoh.ZError as exc:
        why = zenoh_error(exc)
        tried = f" (tried with {', '.join(secure)} on 127.0.0.1 port 0)" if listen else ""
        raise TransportError(
            f"zenoh configuration{_source(zc)} fails every open, whatever the network{tried}: {why}"
        ) from exc


def check_session(zc: ZenohConfig) -> None:
    """TransportError for a config from which no session could ever open, or that would not
    hold: check_endpoints, check_security, then check_open (the first two name the field)."""
    check_endpoints(zc)
    check_security(zc)
    check_open(zc)


def open_session(zc: ZenohConfig) -> zenoh.Session:
    zenoh.init_log_from_env_or("error")
    try:
        return zenoh.open(zenoh_config(zc))
    except zenoh.ZError as exc:
        endpoints = ", ".join(zc.listen + zc.connect) or "default endpoints"
        mode = zc.mode or (f"{zc.config_file!r}-configured" if zc.config_file else "peer")
        why = zenoh_error(exc)
        raise TransportError(f"cannot open a zenoh {mode} session on {endpoints}: {why}") from exc


class Demand:
    """Whether anyone wants what a publisher would send: a subscriber matches it (Zenoh's
    matching status), or it was declared less than ``warmup_s`` ago. A publisher learns of the
    subscribers that match it asynchronously (in client mode, from the router, after its
    declaration), so a fresh "no" is not trusted: a scene's first ticks reach the subscribers
    that were already there."""

    def __init__(self, publisher: zenoh.Publisher, warmup_s: float):
        self.publisher = publisher
        self._trusted_from = time.monotonic() + warmup_s

    def __bool__(self) -> bool:
        # zenoh 1.10's stubs type matching_status as a bool; at run time it is a MatchingStatus
        status: zenoh.MatchingStatus = self.publisher.matching_status  # type: ignore[assignment]
        return status.matching or time.monotonic() < self._trusted_from
