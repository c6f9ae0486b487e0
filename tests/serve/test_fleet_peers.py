"""A fleet in peer mode on one host (no router): two in-process daemons, each listening on its
own loopback port, the second connecting to the first; the tracker and the robot connect to
the first only (gossip introduces the rest). A member that joins takes its share from the
running one with no tick missing and none published twice; a member that stops hands its
scenes over with no tick missing."""

from __future__ import annotations

import json
import threading
import time
from collections import defaultdict

import pytest
from click.testing import CliRunner

from starnetd.cli import main as cli_main
from starnetd.client import Client
from starnetd.config import DaemonConfig, FleetConfig, ZenohConfig
from starnetd.dashboard.metrics import fields_missing
from starnetd.model.checkpoint import load_model
from starnetd.serve.daemon import Daemon
from starnetd.serve.transport import DaemonTransport
from starnetd.tools.loopback import loopback_endpoint
from starnetd.tools.sim import Crowd, SimConfig
from starnetd.wire.messages import decode_predictions

MODEL = "models/starnet-zara1.pt"
SCENES = [f"peers/plaza{i}" for i in range(6)]
pytestmark = pytest.mark.slow


def member(name: str, listen: str, connect: tuple[str, ...], model_and_meta) -> Daemon:
    model, meta = model_and_meta
    cfg = DaemonConfig(
        model_path=MODEL,
        instance=name,
        lossless=True,
        fleet=FleetConfig(name="peers"),
        zenoh=ZenohConfig(mode="peer", listen=(listen,), connect=connect),
    )
    return Daemon(cfg, model, meta, DaemonTransport(cfg.zenoh, cfg.keys, name))


