"""The daemon as a subprocess over real Zenoh sessions on loopback TCP (multicast off)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import zenoh
from zenoh_helpers import (  # tests/serve is on sys.path (prepend mode)
    LogReader,
    get_status,
    stop,
    unanswered_router,
)

from starnetd.config import DaemonConfig, KeysConfig, ZenohConfig
from starnetd.research import data
from starnetd.research.batch import collate
from starnetd.research.evaluate import ErrorSums, run_evaluation
from starnetd.serve.daemon import trained_on, worker_of
from starnetd.tools.commands import replay
from starnetd.tools.loopback import free_port, loopback_endpoint
from starnetd.wire.messages import decode_predictions, encode_detections

PROJECT = Path(__file__).resolve().parents[2]
MODEL = PROJECT / "models" / "starnet-zara1.pt"
pytestmark = pytest.mark.slow
ROUTER_OUTAGE_S = 1.0
REPLAY_SPEED = float(os.environ.get("STARNETD_TEST_REPLAY_SPEED", "10"))


def client_config(endpoint: str, mode: str = "peer") -> ZenohConfig:
    listen = () if mode == "client" else ("tcp/127.0.0.1:0",)
    return ZenohConfig(mode=mode, connect=(endpoint,), listen=listen)


def open_client(endpoint: str, mode: str = "peer") -> zenoh.Session:
    from starnetd.session import open_session

    return open_session(client_config(endpoint, mode))


def start_daemon(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "starnetd.cli", "--log-level", "info", "run", *args],
        cwd=PROJECT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def wait_alive(
    session: zenoh.Session, instance: str, proc: subprocess.Popen, timeout_s: float = 60.0
) -> None:
    """Until the daemon's token is seen; an AssertionError at once if it exited (its port
    taken meanwhile, say: exit 4), not after the timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(r.ok for r in session.liveliness().get(f"starnet/alive/{instance}", timeout=1.0)):
            return
        assert proc.poll() is None, f"{instance} exited {proc.returncode} before it was alive"
        time.sleep(0.2)
    raise AssertionError(f"{instance} never became alive")


