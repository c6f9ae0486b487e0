"""Config validation at load: every key type- and range-checked, errors that name the key."""

import json
import tomllib
from dataclasses import fields, is_dataclass

import pytest
from click.testing import CliRunner

from starnetd.cli import main
from starnetd.config import (
    ConfigError,
    DaemonConfig,
    EngineConfig,
    FleetConfig,
    KeysConfig,
    ModelConfig,
    Ros2Config,
    ZenohConfig,
    load_daemon_config,
    to_toml,
)
from starnetd.session import security_warnings

SECTIONS = {
    "engine": EngineConfig,
    "zenoh": ZenohConfig,
    "keys": KeysConfig,
    "ros2": Ros2Config,
    "fleet": FleetConfig,
}


def test_every_section_of_the_daemon_config_is_covered():
    """A new section of DaemonConfig must join SECTIONS: its keys are tested below."""
    nested = {f.name for f in fields(DaemonConfig) if str(f.type).endswith("Config")}
    assert nested == set(SECTIONS), nested ^ set(SECTIONS)


def _keys():
    """(section or None, field) for every key a daemon config file may hold."""
    for f in fields(DaemonConfig):
        if f.name in SECTIONS:
            yield from ((f.name, g) for g in fields(SECTIONS[f.name]))
        else:
            yield None, f


def _write(tmp_path, section, name, value_toml: str):
    text = (
        f"{name} = {value_toml}\n" if section is None else f"[{section}]\n{name} = {value_toml}\n"
    )
    path = tmp_path / "c.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("section,f", list(_keys()), ids=lambda x: getattr(x, "name", x))
def test_every_key_rejects_a_value_of_the_wrong_type(tmp_path, section, f):
    # a table is the wrong type for every key; a string for every non-string one
    wrong = "{ a = 1 }" if f.type in ("str", "str | None", "tuple[str, ...]") else '"60"'
    path = _write(tmp_path, section, f.name, wrong)
    with pytest.raises(ConfigError) as err:
        load_daemon_config(str(path))
    message = str(err.value)
    assert f.name in message and "expected" in message and str(path) in message, message
    if section:
        assert f"[{section}]" in message, message


@pytest.mark.parametrize(
    "section,name,value,needle",
    [
        (None, "max_message_bytes", "-1", ">= 64"),
        (None, "scene_idle_s", "0", "> 0"),
        (None, "max_scenes", "0", ">= 1"),
        (None, "workers", "0", ">= 1"),
        (None, "max_scene_rate_hz", "-5.0", ">= 0"),
        (None, "stall_timeout_s", "nan", "number"),
        ("engine", "min_obs", "1", ">= 2"),
        ("engine", "min_obs", "9", "obs_len"),
        ("engine", "max_gap_ticks", "9", "obs_len"),
        ("engine", "dt_s", "-0.4", "> 0"),
        ("zenoh", "mode", '"peers"', "one of 'peer', 'client', 'router'"),
        ("keys", "predictions", '"starnet/pred/"', "trailing"),
        (None, "allowed_scenes", '["a/**", ""]', "not a key expression"),
        # values that passed and failed later: a join's OverflowError on SIGTERM, threads
        # that do not exist, markers that never expire (0 s in RViz) or do not encode
        (None, "shutdown_timeout_s", "1e10", "<= 3600"),
        (None, "torch_threads", "1099511627776", "<= 1024"),
        (None, "workers", "100000", "<= 1024"),
        ("ros2", "marker_lifetime_s", "1e-10", ">= 0.001"),
        ("ros2", "marker_lifetime_s", "3e9", "<= 3600"),
        ("ros2", "people_scenes", '["a//b"]', "empty chunk"),
        ("ros2", "people_scenes", '["*"]', "wildcard"),
        ("ros2", "people_scenes", '["x", "x"]', "named twice"),
        ("ros2", "scene_topics", '["a=lab", "b=lab"]', "ROS name 'lab' is given twice"),
        ("ros2", "scene_topics", '["a=lab", "a=other"]', "scene 'a' is given twice"),
    ],
)
def test_out_of_range_values_are_refused_with_what_was_expected(
    tmp_path, section, name, value, needle
):
    with pytest.raises(ConfigError, match=name) as err:
        load_daemon_config(str(_write(tmp_path, section, name, value)))
    assert needle in str(err.value), err.value


