"""deploy/: what can't run here (systemd, Docker, a TLS/ACL router) is parsed and cross-checked.

The JSON5 files are also checked against Zenoh's own config schema (``zenoh.Config.from_json5``
rejects unknown keys and message names), both as shipped and with every optional section turned on.
"""

from __future__ import annotations

import configparser
import re
import shlex
from dataclasses import fields, replace
from pathlib import Path

import json5
import pytest
import yaml
import zenoh

from starnetd import session
from starnetd.cli import main as cli_main
from starnetd.config import (
    DaemonConfig,
    EngineConfig,
    FleetConfig,
    KeysConfig,
    Ros2Config,
    ZenohConfig,
    load_daemon_config,
)
from starnetd.serve.daemon import stop_takes_s
from starnetd.serve.lifecycle import HUNG_AFTER_S, STACKS_WRITTEN_S

PROJECT = Path(__file__).resolve().parents[2]
DEPLOY = PROJECT / "deploy"

# Options of the starnetd commands, kept in sync by hand with the CLI contract (to be wired to
# the click commands in starnetd.cli). --log-level is an option of the group
# (`starnetd --log-level debug run ...`), not of run, so it is not listed here.
# The options each command really has, from the CLI itself.
COMMAND_OPTIONS = {
    name: {opt for param in cli_main.commands[name].params for opt in param.opts}
    for name in ("run", "router", "status")
}
EXIT_CONFIG, EXIT_MODEL = 2, 3  # the daemon's exit codes that a restart can't fix
# Taken from the checkpoint at run time: the example config must not set them.
FROM_CHECKPOINT = {"dt_s", "obs_len", "pred_len"}

OPTIONAL = re.compile(r"^\s*// (BEGIN|END) OPTIONAL (\w+)\s*$")


def optional_sections(text: str) -> set[str]:
    return {m[2] for line in text.splitlines() if (m := OPTIONAL.match(line)) and m[1] == "BEGIN"}


def enable(text: str, names: set[str]) -> str:
    """Turn on the named BEGIN/END OPTIONAL blocks, as deploy/README.md tells a user to do."""
    out, active = [], None
    for n, line in enumerate(text.splitlines(), 1):
        m = OPTIONAL.match(line)
        if m:
            kind, name = m[1], m[2]
            assert (active is None) == (kind == "BEGIN") and (kind == "BEGIN" or active == name), (
                f"line {n}: unbalanced {line.strip()!r}"
            )
            active = name if kind == "BEGIN" else None
        elif active in names:
            assert re.match(r"\s*//", line), f"line {n}: not commented inside {active}: {line!r}"
            line = re.sub(r"^(\s*)// ?", r"\1", line, count=1)
        out.append(line)
    assert active is None, f"unterminated OPTIONAL block {active}"
    return "\n".join(out)


def load_json5(name: str, sections: set[str] = frozenset()) -> dict:
    text = enable((DEPLOY / name).read_text(), set(sections))
    zenoh.Config.from_json5(text)  # Zenoh's schema: unknown keys and values raise ZError
    return json5.loads(text)


def option_flags(argv: list[str]) -> dict[str, list[str]]:
    """{--flag: [values]} from an argv tail of '--flag value' pairs (and value-less flags)."""
    flags: dict[str, list[str]] = {}
    i = 0
    while i < len(argv):
        assert argv[i].startswith("--"), f"stray argument {argv[i]!r} in {argv}"
        has_value = i + 1 < len(argv) and not argv[i + 1].startswith("--")
        flags.setdefault(argv[i], []).append(argv[i + 1] if has_value else "")
        i += 2 if has_value else 1
    return flags


def check_command(argv: list[str]) -> dict[str, list[str]]:
    command, flags = argv[0], option_flags(argv[1:])
    assert command in COMMAND_OPTIONS, argv
    unknown = set(flags) - COMMAND_OPTIONS[command]
    assert not unknown, f"starnetd {command} has no option(s) {sorted(unknown)}"
    return flags


# --- Zenoh JSON5 -----------------------------------------------------------------------------


