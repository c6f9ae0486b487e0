"""A router's config checked before it opens: what no open could take (access control, auth
files, a TLS listener's certificate) exits 2, which a unit does not restart; a network failure
at open (the port in use) stays 4. `router --check` says which, without opening."""

from __future__ import annotations

import json
import socket
from collections.abc import Callable
from pathlib import Path

import pytest
from click.testing import CliRunner
from test_deploy import DEPLOY, load_json5  # pytest (prepend mode) puts tests/serve on sys.path
from test_security import USERS, make_certificates, router_config, write_config
from zenoh_helpers import start, stop

from starnetd.cli import main
from starnetd.tools.loopback import loopback_endpoint

SHIPPED = str(DEPLOY / "zenoh-router.json5")


def acl_router(path: Path, change: Callable[[dict], object]) -> Path:
    """The shipped router file with its access_control on, changed by ``change``."""
    conf = load_json5("zenoh-router.json5", {"access_control"})
    change(conf["access_control"])
    return write_config(path, conf)


def full_router(tmp_path: Path) -> Path:
    """The shipped router file with usrpwd, TLS and access control on, as deploy/README.md
    says, on loopback."""
    make_certificates(tmp_path / "tls", USERS)
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{user}:pw-{user}\n" for user in USERS))
    users.chmod(0o600)
    endpoints = [loopback_endpoint(), loopback_endpoint().replace("tcp/", "tls/")]
    sections = {"usrpwd", "tls", "access_control"}
    return router_config(tmp_path / "router.json5", endpoints, sections, tmp_path / "tls")


def changed(path: Path, change: Callable[[dict], object]) -> Path:
    conf = json.loads(path.read_text())
    change(conf)
    path.write_text(json.dumps(conf))  # not write_config: some are refused by its schema check
    return path


def router_check(*args: str):
    return CliRunner().invoke(main, ["router", "--check", *args])


def misspelt_subject(acl: dict) -> None:
    acl["policies"][2]["subjects"] = ["robot"]  # the subject is "robots"


def test_a_router_with_a_bad_access_control_exits_2_before_opening(tmp_path):
    """Zenoh reads access_control in zenoh.open and fails it: that was exit 4, restarted
    into the same failure for ever."""
    bad = acl_router(tmp_path / "router.json5", misspelt_subject)
    proc = start(
        ["router", "--zenoh-config", str(bad), "--listen", loopback_endpoint()], tmp_path / "r.log"
    )
    try:
        assert proc.wait(60) == 2
    finally:
        stop(proc)
    log = (tmp_path / "r.log").read_text()
    assert "Subject 'robot' in policy #2 does not exist in subjects list" in log, log
    assert log.count(" ERROR ") == 1 and "Traceback" not in log, log