class Collector:
    """A plain subscriber, as a robot would have one; callbacks only store."""

    def __init__(self, session: zenoh.Session, keyexpr: str):
        self.messages: list[dict] = []
        self.event = threading.Event()

        def on_sample(sample):
            self.messages.append(decode_predictions(sample.payload.to_bytes()))
            self.event.set()

        self.sub = session.declare_subscriber(keyexpr, on_sample)

    def wait_for(self, predicate, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate(self.messages):
                return True
            self.event.wait(0.1)
            self.event.clear()
        return predicate(self.messages)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    """Two workers of one torch thread each, lossless: the tests below send scenes owned by
    each and count exactly."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    config = tmp_path_factory.mktemp("t1") / "starnetd.toml"
    # lossless: every frame decoded and none refused, whatever the machine's speed
    # scene_idle_s: the scenes must outlive the tests' slowest offline step on a busy machine
    config.write_text("workers = 2\ntorch_threads = 1\nlossless = true\nscene_idle_s = 3600\n")
    proc = start_daemon(
        "--model", str(MODEL), "--listen", endpoint, "--instance", "t1", "--config", str(config)
    )
    session = open_client(endpoint)
    try:
        wait_alive(session, "t1", proc)
        yield proc, endpoint, session
    finally:
        session.close()
        stop(proc)


def test_replayed_zara1_over_zenoh_scores_like_eval_streaming(daemon, data_root):
    _, endpoint, session = daemon
    collector = Collector(session, "starnet/pred/zara1")
    path = data_root / "zara1" / "test" / "crowds_zara01.txt"
    rec = data.read_recording(path)
    # REPLAY_SPEED x real time (2.5 frames/s at 1x): fast, yet the daemon keeps up (checked).
    replay(
        client_config(endpoint),
        KeysConfig(),
        str(path),
        "zara1",
        speed=REPLAY_SPEED,
        rate_hz=None,
        stop=threading.Event(),
    )
    windows = data.windows([rec])
    last_tick = max(w.last_tick for w in windows)
    assert collector.wait_for(lambda m: any(p.tick >= last_tick for p in m), 120)
    by_tick = {p.tick: p for p in collector.messages}
    deadline = time.monotonic() + 60
    while (status := get_status(session, "t1"))["frames_accepted"] < len(rec.frames):
        assert time.monotonic() < deadline, status
        time.sleep(0.2)
    assert status["skipped_decodes"] == 0 and status["frames_rejected"] == 0, status
    sums = ErrorSums()
    for w in windows:
        p = by_tick[w.last_tick]
        col = {tid: i for i, tid in enumerate(p.ids)}
        want = [int(t) for t in w.ped_ids[w.agents]]
        # [N, K, T, 2] on the wire -> [K, T, A, 2] in the window's agent order
        samples = p.samples[[col[t] for t in want]].transpose(1, 2, 0, 3)
        sums.add(torch.from_numpy(np.ascontiguousarray(samples)), collate([w]))
    over_zenoh = sums.result()

    # query: the latest prediction of the scene, whole, as summary, or one track; a wildcard
    # gets summaries unless it asks for samples
    def ask(selector: str) -> list[dict]:
        return [
            decode_predictions(r.ok.payload.to_bytes())
            for r in session.get(selector, timeout=3.0)
            if r.ok
        ]

    latest = [p for p in ask("starnet/pred/**") if p.scene == "zara1"]
    assert len(latest) == 1 and latest[0].summary, latest
    # every frame is handled, so that is the last tick published; our subscriber, which may
    # still be receiving the last ones (seen under `stress`), gets it and none later
    assert collector.wait_for(lambda m: any(p.tick == latest[0].tick for p in m), 30)
    assert latest[0].tick == max(p.tick for p in collector.messages)
    full = [p for p in ask("starnet/pred/**?full=true") if p.scene == "zara1"]
    assert len(full) == 1 and full[0].samples.shape[1] == 20
    exact = ask("starnet/pred/zara1")
    assert len(exact) == 1 and exact[0].samples is not None
    summary = [
        decode_predictions(r.ok.payload.to_bytes())
        for r in session.get("starnet/pred/zara1?summary=true", timeout=3.0)
        if r.ok
    ]
    assert len(summary) == 1 and summary[0].summary and summary[0].samples is None
    assert summary[0].mean.shape == (len(by_tick[max(by_tick)].ids), 12, 2)
    one_id = by_tick[max(by_tick)].ids[0]
    one = [
        decode_predictions(r.ok.payload.to_bytes())
        for r in session.get(f"starnet/pred/zara1?track={one_id}", timeout=3.0)
        if r.ok
    ]
    assert len(one) == 1 and list(one[0].ids) == [one_id]

    # the decoder GEMM the daemon chose ("auto": bfloat16 on a CPU with AMX or AVX-512 BF16)
    gemm = status["decoder_gemm"]
    assert gemm["setting"] == "auto" and gemm["dtype"] == (
        "bfloat16" if gemm["cpu"]["amx"] or gemm["cpu"]["avx512_bf16"] else "float32"
    ), gemm
    # and what ran the decoder's steps: the kernels built for this CPU ("auto"; setup builds them)
    assert status["decoder_kernels"]["setting"] == "auto"
    assert status["decoder_kernels"]["running"] == "native", status["decoder_kernels"]
    assert status["decoder"] == "fused"  # STARNETD_REFERENCE_ROLLOUT unset
    offline = run_evaluation(
        "zara1", model_path=MODEL, data_root=data_root, streaming=True, decoder_gemm=gemm["dtype"]
    )
    assert (over_zenoh["windows"], over_zenoh["agents"]) == (offline["windows"], offline["agents"])
    for key in ("ade", "fde", "ade_joint", "fde_joint"):
        assert over_zenoh[key] == pytest.approx(offline[key], abs=1e-6), key


def test_malformed_payloads_are_counted_while_a_good_scene_flows(daemon):
    proc, _, session = daemon
    collector = Collector(session, "starnet/pred/good")
    bad_payloads = {
        "not_msgpack": b"\xc1\xff garbage",
        "unknown_version": msgpack.packb(
            {"schema": "starnet.detections", "version": 99, "stamp_s": 0.0, "ids": [], "xy": []}
        ),
        "wrong_type": msgpack.packb(
            {"schema": "starnet.detections", "version": 1, "stamp_s": "noon", "ids": [], "xy": []}
        ),
        "missing_field": msgpack.packb({"schema": "starnet.detections", "version": 1}),
        "non_finite": encode_detections(1.0, [1], np.array([[np.nan, 0.0]]), binary=False),
        "too_large": b"\x00" * (2 << 20),
    }
    # a valid frame on a key that is no one scene: "*" would be published on starnet/pred/*,
    # which the good scene's subscriber (and its queries) match; the bare prefix names none
    spoof = encode_detections(0.0, [666], np.array([[1.0, 1.0]]))
    # as are a name over 256 bytes and one with a control character (a log line each)
    bad_scenes = ["starnet/det/*", "starnet/det/**", "starnet/det/go$*", "starnet/det"]
    bad_scenes += ["starnet/det/" + "x" * 257, "starnet/det/new\nline"]
    # the good and the bad scene are owned by different workers
    assert {worker_of("good", 2), worker_of("bad", 2)} == {0, 1}
    status_before = get_status(session, "t1")
    assert status_before["workers"] == 2
    before = status_before["rejected_by_reason"]
    for k in range(30):
        stamp = 0.4 * k
        session.put(  # BLOCK too: a good frame queued behind a burst must not be thinned
            "starnet/det/good",
            encode_detections(
                stamp, [1, 2, 3], np.array([[0.4 * k, 0.0], [0.0, 0.3 * k], [5.0 - 0.2 * k, 5.0]])
            ),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        if k % 5 == 2:
            for payload in bad_payloads.values():
                # BLOCK: with the default DROP, a burst of 2 MiB puts can be thinned in this
                # session's own queue before it reaches the daemon.
                session.put(
                    "starnet/det/bad", payload, congestion_control=zenoh.CongestionControl.BLOCK
                )
            for key in bad_scenes:
                session.put(key, spoof, congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.02)
    assert collector.wait_for(lambda m: any(p.tick == 29 for p in m), 60)
    assert proc.poll() is None
    ticks = sorted(p.tick for p in collector.messages)

    def counted(status) -> bool:
        after = status["rejected_by_reason"]
        scenes_refused = after.get("bad_scene", 0) - before.get("bad_scene", 0)
        return scenes_refused >= 6 * len(bad_scenes) and all(
            after.get(r, 0) - before.get(r, 0) >= 6 for r in bad_payloads
        )

    deadline = time.monotonic() + 60
    while not counted(status := get_status(session, "t1")):
        assert time.monotonic() < deadline, status
        time.sleep(0.1)
    after = status["rejected_by_reason"]
    # Lossless: every tick with 2 observations is predicted, once.
    assert status["skipped_decodes"] == status_before["skipped_decodes"]
    assert ticks == list(range(1, 30)), ticks
    assert all(p.scene == "good" and 666 not in p.ids for p in collector.messages)
    for reason in bad_payloads:
        assert after.get(reason, 0) - before.get(reason, 0) == 6, (reason, after)
    assert after.get("bad_scene", 0) - before.get("bad_scene", 0) == 6 * len(bad_scenes)
    assert status["internal_errors"] == 0


def _hypothesis_checkpoint(path: Path, hypotheses: int = 20) -> Path:
    """An untrained per-agent model with K learned hypotheses and a head that does decide."""
    from starnetd.config import ModelConfig
    from starnetd.model.checkpoint import save_model
    from starnetd.model.starnet import StarNet

    torch.manual_seed(3)
    cfg = ModelConfig(host_frame="agent", agent_feature="bump", hypotheses=hypotheses)
    model = StarNet(cfg)
    with torch.no_grad():
        model.weight_head[-1].weight.normal_(0, 1.0)
    save_model(path, model, dt_s=0.4, obs_len=8, pred_len=12, min_obs=2)
    return path


def test_predictions_of_a_model_with_learned_hypotheses_carry_its_weights(tmp_path):
    """Issue 12: `weights` [N, K] on the wire, the summary's mean weighted by them, and both
    what the engine computes offline from the same frames."""
    from starnetd.config import EngineConfig
    from starnetd.engine.streaming import SceneEngine
    from starnetd.model.checkpoint import load_model

    model_path = _hypothesis_checkpoint(tmp_path / "hypotheses.pt")
    endpoint = loopback_endpoint()
    config = tmp_path / "starnetd.toml"
    # float32: compared with an offline float32 engine (on an AMX CPU "auto" is bfloat16)
    config.write_text('lossless = true\nscene_idle_s = 3600\n[engine]\ndecoder_gemm = "float32"\n')
    proc = start_daemon(
        "--model", str(model_path), "--listen", endpoint, "--instance", "h1", "--config",
        str(config),
    )  # fmt: skip
    session = open_client(endpoint)
    frames = [
        (0.4 * k, [1, 2, 3], np.array([[0.4 * k, 0.0], [0.0, 0.3 * k], [5.0 - 0.2 * k, 5.0]]))
        for k in range(12)
    ]
    try:
        wait_alive(session, "h1", proc)
        collector = Collector(session, "starnet/pred/hyp")
        for stamp, ids, xy in frames:
            session.put("starnet/det/hyp", encode_detections(stamp, ids, xy))
            time.sleep(0.02)
        assert collector.wait_for(lambda m: any(p.tick == 11 for p in m), 60)
    finally:
        session.close()
        stop(proc)
    model, _ = load_model(model_path)
    engine = SceneEngine(model, EngineConfig(decoder_gemm="float32"))
    offline = {}
    for stamp, ids, xy in frames:
        for pred in engine.push(stamp, list(zip(ids, *xy.T, strict=True))).predictions:
            offline[pred.scene_tick] = pred
    got = {p.tick: p for p in collector.messages}
    assert sorted(got) == sorted(offline) == list(range(1, 12))
    for tick, msg in got.items():
        assert msg.weights.shape == (3, 20) and float(msg.weights.min()) >= 0
        np.testing.assert_allclose(msg.weights.sum(1), 1, atol=1e-6)
        np.testing.assert_allclose(msg.weights, offline[tick].weights, atol=1e-5)
        traj = msg.samples  # [N, K, T, 2]
        np.testing.assert_allclose(traj.transpose(1, 2, 0, 3), offline[tick].samples, atol=1e-5)
        weighted = (msg.weights[:, :, None, None] * traj).sum(1)  # [N, T, 2]
        np.testing.assert_allclose(msg.mean, weighted, atol=1e-4)
        assert np.abs(msg.mean - traj.mean(1)).max() > 1e-3  # the weights did weigh


def test_sigterm_withdraws_the_token_and_exits_quickly(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = start_daemon("--model", str(MODEL), "--listen", endpoint, "--instance", "t2")
    session = open_client(endpoint)
    try:
        wait_alive(session, "t2", proc)
        gone = threading.Event()

        def on_token(sample):
            if sample.kind == zenoh.SampleKind.DELETE:
                gone.set()

        lsub = session.liveliness().declare_subscriber("starnet/alive/t2", on_token)
        proc.send_signal(signal.SIGTERM)
        # within its own shutdown bound (plus the interpreter's exit), on any machine: a
        # wall-clock figure here failed once under `stress` with a test run beside it (2.14 s)
        assert proc.wait(DaemonConfig().shutdown_timeout_s + 20) == 0
        assert gone.wait(30.0)
        lsub.undeclare()
    finally:
        session.close()
        if proc.poll() is None:
            proc.kill()


def test_daemon_survives_a_router_restart():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"

    def start_router():
        return subprocess.Popen(
            [sys.executable, "-m", "starnetd.cli", "router", "--listen", endpoint],
            cwd=PROJECT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )

    def wait_listening(timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            with socket.socket() as probe:
                if probe.connect_ex(("127.0.0.1", port)) == 0:
                    return
            assert time.monotonic() < deadline and router.poll() is None, "router not listening"
            time.sleep(0.1)

    router = start_router()
    wait_listening()
    proc = start_daemon(
        "--model", str(MODEL), "--mode", "client", "--connect", endpoint, "--instance", "t3"
    )
    session = None
    try:
        session = open_client(endpoint, mode="client")
        wait_alive(session, "t3", proc)
        collector = Collector(session, "starnet/pred/r")
        k = 0

        def publish_until(tick_wanted, timeout_s):
            nonlocal k
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                session.put(
                    "starnet/det/r",
                    encode_detections(0.4 * k, [1, 2], np.array([[0.1 * k, 0.0], [0.0, 0.1 * k]])),
                )
                k += 1
                if any(p.tick >= tick_wanted for p in collector.messages):
                    return True
                time.sleep(0.05)
            return False

        assert publish_until(3, 20)
        router.send_signal(signal.SIGKILL)
        router.wait(5)
        time.sleep(ROUTER_OUTAGE_S)  # the outage being tested, not a wait for a condition
        router = start_router()
        resumed_from = k
        assert publish_until(resumed_from + 3, 30), "no predictions after the router came back"
        assert proc.poll() is None
    finally:
        if session is not None:
            session.close()
        stop(proc)
        stop(router)


@pytest.mark.parametrize(
    "case,code",
    [
        ("missing_model", 3),
        ("unsafe_model", 3),
        ("wrong_shapes", 3),
        ("bad_config", 2),
        ("bad_value", 2),
        ("port_in_use", 4),
        ("samples_not_hypotheses", 2),
        ("instance_name_taken", 2),
    ],
)
def test_failed_start_exits_with_a_distinct_code(tmp_path, case, code):
    from starnetd.session import open_session

    args = ["--model", str(MODEL), "--listen", loopback_endpoint()]
    blocker = None
    if case == "missing_model":
        args[1] = str(tmp_path / "nope.pt")
    elif case == "unsafe_model":

        class Evil:
            def __reduce__(self):
                return (os.system, ("echo pwned",))

        torch.save({"format": "starnetd-checkpoint/1", "x": Evil()}, tmp_path / "evil.pt")
        args[1] = str(tmp_path / "evil.pt")
    elif case == "wrong_shapes":
        payload = torch.load(MODEL, weights_only=True)
        payload["state_dict"]["head.weight"] = torch.zeros(3, 64)
        torch.save(payload, tmp_path / "shapes.pt")
        args[1] = str(tmp_path / "shapes.pt")
    elif case == "bad_value":
        (tmp_path / "c.toml").write_text('scene_idle_s = "60"\n')
        args += ["--config", str(tmp_path / "c.toml")]
    elif case == "bad_config":
        (tmp_path / "c.toml").write_text("no_such_key = 1\n")
        args += ["--config", str(tmp_path / "c.toml")]
    elif case == "samples_not_hypotheses":
        args[1] = str(_hypothesis_checkpoint(tmp_path / "k20.pt"))
        (tmp_path / "c.toml").write_text("[engine]\nsamples = 5\n")
        args += ["--config", str(tmp_path / "c.toml")]
    elif case == "port_in_use":
        blocker = socket.socket()
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        args[3] = f"tcp/127.0.0.1:{blocker.getsockname()[1]}"
    holder = None
    if case == "instance_name_taken":
        # another live daemon's token holds the name (Zenoh would merge ours into it); it
        # is waited for a lease, cut to 1 s here
        endpoint = loopback_endpoint()
        holder = open_session(ZenohConfig(listen=(endpoint,)))
        token = holder.liveliness().declare_token("starnet/alive/twin")
        lease = tmp_path / "zenoh.json5"
        lease.write_text('{"transport": {"link": {"tx": {"lease": 1000}}}}')
        args += ["--connect", endpoint, "--instance", "twin", "--zenoh-config", str(lease)]
        args += ["--mode", "peer"]
    proc = start_daemon(*args)
    try:
        out, _ = proc.communicate(timeout=60)
    finally:
        if holder is not None:
            token.undeclare()
            holder.close()
    if blocker:
        blocker.close()
    assert proc.returncode == code, out
    assert "pwned" not in out
    errors = [line for line in out.splitlines() if " ERROR " in line]
    assert len(errors) == 1, out


def test_sigterm_while_the_instance_name_is_waited_for_exits_at_once():
    """The wait for a held name (up to a lease and a second, 11 s by default) ignored
    SIGTERM: a service manager's stop timeout then killed the daemon."""
    from starnetd.session import open_session

    endpoint = loopback_endpoint()
    holder = open_session(ZenohConfig(listen=(endpoint,)))
    token = holder.liveliness().declare_token("starnet/alive/held")
    proc = start_daemon(
        "--model", str(MODEL), "--listen", loopback_endpoint(), "--connect", endpoint,
        "--instance", "held", "--mode", "peer",
    )  # fmt: skip
    try:
        out = LogReader(proc).sigterm_once("is held; waiting", wait_s=30)
    finally:
        token.undeclare()
        holder.close()
    assert "stopped while waiting" in out


def test_sigterm_while_the_zenoh_session_opens_exits_at_once(tmp_path):
    """zenoh.open waits for an unanswering router as long as the config's connect timeout
    (here 300 s; 30 s in deploy/), where no signal handler ran: a service manager's stop
    timeout killed the daemon, or it exited 4 when the timeout ended."""
    proc = start_daemon(
        "--model", str(MODEL), *unanswered_router(tmp_path), "--instance", "opening"
    )
    out = LogReader(proc).sigterm_once("opening a zenoh session")
    assert "stopped while the zenoh session was opening" in out


def test_sigterm_while_the_daemon_imports_exits_0():
    """`run` set its signal handlers only after importing the daemon (torch and the model:
    seconds), so a SIGTERM in its first seconds (a `docker stop` right after a start) killed
    it with the signal's default action: exit 143, nothing said. The handlers now come
    first; whatever stage the signal lands in, the exit is 0."""
    script = f"""
import sys, time

class SlowDaemonImport:  # torch's import, made to last until the signal comes
    def find_spec(self, name, path=None, target=None):
        if name == "starnetd.serve.daemon":
            print("importing the daemon", flush=True)
            time.sleep(300)

sys.meta_path.insert(0, SlowDaemonImport())
sys.argv = ["starnetd", "run", "--model", {str(MODEL)!r}, "--listen", {loopback_endpoint()!r}]
from starnetd.cli import main
main()
"""
    proc = subprocess.Popen(
        [sys.executable, "-c", script], cwd=PROJECT, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    out = LogReader(proc).sigterm_once("importing the daemon")
    assert "stopped by SIGTERM while loading" in out


def test_a_second_signal_during_a_stop_exits_at_once_with_its_code():
    """An operator's second Ctrl-C (or a service manager's second SIGTERM) ends a stop that
    takes its time, here one that would last 300 s: exit 128 + the signal, said in the log."""
    script = """
import logging, sys, time
from starnetd.serve.lifecycle import run_until_signalled

logging.basicConfig(level=logging.INFO, stream=sys.stdout)

def body(stop, loaded, manager):
    loaded.set()
    print("serving", flush=True)
    stop.wait()
    print("stopping slowly", flush=True)
    time.sleep(300)
    return 0

sys.exit(run_until_signalled(body))
"""
    proc = subprocess.Popen(
        [sys.executable, "-c", script], cwd=PROJECT, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    log = LogReader(proc)
    try:
        log.wait_for("serving")
        proc.send_signal(signal.SIGINT)
        log.wait_for("stopping slowly")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 128 + signal.SIGTERM, log.text
    finally:
        stop(proc)
    out = log.join()
    assert "SIGINT: stopping" in out and "second signal: exiting now" in out, out


def test_sigterm_while_the_kernels_build_ends_the_build_and_exits_0(tmp_path):
    """A signal while the model and the kernels load (a first start's build: about a
    minute, here a child that would sleep for 300 s) ends the wait: the build is killed."""
    script = f"""
import subprocess, sys
from starnetd.model import native
from starnetd.serve.daemon import run
from starnetd.config import DaemonConfig

def build(setting):
    print("building", flush=True)
    subprocess.run([sys.executable, "-c", "import time; time.sleep(300)"])
    raise AssertionError("the build was waited for to its end")

native.resolve = build
sys.exit(run(DaemonConfig(model_path={str(MODEL)!r})))
"""
    proc = subprocess.Popen(
        [sys.executable, "-c", script], cwd=PROJECT, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    assert "waited for to its end" not in LogReader(proc).sigterm_once("building")


def test_sighup_is_logged_and_ignored():
    """SIGHUP's default action ended the daemon, which systemd counts as a clean exit and
    does not restart: the daemon now logs it and serves on."""
    endpoint = loopback_endpoint()
    proc = start_daemon(
        "--model", str(MODEL), "--listen", endpoint, "--instance", "hup", "--mode", "peer"
    )  # fmt: skip
    log = LogReader(proc)
    session = None
    try:
        session = open_client(endpoint)
        wait_alive(session, "hup", proc)
        proc.send_signal(signal.SIGHUP)
        log.wait_for("SIGHUP: ignored")
        assert get_status(session, "hup", timeout_s=10)["instance"] == "hup"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0, log.text
    finally:
        if session is not None:
            session.close()
        stop(proc)


def test_the_log_names_the_files_a_model_trained_on_not_its_fold():
    """starnet-zara1.pt is the zara1 fold's: it trained on the other sets' files (the log said
    "trained on zara1", the one set it never saw)."""
    from starnetd.model.checkpoint import load_model

    _, meta = load_model(Path(__file__).resolve().parents[2] / "models" / "starnet-zara1.pt")
    said = trained_on(meta)
    assert said.startswith("biwi_eth_train, biwi_hotel_train"), said
    assert "crowds_zara01" not in said and said.endswith("(the train split of zara1)"), said
    assert trained_on({}) == "files not recorded"