def test_router_config_as_shipped_is_plain_tcp_router():
    conf = load_json5("zenoh-router.json5")
    assert conf["mode"] == "router"
    assert conf["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]
    assert conf["scouting"]["multicast"]["enabled"] is False
    assert conf["scouting"]["gossip"]["enabled"] is True
    assert "access_control" not in conf
    assert "usrpwd" not in conf["transport"]["auth"] and "tls" not in conf["transport"]["link"]


def test_router_optional_sections_parse_and_have_1x_keys():
    text = (DEPLOY / "zenoh-router.json5").read_text()
    assert optional_sections(text) == {"usrpwd", "tls", "access_control"}
    conf = load_json5("zenoh-router.json5", {"usrpwd", "tls", "access_control"})

    assert conf["transport"]["auth"]["usrpwd"]["dictionary_file"]
    tls = conf["transport"]["link"]["tls"]
    assert {"root_ca_certificate", "listen_certificate", "listen_private_key"} <= set(tls)
    assert tls["enable_mtls"] is True
    assert any(e.startswith("tls/") for e in conf["listen"]["endpoints"])

    acl = conf["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"] for s in acl["subjects"]}
    assert subjects == {"trackers", "starnetd", "robots", "dashboards"}
    for policy in acl["policies"]:
        assert set(policy["subjects"]) <= subjects and set(policy["rules"]) <= set(rules), policy

    def allowed(subject: str, message: str, key: str, flow: str) -> bool:
        return any(
            p_rule in rules
            and message in rules[p_rule]["messages"]
            and key in rules[p_rule]["key_exprs"]
            and flow in rules[p_rule]["flows"]
            and rules[p_rule]["permission"] == "allow"
            for policy in acl["policies"]
            if subject in policy["subjects"]
            for p_rule in policy["rules"]
        )

    det, pred, status, alive = (
        "starnet/det/**",
        "starnet/pred/**",
        "starnet/status/**",
        "starnet/alive/**",
    )
    assert allowed("trackers", "put", det, "ingress")
    assert allowed("starnetd", "declare_subscriber", det, "ingress")
    assert allowed("starnetd", "put", det, "egress")
    tiers = (pred, "starnet/compact/**", "starnet/summary/**")
    for tier in tiers:
        assert allowed("starnetd", "put", tier, "ingress")
        assert allowed("starnetd", "declare_subscriber", tier, "egress")  # matching status
    for key in (pred, status):
        assert allowed("starnetd", "declare_queryable", key, "ingress")
        assert allowed("starnetd", "query", key, "egress")
        assert allowed("starnetd", "reply", key, "ingress")
    assert allowed("starnetd", "liveliness_token", alive, "ingress")
    # a daemon asks who else answers for its instance name (twins), as a dashboard reads status
    assert allowed("starnetd", "query", status, "ingress")
    assert allowed("starnetd", "reply", status, "egress")
    fleet = "starnet/fleet/**"  # members' tokens, watches and handover messages
    for message, flow in [
        ("liveliness_token", "ingress"),
        ("declare_liveliness_subscriber", "ingress"),
        ("liveliness_query", "ingress"),
        ("liveliness_token", "egress"),
        ("reply", "egress"),
        ("put", "ingress"),
        ("put", "egress"),
    ]:
        assert allowed("starnetd", message, fleet, flow), (message, flow)
        for other in ("trackers", "robots", "dashboards"):
            assert not allowed(other, message, fleet, flow), (other, message, flow)
    for consumer in ("robots", "dashboards"):
        for tier in tiers:
            assert allowed(consumer, "declare_subscriber", tier, "ingress")
            assert allowed(consumer, "put", tier, "egress")
            assert not allowed(consumer, "put", tier, "ingress")
        assert allowed(consumer, "query", pred, "ingress")
        assert allowed(consumer, "reply", pred, "egress")
        # Only starnetd may publish predictions; nobody else may publish detections.
        assert not allowed(consumer, "put", pred, "ingress")
        assert not allowed(consumer, "put", det, "ingress")
    assert not allowed("trackers", "put", pred, "ingress")


def test_client_config_connects_to_the_compose_router():
    conf = load_json5("zenoh-client.json5")
    assert conf["mode"] == "client"
    assert conf["connect"]["endpoints"] == ["tcp/router:7447"]
    assert conf["connect"]["timeout_ms"] > 0  # 0 = fail at once when the router is late
    assert conf["connect"]["retry"] == session.RECONNECT  # the flags-only sessions retry alike
    assert conf["scouting"]["multicast"]["enabled"] is False
    assert "listen" not in conf


def test_client_optional_sections_match_the_router():
    router_text = (DEPLOY / "zenoh-router.json5").read_text()
    client_text = (DEPLOY / "zenoh-client.json5").read_text()
    assert optional_sections(client_text) == {"usrpwd", "tls"}
    assert optional_sections(client_text) <= optional_sections(router_text)
    conf = load_json5("zenoh-client.json5", {"usrpwd", "tls"})
    router = load_json5("zenoh-router.json5", {"usrpwd", "tls", "access_control"})
    usrpwd = conf["transport"]["auth"]["usrpwd"]
    assert usrpwd["user"] in {
        u
        for s in router["access_control"]["subjects"]
        if s["id"] == "starnetd"
        for u in s["usernames"]
    }
    tls = conf["transport"]["link"]["tls"]
    assert {"root_ca_certificate", "connect_certificate", "connect_private_key"} <= set(tls)
    # A client that doesn't set enable_mtls sends no certificate to an mTLS router.
    assert tls["enable_mtls"] is True
    tls_port = {e.rsplit(":", 1)[1] for e in router["listen"]["endpoints"] if e.startswith("tls/")}
    assert {
        e.rsplit(":", 1)[1] for e in conf["connect"]["endpoints"] if e.startswith("tls/")
    } == tls_port


