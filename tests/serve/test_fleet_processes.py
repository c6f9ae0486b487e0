"""A fleet of daemon processes through a router (issue 13), on loopback, at 2.5 Hz real time.

Twelve scenes (the six ETH/UCY test files and six simulated plazas) stream while members come
and go: three start; one is killed (SIGKILL); a fourth joins; one leaves on SIGTERM; the router
is killed and restarted. Measured from the predictions a watcher receives (every message says
which instance published it): the largest gap between consecutive predicted ticks of each
scene around each event, the ticks published by two members, and, for every prediction before
the router's restart, equality to 1e-5 with what one uninterrupted engine per scene predicts
from the same frames (noise is keyed by seed, track and tick).
"""

from __future__ import annotations

import json
import signal
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch
import zenoh
from zenoh_helpers import open_client, start, stop  # tests/serve is on sys.path (prepend mode)

from starnetd.config import EngineConfig
from starnetd.engine.streaming import SceneEngine
from starnetd.model.checkpoint import load_model
from starnetd.research import data
from starnetd.tools.commands import replay_frames
from starnetd.tools.loopback import free_port, wait_port
from starnetd.tools.sim import Crowd, SimConfig
from starnetd.wire.messages import decode_predictions, encode_detections

PROJECT = Path(__file__).resolve().parents[2]
MODEL = PROJECT / "models" / "starnet-zara1.pt"
DT_S = 0.4
FLEET = "test-fleet"
pytestmark = pytest.mark.slow


def scene_frames(data_root: Path, seconds: float) -> dict[str, list]:
    """scene -> [(stamp_s, ids, xy)] at 2.5 Hz: the six test files (from their first frame
    with people) and six simulated plazas."""
    out = {}
    for dataset in ("eth", "hotel", "univ", "zara1", "zara2"):
        for path in sorted((data_root / dataset / "test").glob("*.txt")):
            frames = [f for f in replay_frames(data.read_recording(path)) if len(f[1])]
            out[f"data/{path.stem}"] = frames[: int(seconds / DT_S)]
    for seed in range(12 - len(out)):
        crowd = Crowd(SimConfig(groups=2 + seed % 3), seed=seed)
        out[f"sim/plaza{seed}"] = list(crowd.frames(seconds, 1 / DT_S))
    return out


class Feeder:
    """Publishes every scene's frames on their own clock (stamp - first stamp) from t0, with
    BLOCK congestion control: the members see the frames the reference engines see."""

    def __init__(self, session: zenoh.Session, frames: dict[str, list]):
        self.frames, self.stopped = frames, threading.Event()
        self.pubs = {
            s: session.declare_publisher(
                f"starnet/det/{s}", congestion_control=zenoh.CongestionControl.BLOCK
            )
            for s in frames
        }
        events = [
            (stamp - fs[0][0], scene, i)
            for scene, fs in frames.items()
            for i, (stamp, _, _) in enumerate(fs)
        ]
        self.events = sorted(events)
        self.thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self.t0 = time.monotonic()
        self.thread.start()

    def _run(self) -> None:
        for due, scene, i in self.events:
            if self.stopped.wait(max(0.0, self.t0 + due - time.monotonic())):
                return
            stamp, ids, xy = self.frames[scene][i]
            self.pubs[scene].put(encode_detections(stamp, ids, np.asarray(xy)))

    def stop(self) -> None:
        self.stopped.set()
        self.thread.join(5)


