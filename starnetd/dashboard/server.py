"""A live fleet dashboard: one web page, fed by one Zenoh subscriber, over Server-Sent Events.

Zenoh's own web routes (the REST plugin) live only inside zenohd, which no Python package ships,
so the page is served here, by the standard library's ThreadingHTTPServer (one thread per
browser; a page, two JSON routes and an event stream need no framework).

Data flow: one subscription to the compact tier of every scene (float16 samples: half the bytes
of the full tier; the client library's latest-wins queue, so a burst never builds a backlog)
-> ``Hub.scenes`` (the newest tick of each scene, as it came) and a poller of the fleet
(liveliness + each instance's status) -> each browser's stream thread, which wakes on a change
and sends the newest view of its scene and of the fleet, at most ``max_fps`` a second: a slow
browser skips frames (its slot is the latest view, never a queue) and never slows the others.
A tick is turned into its view (tracks, mean paths, a few samples, 2σ ellipses) and its event
only when a browser shows it, once for all the browsers that do: a thousand scenes nobody
watches cost their decoding alone.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import ipaddress
import json
import logging
import math
import re
import socket
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from urllib.parse import parse_qs, urlparse, urlsplit

import numpy as np

from starnetd.client import Client, Predictions
from starnetd.dashboard.metrics import Snapshot, exposition

log = logging.getLogger(__name__)

HEARTBEAT_S = 5.0  # an SSE comment this often: proxies keep the stream, browsers see it alive
SCENE_STALE_S = 30.0  # a scene silent this long leaves the list
RATE_WINDOW_S = 10.0  # a scene's rate: its ticks of the last this many seconds


@dataclass(frozen=True)
class DashboardConfig:
    max_fps: float = 5.0  # events per second per browser, at most
    samples_drawn: int = 5  # of the K samples per track
    ellipse_steps: tuple[int, ...] = (3, 7, 11)  # 0-based prediction steps with a 2σ ellipse
    fleet_every_s: float = 1.0  # how often instances and their status are polled
    # scenes listed at once: past it, a new scene takes the place of the one silent longest
    # (a publisher of many names must not grow the hub, nor every browser's fleet event)
    max_scenes: int = 1000
    max_streams: int = 64  # browsers streaming at once; one more gets 503 (a thread each)
    # connections at once, streams included (a thread each); one more gets 503 at once
    max_connections: int = 128
    # a request's line and headers must come within this (a client sending a byte every few
    # seconds held its thread for good: the socket's timeout is per read)
    head_timeout_s: float = 10.0
    # Host names the page answers to besides localhost and IP addresses (a name the board is
    # reached by on a LAN): any other Host is refused, so that a web page on another origin
    # cannot read the fleet through a name it made resolve here (DNS rebinding)
    allowed_hosts: tuple[str, ...] = ()


def scene_view(p: Predictions, cfg: DashboardConfig) -> dict:
    """The JSON the page draws for one tick, rounded to centimetres.

    Per track: id, position, mean path [T, 2], ``samples_drawn`` sampled paths (the most
    probable ones where the samples are weighted), and 2σ ellipses (centre, semi-axes, angle)
    at ``ellipse_steps``. Whole arrays are rounded and listed at once: per track, that cost
    325 ms for a 1,000-track tick.
    """
    steps = [s for s in cfg.ellipse_steps if s < p.pred_len]
    cov = p.cov[:, steps]  # [N, S, 3] (xx, xy, yy)
    # eigen-decomposition of each 2x2 covariance, in closed form: [N, S]
    half_trace = (cov[..., 0] + cov[..., 2]) / 2
    root = np.sqrt(((cov[..., 0] - cov[..., 2]) / 2) ** 2 + cov[..., 1] ** 2)
    major = 2 * np.sqrt(np.maximum(half_trace + root, 0))
    minor = 2 * np.sqrt(np.maximum(half_trace - root, 0))
    angle = 0.5 * np.arctan2(2 * cov[..., 1], cov[..., 0] - cov[..., 2])
    # [N, S, 4]: centre x, y, semi-axes
    axes = np.concatenate([p.mean[:, steps], major[..., None], minor[..., None]], axis=-1)
    ellipses = [
        [[*a, t] for a, t in zip(track_axes, track_angles, strict=True)]
        for track_axes, track_angles in zip(
            _r(axes), np.round(angle.astype(np.float64), 3).tolist(), strict=True
        )
    ]
    positions, means = _r(p.positions), _r(p.mean)
    tracks = [
        {"id": tid, "xy": positions[i], "mean": means[i], "ellipses": ellipses[i]}
        for i, tid in enumerate(p.ids)
    ]
    if p.samples is not None:  # [N, K, T, 2]
        if p.weights is None:
            drawn = p.samples[:, : cfg.samples_drawn]
        else:  # weighted samples (learned hypotheses): the most probable ones
            order = np.argsort(-p.weights, axis=1, kind="stable")[:, : cfg.samples_drawn]
            drawn = np.take_along_axis(p.samples, order[:, :, None, None], axis=1)
        for track, samples in zip(tracks, _r(drawn), strict=True):  # [D, T, 2] each
            track["samples"] = samples
    return {
        "scene": p.scene,
        "tick": p.tick,
        "stamp_s": p.stamp_s,
        "instance": p.instance,
        "model": p.model,
        "samples": p.num_samples,
        "tracks": tracks,
    }


def _r(a):
    return np.round(np.asarray(a, dtype=np.float64), 2).tolist()


class Hub:
    """The newest view of every scene and of the fleet; browsers wait on ``changed``."""

    def __init__(self, client: Client, cfg: DashboardConfig):
        self.client, self.cfg = client, cfg
        self.changed = threading.Condition()
        self.version = 0  # bumped on every change, under ``changed``
        # scene -> {"tick": its newest Predictions, "at": when it came, "arrivals",
        # "drawn": drawn()'s, or None until a browser shows it}
        self.scenes: dict[str, dict] = {}
        self.fleet: dict = {"instances": [], "at": None}
        # instance -> its status as it answered the latest poll (None: alive, no answer)
        self.statuses: dict[str, dict | None] = {}
        # time.time() of the last poll that saw the fleet (raised nothing, with a router or
        # a peer to ask), at first the start: how blind the board is (its metrics)
        self.fleet_seen_at = time.time()
        self.received = self.scenes_evicted = 0
        self.refused: Counter = Counter()  # requests refused, by reason (under ``changed``)
        self.streams = 0  # browsers streaming now (under ``changed``)
        self._busiest: str | None = None  # chosen()'s, until the next change
        self._fleet_event: tuple[float | None, bytes] | None = None  # (the poll's "at", event)
        self.stopping = threading.Event()
        self._sub = client.subscribe("**", tier="compact")
        self._threads = [
            threading.Thread(target=self._follow_predictions, name="dashboard-preds", daemon=True),
            threading.Thread(target=self._follow_fleet, name="dashboard-fleet", daemon=True),
        ]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self.stopping.set()
        self._sub.close()
        for t in self._threads:
            if t.is_alive():
                t.join(5)

    def count(self, reason: str) -> None:
        with self.changed:
            self.refused[reason] += 1

    @property
    def dropped(self) -> int:
        """Ticks replaced by a newer one of the same scene before the hub read them."""
        return self._sub.dropped

    @property
    def repeated(self) -> int:
        """Ticks not after one the hub had read of the same scene (a fleet's handover)."""
        return self._sub.repeated

    def _follow_predictions(self) -> None:
        """Keeps each scene's newest tick as it came: it is drawn (``drawn``) only once a
        browser shows it, once for all of them."""
        while not self.stopping.is_set():
            p = self._sub.get(0.5)  # an undecodable message is counted there, never raised
            if p is None:
                continue
            now = time.monotonic()
            with self.changed:
                entry = self.scenes.get(p.scene)
                if entry is None:
                    if len(self.scenes) >= self.cfg.max_scenes:
                        del self.scenes[min(self.scenes, key=lambda s: self.scenes[s]["at"])]
                        self.scenes_evicted += 1
                    entry = self.scenes[p.scene] = {"arrivals": deque(maxlen=256)}
                entry.update(tick=p, at=now, drawn=None)
                entry["arrivals"].append(now)
                self.received += 1
                self.version += 1
                self._busiest = None
                self.changed.notify_all()

    def _follow_fleet(self) -> None:
        while not self.stopping.is_set():
            try:  # a daemon answering nonsense must not end this thread
                alive = self.client.instances(timeout_s=1.0)
                replies = self.client.status(timeout_s=1.0)
                status = {r["instance"]: r for r in replies if isinstance(r.get("instance"), str)}
                instances = [_instance_row(name, status.get(name)) for name in alive]
                statuses = {name: status.get(name) for name in alive}
                saw = self.client.connected()
            except Exception:  # the poll itself (each row is built apart)
                log.exception("polling the fleet")
                instances, statuses, saw = [], {}, False
            with self.changed:
                self.fleet = {"instances": instances, "at": time.time()}
                self.statuses = statuses
                if saw:
                    self.fleet_seen_at = self.fleet["at"]
                now = time.monotonic()
                for scene in [s for s, e in self.scenes.items() if now - e["at"] > SCENE_STALE_S]:
                    del self.scenes[scene]
                self._busiest = None
                self.version += 1
                self.changed.notify_all()
            self.stopping.wait(self.cfg.fleet_every_s)

    # ---- read by the browsers' threads, under ``changed`` --------------------------------

    def scene_list(self) -> list[dict]:
        """age_s: since the scene's newest tick came (the page greys a stale one); rate_hz:
        over the last RATE_WINDOW_S (a silent scene's falls to 0)."""
        now = time.monotonic()
        return [
            {
                "scene": name,
                "tracks": len(e["tick"].ids),
                "tick": e["tick"].tick,
                "instance": e["tick"].instance,
                "rate_hz": round(_recent_rate(e["arrivals"], now), 2),
                "age_s": round(now - e["at"], 1),
            }
            for name, e in sorted(self.scenes.items())
        ]

    def chosen(self, wanted: str | None) -> str | None:
        """The scene a browser shows: the one named, else the busiest (most tracks; found
        once per change, not by every browser)."""
        if wanted:
            return wanted
        if self._busiest is None and self.scenes:
            self._busiest = max(self.scenes, key=lambda s: (len(self.scenes[s]["tick"].ids), s))
        return self._busiest

    def counts(self) -> dict:
        """The hub's own counts (/api/fleet's ``hub``, the dashboard's metrics)."""
        return {
            "received": self.received,
            "skipped": self.dropped,
            "repeated": self.repeated,
            "scenes_evicted": self.scenes_evicted,
            "streams": self.streams,
            "refused": dict(self.refused),
        }

    def snapshot(self) -> Snapshot:
        """What a scrape of /metrics renders: the latest poll, as one consistent whole."""
        with self.changed:
            return Snapshot(
                statuses=dict(self.statuses),
                polled_at=self.fleet_seen_at,
                hub=self.counts(),
                scenes=self.scene_list(),
            )

    def fleet_event(self) -> bytes:
        """The ``fleet`` event of the latest poll, made once for every browser."""
        if self._fleet_event is None or self._fleet_event[0] != self.fleet["at"]:
            body = {**self.fleet, "scenes": self.scene_list()}
            self._fleet_event = (self.fleet["at"], _event("fleet", body))
        return self._fleet_event[1]

    # ---- drawn for the browsers, outside ``changed`` -----------------------------------

    def drawn(self, name: str) -> tuple[Predictions, dict, bytes] | None:
        """The scene's newest tick, its view and its ``scene`` event, made once per tick
        whatever the number of browsers; None if the scene is not listed or cannot be drawn
        (logged: a view bug must not end a browser's stream)."""
        with self.changed:
            entry = self.scenes.get(name)
            if entry is None:
                return None
            tick, drawn = entry["tick"], entry["drawn"]
        if drawn is not None:
            return drawn or None  # () : this tick could not be drawn
        try:
            view = scene_view(tick, self.cfg)
            drawn = (tick, view, _event("scene", view))
        except Exception:  # logged once for the tick, not by every browser at every wake
            log.exception("cannot draw scene %r tick %d", tick.scene, tick.tick)
            drawn = ()
        with self.changed:
            entry = self.scenes.get(name)
            if entry is not None and entry["tick"] is tick:
                entry["drawn"] = drawn
        return drawn or None


def _recent_rate(arrivals: deque, now: float) -> float:
    """Ticks a second between the first and the last of those of the last RATE_WINDOW_S (0
    with fewer than two: a silent scene's falls to 0)."""
    recent = [t for t in arrivals if now - t <= RATE_WINDOW_S]
    span = recent[-1] - recent[0] if len(recent) > 1 else 0.0
    return (len(recent) - 1) / span if span > 0 else 0.0


def _instance_row(name: str, status: dict | None) -> dict:
    """What the page shows of one instance. A status is another process's JSON: a field of
    the wrong type or out of range (NaN, an integer past 2**53) shows as missing ("–"), and
    the row as "odd", never as no rows at all, nor as a fleet event the page cannot parse."""
    if status is None:
        return {"instance": name, "status": None}
    try:
        return _status_row(name, status)
    except Exception:  # nonsense no check foresaw: the row alone is odd
        log.exception("instance %r: a status the page cannot show", name)
        return {"instance": name, "status": "odd", "rejected_by_reason": {}}


def _status_row(name: str, status: dict) -> dict:
    lat = status.get("tick_latency_ms")
    lat = lat if isinstance(lat, dict) else {}
    fields = {
        "scenes": status.get("scenes"),
        "tracks": status.get("tracks"),
        "ticks": status.get("ticks"),
        "uptime_s": status.get("uptime_s"),
        "latency_p50_ms": lat.get("p50"),
        "latency_p99_ms": lat.get("p99"),
        "frames_received": status.get("frames_received"),
        "frames_rejected": status.get("frames_rejected"),
        "internal_errors": status.get("internal_errors"),
    }
    numbers = {k: _number_or_none(v) for k, v in fields.items()}
    odd = any(numbers[k] is None and v is not None for k, v in fields.items())
    reasons = status.get("rejected_by_reason")
    reasons = reasons if isinstance(reasons, dict) else {}
    shown = {  # reason -> count, as many as a row can show
        k: _number_or_none(v) for k, v in list(reasons.items())[:MAX_REASONS] if isinstance(k, str)
    }
    odd = odd or len(shown) < len(reasons) or None in shown.values()
    model = status.get("model")
    return {
        "instance": name,
        "status": "odd" if odd else "ok",
        "model": model if isinstance(model, str) else None,
        **numbers,
        "uptime_s": None if numbers["uptime_s"] is None else round(numbers["uptime_s"], 1),
        "rejected_by_reason": {k: v for k, v in shown.items() if v is not None},
    }


MAX_REASONS = 64  # a row's rejection reasons, at most (the daemon has some twenty)


def _number_or_none(value):
    """A JSON number (not a bool) that a browser reads exactly, anything else None: finite,
    and an integer within 2**53 (Python reads any size; JavaScript's numbers are doubles)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    if isinstance(value, int):
        return value if abs(value) <= 1 << 53 else None
    return value if math.isfinite(value) else None


def host_allowed(host: str | None, allowed: tuple[str, ...] = ()) -> bool:
    """Whether a request's Host header names this board: an IP address, localhost (or a name
    under .localhost), or one of ``allowed``; a request without one (no browser sends that)
    too. A name that an attacker's DNS points here is none of these."""
    if host is None:
        return True
    try:
        name = urlsplit("//" + host).hostname
    except ValueError:  # a bad port or bracket
        return False
    if not name:
        return False
    name = name.rstrip(".")  # "localhost." is localhost (urlsplit lowercased it already)
    if name == "localhost" or name.endswith(".localhost"):
        return True
    if name in {a.lower().rstrip(".") for a in allowed}:  # as a browser sends it: lowercase
        return True
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def content_security_policy(page: bytes) -> str:
    """The page may run its own inline script and style (by their hashes) and talk to this
    origin, nothing else: a script injected anywhere in it would not run."""

    def hashes(tag: bytes) -> str:
        bodies = re.findall(rb"<%s>(.*?)</%s>" % (tag, tag), page, re.DOTALL)
        return " ".join(
            f"'sha256-{base64.b64encode(hashlib.sha256(b).digest()).decode()}'" for b in bodies
        )

    return (
        f"default-src 'none'; script-src {hashes(b'script')}; style-src {hashes(b'style')}; "
        "connect-src 'self'; img-src 'self'; base-uri 'none'; form-action 'none'; "
        "frame-ancestors 'none'"
    )