# --- starnetd TOML ---------------------------------------------------------------------------


def test_example_toml_loads_and_sets_every_key_but_the_checkpoints():
    import tomllib

    config = load_daemon_config(str(DEPLOY / "starnetd.toml"))
    assert isinstance(config, DaemonConfig)
    raw = tomllib.loads((DEPLOY / "starnetd.toml").read_text())
    tables = {
        "engine": EngineConfig,
        "zenoh": ZenohConfig,
        "keys": KeysConfig,
        "ros2": Ros2Config,
        "fleet": FleetConfig,
    }
    assert set(raw) == {f.name for f in fields(DaemonConfig)}
    for table, cls in tables.items():
        expected = {f.name for f in fields(cls)} - (
            FROM_CHECKPOINT if cls is EngineConfig else set()
        )
        assert set(raw[table]) == expected, table
    assert config.shutdown_timeout_s < 5  # below the unit's TimeoutStopSec
    assert stop_takes_s(config, handover=True) == 4.0  # as deploy/starnetd.service says
    # a fleet member first serves until its scenes are taken (Daemon.stop), then stops
    assert config.fleet.handover_timeout_s + 0.5 + config.shutdown_timeout_s < 5
    zenoh_conf = load_json5("zenoh-client.json5")
    assert config.zenoh.mode == zenoh_conf["mode"]
    assert list(config.zenoh.connect) == zenoh_conf["connect"]["endpoints"]
    assert config.zenoh.multicast_scouting is False


# --- systemd ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read_string((DEPLOY / "starnetd.service").read_text())
    return parser


def test_unit_runs_as_its_own_user_hardened(unit):
    service = unit["Service"]
    assert service.get("User") == "starnetd" or service.get("DynamicUser") == "yes"
    for key, value in {
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "PrivateDevices": "yes",
        "KillSignal": "SIGTERM",
        "TimeoutStopSec": "5",
        "Restart": "on-failure",
        "Type": "notify",  # READY and WATCHDOG from service_manager.py
        "NotifyAccess": "main",
    }.items():
        assert service.get(key) == value, key
    assert int(service["RestartSec"]) > 0
    # kicked every WatchdogSec / 2 from the supervisor's loop, which polls every 0.2 s
    assert int(service["WatchdogSec"]) >= 2
    assert service["TimeoutStartSec"] == "15min"  # a first start's kernel build, then READY
    assert set(service["RestartPreventExitStatus"].split()) == {str(EXIT_CONFIG), str(EXIT_MODEL)}
    assert "network-online.target" in unit["Unit"]["After"].split()
    assert "network-online.target" in unit["Unit"]["Wants"].split()
    assert unit["Install"]["WantedBy"] == "multi-user.target"
    assert "MemoryDenyWriteExecute" not in service  # oneDNN's JIT needs W+X memory
    assert service.get("LimitNICE") == "+0"  # RLIMIT_NICE 20: helpers_sched_idle's way back


def test_unit_execstart_uses_real_run_options(unit):
    argv = shlex.split(unit["Service"]["ExecStart"])
    assert argv[0] == "/opt/starnetd/venv/bin/starnetd" and argv[1] == "run"
    flags = check_command(argv[1:])
    assert flags["--config"] == ["/etc/starnetd/starnetd.toml"]
    assert flags["--model"] == ["/opt/starnetd/models/best.pt"]
    assert flags["--zenoh-config"] == ["/etc/starnetd/zenoh-client.json5"]
    assert (
        load_daemon_config(str(DEPLOY / "starnetd.toml")).zenoh.config_file
        == flags["--zenoh-config"][0]
    )


# --- Docker ----------------------------------------------------------------------------------


def dockerfile_instructions() -> list[tuple[str, str]]:
    text = re.sub(r"\\\n", " ", (DEPLOY / "Dockerfile").read_text())
    return [
        (line.split(None, 1)[0].upper(), line.split(None, 1)[1].strip())
        for line in text.splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]


def test_dockerfile_slim_cpu_torch_first_non_root():
    instructions = dockerfile_instructions()
    assert instructions[0] == ("FROM", "python:3.11-slim")
    runs = [(i, args) for i, (op, args) in enumerate(instructions) if op == "RUN"]
    torch_at = next(
        i
        for i, args in runs
        if "torch==2.13.0" in args and "--index-url https://download.pytorch.org/whl/cpu" in args
    )
    install_at = next(i for i, args in runs if re.search(r"pip install \.(\s|$)", args))
    assert torch_at < install_at
    users = [args for op, args in instructions if op == "USER"]
    assert users and users[-1].split(":")[0] not in {"root", "0"}
    assert dict(instructions)["ENTRYPOINT"] == '["starnetd"]'