class Watcher:
    """Every prediction: (scene, tick) -> [(instance, arrival, samples)]."""

    def __init__(self, session: zenoh.Session):
        self.got: dict = defaultdict(list)
        self._cond = threading.Condition()

        def on_sample(sample):
            p = decode_predictions(sample.payload.to_bytes())
            with self._cond:
                self.got[(p.scene, p.tick)].append((p.instance, time.monotonic(), p))
                self._cond.notify_all()

        self.sub = session.declare_subscriber("starnet/pred/**", on_sample)

    def first_after(self, scene: str, when: float) -> float:
        """When the scene's first prediction after ``when`` arrived."""
        with self._cond:
            return min(v[0][1] for (s, _), v in self.got.items() if s == scene and v[0][1] > when)

    def ticks(self, scene: str, after: float = 0.0) -> list[int]:
        with self._cond:
            return sorted(t for (s, t), v in self.got.items() if s == scene and v[0][1] > after)

    def wait_for(self, predicate, timeout_s: float, what: str) -> None:
        with self._cond:
            assert self._cond.wait_for(predicate, timeout_s), f"timed out waiting for {what}"


def statuses(session: zenoh.Session) -> dict[str, dict]:
    out = {}
    for r in session.get("starnet/status/**", timeout=3.0):
        if r.ok is not None:
            s = json.loads(r.ok.payload.to_string())
            out[s["instance"]] = s
    return out


def formed(session: zenoh.Session, members: set[str]) -> bool:
    """Every member answers and sees exactly ``members``."""
    st = statuses(session)
    return set(st) >= members and all(set(st[m]["fleet"]["members"]) == members for m in members)


def wait_formed(session, members: set[str], timeout_s: float = 90.0) -> float:
    deadline = time.monotonic() + timeout_s
    while not formed(session, members):
        assert time.monotonic() < deadline, f"the fleet never formed as {sorted(members)}"
        time.sleep(0.2)
    return time.monotonic()


