"""The dashboard: its drawing maths, and the page in a real headless Chromium against a running
daemon fed by the simulator (two scenes, so that "the busiest when none is named" is tested).

STARNETD_SCREENSHOT=PATH also writes the screenshot there (the README's picture comes from
`STARNETD_SCREENSHOT=docs/dashboard.png pytest tests/dashboard`).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import subprocess
import threading
import time
import urllib.parse
import urllib.request
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import WebDriverWait

from starnetd.client import Client
from starnetd.config import DaemonConfig, ZenohConfig
from starnetd.dashboard import Dashboard, DashboardConfig
from starnetd.dashboard.metrics import fields_missing
from starnetd.dashboard.server import Hub, _recent_rate, host_allowed, scene_view
from starnetd.model.checkpoint import load_model
from starnetd.serve.daemon import Daemon
from starnetd.serve.transport import DaemonTransport
from starnetd.tools.loopback import free_port, loopback_endpoint, wait_port
from starnetd.tools.sim import Crowd, SimConfig
from starnetd.wire.messages import decode_predictions, encode_predictions

PROJECT = Path(__file__).resolve().parents[2]
MODEL = PROJECT / "models" / "starnet-zara1.pt"
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"


def test_scene_view_draws_the_most_probable_of_weighted_samples():
    K, T, N = 6, 12, 2
    samples = np.arange(K, dtype=np.float32).reshape(K, 1, 1, 1) * np.ones((K, T, N, 2))
    weights = np.array([[0.1, 0.05, 0.4, 0.05, 0.3, 0.1], [1, 0, 0, 0, 0, 0]])
    fields = dict(scene="s", tick=3, stamp_s=1.2, dt_s=0.4, model_id="m", ids=[1, 2])
    p = decode_predictions(
        encode_predictions(
            **fields, history_len=[8, 8], positions=np.zeros((N, 2)), samples=samples,
            weights=weights,
        )
    )  # fmt: skip
    view = scene_view(p, DashboardConfig(samples_drawn=3))
    # sample k is the constant path k: which were drawn, most probable first
    assert [s[0][0] for s in view["tracks"][0]["samples"]] == [2, 4, 0]
    assert [s[0][0] for s in view["tracks"][1]["samples"]] == [0, 1, 2]


def test_scene_view_ellipses_are_the_2_sigma_axes_of_each_covariance():
    rng = np.random.default_rng(0)
    K, T, N = 50, 12, 3
    samples = rng.normal(size=(K, T, N, 2)) * [0.5, 0.2] + rng.normal(size=(1, T, N, 2))
    p = decode_predictions(
        encode_predictions(
            scene="s",
            tick=3,
            stamp_s=1.2,
            dt_s=0.4,
            model_id="m",
            ids=[1, 2, "c"],
            history_len=[2, 3, 8],
            positions=rng.normal(size=(N, 2)),
            samples=samples,
            tier="compact",
        )
    )
    view = scene_view(p, DashboardConfig(samples_drawn=4, ellipse_steps=(0, 11, 40)))
    assert [t["id"] for t in view["tracks"]] == [1, 2, "c"]
    for i, track in enumerate(view["tracks"]):
        assert len(track["samples"]) == 4 and len(track["mean"]) == T
        assert len(track["ellipses"]) == 2  # step 40 is beyond the horizon
        for (cx, cy, major, minor, angle), step in zip(track["ellipses"], (0, 11), strict=True):
            xx, xy, yy = p.cov[i, step]
            values, vectors = np.linalg.eigh([[xx, xy], [xy, yy]])
            assert (cx, cy) == pytest.approx(p.mean[i, step], abs=0.006)
            assert major == pytest.approx(2 * np.sqrt(values[1]), abs=0.006)
            assert minor == pytest.approx(2 * np.sqrt(values[0]), abs=0.006)
            # the major axis's direction, up to its sign
            direction = np.array([np.cos(angle), np.sin(angle)])
            assert abs(direction @ vectors[:, 1]) == pytest.approx(1, abs=1e-3)


@pytest.fixture(scope="module")
def fleet():
    """A daemon, a tracker streaming two simulated plazas (one busier), and the dashboard."""
    endpoint = loopback_endpoint()
    model, meta = load_model(MODEL)
    cfg = DaemonConfig(
        model_path=str(MODEL),
        instance="dash-test",
        zenoh=ZenohConfig(listen=(endpoint,)),
    )
    daemon = Daemon(cfg, model, meta, DaemonTransport(cfg.zenoh, cfg.keys, cfg.instance))
    daemon.start()
    stop = threading.Event()
    tracker = Client(connect=[endpoint])
    crowds = {
        "plaza/busy": Crowd(SimConfig(groups=8), seed=1),
        "plaza/quiet": Crowd(SimConfig(groups=1, group_size=(2, 2)), seed=2),
    }

    def stream() -> None:  # 5 Hz of scene time, in real time: what a tracker would send
        pubs = {scene: tracker.publisher(scene) for scene in crowds}
        frames = {scene: crowd.frames(3600, 5.0) for scene, crowd in crowds.items()}
        t0 = time.monotonic()
        for k in range(100_000):
            if stop.wait(max(0.0, t0 + k * 0.2 - time.monotonic())):
                return
            for scene, pub in pubs.items():
                pub.put(*next(frames[scene]))

    feeder = threading.Thread(target=stream, daemon=True)
    feeder.start()
    viewer = Client(connect=[endpoint])
    board = Dashboard(viewer, "127.0.0.1", 0, DashboardConfig(max_fps=5)).start()
    try:
        yield board
    finally:
        stop.set()
        feeder.join(5)
        board.stop()
        viewer.close()
        tracker.close()
        daemon.stop(2.0)


@pytest.fixture(scope="module")
def browser():
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu"):
        options.add_argument(flag)
    options.add_argument("--window-size=1280,800")
    # An explicit driver: Selenium Manager would try to download one (no internet here).
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
    try:
        yield driver
    finally:
        driver.quit()


def _drawn_pixels(driver) -> int:
    """Canvas pixels that are neither the background nor the grid."""
    return driver.execute_script(
        """
        const c = document.getElementById('view');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0;
        for (let i = 0; i < d.length; i += 4) {
          if (d[i] + d[i + 1] + d[i + 2] > 150) n++;
        }
        return n;
        """
    )


@pytest.mark.slow
def test_the_page_draws_the_busiest_scene_and_a_named_one_in_chromium(fleet, browser, tmp_path):
    wait = WebDriverWait(browser, 60, poll_frequency=0.2)
    browser.get(fleet.url)
    # no scene named: the busiest (the plaza with eight groups) is drawn, with its tracks
    wait.until(lambda d: d.find_element(By.ID, "scene-name").text == "plaza/busy")
    wait.until(lambda d: int(d.find_element(By.ID, "drawn-tracks").text) >= 4)
    wait.until(lambda d: "dash-test" in d.find_element(By.ID, "instances").text)
    wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#scenes tr")) == 2)
    drawn = int(browser.find_element(By.ID, "drawn-tracks").text)
    with urllib.request.urlopen(fleet.url + "api/scene?scene=plaza/busy", timeout=10) as r:
        tracks = len(json.load(r)["tracks"])
    assert abs(drawn - tracks) <= 4  # people come and go between the two reads
    assert _drawn_pixels(browser) > 500  # paths, ellipses and labels, not a blank canvas
    # it stays live: later ticks replace the drawing (8 later: the tracks have a full history)
    tick = int(browser.find_element(By.TAG_NAME, "body").get_attribute("data-tick"))
    wait.until(
        lambda d: int(d.find_element(By.TAG_NAME, "body").get_attribute("data-tick")) >= tick + 8
    )
    shot = tmp_path / "dashboard.png"
    assert browser.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
    if os.environ.get("STARNETD_SCREENSHOT"):
        shutil.copy(shot, os.environ["STARNETD_SCREENSHOT"])
    # a named scene is shown whatever its size
    browser.get(fleet.url + "?scene=plaza/quiet")
    wait.until(lambda d: d.find_element(By.ID, "scene-name").text == "plaza/quiet")
    wait.until(lambda d: int(d.find_element(By.ID, "drawn-tracks").text) >= 1)
    assert "busiest" not in browser.find_element(By.ID, "scene-detail").text
    # the page's own style ran under its Content-Security-Policy (the script did: it drew)
    grid = browser.execute_script("return getComputedStyle(document.body).display")
    assert grid == "grid"


def test_json_routes_and_unknown_paths(fleet):
    deadline = time.monotonic() + 60
    while True:
        with urllib.request.urlopen(fleet.url + "api/fleet", timeout=10) as r:
            body = json.load(r)
        if len(body["scenes"]) == 2 and body["instances"]:
            break
        assert time.monotonic() < deadline, body
        time.sleep(0.2)
    assert body["instances"][0]["instance"] == "dash-test"
    assert {s["scene"] for s in body["scenes"]} == {"plaza/busy", "plaza/quiet"}
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(fleet.url + "api/scene?scene=nowhere", timeout=10)
    assert info.value.code == 404
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(fleet.url + "nothing-here", timeout=10)
    assert info.value.code == 404
    page = urllib.request.urlopen(fleet.url, timeout=10)
    assert "script-src 'sha256-" in page.headers["Content-Security-Policy"]
    assert page.headers["X-Content-Type-Options"] == "nosniff"


def test_a_request_for_another_host_name_is_refused_and_counted(fleet):
    """DNS rebinding: a page on attacker.example makes its name resolve to the board's
    address, and its script reads the fleet as same-origin. The Host it sends gives it away."""
    refused = urllib.request.Request(fleet.url + "api/fleet", headers={"Host": "attacker.example"})
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(refused, timeout=10)
    assert info.value.code == 403
    body = json.loads(urllib.request.urlopen(fleet.url + "api/fleet", timeout=10).read())
    assert body["hub"]["refused"] == {"refused_host": 1}


@pytest.mark.parametrize(
    "host, allowed",
    [
        (None, True),
        ("127.0.0.1:8080", True),
        ("[::1]:8080", True),
        ("10.0.0.5", True),
        ("localhost:8080", True),
        ("board.localhost", True),
        ("localhost.:8080", True),
        ("board.lan:8080", False),
        ("attacker.example", False),
        ("[::1", False),
        ("", False),
    ],
)
def test_the_board_answers_to_addresses_localhost_and_the_names_it_is_given(host, allowed):
    assert host_allowed(host) is allowed
    assert host_allowed("board.lan:8080", ("board.lan",))
    assert host_allowed("board.lan:8080", ("Board.LAN.",))  # browsers send it lowercase


class _NoPredictions:
    """A subscription that gives what a test puts in ``waiting``, then nothing."""

    dropped = repeated = 0

    def __init__(self):
        self.waiting: list = []

    def get(self, timeout_s):
        if self.waiting:
            return self.waiting.pop(0)
        time.sleep(timeout_s)

    def close(self):
        pass


class _FleetOf:
    """A client whose fleet is what a test says: live names and their status replies."""

    def __init__(self, alive, replies):
        self.alive, self.replies = alive, replies

    def subscribe(self, *args, **kwargs):
        self.sub = _NoPredictions()
        return self.sub

    def instances(self, timeout_s):
        return self.alive

    def status(self, timeout_s):
        return self.replies

    def connected(self):
        return True


def test_one_odd_status_reply_is_its_own_row_not_an_empty_fleet():
    """Before, one reply with a field of the wrong type (or an unhashable instance) emptied
    the whole instance list, the healthy daemons' rows too."""
    good = {"instance": "good", "scenes": 2, "tracks": 9, "tick_latency_ms": {"p50": 3.0}}
    odd = {"instance": "odd", "uptime_s": None, "tick_latency_ms": [1], "ticks": "many"}
    rogue = {"instance": ["not", "a", "name"]}
    # valid JSON that Python reads: an integer no float holds (OverflowError emptied the
    # list), NaN (the fleet event then was no JSON the page could parse)
    huge = json.loads('{"instance": "huge", "ticks": 1' + "0" * 400 + "}")
    nan = json.loads('{"instance": "nan", "rejected_by_reason": {"x": NaN, "y": 2}}')
    replies = [good, odd, rogue, huge, nan]
    alive = ["good", "odd", "huge", "nan"]
    hub = Hub(_FleetOf(alive, replies), DashboardConfig(fleet_every_s=0.05))
    hub.start()
    try:
        deadline = time.monotonic() + 30
        while not hub.fleet["instances"]:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        rows = {r["instance"]: r for r in hub.fleet["instances"]}
    finally:
        hub.stop()
    assert rows["good"]["status"] == "ok" and rows["good"]["latency_p50_ms"] == 3.0
    assert rows["good"]["tracks"] == 9
    assert rows["odd"]["status"] == "odd" and rows["odd"]["ticks"] is None
    assert rows["odd"]["latency_p50_ms"] is None and rows["odd"]["uptime_s"] is None
    assert rows["huge"]["status"] == "odd" and rows["huge"]["ticks"] is None
    assert rows["nan"]["status"] == "odd" and rows["nan"]["rejected_by_reason"] == {"y": 2}
    json.loads(json.dumps(hub.fleet, allow_nan=False))  # what the page parses