def test_dockerfile_copy_sources_exist_and_cmd_is_valid():
    import json

    instructions = dockerfile_instructions()
    copies = [shlex.split(args) for op, args in instructions if op in {"COPY", "ADD"}]
    sources = [src for argv in copies for src in [a for a in argv if not a.startswith("--")][:-1]]
    assert {"pyproject.toml", "README.md", "starnetd/", "models/"} <= set(sources)
    for src in sources:
        path = PROJECT / src
        assert path.is_dir() if src.endswith("/") else path.is_file(), (
            f"COPY source {src} missing from the repository"
        )
    cmd = json.loads(dict(instructions)["CMD"])
    flags = check_command(cmd)
    assert flags["--model"] == ["/app/models/best.pt"]


# --- compose ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())


def test_compose_services_and_files(compose):
    services = compose["services"]
    assert set(services) == {"router", "starnetd"}
    for name, service in services.items():
        assert service.get("restart"), name
        build = service["build"]
        assert (DEPLOY / build["context"]).resolve() == PROJECT
        assert (PROJECT / build["dockerfile"]).is_file()
        for volume in service.get("volumes", []):
            host = volume.split(":")[0]
            assert (DEPLOY / host).exists(), f"{name}: mounts missing {host}"

    router = check_command(services["router"]["command"])
    assert router["--listen"] == ["tcp/0.0.0.0:7447"]
    mounted = {v.split(":")[1]: v.split(":")[0] for v in services["router"]["volumes"]}
    assert mounted[router["--zenoh-config"][0]] == "./zenoh-router.json5"

    daemon = services["starnetd"]
    assert "router" in daemon["depends_on"]
    run = check_command(daemon["command"])
    assert run["--connect"] == ["tcp/router:7447"] and run["--mode"] == ["client"]
    mounted = {v.split(":")[1]: v.split(":")[0] for v in daemon["volumes"]}
    assert mounted[run["--config"][0]] == "./starnetd.toml"
    assert mounted[run["--zenoh-config"][0]] == "./zenoh-client.json5"
    assert daemon["ulimits"]["nice"] == 20  # RLIMIT_NICE: helpers_sched_idle's way back


def assert_checks_its_own_daemon(service: dict) -> None:
    """The health check is `starnetd status` of the service's own instance: another daemon
    on the router must not stand in for it."""
    test = service["healthcheck"]["test"]
    assert test[:3] == ["CMD", "starnetd", "status"]
    flags = check_command(test[2:])
    assert "--json" in flags
    assert flags["--connect"] == ["tcp/router:7447"] and flags["--mode"] == ["client"]
    assert flags["--instance"] == check_command(service["command"])["--instance"]


def test_compose_healthcheck_is_starnetd_status(compose):
    assert_checks_its_own_daemon(compose["services"]["starnetd"])


def test_fleet_compose_runs_three_members_of_one_fleet_through_the_router(compose):
    fleet = yaml.safe_load((DEPLOY / "docker-compose.fleet.yml").read_text())
    services = fleet["services"]
    members = {name: s for name, s in services.items() if name != "router"}
    assert set(services) == {"router", *members} and len(members) == 3
    assert services["router"]["command"] == compose["services"]["router"]["command"]
    instances, fleets = set(), set()
    for name, service in members.items():
        flags = check_command(service["command"])
        assert flags["--mode"] == ["client"] and flags["--connect"] == ["tcp/router:7447"]
        fleets.update(flags["--fleet"])
        instances.update(flags["--instance"])
        assert service["depends_on"]["router"]["condition"] == "service_healthy"
        assert service["ulimits"]["nice"] == 20
        assert_checks_its_own_daemon(service)
        for volume in service["volumes"]:
            assert (DEPLOY / volume.split(":")[0]).exists(), f"{name}: mounts missing {volume}"
        # SIGTERM hands the scenes over first (Daemon.stop): compose must wait for that, and
        # a stop that hangs must have written its stacks before compose's SIGKILL
        config = load_daemon_config(str(DEPLOY / "starnetd.toml"))
        config = replace(config, fleet=replace(config.fleet, name=flags["--fleet"][0]))
        grace = float(service["stop_grace_period"].removesuffix("s"))
        assert stop_takes_s(config, handover=True) + HUNG_AFTER_S + STACKS_WRITTEN_S <= grace
    assert len(fleets) == 1 and len(instances) == 3
