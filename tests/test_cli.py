"""The command line contract other tools depend on."""

import json
import os
import re
import subprocess
import sys

import pytest
from click.testing import CliRunner

from starnetd.cli import main


def test_eval_json_contract_for_a_baseline(data_root):
    r = CliRunner().invoke(
        main,
        [
            "eval",
            "--baseline",
            "cvm-s",
            "--dataset",
            "zara1",
            "--samples",
            "20",
            "--pred-len",
            "12",
            "--data-root",
            str(data_root),
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    out = json.loads(r.output.strip().splitlines()[-1])
    for key in (
        "dataset",
        "model",
        "pred_len",
        "samples",
        "windows",
        "agents",
        "ade",
        "fde",
        "ade_joint",
        "fde_joint",
    ):
        assert key in out
    assert (out["windows"], out["agents"]) == (602, 2253)
    assert out["ade_joint"] >= out["ade"]  # a joint minimum can't beat per-agent minima


def test_eval_json_contract_for_a_model(data_root):
    evaluate = ["eval", "--model", "models/starnet-eth.pt", "--dataset", "eth", "--pred-len", "8"]
    r = CliRunner().invoke(main, [*evaluate, "--data-root", str(data_root), "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output.strip().splitlines()[-1])
    assert out["pred_len"] == 8 and out["agents"] == 614 and out["model"].endswith("starnet-eth.pt")
    assert out["trained_on_test"] == []


def test_eval_refuses_a_model_that_trained_on_the_test_recording(data_root, caplog):
    """The zara1 fold trains on every other set's train files, biwi_eth_train among them:
    part of eth's test recording. Scored only when asked, and the result says so."""
    evaluate = ["eval", "--model", "models/starnet-zara1.pt", "--dataset", "eth", "--pred-len", "8"]
    evaluate += ["--data-root", str(data_root)]
    r = CliRunner().invoke(main, evaluate)
    assert r.exit_code == 2 and "would not be test scores" in caplog.text, caplog.text
    assert "biwi_eth" in caplog.text and "models/starnet-eth.pt" in caplog.text
    r = CliRunner().invoke(main, [*evaluate, "--allow-trained-on-test"])
    assert r.exit_code == 0 and "not test scores: the model trained on biwi_eth" in r.output


@pytest.mark.parametrize(
    "args,needle",
    [
        (["eval", "--dataset", "zara1"], "exactly one of --model or --baseline"),
        (["eval", "--baseline", "cvm", "--dataset", "mars"], "mars"),
        (["eval", "--baseline", "cvm", "--dataset", "zara1", "--streaming"], "--streaming"),
        (["replay", "nofile.txt", "--scene", "x"], "nofile.txt"),
        (["replay", "README.md", "--scene", "site/*"], "wildcard"),
        (["replay", "README.md", "--scene", "site//a"], "empty chunk"),
        (["replay", "README.md", "--scene", "x", "--speed", "nan"], "--speed"),
        (["replay", "README.md", "--scene", "x", "--rate", "inf"], "--rate"),
        (["status", "--timeout", "nan"], "not a finite number"),
        (["replay", "README.md", "--scene", "x", "--rate", "nan"], "not a finite number"),
        (["demo", "--duration", "inf"], "not a finite number"),
        (["status", "--timeout", "-1"], "--timeout"),
        (["status", "--instance", "a//b"], "empty chunks are forbidden"),
        (["query", "x", "--timeout", "inf"], "--timeout"),
        (["query", "x", "--track", "a;tier=full"], "ends a query parameter"),
        (["watch", "--duration", "0"], "--duration"),
        (["watch", "a//b"], "empty chunks are forbidden"),
        (["query", "a?b"], "forbidden characters"),
    ],
)
def test_errors_name_the_offending_flag_or_value(args, needle):
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2 and needle in r.output, r.output


def test_every_command_has_help_with_defaults():
    for name, cmd in main.commands.items():
        r = CliRunner().invoke(main, [name, "--help"])
        assert r.exit_code == 0 and cmd.help and len(cmd.help) > 20, name
    r = CliRunner().invoke(main, ["eval", "--help"])
    assert "(default: 20, or the model's K learned hypotheses)" in " ".join(r.output.split())
    assert re.search(r"\[default:\s+0[;\]]", r.output), r.output  # --seed


def test_console_script_is_installed():
    out = subprocess.run(
        [sys.executable, "-m", "starnetd.cli", "--version"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "version" in out.stdout


@pytest.mark.parametrize(
    "args",
    [
        ["status"],
        ["query", "some/scene"],
        ["watch", "some/scene", "--duration", "1"],
    ],
)
def test_a_zenoh_that_cannot_be_reached_is_one_line_and_exit_4(args):
    """A client-mode command towards a loopback port that nothing listens on."""
    from starnetd.tools.loopback import free_port

    unreachable = ["-m", "client", "-e", f"tcp/127.0.0.1:{free_port()}"]
    out = subprocess.run(
        [sys.executable, "-m", "starnetd.cli", *args, *unreachable],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 4, out.stderr
    assert "Traceback" not in out.stderr and "cannot open a zenoh client session" in out.stderr


def test_status_of_one_instance_exits_1_unless_that_one_answers(caplog):
    """A container's health check (deploy/docker-compose*.yml) names its own daemon: with
    another daemon answering on the same router, the check of one that is down must fail."""
    from starnetd.config import ZenohConfig
    from starnetd.session import open_session
    from starnetd.tools.loopback import loopback_endpoint

    endpoint = loopback_endpoint()
    other = open_session(ZenohConfig(listen=(endpoint,)))
    try:
        other.declare_queryable(
            "starnet/status/up", lambda q: q.reply("starnet/status/up", '{"instance": "up"}')
        )
        flags = ["--json", "-e", endpoint, "--timeout", "5"]
        answered = CliRunner().invoke(main, ["status", "--instance", "up", *flags])
        assert answered.exit_code == 0, answered.output
        assert json.loads(answered.output.splitlines()[-1]) == [{"instance": "up"}]
        down = CliRunner().invoke(
            main, ["status", "--instance", "down", *flags[:-2], "--timeout", "1"]
        )
        assert down.exit_code == 1 and json.loads(down.output.splitlines()[-1]) == []
        assert "instance 'down' did not answer within 1 s" in caplog.text  # not "answered"
        assert CliRunner().invoke(main, ["status", *flags]).exit_code == 0  # any instance
    finally:
        other.close()


def test_a_missing_zenoh_config_file_is_named(tmp_path):
    """config_file from a --config TOML (the flag's own check does not see it)."""
    from starnetd.config import ZenohConfig
    from starnetd.session import TransportError, zenoh_config

    missing = tmp_path / "zenoh-client.json5"
    with pytest.raises(TransportError, match=r"zenoh-client\.json5.*no such file"):
        zenoh_config(ZenohConfig(config_file=str(missing)))


def test_a_recording_that_cannot_be_read_is_one_line_and_exit_2(tmp_path, caplog):
    bad = tmp_path / "bad.txt"
    bad.write_text("0\t1\t1.0\t2.0\n10\t1\tinf\t2.0\n")
    r = CliRunner().invoke(main, ["replay", str(bad), "--scene", "x", "-e", "tcp/127.0.0.1:1"])
    assert r.exit_code == 2 and "row 2 is not four finite numbers" in caplog.text, r.output
    assert isinstance(r.exception, SystemExit)  # not the DataError's traceback


def test_json_logs_are_one_object_a_record_a_traceback_included():
    """--log-format json: a log store indexes the fields, and a record that spans lines in
    the text format (a traceback, a message with a newline) is still one line."""
    import logging

    from starnetd.cli import _JsonLines
    from starnetd.tools.loopback import free_port

    unreachable = ["-m", "client", "-e", f"tcp/127.0.0.1:{free_port()}"]
    out = subprocess.run(
        [sys.executable, "-m", "starnetd.cli", "status", *unreachable],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "STARNETD_LOG_FORMAT": "json"},
    )
    assert out.returncode == 4, out.stderr
    records = [json.loads(line) for line in out.stderr.splitlines()]
    assert records[-1]["level"] == "ERROR" and records[-1]["logger"] == "starnetd"
    assert "cannot open a zenoh client session" in records[-1]["message"]
    assert records[-1]["ts"].endswith("Z")

    try:
        raise ValueError("two\nlines")
    except ValueError:
        record = logging.LogRecord("x", logging.ERROR, __file__, 1, "a\nb %d", (1,), sys.exc_info())
    line = _JsonLines().format(record)
    assert "\n" not in line
    parsed = json.loads(line)
    assert parsed["message"] == "a\nb 1" and "ValueError: two\nlines" in parsed["exception"]


def test_a_demo_that_received_no_prediction_exits_1_saying_why(monkeypatch):
    """`make demo` looked green with a decoder that failed every tick: 0 predictions, no PNG,
    exit 0. The result here is what that run measured."""
    import starnetd.tools.demo as demo

    status = {"rejected_by_reason": {"internal_error": 7}, "internal_errors": 8}
    measured = {"ticks": 0, "daemon_ticks": 8, "frames_rejected": 7, "png": None}
    monkeypatch.setattr(demo, "run_demo", lambda **_: {**measured, "status": status})
    r = CliRunner().invoke(main, ["demo", "--duration", "6"])
    assert r.exit_code == 1, r.output
    assert "received no prediction (8 daemon ticks, 7 frames rejected" in r.output
    assert "8 internal errors" in r.output


@pytest.mark.parametrize(
    "flags, mode",
    [
        (["-e", "tcp/127.0.0.1:7447"], "client"),  # routed by the one it connects to
        (["-e", "tcp/127.0.0.1:7447", "-e", "tcp/127.0.0.1:7448"], None),  # a client: one
        (["-e", "tcp/127.0.0.1:7447", "-l", "tcp/127.0.0.1:7449"], None),  # a client can't listen
        (["-e", "tcp/127.0.0.1:7447", "-m", "peer"], "peer"),
        ([], None),
    ],
)
def test_query_and_status_are_clients_of_one_endpoint_and_streams_stay_peers(
    monkeypatch, flags, mode
):
    """The session mode each tool opens for its flags (None: Zenoh's default, a peer)."""
    import starnetd.tools.commands as commands

    opened: dict[str, str | None] = {}

    def recorded(name, answer):
        def run(zc, *args, **kwargs):
            opened[name] = zc.mode
            return answer

        return run

    for name, answer in (("query", []), ("status", []), ("watch", None)):
        monkeypatch.setattr(commands, name, recorded(name, answer))
    runner = CliRunner()
    runner.invoke(main, ["query", "s", *flags])
    runner.invoke(main, ["status", *flags])
    runner.invoke(main, ["watch", "s", "--duration", "1", *flags])
    stream_mode = "peer" if "-m" in flags else None
    assert opened == {"query": mode, "status": mode, "watch": stream_mode}