def test_a_scene_that_goes_silent_is_cleared_from_the_stream_and_its_rate_falls(fleet):
    hub = fleet.hub
    ghost = _tick_of("ghost")
    with hub.changed:
        hub.scenes["ghost"] = {
            "tick": ghost,
            "at": time.monotonic(),
            "arrivals": deque([0.0]),
            "drawn": None,
        }
        hub.version += 1
        hub.changed.notify_all()
    scene_events = []
    with urllib.request.urlopen(fleet.url + "events?scene=ghost", timeout=30) as stream:
        for line in stream:
            if line != b"event: scene\n":
                continue
            scene_events.append(next(stream))
            if len(scene_events) == 1:
                with hub.changed:  # what SCENE_STALE_S does to a silent scene
                    del hub.scenes["ghost"]
                    hub.version += 1
                    hub.changed.notify_all()
            else:
                break
    assert b'"scene":"ghost"' in scene_events[0] and b'"tick":1' in scene_events[0]
    assert scene_events[1] == b"data: null\n"
    assert _recent_rate(deque([100.0, 100.4, 100.8]), 101.0) == pytest.approx(2.5)
    assert _recent_rate(deque([100.0]), 100.1) == 0.0  # a new scene: no rate yet, not 10 Hz
    assert _recent_rate(deque([100.0, 100.4, 100.8]), 200.0) == 0.0  # silent: no rate