def test_peers_share_the_scenes_take_them_on_join_and_hand_them_over_on_stop():
    model_and_meta = load_model(MODEL)
    ep1, ep2 = loopback_endpoint(), loopback_endpoint()
    p1 = member("p1", ep1, (), model_and_meta)
    p2 = member("p2", ep2, (ep1,), model_and_meta)
    stopped, got = threading.Event(), defaultdict(set)  # (scene, tick) -> instances
    lock = threading.Lock()
    try:
        p1.start()
        client = Client(zenoh_config=ZenohConfig(mode="peer", connect=(ep1,)))
    except BaseException:
        p1.stop(2.0)
        p2.stop(2.0)
        raise

    def on_sample(key: str, payload: bytes) -> None:
        # every sample, on Zenoh's thread (a tap): the queue behind a subscription's callback
        # keeps a scene's latest message only, so a newcomer's caught-up tick and the next
        # one, published ms apart, could reach a callback as one (seen: tick 50 of a moved
        # scene "missing" in 3 runs of 8). Decoding a summary here is tens of µs.
        p = decode_predictions(payload)
        with lock:
            got[(p.scene, p.tick)].add(p.instance)

    def stream() -> None:  # 2.5 Hz of scene time, in real time
        pubs = {s: client.publisher(s, block=True) for s in SCENES}
        crowds = {
            s: Crowd(SimConfig(groups=2), seed=i).frames(600, 2.5) for i, s in enumerate(SCENES)
        }
        t0 = time.monotonic()
        for k in range(1500):
            if stopped.wait(max(0.0, t0 + 0.4 * k - time.monotonic())):
                return
            for s, pub in pubs.items():
                pub.put(*next(crowds[s]))

    feeder = threading.Thread(target=stream, daemon=True)
    try:
        client.subscribe("peers/**", tier="summary", tap=on_sample)
        feeder.start()

        def ticks_of(scene: str) -> list[int]:
            with lock:
                return sorted(t for (s, t) in got if s == scene)

        def every_scene(n: int, after: dict | None = None) -> bool:
            return all(
                len([t for t in ticks_of(s) if t > (after or {}).get(s, -1)]) >= n for s in SCENES
            )

        deadline = time.monotonic() + 60
        while not every_scene(3):
            assert time.monotonic() < deadline, dict(got)
            time.sleep(0.05)
        join_at = {s: ticks_of(s)[-1] for s in SCENES}
        p2.start()  # keeps frames until its standby window is whole, then joins
        while not all(set(d.fleet.members()) == {"p1", "p2"} for d in (p1, p2)):
            assert time.monotonic() < deadline, "the peers never saw each other"
            time.sleep(0.05)
        joined_at = {s: ticks_of(s)[-1] for s in SCENES}
        while not every_scene(5, joined_at):
            assert time.monotonic() < deadline, dict(got)
            time.sleep(0.05)
        with lock:
            twice_on_join = {sc: t for (sc, t), v in got.items() if len(v) > 1}
        assert not twice_on_join, twice_on_join  # both alive: one stops, then the other starts
        joined = p2.status()["fleet"]
        assert joined["release_timeouts"] == 0 and joined["scenes_taken_over"] > 0, joined
        assert fields_missing(p2.status(), "fleet") == []  # what the dashboard's metrics read
        served = {d.transport.instance: d.status()["fleet"]["served_scenes"] for d in (p1, p2)}
        assert set(served["p1"]) | set(served["p2"]) == set(SCENES)
        assert not set(served["p1"]) & set(served["p2"]) and served["p1"] and served["p2"]
        # the latest predictions: each scene answered once, by the member that serves it
        reply = client.latest("peers/**")
        assert sorted(p.scene for p in reply.predictions) == sorted(SCENES), reply
        for p in reply.predictions:
            assert p.scene in served[p.instance]
        # the tools, told to connect to the second member alone: the whole fleet (in peer
        # mode, a query made at once reached the member connected to, and said nothing)
        cli = CliRunner()
        found = cli.invoke(  # a get ends at its last reply: the timeout costs nothing here
            cli_main, ["query", "peers/**", "--tier", "summary", "--timeout", "10", "-e", ep2]
        )
        assert found.exit_code == 0, found.output
        scenes = sorted(json.loads(line)["scene"] for line in found.stdout.splitlines())
        assert scenes == sorted(SCENES), found.output
        found = cli.invoke(cli_main, ["status", "--json", "--timeout", "10", "-e", ep2])
        assert found.exit_code == 0, found.output
        assert sorted(st["instance"] for st in json.loads(found.stdout)) == ["p1", "p2"]
        found = cli.invoke(cli_main, ["status", "--timeout", "10", "-e", ep2])
        assert found.stdout.count("fleet peers (epoch ") == 2, found.output
        assert found.stdout.count(", members p1, p2; weight 1):") == 2, found.output
        stop_at = {s: ticks_of(s)[-1] for s in SCENES}
        p1.stop(2.0)  # leaves, serves until p2 took its scenes, then stops
        deadline = time.monotonic() + 30
        while not every_scene(5, stop_at):
            assert time.monotonic() < deadline, dict(got)
            time.sleep(0.05)
    finally:
        stopped.set()
        if feeder.is_alive():
            feeder.join(5)
        client.close()
        p1.stop(2.0)
        p2.stop(2.0)
    moved = [s for s in SCENES if s in served["p2"]]
    late = joined["ticks_caught_up"]
    print(f"join: {len(moved)} scenes moved, {late} ticks published late by the newcomer")
    for s in SCENES:  # no tick missing across the join
        run = [t for t in ticks_of(s) if join_at[s] <= t <= stop_at[s]]
        assert run == list(range(join_at[s], stop_at[s] + 1)), (s, run)
    twice = {s: sum(len(v) > 1 for (sc, _), v in got.items() if sc == s) for s in SCENES}
    print(f"stop: ticks published by both, per scene: {twice}")
    for s in SCENES:  # no tick missing across the handover
        ticks = ticks_of(s)
        first = min(t for t in ticks if t > stop_at[s] - 5)
        run = [t for t in ticks if t >= first]
        assert run == list(range(first, run[-1] + 1)), (s, run)
        # The leaver serves until it hears its scene was taken, handover_timeout_s at most
        # (measured: 0 or 1 per scene idle, 2 under `stress`): the ticks both published are
        # one run at the handover, not scattered
        both = sorted(t for (sc, t), v in got.items() if sc == s and len(v) > 1)
        if both:
            assert both == list(range(both[0], both[-1] + 1)), both
            assert stop_at[s] - 5 <= both[0] <= stop_at[s] + 15, (both, stop_at[s])
    assert all(v <= {"p1", "p2"} for v in got.values())