def test_values_set_in_code_are_checked_too():
    with pytest.raises(ConfigError, match="scene_idle_s = '60'"):
        DaemonConfig(scene_idle_s="60")
    with pytest.raises(ConfigError, match="hub_hidden"):
        ModelConfig(hub_hidden=0)
    assert DaemonConfig(scene_idle_s=3).scene_idle_s == 3.0  # ints widen to floats


def test_the_effective_config_round_trips_through_toml(tmp_path):
    cfg = load_daemon_config("deploy/starnetd.toml")
    again = tomllib.loads(to_toml(cfg))
    path = tmp_path / "again.toml"
    path.write_text(to_toml(cfg))
    assert load_daemon_config(str(path)) == cfg
    assert set(again) == {f.name for f in fields(DaemonConfig)} - {
        f.name for f in fields(DaemonConfig) if getattr(cfg, f.name) is None
    }
    assert all(is_dataclass(getattr(cfg, s)) for s in SECTIONS)


def test_config_check_prints_the_effective_config_or_exits_2(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text("workers = 2\n[engine]\nsamples = 5\n")
    r = CliRunner().invoke(main, ["config", "check", str(good)])
    assert r.exit_code == 0, r.output
    printed = tmp_path / "printed.toml"
    printed.write_text(r.stdout)  # the warnings go to stderr
    cfg = load_daemon_config(str(printed))
    assert cfg.workers == 2 and cfg.engine.samples == 5 and cfg.scene_idle_s == 60.0
    bad = _write(tmp_path, None, "scene_idle_s", '"60"')
    r = CliRunner().invoke(main, ["config", "check", str(bad)])
    assert r.exit_code == 2 and "scene_idle_s = '60': expected a number > 0" in r.output


@pytest.mark.parametrize(
    "text,needle",
    [
        ('instance = "a/*"\n', "expected no wildcard"),
        ('[keys]\npredictions = "starnet//pred"\n', "not a Zenoh key expression"),
        ('allowed_scenes = ["site-a//cam"]\n', "allowed_scenes"),
        ('workers = 2\nworker_scenes = ["plaza?=1"]\n', "worker_scenes"),
        ('[ros2]\npeople_scenes = ["cam#1"]\n', "people_scenes: 'cam#1'"),
        ('[keys]\ndetections = "starnet/**"\n', "covers keys.predictions's starnet/pred/**"),
        ('[keys]\ndetections = "starnet/status/**"\n', "covers keys.status's starnet/status/**"),
        # every key made scene '' (bad_scene), or a/det of starnet/a/det
        ('[keys]\ndetections = "starnet/det"\n', "expected a key prefix and /**"),
        ('[keys]\ndetections = "*/det/**"\n', "expected a key prefix and /**"),
        ('[keys]\ndetections = "starnet/*/det"\n', "expected a key prefix and /**"),
        # scene x's compact tier would be scene compact/x's full one
        ('[keys]\ncompact = "starnet/pred/compact"\n', "overlap"),
        ('[keys]\nalive = "starnet/status"\n', "overlap"),
        # no wildcard matches a verbatim chunk: status/** and a fleet's watch never see it
        ('instance = "@rv"\n', "is verbatim"),
        ('[keys]\nstatus = "starnet/@status"\n', "is verbatim"),
        ('[zenoh]\nlisten = ["bogus"]\n', "zenoh configuration rejected"),
        ('[zenoh]\nlisten = ["tcp/127.0.0.1:99999"]\n', "port '99999': expected 0 to 65535"),
        ('[zenoh]\nconnect = ["tcp/127.0.0.1"]\n', "connect endpoint 'tcp/127.0.0.1'"),
        ('[zenoh]\nconfig_file = "/nonexistent/z.json5"\n', "no such file"),
    ],
)
def test_config_check_refuses_what_zenoh_would_refuse_later(tmp_path, text, needle):
    path = tmp_path / "c.toml"
    path.write_text(text)
    r = CliRunner().invoke(main, ["config", "check", str(path)])
    assert r.exit_code == 2 and needle in r.output, r.output
    assert ".rs:" not in r.output, r.output  # Zenoh's Rust source locations are cut


def _tls_setup(tmp_path, case: str) -> tuple[str, str | None]:
    """A [zenoh] section and a client file with TLS (or a password) as ``case`` has it ->
    (the TOML, what config check must say: an error, exit 2; a "warning: ", exit 0; None:
    nothing, exit 0)."""
    for name in ("ca.pem", "me.pem", "me-key.pem"):
        (tmp_path / name).write_text("-----BEGIN PLACEHOLDER-----\n")  # read by Zenoh at open
    (tmp_path / "me-key.pem").chmod(0o600)
    tls = {
        "root_ca_certificate": str(tmp_path / "ca.pem"),
        "enable_mtls": True,
        "connect_certificate": str(tmp_path / "me.pem"),
        "connect_private_key": str(tmp_path / "me-key.pem"),
    }
    connect, mode, auth, expected = ["tls/10.0.0.5:7448"], "client", {}, None
    listen = None
    if case == "missing_ca":
        tls["root_ca_certificate"] = str(tmp_path / "nope.pem")
        expected = "root_ca_certificate"
    elif case == "key_readable_by_all":  # warned of: a container's mount has the host's mode
        (tmp_path / "me-key.pem").chmod(0o644)
        expected = "warning: zenoh transport/link/tls/connect_private_key"
    elif case == "plain_connect":  # the file's tls/ endpoint replaced by [zenoh] connect
        connect, expected = ["tcp/10.0.0.5:7447"], "is plain while TLS is configured"
    elif case == "plain_beside_tls":  # a deliberate mix (a private network): warned of
        connect = ["tls/10.0.0.5:7448", "tcp/10.0.0.6:7447"]
        expected = "warning: zenoh connect endpoints tcp/10.0.0.6:7447 are plain beside"
    elif case == "plain_loopback":
        connect = ["tcp/127.0.0.1:7447"]
    elif case == "plain_loopback_net":
        connect = ["tcp/127.0.0.2:7447"]
    elif case == "unix_socket":
        mode, listen = "peer", f"unixsock-stream/{tmp_path / 'z.sock'}"
    elif case == "peer_default_listen":  # Zenoh's peer default: tcp/[::]:0, every interface
        mode, expected = "peer", "'tcp/[::]:0' (Zenoh's default listen) is plain while TLS"
    elif case in ("password", "password_readable_by_all"):
        tls, connect = {}, ["tcp/10.0.0.5:7447"]
        auth = {"usrpwd": {"user": "starnetd", "password": "secret"}}
        if case == "password_readable_by_all":
            expected = "warning: zenoh config_file"
    client = tmp_path / "client.json5"
    client.write_text(json.dumps({"transport": {"link": {"tls": tls}, "auth": auth}}))
    client.chmod(0o644 if case == "password_readable_by_all" else 0o640)
    toml = f'[zenoh]\nmode = "{mode}"\nconnect = {json.dumps(connect)}\nconfig_file = "{client}"\n'
    if listen:
        toml += f'listen = ["{listen}"]\n'
    return toml, expected


@pytest.mark.parametrize(
    "case",
    [
        "tls",
        "missing_ca",
        "key_readable_by_all",
        "plain_connect",
        "plain_beside_tls",
        "plain_loopback",
        "plain_loopback_net",
        "unix_socket",
        "peer_default_listen",
        "password",
        "password_readable_by_all",
    ],
)
def test_config_check_refuses_a_security_setup_that_would_fail_or_not_hold(tmp_path, case):
    """A TLS file missing failed the session's open as a router down would (exit 4, restarted
    for good); TLS configured beside a plain endpoint off loopback ran unencrypted."""
    toml, expected = _tls_setup(tmp_path, case)
    (tmp_path / "c.toml").write_text(toml)
    r = CliRunner().invoke(main, ["config", "check", str(tmp_path / "c.toml")])
    if expected is None:
        assert r.exit_code == 0 and "warning" not in r.output, r.output
    elif expected.startswith("warning: "):
        assert r.exit_code == 0 and expected in r.output, r.output
    else:
        assert r.exit_code == 2 and expected in r.output, r.output


def test_a_config_file_that_is_not_utf8_is_a_config_error(tmp_path):
    path = tmp_path / "c.toml"
    path.write_bytes(b'instance = "caf\xe9"\n')  # latin-1
    with pytest.raises(ConfigError, match="utf-8"):
        load_daemon_config(str(path))


@pytest.mark.parametrize("text", ["a\nb", "tab\there", "x\x01y", "del\x7f", 'q"\\w', "é"])
def test_the_effective_config_writes_any_string_as_toml_that_reads_back(text):
    """A newline or a control character came out raw: `config check` printed a config that
    would not load."""
    assert tomllib.loads(to_toml(DaemonConfig(model_path=text)))["model_path"] == text


@pytest.mark.parametrize(
    "override, needle",
    [
        ("batch_windows=0", ">= 1"),  # ZeroDivisionError half-way into loading the data
        ("threads=0", ">= 1"),  # torch's RuntimeError
        ("loss=bogus", "one of 'agent', 'scene'"),
        ("lr=-1", "> 0"),
        ("min_obs=50", "<= obs_len"),
        ("seed=-1", ">= 0"),
    ],
)
def test_a_training_config_out_of_range_is_a_usage_error_before_any_work(
    tmp_path, override, needle
):
    r = CliRunner().invoke(
        main,
        [
            "train",
            "--test-set",
            "zara1",
            "--out",
            str(tmp_path / "m.pt"),
            "--run-dir",
            str(tmp_path),
            "--train-config",
            override,
        ],
    )
    assert r.exit_code == 2 and needle in r.output, r.output
    assert not (tmp_path / "m.pt").exists()


@pytest.mark.parametrize(
    "endpoint, refused",
    [
        ("tcp/127.0.0.1:0", False),
        ("tcp/localhost:0", False),
        ("tcp/127.0.0.1:0?iface=lo", False),  # Zenoh takes ?metadata after the address
        ("tcp/127.0.0.1", True),
        ("tcp/127.0.0.1:65536", True),
        ("tcp/127.0.0.1:-1", True),
        ("tcp/:0", True),
    ],
)
def test_config_check_refuses_an_endpoint_exactly_when_zenoh_cannot_open_it(endpoint, refused):
    """The check refuses the endpoints a daemon would fail to listen on at every start (exit 4,
    restarted into the same failure) and no endpoint that Zenoh opens."""
    import json

    import zenoh

    from starnetd.session import endpoint_problem

    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    try:
        zenoh.open(conf).close()
        opened = True
    except zenoh.ZError:
        opened = False
    assert opened is not refused, f"{endpoint}: the test's premise, Zenoh opened={opened}"
    assert (endpoint_problem(endpoint) is not None) is refused, endpoint


@pytest.mark.parametrize(
    "zc, exposed",
    [
        (ZenohConfig(), "tcp/[::]:0"),  # Zenoh's peer default: every interface
        (ZenohConfig(listen=("tcp/0.0.0.0:7447",)), "tcp/0.0.0.0:7447"),
        (ZenohConfig(listen=("tcp/127.0.0.1:7447", "tcp/[::1]:7448")), None),
        (ZenohConfig(mode="client", connect=("tcp/10.0.0.5:7447",)), None),  # no listener
        (ZenohConfig(listen=("unixsock-stream//run/starnetd.sock",)), None),  # this host only
    ],
)
def test_a_listener_off_loopback_without_tls_or_authentication_is_warned_of(zc, exposed):
    warnings = security_warnings(zc)
    assert warnings == [] if exposed is None else (len(warnings) == 1 and exposed in warnings[0])


def test_authentication_is_no_exposure(tmp_path):
    client = tmp_path / "z.json5"
    client.write_text(
        json.dumps({"transport": {"auth": {"usrpwd": {"user": "u", "password": "p"}}}})
    )
    client.chmod(0o640)
    zc = ZenohConfig(listen=("tcp/0.0.0.0:7447",), config_file=str(client))
    assert security_warnings(zc) == []