def test_a_fleet_shares_scenes_takes_over_without_gaps_and_survives_its_router(tmp_path, data_root):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    frames = scene_frames(data_root, seconds=80.0)
    assert len(frames) == 12
    config = tmp_path / "member.toml"
    config.write_text("lossless = true\nscene_idle_s = 3600\n")  # every frame decoded

    def member(name: str):
        args = ["run", "--model", str(MODEL), "--mode", "client", "--connect", endpoint]
        args += ["--instance", name, "--fleet", FLEET, "--config", str(config)]
        return start(args, tmp_path / f"{name}.log")

    router = start(["router", "--listen", endpoint], tmp_path / "router.log")
    began = time.monotonic()

    def phase(what: str) -> None:  # shown with pytest -s, and in the log of a failure
        print(f"{time.monotonic() - began:6.1f} s  {what}")

    procs: dict = {}
    session = feeder = None
    try:
        session = open_client(endpoint, router)
        watcher = Watcher(session)
        for name in ("m1", "m2", "m3"):
            procs[name] = member(name)
        wait_formed(session, {"m1", "m2", "m3"})
        phase("formed: m1 m2 m3")
        feeder = Feeder(session, frames)
        feeder.start()
        scenes = list(frames)

        def all_at(n: int, after: float = 0.0):
            return lambda: all(len(watcher.ticks(s, after)) >= n for s in scenes)

        watcher.wait_for(all_at(5), 60, "every scene predicted by the first three")
        phase("every scene predicted")
        served = {m: st["fleet"]["served_scenes"] for m, st in statuses(session).items()}
        assert {m for m, s in served.items() if s} == {"m1", "m2", "m3"}, served

        # SIGKILL: m2's scenes move to m1 and m3 after at most one missing tick each
        killed_at = time.monotonic()
        victims = set(served["m2"])
        procs["m2"].send_signal(signal.SIGKILL)
        procs["m2"].wait(10)
        watcher.wait_for(all_at(8, killed_at), 60, "every scene predicted after the kill")
        wait_formed(session, {"m1", "m3"})
        phase("m2 killed, re-formed")

        # a fourth member: scenes rebalance with no tick missing
        joined_from = time.monotonic()
        procs["m4"] = member("m4")
        wait_formed(session, {"m1", "m3", "m4"})
        phase("m4 joined")
        joined_at = time.monotonic()
        watcher.wait_for(all_at(6, joined_at), 60, "every scene predicted after the join")
        served = {m: st["fleet"]["served_scenes"] for m, st in statuses(session).items()}
        assert served["m4"], served

        # SIGTERM: m1 leaves; its scenes move with no tick missing
        left_at = time.monotonic()
        procs["m1"].send_signal(signal.SIGTERM)
        assert procs["m1"].wait(15) == 0
        watcher.wait_for(all_at(6, time.monotonic()), 60, "every scene predicted after m1 left")
        phase("m1 left")

        # the router dies and comes back on the same port: the fleet re-forms, predictions resume
        stop(router)
        down_at = time.monotonic()
        router = start(["router", "--listen", endpoint], tmp_path / "router-2.log")
        back_at = wait_port(port, router)
        reformed_at = wait_formed(session, {"m3", "m4"}, timeout_s=30)
        watcher.wait_for(all_at(1, back_at), 30, "predictions after the router restart")
        phase("router back, predictions resumed")
        # the simulated plazas always have people; a recording may be between people then
        resumed_at = max(watcher.first_after(s, back_at) for s in scenes if s.startswith("sim/"))
        feeder.stop()
    finally:
        if feeder is not None:
            feeder.stop()
        if session is not None:
            session.close()
        for proc in procs.values():
            stop(proc)
        stop(router)

    # ---- one uninterrupted engine per scene, on the frames fed before the router went down --
    torch.set_num_threads(1)  # the members are gone; one thread spins least on a busy machine
    model, meta = load_model(MODEL)
    cfg = EngineConfig(dt_s=meta["dt_s"], obs_len=meta["obs_len"], pred_len=meta["pred_len"])
    fed_until = down_at - feeder.t0  # scene time (from each scene's first stamp) fed before
    reference: dict[str, dict] = {}  # scene -> tick -> TickPrediction
    fed_at: dict[str, dict] = {}  # scene -> tick -> when the feeder put its frame
    for s, fs in frames.items():
        engine, reference[s], fed_at[s] = SceneEngine(model, cfg), {}, {}
        for stamp, ids, xy in fs:
            if stamp - fs[0][0] > fed_until:
                break
            # as the members got them: float32 on the wire
            rows = np.asarray(xy, dtype=np.float32).astype(np.float64).tolist()
            tracks = [(t, x, y) for t, (x, y) in zip(ids, rows, strict=True)]
            # every tick decoded, as a lossless member decodes them: the reference holds each
            # tick that should have been published, so that `missing` finds the ones that were
            # not (decoding only the published ticks made it find none, whatever was lost)
            result = engine.push(stamp, tracks, decode="all")
            reference[s].update((pred.scene_tick, pred) for pred in result.predictions)
            put_at = feeder.t0 + stamp - fs[0][0]  # (the feeder's schedule)
            fed_at[s].update((pred.scene_tick, put_at) for pred in result.predictions)

    phase("reference computed")

    # ---- what was measured --------------------------------------------------------------
    report, unpublished = {}, {}
    for s in scenes:
        got = set(watcher.ticks(s))
        by_time = sorted((v[0][1], t) for (sc, t), v in watcher.got.items() if sc == s)

        def tick_after(when: float, by_time=by_time) -> int:
            return next(t for at, t in by_time if at > when)

        def missing(lo: int, hi: int, s=s, got=got) -> int:
            """The longest run of ticks the single engine predicted and nobody published."""
            run = longest = 0
            lo = max(lo, min(reference[s]))  # (a window may begin before the first tick)
            predicted = sorted(t for t in reference[s] if lo <= t <= hi)
            # a simulated plaza always has people: each of its ticks is one to miss
            assert not s.startswith("sim/") or len(predicted) == hi - lo + 1, (s, lo, hi)
            for t in predicted:
                run = run + 1 if t not in got else 0
                longest = max(longest, run)
            return longest

        # the ticks the killed member had been sent and not yet published when it died: its
        # backlog, which dies with it (a taker publishes from the frame it takes the scene at)
        by_killed = [
            t for (sc, t), v in watcher.got.items() if sc == s and "m2" in (i for i, *_ in v)
        ]
        last_of_killed = max(by_killed, default=-1)
        unpublished[s] = (
            sum(1 for t, at in fed_at[s].items() if t > last_of_killed and at <= killed_at)
            if s in victims
            else 0
        )
        report[s] = {
            "kill": missing(tick_after(killed_at) - 3 - unpublished[s], tick_after(killed_at) + 3),
            "join": missing(tick_after(joined_from), tick_after(joined_at) + 3),
            "leave": missing(tick_after(left_at) - 3, tick_after(left_at) + 3),
        }
    # scene -> ticks published by two members, before the router went down (while it is away
    # and until the members see each other again, each serves every scene: nobody receives)
    duplicates = {"kill": defaultdict(int), "join": defaultdict(int), "leave": defaultdict(int)}
    publishers_of_leave_duplicates = []
    for (s, _), v in watcher.got.items():
        if len(by := {i for i, at, _ in v if at < down_at}) > 1:
            # by its last copy: a taker that is behind may repeat a tick the member it takes
            # from had published just before it was killed or left
            last = max(at for _, at, _ in v if at < down_at)
            phase = "kill" if last < joined_from else "join" if last < left_at else "leave"
            duplicates[phase][s] += 1
            if phase == "leave":
                publishers_of_leave_duplicates.append(by)
    timing = {"re-formed after": reformed_at - back_at, "resumed after": resumed_at - back_at}
    summary = json.dumps(
        {
            "missing": report,
            "killed member's backlog": {s: unpublished[s] for s in victims},
            "duplicated ticks": duplicates,
            "router back": timing,
        },
        indent=1,
    )
    print(summary)
    for s, r in report.items():
        # a victim's scene loses its member's backlog (none to a few ticks, as the machine is
        # busy) and at most the frame in flight while the router saw the member go
        assert r["kill"] <= (1 + unpublished[s] if s in victims else 0), summary
        assert r["join"] == 0 and r["leave"] == 0, summary
    # A join moves scenes between live members: the one losing a scene stops, says so, and
    # only then the newcomer publishes. (A kill's duplicates, the dead member's last tick
    # published again by a taker that was behind, are printed only: nothing bounds them but
    # the taker's backlog.)
    assert not duplicates["join"], summary
    # A leaver's scenes are taken at once (a leaver looks like a dead member) while it serves
    # on until it hears so, handover_timeout_s at most: ticks published twice are measured and
    # printed (idle: 0 or 1 per scene; under `stress`: up to 3, and 7 with a second test run
    # on the machine: a backlogged leaver handles many frames in its 2 s). Each is the
    # leaver's and its taker's, nobody else's.
    assert all(len(by) == 2 and "m1" in by for by in publishers_of_leave_duplicates), summary
    # The router restart is waited on with deadlines above (30 s): re-formed and resumed is
    # what this test decides. How fast is a performance figure, printed here and measured
    # by `starnetd bench --fleet` (router back -> next prediction of every scene, p50 / p99
    # over 5 restarts; issue 13 asks for 2 s): 0.45-1.5 s here under `stress`, 2.1 s once with
    # `stress` and two training processes on the 2 cores. (An 8 s bound here was a timed
    # assertion: a busy CI machine could fail it with nothing wrong.)

    # ---- and each prediction before the router went down is the single engine's ---------
    compared, wrong = 0, []
    for (s, tick), v in sorted(watcher.got.items()):
        for instance, at, p in v:
            if at < down_at:
                pred = reference[s][tick]
                error = np.abs(p.samples - pred.samples.transpose(2, 0, 1, 3)).max()
                if p.ids != list(pred.track_ids) or error > 1e-5:
                    wrong.append((s, tick, instance, float(error)))
                compared += 1
    assert not wrong, (len(wrong), compared, wrong[:20])
    assert compared >= 12 * 20, compared
    print(summary)