class _Handler(BaseHTTPRequestHandler):
    hub: Hub  # set on the subclass made by serve()
    page: bytes
    csp: str
    timeout = 30  # a browser that stops reading frees its thread (socket timeout)

    def log_message(self, fmt, *args) -> None:  # through logging, not stderr
        log.debug("%s %s", self.address_string(), fmt % args)

    def setup(self) -> None:
        super().setup()
        self._head_timer = threading.Timer(self.hub.cfg.head_timeout_s, self._head_too_slow)
        self._head_timer.daemon = True
        self._head_timer.start()

    def parse_request(self) -> bool:  # the request line is read; this reads the headers
        try:
            return super().parse_request()
        finally:
            self._head_timer.cancel()

    def finish(self) -> None:
        self._head_timer.cancel()
        super().finish()

    def _head_too_slow(self) -> None:
        self.hub.count("head_timeout")
        with contextlib.suppress(OSError):  # the handler's read ends; its thread is freed
            self.connection.shutdown(socket.SHUT_RDWR)

    def do_HEAD(self) -> None:  # health probes
        if urlparse(self.path).path == "/healthz":
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/plain")
            self.send_header("Content-Length", "3")
            self._common_headers()
            self.end_headers()
        else:
            self.send_error(HTTPStatus.METHOD_NOT_ALLOWED)

    def do_GET(self) -> None:
        if not host_allowed(self.headers.get("Host"), self.hub.cfg.allowed_hosts):
            self.hub.count("refused_host")
            text = (
                f"Host {self.headers.get('Host')!r} is not served here (the dashboard answers "
                "to IP addresses and localhost; more names: --allowed-host NAME)\n"
            )
            return self._send(HTTPStatus.FORBIDDEN, "text/plain; charset=utf-8", text.encode())
        url = urlparse(self.path)
        named = parse_qs(url.query).get("scene")
        scene = named[0] if named else None
        if url.path in ("/", "/index.html"):
            self._send(HTTPStatus.OK, "text/html; charset=utf-8", self.page, csp=True)
        elif url.path == "/events":
            self._stream(scene)
        elif url.path == "/api/fleet":
            with self.hub.changed:
                body = {**self.hub.fleet, "scenes": self.hub.scene_list()}
                body["hub"] = self.hub.counts()
            self._json(body)
        elif url.path == "/metrics":
            metrics, kind = exposition(self.hub.snapshot, self.headers.get("Accept"))
            self._send(HTTPStatus.OK, kind, metrics)
        elif url.path == "/api/scene":
            with self.hub.changed:
                name = self.hub.chosen(scene)
            drawn = self.hub.drawn(name) if name else None
            view = drawn[1] if drawn else None
            self._json(view, HTTPStatus.OK if view else HTTPStatus.NOT_FOUND)
        elif url.path == "/healthz":
            self._send(HTTPStatus.OK, "text/plain", b"ok\n")
        else:
            self._send(HTTPStatus.NOT_FOUND, "text/plain", b"not found\n")

    def _send(self, code: HTTPStatus, kind: str, body: bytes, csp: bool = False) -> None:
        self.send_response(code)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self._common_headers()
        if csp:
            self.send_header("Content-Security-Policy", self.csp)
        self.end_headers()
        self.wfile.write(body)

    def _common_headers(self) -> None:
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")  # JSON is never run as script

    def _json(self, body, code: HTTPStatus = HTTPStatus.OK) -> None:
        # allow_nan=False: a NaN that got this far is a bug, not a body the page chokes on
        self._send(code, "application/json", json.dumps(body, allow_nan=False).encode())

    def _stream(self, wanted: str | None) -> None:
        """Server-Sent Events: ``fleet`` and ``scene`` events, the newest only, at most
        max_fps a second; a comment every HEARTBEAT_S. Ends when the browser goes."""
        hub = self.hub
        with hub.changed:
            full = hub.streams >= hub.cfg.max_streams
            hub.streams += not full
        if full:
            busy = f"{hub.cfg.max_streams} browsers are streaming: try again later\n"
            return self._send(HTTPStatus.SERVICE_UNAVAILABLE, "text/plain", busy.encode())
        try:
            self._events(wanted)
        finally:
            with hub.changed:
                hub.streams -= 1

    def _events(self, wanted: str | None) -> None:
        hub = self.hub
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream")
        self._common_headers()
        self.end_headers()
        seen_version, sent_fleet_at = -1, None
        sent: tuple[str, Predictions] | None = None  # the scene and tick last sent
        period = 1.0 / hub.cfg.max_fps
        last_write = time.monotonic()
        try:
            while not hub.stopping.is_set():
                with hub.changed:
                    if hub.version == seen_version:
                        hub.changed.wait(HEARTBEAT_S)
                    seen_version = hub.version
                    fleet = None
                    if hub.fleet["at"] != sent_fleet_at:
                        fleet = hub.fleet_event()
                        sent_fleet_at = hub.fleet["at"]
                    name = hub.chosen(wanted)
                    entry = hub.scenes.get(name) if name else None
                    newer = entry is not None and (
                        sent is None or sent[0] != name or sent[1] is not entry["tick"]
                    )
                    # the scene shown went silent (SCENE_STALE_S): the page clears it
                    gone = entry is None and sent is not None
                chunks = []
                if fleet is not None:
                    chunks.append(fleet)
                drawn = hub.drawn(name) if newer and name else None
                if drawn is not None and name:
                    chunks.append(drawn[2])
                    sent = (name, drawn[0])
                elif gone:
                    chunks.append(_event("scene", None))
                    sent = None
                if chunks:
                    self.wfile.write(b"".join(chunks))
                    self.wfile.flush()
                    last_write = time.monotonic()
                    time.sleep(period)  # the rate cap: what changes meanwhile is coalesced
                elif time.monotonic() - last_write >= HEARTBEAT_S:
                    self.wfile.write(b": heartbeat\n\n")
                    self.wfile.flush()
                    last_write = time.monotonic()
        except OSError:
            pass  # the browser left, or stopped reading (timeout)