@pytest.mark.slow
def test_the_page_grid_stays_bounded_for_a_track_far_away_in_chromium(fleet, browser):
    """The page once drew a line per metre of the view: 200,000 a frame for a track 100 km
    off, and a loop that never ended past 2^53 m. The page's own fit() and draw() here."""
    browser.get(fleet.url + "?scene=plaza/quiet")
    WebDriverWait(browser, 60, poll_frequency=0.2).until(
        lambda d: d.find_element(By.ID, "scene-name").text == "plaza/quiet"
    )
    for far, step in ((50, "1 m"), (1e5, "1000 m"), (1e17, "1000000000000000 m")):
        shown = browser.execute_script(
            """
            const far = arguments[0];
            const v = {scene: "far", tick: 1, samples: 1, tracks: [
              {id: 1, xy: [0, 0], mean: [[1, 0]], ellipses: [], samples: []},
              {id: 2, xy: [far, far], mean: [[far, far]], ellipses: [], samples: []}]};
            view = v; bounds = fit(v); draw();
            return document.getElementById("grid-step").textContent;
            """,
            far,
        )
        assert shown == step


def _tick_of(scene: str):
    samples = np.zeros((2, 3, 1, 2), np.float32)
    fields = dict(scene=scene, tick=1, stamp_s=0.4, dt_s=0.4, model_id="m", ids=[1])
    payload = encode_predictions(
        **fields, history_len=np.array([2]), positions=np.zeros((1, 2)), samples=samples
    )
    return decode_predictions(payload)