def test_a_router_whose_port_is_taken_still_exits_4(tmp_path):
    """A network failure at open, which a restart may cure."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        proc = start(
            ["router", "--zenoh-config", SHIPPED, "--listen", endpoint], tmp_path / "r.log"
        )
        try:
            assert proc.wait(60) == 4
        finally:
            stop(proc)
    log = (tmp_path / "r.log").read_text()
    assert "Address already in use" in log and "Traceback" not in log, log


def test_router_check_passes_the_shipped_file_and_prints_what_it_would_open():
    r = router_check("--zenoh-config", SHIPPED)
    assert r.exit_code == 0, r.output
    assert "listen: tcp/0.0.0.0:7447\nconnect: (none)\n" in r.output
    assert "warning: listening on tcp/0.0.0.0:7447 with neither TLS nor authentication" in r.output


def test_router_check_passes_the_shipped_file_with_usrpwd_tls_and_acl_on(tmp_path):
    path = full_router(tmp_path)
    r = router_check("--zenoh-config", str(path))
    assert r.exit_code == 0 and "warning" not in r.output, r.output
    listen = json.loads(path.read_text())["listen"]["endpoints"]
    assert f"listen: {', '.join(listen)}\n" in r.output


def _bad_dictionary(tmp_path: Path, conf: dict) -> None:
    (tmp_path / "users.txt").write_text("tracker pw\n")  # no colon


def _no_dictionary(tmp_path: Path, conf: dict) -> None:
    (tmp_path / "users.txt").unlink()


def _bad_certificate(tmp_path: Path, conf: dict) -> None:
    (tmp_path / "tls" / "router.pem").write_text("not a certificate\n")


@pytest.mark.parametrize(
    "change, needle",
    [
        (
            lambda _, conf: misspelt_subject(conf["access_control"]),
            "Subject 'robot' in policy #2 does not exist in subjects list",
        ),
        (
            lambda _, conf: conf["access_control"]["policies"][0]["rules"].append("det_put"),
            "Rule 'det_put' in policy #0 does not exist in rules list",
        ),
        (
            lambda _, conf: conf["access_control"]["rules"].append(
                conf["access_control"]["rules"][0]
            ),
            "Rule id must be unique: id 'det_put_in' is repeated",
        ),
        (  # Zenoh's schema: refused when the file is read
            lambda _, conf: conf["access_control"].update(default_permission="maybe"),
            "unknown variant `maybe`, expected `allow` or `deny`",
        ),
        (_no_dictionary, "usrpwd/dictionary_file"),
        (_bad_dictionary, "Invalid user-password dictionary file: invalid format"),
        (_bad_certificate, "Cannot create a new TLS listener"),
    ],
    ids=[
        "unknown_subject",
        "unknown_rule",
        "repeated_rule",
        "bad_default_permission",
        "no_dictionary",
        "bad_dictionary",
        "bad_certificate",
    ],
)
def test_router_check_refuses_what_no_open_could_take(tmp_path, change, needle):
    path = changed(full_router(tmp_path), lambda conf: change(tmp_path, conf))
    r = router_check("--zenoh-config", str(path))
    assert r.exit_code == 2 and "error: zenoh " in r.output and needle in r.output, r.output


def test_daemon_config_check_refuses_a_client_file_with_a_bad_access_control(tmp_path):
    """The daemon's own --zenoh-config file: its open failed with exit 4, as a router down."""
    client = load_json5("zenoh-client.json5")
    client["access_control"] = load_json5("zenoh-router.json5", {"access_control"})[
        "access_control"
    ]
    misspelt_subject(client["access_control"])
    path = write_config(tmp_path / "client.json5", client)
    toml = tmp_path / "c.toml"
    toml.write_text(
        f'[zenoh]\nmode = "client"\nconnect = ["{loopback_endpoint()}"]\nconfig_file = "{path}"\n'
    )
    r = CliRunner().invoke(main, ["config", "check", str(toml)])
    assert r.exit_code == 2, r.output
    assert "Subject 'robot' in policy #2 does not exist in subjects list" in r.output


@pytest.mark.parametrize(
    "listen, refused",
    [
        (["tcp/0.0.0.0:7447"], True),  # compose's --listen replaced the file's tls/ listener
        (["tls/127.0.0.1:0", "tcp/10.0.0.5:7447"], False),  # TLS beside a private network
    ],
    ids=["tls_lost", "tls_beside_plain"],
)
def test_router_check_refuses_tls_lost_to_plain_listeners_and_warns_of_a_mix(
    tmp_path, listen, refused
):
    """--listen replaces the file's endpoints: with TLS on, a plain listener alone would carry
    everything unencrypted. Beside a tls/ one it may be meant (trackers on the host's private
    network): said, not refused."""
    flags = ["--zenoh-config", str(full_router(tmp_path))]
    r = router_check(*flags, *(f"--listen={endpoint}" for endpoint in listen))
    if refused:
        assert r.exit_code == 2 and "no tls/ endpoint is left" in r.output, r.output
    else:
        assert r.exit_code == 0, r.output
        assert "warning: zenoh listen endpoints tcp/10.0.0.5:7447 are plain beside" in r.output