def _event(name: str, body) -> bytes:
    data = json.dumps(body, separators=(",", ":"), allow_nan=False)
    return f"event: {name}\ndata: {data}\n\n".encode()


class _Server(ThreadingHTTPServer):
    """ThreadingHTTPServer with at most ``hub.cfg.max_connections`` connections (a thread
    each): one more is answered 503 from the accepting thread and closed."""

    daemon_threads = True
    request_queue_size = 128  # the listen backlog (5 by default: connections queued behind)

    def __init__(self, address, handler, hub: Hub):
        self.hub = hub
        self._slots = threading.BoundedSemaphore(hub.cfg.max_connections)
        super().__init__(address, handler)

    def process_request(self, request, client_address) -> None:
        if not self._slots.acquire(blocking=False):
            self.hub.count("too_many_connections")
            busy = b"too many connections: try again later\n"
            head = b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: text/plain\r\n"
            with contextlib.suppress(OSError):  # a fresh socket's buffer takes these bytes
                request.settimeout(1.0)
                request.sendall(head + b"Content-Length: %d\r\n\r\n" % len(busy) + busy)
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._slots.release()
            raise

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()


class Dashboard:
    """The hub and the HTTP server; ``url`` once started."""

    def __init__(self, client: Client, host: str, port: int, cfg: DashboardConfig | None = None):
        self.hub = Hub(client, cfg or DashboardConfig())
        page = resources.files("starnetd.dashboard").joinpath("index.html").read_bytes()
        handler = type(
            "Handler",
            (_Handler,),
            {"hub": self.hub, "page": page, "csp": content_security_policy(page)},
        )
        self.httpd = _Server((host, port), handler, self.hub)
        self._thread = threading.Thread(
            target=self.httpd.serve_forever, name="dashboard-http", daemon=True
        )

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host!s}:{port}/"

    def start(self) -> Dashboard:
        self.hub.start()
        self._thread.start()
        log.info("dashboard on %s", self.url)
        return self

    def stop(self) -> None:
        """Stops what was started and closes the listening socket (also of a board never
        started: shutdown() would wait for a serve_forever that never ran)."""
        self.hub.stop()
        if self._thread.is_alive():
            self.httpd.shutdown()
            self._thread.join(5)
        self.httpd.server_close()

    close = stop  # like the clients it is closed with

    def __enter__(self) -> Dashboard:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