def test_the_hub_holds_at_most_max_scenes_and_the_page_at_most_max_streams():
    """A publisher of many scene names grew the hub (and every browser's fleet event) without
    end; every browser streaming holds a thread."""
    fleet = _FleetOf([], [])
    board = Dashboard(fleet, "127.0.0.1", 0, DashboardConfig(max_scenes=3, max_streams=1))
    fleet.sub.waiting = [_tick_of(f"s{i}") for i in range(5)]
    with board:
        deadline = time.monotonic() + 30
        while board.hub.received < 5:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert sorted(board.hub.scenes) == ["s2", "s3", "s4"] and board.hub.scenes_evicted == 2
        with urllib.request.urlopen(board.url + "events", timeout=30) as first:
            assert first.status == 200
            with pytest.raises(urllib.error.HTTPError) as info:
                urllib.request.urlopen(board.url + "events", timeout=30)
            assert info.value.code == 503
        # the first stream's thread ends once it finds its browser gone
        wait_until_served(board.url + "events")


def wait_until_served(url: str, timeout_s: float = 30.0) -> None:
    """Until ``url`` answers 200; a 503 (a slot not given back yet) is asked again."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(url, timeout=30) as r:
                assert r.status == 200
            return
        except urllib.error.HTTPError as exc:
            assert exc.code == 503 and time.monotonic() < deadline
            time.sleep(0.05)


def test_connections_beyond_the_limit_get_503_at_once():
    """ThreadingHTTPServer took every connection with a thread of its own: 400 half-sent
    requests held 243 threads."""
    cfg = DashboardConfig(max_connections=2, head_timeout_s=600.0)
    with Dashboard(_FleetOf([], []), "127.0.0.1", 0, cfg) as board:
        address = board.httpd.server_address[:2]
        slow = [socket.create_connection(address, timeout=30) for _ in range(2)]
        try:
            for conn in slow:
                conn.sendall(b"GET /healthz HTTP/1.0\r\n")  # and the rest never
            with socket.create_connection(address, timeout=30) as third:  # accepted after them
                third.sendall(b"GET /healthz HTTP/1.0\r\n\r\n")
                assert third.recv(100).startswith(b"HTTP/1.0 503")
            assert board.hub.refused["too_many_connections"] == 1
        finally:
            for conn in slow:
                conn.close()
        wait_until_served(board.url + "healthz")  # slots come back as their threads end


def test_a_request_head_that_comes_too_slowly_is_cut():
    """A client sending a byte every few seconds kept its thread for good: the socket's
    timeout is per read."""
    cfg = DashboardConfig(head_timeout_s=0.5)
    with Dashboard(_FleetOf([], []), "127.0.0.1", 0, cfg) as board:
        with socket.create_connection(board.httpd.server_address[:2], timeout=30) as slow:
            slow.sendall(b"GET /healthz HTTP/1.0\r\n")
            assert slow.recv(100) == b""  # closed, with no answer (else a timeout here)
        assert board.hub.refused["head_timeout"] == 1


def test_a_board_never_started_stops_and_frees_its_port():
    board = Dashboard(_FleetOf([], []), "127.0.0.1", 0)
    port = board.httpd.server_address[1]
    board.stop()
    with socket.socket() as again:
        again.bind(("127.0.0.1", port))  # the listening socket was closed


PROMETHEUS = shutil.which("prometheus") or "/usr/bin/prometheus"
PROMTOOL = shutil.which("promtool") or "/usr/bin/promtool"
OPENMETRICS = "application/openmetrics-text;version=1.0.0,text/plain;version=0.0.4;q=0.5"


def _scrape(url: str, accept: str | None = None) -> tuple[str, str]:
    """-> (content type, body) of GET url/metrics."""
    req = urllib.request.Request(url + "metrics", headers={"Accept": accept} if accept else {})
    with urllib.request.urlopen(req, timeout=10) as r:
        return r.headers["Content-Type"], r.read().decode()


def _samples_of(text: str, parse=None) -> dict[tuple, float]:
    """(sample name, sorted labels) -> value."""
    from prometheus_client.parser import text_string_to_metric_families

    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in (parse or text_string_to_metric_families)(text)
        for s in family.samples
    }


def _promtool_check(text: str) -> None:
    """promtool's parser and lint: the exposition as Prometheus reads it."""
    check = subprocess.run(
        [PROMTOOL, "check", "metrics"], input=text, capture_output=True, text=True, timeout=60
    )
    assert check.returncode == 0, check.stdout + check.stderr


def test_metrics_are_the_daemons_status_in_both_formats(fleet):
    """/metrics renders the hub's latest poll: each counter lies between a status asked
    before the scrape and one asked after it, with the daemon's name as a label."""
    from prometheus_client.openmetrics.parser import (
        text_string_to_metric_families as openmetrics_families,
    )

    up = ("starnetd_up", (("daemon", "dash-test"),))
    asker = fleet.hub.client

    def status() -> dict:
        return next(r for r in asker.status(timeout_s=5.0) if r["instance"] == "dash-test")

    deadline = time.monotonic() + 60

    def polled_since(t: float) -> float:
        """When the hub's first poll to end after t ended."""
        while (at := fleet.hub.fleet["at"] or 0) <= t:
            assert time.monotonic() < deadline, "the hub does not poll"
            time.sleep(0.05)
        return at

    while True:  # the hub has polled a daemon that has ticked, after ``before`` was asked
        before = status()
        # the poll that ends next may have been answered before ``before``: the one after it
        # began once it ended, after ``before``
        polled_since(polled_since(time.time()))
        kind, text = _scrape(fleet.url)
        samples = _samples_of(text)
        if samples.get(up) == 1 and before["ticks"] > 0:
            break
        assert time.monotonic() < deadline, text
        time.sleep(0.2)
    after = status()
    assert fields_missing(before) == []  # the table reads what the daemon says
    assert kind.startswith("text/plain; version=0.0.4")
    _promtool_check(text)
    daemon = (("daemon", "dash-test"),)
    for name, field in (
        ("starnetd_frames_received_total", "frames_received"),
        ("starnetd_frames_accepted_total", "frames_accepted"),
        ("starnetd_ticks_total", "ticks"),
        ("starnetd_decodes_total", "decodes"),
    ):
        assert before[field] <= samples[(name, daemon)] <= after[field], name
    for tier, n in before["published"].items():
        key = ("starnetd_published_total", (("daemon", "dash-test"), ("tier", tier)))
        assert n <= samples[key] <= after["published"][tier], tier
    p50 = samples[("starnetd_tick_latency_seconds", (*daemon, ("percentile", "50")))]
    assert 0 < p50 < 10  # seconds, from the status's milliseconds
    info = ("starnetd_daemon_info", daemon)
    labels = next(dict(k[1]) for k in samples if k[0] == info[0])
    assert labels["model"] == before["model"]
    assert labels["cpu_capability"] == before["decoder_gemm"]["cpu"]["capability"]
    assert samples[("starnetd_status_fields_unreadable", daemon)] == 0
    assert samples[("starnetd_dashboard_daemons", ())] == 1
    assert samples[("starnetd_scene_tracks", (("scene", "plaza/busy"),))] > 0
    assert not any(k[0].startswith("starnetd_fleet_") for k in samples)  # no fleet: no rows

    kind, text = _scrape(fleet.url, OPENMETRICS)  # what Prometheus asks for
    assert kind.startswith("application/openmetrics-text; version=1.0.0")
    assert text.endswith("# EOF\n")
    assert _samples_of(text, openmetrics_families)[up] == 1


def test_a_status_field_that_is_no_number_is_counted_not_rendered():
    """A status is another process's JSON: a string, a bool, NaN or an integer no float holds
    where a number should be is left out and counted; the scrape still parses, and the
    daemon's other fields and the other daemons are rendered."""
    from starnetd.dashboard.metrics import Snapshot, exposition

    odd = json.loads(
        '{"instance": "odd", "ticks": "many", "decodes": true, "frames_received": NaN,'
        ' "frames_accepted": 1' + "0" * 400 + ', "tracks": 7, "scene_resets": [1],'
        ' "rejected_by_reason": {"bad_value": 2, "x": "y"}, "fleet": 3,'
        ' "tick_latency_ms": {"p50": 2.5, "p99": null}, "model": 5,'
        ' "worker_status": [{"index": 0, "inbox_depth": 1}, {"index": 0, "inbox_depth": 2}]}'
    )
    good = {"instance": "good", "ticks": 12, "stages_ms": {"tick": {"p50": 4.0, "p99": 9.0}}}
    snap = Snapshot(
        statuses={"odd": odd, "good": good, "mute": None},
        polled_at=time.time(),
        hub={"received": 0, "skipped": 0, "repeated": 0, "scenes_evicted": 0, "streams": 0,
             "refused": {}},
        scenes=[{"scene": 'quo"te\\d\nline', "tracks": 1, "age_s": 0.5, "rate_hz": 2.5}],
    )  # fmt: skip
    body, _ = exposition(lambda: snap, None)
    text = body.decode()
    _promtool_check(text)
    samples = _samples_of(text)
    odd_, good_ = (("daemon", "odd"),), (("daemon", "good"),)
    # ticks, decodes, frames_received, frames_accepted, scene_resets, rejected_by_reason,
    # fleet, and worker_status (two workers of one index: two series alike, which no valid
    # exposition holds)
    assert samples[("starnetd_status_fields_unreadable", odd_)] == 8
    assert not any(k[0] == "starnetd_worker_inbox_frames" and odd_[0] in k[1] for k in samples)
    assert samples[("starnetd_tracks", odd_)] == 7
    assert ("starnetd_ticks_total", odd_) not in samples
    assert samples[("starnetd_tick_latency_seconds", (*odd_, ("percentile", "50")))] == 0.0025
    assert ("starnetd_tick_latency_seconds", (*odd_, ("percentile", "99"))) not in samples
    assert samples[("starnetd_ticks_total", good_)] == 12
    stage = (*good_, ("percentile", "99"), ("stage", "tick"))
    assert samples[("starnetd_stage_latency_seconds", stage)] == pytest.approx(0.009)
    assert samples[("starnetd_status_fields_unreadable", good_)] == 0
    assert samples[("starnetd_up", (("daemon", "mute"),))] == 0
    assert samples[("starnetd_up", good_)] == 1
    info = next(dict(k[1]) for k in samples if k[0] == "starnetd_daemon_info" and odd_[0] in k[1])
    assert info["model"] == ""  # a number where a name should be
    assert samples[("starnetd_scene_tracks", (("scene", 'quo"te\\d\nline'),))] == 1


@pytest.mark.slow
def test_prometheus_scrapes_the_fleet_from_the_board(fleet, tmp_path):
    """A real Prometheus (the Debian package) scrapes /metrics and answers a query with the
    daemon's counter: its format, content negotiation and labels as a server reads them."""
    port = free_port()
    host, board_port = fleet.httpd.server_address[:2]
    (tmp_path / "prometheus.yml").write_text(
        "global: {scrape_interval: 1s, scrape_timeout: 1s}\n"
        "scrape_configs:\n"
        f"  - job_name: starnetd\n    static_configs: [{{targets: ['{host}:{board_port}']}}]\n"
    )
    proc = subprocess.Popen(
        [PROMETHEUS, f"--config.file={tmp_path / 'prometheus.yml'}",
         f"--storage.tsdb.path={tmp_path / 'data'}", f"--web.listen-address=127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    query = 'starnetd_frames_received_total{daemon="dash-test"}'
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": query})
    try:
        wait_port(port, proc, timeout_s=60)
        deadline = time.monotonic() + 60
        while True:  # ready: it answers 503 until its storage is open
            with contextlib.suppress(urllib.error.HTTPError):
                urllib.request.urlopen(f"http://127.0.0.1:{port}/-/ready", timeout=10).close()
                break
            assert time.monotonic() < deadline and proc.poll() is None, "prometheus not ready"
            time.sleep(0.2)
        while True:
            with urllib.request.urlopen(url, timeout=10) as r:
                result = json.load(r)["data"]["result"]
            if result and float(result[0]["value"][1]) > 0:
                break
            assert time.monotonic() < deadline and proc.poll() is None, result
            time.sleep(0.5)
        targets = f"http://127.0.0.1:{port}/api/v1/targets"
        with urllib.request.urlopen(targets, timeout=10) as r:
            (target,) = json.load(r)["data"]["activeTargets"]
    finally:
        proc.terminate()
        proc.communicate(timeout=30)
    assert result[0]["metric"]["job"] == "starnetd", result
    assert target["health"] == "up" and target["lastError"] == "", target


ALERTS = PROJECT / "deploy" / "prometheus" / "starnetd-alerts.yml"


def _every_series_name() -> set[str]:
    """The sample names /metrics can give: from a status with every field the table reads."""
    from starnetd.dashboard.metrics import PREFIX, SERIES, Snapshot, families

    status: dict = {}
    for series in SERIES:  # merged where series share a field (queries, worker_status)
        leaf: object = {"p50": 1.0, "p99": 2.0} if series.window else 1
        at = status
        for key in series.path[:-1]:
            at = at.setdefault(key, {})
        last = series.path[-1]
        if series.count:
            at[last] = [1]
        elif series.each:
            at.setdefault(last, [{}])[0].update({series.each[0]: 0, series.each[1]: leaf})
        elif series.label:
            at.setdefault(last, {})[(series.keys or ("x",))[0]] = leaf
        else:
            at[last] = leaf
    hub = {"received": 0, "skipped": 0, "repeated": 0, "scenes_evicted": 0, "streams": 0}
    snap = Snapshot(
        statuses={"d": status},
        polled_at=time.time(),
        hub={**hub, "refused": {"x": 1}},
        scenes=[{"scene": "s", "tracks": 1, "age_s": 0.5, "rate_hz": 2.5}],
    )
    names = {s.name for family in families(snap) for s in family.samples}
    each = {PREFIX + s.name + ("_total" if s.kind == "counter" else "") for s in SERIES}
    assert each <= names, each - names  # every row of the table gave its series
    return names


def test_the_shipped_alerts_and_scrape_config_are_valid_and_name_real_metrics():
    """deploy/prometheus/: promtool reads the config and the rules, the rules' unit tests
    (alerts_test.yml) pass, and every starnetd_ metric a rule names is one /metrics gives (a
    typo there is an alert that can never fire)."""
    import re

    for args in (
        ["check", "config", str(ALERTS.parent / "prometheus.yml")],
        ["test", "rules", str(Path(__file__).parent / "alerts_test.yml")],
    ):
        check = subprocess.run([PROMTOOL, *args], capture_output=True, text=True, timeout=60)
        assert check.returncode == 0, check.stdout + check.stderr
    named = set(re.findall(r"\bstarnetd_\w+", ALERTS.read_text()))
    assert named and named <= _every_series_name(), named - _every_series_name()


def test_a_board_that_sees_no_fleet_says_so_in_its_poll_age():
    """Every poll set the age to 0, the failed ones and those of a session with no router:
    the alert on a blind dashboard could never fire. Only a poll that saw the fleet does."""
    blind = _FleetOf([], [])
    blind.connected = lambda: False
    hub = Hub(blind, DashboardConfig(fleet_every_s=0.05))
    started = hub.snapshot().polled_at
    hub.start()
    try:
        deadline = time.monotonic() + 30
        while (hub.fleet["at"] or 0) <= started:  # it polled after the start, and again
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert hub.snapshot().polled_at == started  # blind all along
        blind.connected = lambda: True
        while hub.snapshot().polled_at == started:
            assert time.monotonic() < deadline
            time.sleep(0.02)
    finally:
        hub.stop()
