"""The fleet as Prometheus metrics: ``GET /metrics`` on the dashboard.

One scrape target for a whole fleet. The dashboard already polls every live daemon's status
over Zenoh (Hub._follow_fleet), so a scrape renders the latest poll and asks no daemon anything
itself: a status is up to fleet_every_s + 2 s old (the poll's two queries wait up to 1 s
each), and starnetd_dashboard_poll_age_seconds says how long ago a poll last saw the fleet. Each
daemon's series carry its instance name as the ``daemon`` label: Prometheus's own ``instance``
label names the target, here the dashboard.

What a status says is mapped by the table below (data, not code): a counter for what a daemon
counts since its start (Prometheus's rate() sees a restart as a reset), a gauge for what it has
now. A status is another process's JSON: a field the table names that is present but no finite
number (a string, a bool, NaN, an integer no float holds) is left out and counted in
starnetd_status_fields_unreadable, never rendered as a value nor let to fail the scrape.

prometheus_client writes the exposition: it escapes label values (instance and scene names are
anyone's strings) and speaks both the text format and OpenMetrics, whichever the scraper asks
for, which a hand-written writer would have to get right twice.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass

from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    InfoMetricFamily,
    Metric,
)
from prometheus_client.exposition import choose_encoder
from prometheus_client.registry import Collector, CollectorRegistry

PREFIX = "starnetd_"
# A latency window's fields -> the percentile label. Not "quantile": that label is a summary's,
# whose count and sum grow for ever, where a daemon's window holds its last ticks only.
PERCENTILES = (("p50", "50"), ("p99", "99"))


@dataclass(frozen=True)
class Series:
    """One family of a daemon's series: the status field at ``path``, a number; or with
    ``label``, a {label value: number} map, one series per entry; with ``window``, a
    latency window {"p50", "p99", "n"} in ms, per percentile, in seconds."""

    name: str  # after starnetd_; a counter's without _total (the encoder adds it)
    kind: str  # "counter" or "gauge"
    help: str
    path: tuple[str, ...]
    label: str | None = None
    scale: float = 1.0  # the field's unit -> the metric's (ms -> s, MiB -> bytes)
    count: bool = False  # the number of entries of a list or map, not its values
    window: bool = False  # a latency window (or with label, a map of them): per percentile
    keys: tuple[str, ...] | None = None  # with label: only these entries of the map
    # a list of objects, one series each: (the field of the label's value, of the number)
    each: tuple[str, str] | None = None


def _counter(name: str, help: str, *path: str, label: str | None = None) -> Series:
    return Series(name, "counter", help, path or (name,), label)


def _gauge(name: str, help: str, *path: str, scale: float = 1.0, count: bool = False) -> Series:
    return Series(name, "gauge", help, path or (name,), scale=scale, count=count)


def _latency(name: str, help: str, *path: str, label: str | None = None) -> Series:
    return Series(name, "gauge", help, path, label, scale=1e-3, window=True)


def _per_worker(name: str, help: str, field: str) -> Series:
    return Series(name, "gauge", help, ("worker_status",), "worker", each=("index", field))


# fmt: off
# What a daemon's status says, as metrics (README, Operations: Prometheus). The fleet and ROS 2
# rows are absent from a daemon that has neither.
SERIES: tuple[Series, ...] = (
    _gauge("uptime_seconds", "Seconds since the daemon started.", "uptime_s"),
    _gauge("workers", "Scene workers (threads), alive or not.", "workers"),
    _counter("frames_received", "Detection frames that came in."),
    _counter("frames_accepted", "Frames an engine took."),
    _counter(
        "frames_rejected", "Frames refused, by reason.", "rejected_by_reason", label="reason"
    ),
    _gauge("frames_held", "Frames far from their scene's clock, held until a run agrees."),
    _counter("ticks", "Ticks predicted."),
    _counter("decodes", "Decoder runs (a tick's predictions)."),
    _counter("skipped_decodes", "Ticks left undecoded under a backlog for a newer one."),
    _gauge("scenes", "Scenes served now."),
    _gauge("tracks", "Tracks served now."),
    _counter("scenes_forgotten", "Scenes dropped after scene_idle_s of silence."),
    _counter("scenes_evicted", "Scenes dropped for room (max_scenes)."),
    _counter("scene_resets", "Scenes started afresh, by cause.", "scene_resets", label="cause"),
    _latency("tick_latency_seconds", "A tick's time, over each worker's last ticks.",
             "tick_latency_ms"),
    _latency("stage_latency_seconds", "A predicted frame's time in each stage.",
             "stages_ms", label="stage"),
    _gauge("inbox_frames", "Frames waiting for a worker.", "inbox", "depth"),
    _gauge("inbox_capacity_frames", "Frames the inboxes hold at most.", "inbox", "capacity"),
    _gauge("inbox_bytes", "Bytes of frames waiting.", "inbox", "bytes"),
    _gauge("inbox_capacity_bytes", "Bytes the inboxes hold at most.", "inbox", "capacity_bytes"),
    _gauge("heavy_scenes", "Scenes that took most of their worker lately.", "inbox",
           "heavy_scenes", count=True),
    # a scene is one worker's: one inbox fills while the totals above look half empty
    _per_worker("worker_inbox_frames", "Frames waiting for this worker.", "inbox_depth"),
    _per_worker("worker_inbox_capacity_frames", "Frames this worker's inbox holds at most.",
                "inbox_capacity"),
    _per_worker("worker_inbox_bytes", "Bytes of frames waiting for this worker.",
                "inbox_bytes"),
    _per_worker("worker_inbox_capacity_bytes", "Bytes this worker's inbox holds at most.",
                "inbox_capacity_bytes"),
    _per_worker("worker_last_progress_age_seconds", "Seconds since this worker last made "
                "progress (the daemon exits 5 past its stall limit).", "last_progress_age_s"),
    _counter("queries", "Prediction queries answered.", "queries", "answered"),
    Series("query_errors", "counter", "Queries answered with an error note, by reason (of "
           "starnetd_queries_total).", ("queries",), "reason", keys=("cut", "bad", "no_track")),
    _counter("published", "Ticks published, by tier (none: nobody subscribed).", "published",
             label="tier"),
    _counter("internal_errors", "Faults inside the daemon (a bug: its log says where)."),
    _counter("ticks_cold_one_thread", "Ticks run on one thread after an idle worker."),
    _counter("keep_warm_windows", "Waits spent keeping the cores awake before a large tick."),
    _counter("keep_warm_stalls", "Keep-warm windows given up."),
    _counter("helper_policy_failures", "Helper threads whose scheduling could not be set."),
    _counter("minor_page_faults", "The process's minor page faults."),
    _counter("ros2_published", "Ticks put on a ROS 2 topic.", "ros2", "published"),
    _counter("ros2_not_wanted", "Ticks no ROS 2 subscriber wanted.", "ros2", "not_wanted"),
    _counter("ros2_skipped", "Ticks replaced by a newer one before the ROS 2 side's turn.",
             "ros2", "skipped"),
    _counter("ros2_errors", "Ticks a ROS 2 encoder refused or failed.", "ros2", "errors"),
    _gauge("ros2_name_clashes", "Scenes whose ROS name had to get a suffix.", "ros2",
           "name_clashes"),
    _gauge("fleet_members", "Members this daemon sees in its fleet.", "fleet", "members",
           count=True),
    _counter("fleet_membership_changes", "Fleet membership changes seen.", "fleet",
             "membership_changes"),
    _gauge("fleet_served_scenes", "Scenes this member owns.", "fleet", "served_scenes",
           count=True),
    _gauge("fleet_standby_scenes", "Scenes kept on standby.", "fleet", "standby_scenes"),
    _gauge("fleet_standby_bytes", "Standby frames' memory.", "fleet", "standby_mib",
           scale=1 << 20),
    _counter("fleet_standby_scenes_evicted", "Idle standby scenes forgotten for room.",
             "fleet", "standby_scenes_evicted"),
    _counter("fleet_standby_scenes_refused", "New scenes not kept on standby (full).",
             "fleet", "standby_scenes_refused"),
    _counter("fleet_standby_frames_trimmed", "Standby frames trimmed for room.", "fleet",
             "standby_frames_trimmed"),
    _counter("fleet_frames_standby", "Frames kept for scenes others own.", "fleet",
             "frames_standby"),
    _counter("fleet_scenes_taken_over", "Scenes taken over.", "fleet", "scenes_taken_over"),
    _counter("fleet_scenes_handed_over", "Scenes handed over.", "fleet", "scenes_handed_over"),
    _counter("fleet_ticks_caught_up", "Ticks published late on a takeover.", "fleet",
             "ticks_caught_up"),
    _counter("fleet_ticks_not_caught_up", "Kept ticks too far behind to publish on a takeover.",
             "fleet", "ticks_not_caught_up"),
    _counter("fleet_release_timeouts", "Scenes taken without their owner's release.", "fleet",
             "release_timeouts"),
    _counter("fleet_release_clock_restarts", "Scenes taken at a clock restarted behind the "
             "release.", "fleet", "release_clock_restarts"),
    _latency("fleet_takeover_replay_seconds", "A takeover's replay of its kept frames.",
             "fleet", "takeover_replay_ms"),
)
# fmt: on


Path = tuple[str, ...]
Samples = list[tuple[tuple[str, ...], float]]  # (label values after daemon, value)


class _Reading:
    """One daemon's status, read series by series: the samples, and the paths of the fields
    that are present but no finite number (each once, however many series it feeds: a
    ``fleet`` that is no map is one odd field, not sixteen)."""

    def __init__(self, status: dict):
        self.status = status
        self.unreadable: set[Path] = set()

    def samples(self, series: Series) -> Samples:
        value = self._at(series.path)
        if value is None:
            return []
        if series.count:
            if isinstance(value, (list, dict)):
                return [((), float(len(value)))]
            return self._odd(series.path)
        entries: list[tuple[tuple[str, ...], object]] = [((), value)]
        if series.each:  # [{label field: ..., value field: number}, ...]
            if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
                return self._odd(series.path)
            by, field = series.each
            entries = [((str(v.get(by)),), v.get(field)) for v in value]
            if len({labels for labels, _ in entries}) < len(entries):  # two series alike:
                return self._odd(series.path)  # no valid exposition holds both
        elif series.label:  # {label value: number (or a window)}
            if not isinstance(value, dict):
                return self._odd(series.path)
            entries = [
                ((str(k),), v) for k, v in value.items() if series.keys is None or k in series.keys
            ]
        out: Samples = []
        for labels, v in entries:
            if v is None:  # absent (an older daemon's worker without the field)
                continue
            path = series.path + labels
            if series.window:  # {"p50", "p99", "n"}: a sample per percentile it has
                if not isinstance(v, dict):
                    self._odd(path)
                    continue
                for field, percentile in PERCENTILES:
                    if v.get(field) is not None:  # no ticks yet: none
                        self._add(out, (*labels, percentile), v[field], series, (*path, field))
            else:
                self._add(out, labels, v, series, path)
        return out

    def _at(self, path: Path):
        """The value at ``path``; None where a step is missing or null (a daemon without a
        fleet, an older daemon without the field)."""
        value: object = self.status
        for i, key in enumerate(path):
            if not isinstance(value, dict):
                return self._odd(path[:i]) or None
            value = value.get(key)
            if value is None:
                return None
        return value

    def _add(self, out: Samples, labels: tuple[str, ...], value, series: Series, path: Path):
        """value, a JSON number (not a bool) finite as a float, scaled, into out; else odd."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self._odd(path)
            return
        try:
            number = float(value) * series.scale
        except OverflowError:  # an integer past a float's range
            number = math.inf
        if math.isfinite(number):
            out.append((labels, number))
        else:
            self._odd(path)

    def _odd(self, path: Path) -> Samples:
        self.unreadable.add(path)
        return []

    def text(self, *path: str) -> str:
        """A string the status gives, "" where it gives none (the info metric's labels)."""
        value: object = self.status
        for key in path:
            value = value.get(key) if isinstance(value, dict) else None
        return value if isinstance(value, str) else ""


SECTIONS = ("fleet", "ros2")  # status sections only some daemons have


def fields_missing(status: dict, section: str | None = None) -> list[Path]:
    """The table's fields that a status lacks, of one of SECTIONS or (None) outside them: a
    status field renamed in the daemon would leave its metric absent without a word, so the
    tests ask this of real daemons' statuses."""
    missing = []
    for series in SERIES:
        head = series.path[0] if series.path[0] in SECTIONS else None
        if head != section:
            continue
        value: object = status
        for key in series.path:
            value = value.get(key) if isinstance(value, dict) else None
        if value is None:
            missing.append(series.path)
    return missing


@dataclass
class Snapshot:
    """What a scrape renders: the hub's latest poll and its own counts."""

    statuses: dict  # daemon -> its status dict, or None (alive, no readable status)
    # time.time() of the last poll that saw the fleet (it raised nothing and the dashboard's
    # session had a router or peer), else of the dashboard's start
    polled_at: float
    hub: dict  # the dashboard's own counts (Hub.counts())
    scenes: list[dict]  # Hub.scene_list()


def families(snap: Snapshot, now: float | None = None) -> Iterator[Metric]:
    """The exposition's metric families, from one snapshot."""
    now = time.time() if now is None else now
    up = GaugeMetricFamily(
        PREFIX + "up",
        "1: the daemon's liveliness token is up and its status answered; 0: alive, no status.",
        labels=["daemon"],
    )
    unreadable = GaugeMetricFamily(
        PREFIX + "status_fields_unreadable",
        "Status fields present but no finite number (left out of these metrics).",
        labels=["daemon"],
    )
    info = InfoMetricFamily(
        PREFIX + "daemon", "The model and the CPU path a daemon runs.", labels=["daemon"]
    )
    made: dict[str, GaugeMetricFamily | CounterMetricFamily] = {}
    for daemon, status in sorted(snap.statuses.items()):
        up.add_metric([daemon], 0 if status is None else 1)
        if status is None:
            continue
        reading = _Reading(status)
        for series in SERIES:
            samples = reading.samples(series)
            if not samples:  # not in this daemon's status (no fleet, no ticks yet)
                continue
            if series.name not in made:
                made[series.name] = _family(series)
            for extra, number in samples:
                made[series.name].add_metric([daemon, *extra], number)
        unreadable.add_metric([daemon], len(reading.unreadable))
        info.add_metric(
            [daemon],
            {
                "model": reading.text("model"),
                "decoder_gemm": reading.text("decoder_gemm", "dtype"),
                "cpu": reading.text("decoder_gemm", "cpu", "model"),
                "cpu_capability": reading.text("decoder_gemm", "cpu", "capability"),
                "decoder_kernels": reading.text("decoder_kernels", "running"),
            },
        )
    yield up
    yield unreadable
    yield info
    yield from made.values()
    yield from _dashboard_families(snap, now)


def _family(series: Series) -> GaugeMetricFamily | CounterMetricFamily:
    labels = ["daemon"]
    if series.label:
        labels.append(series.label)
    if series.window:
        labels.append("percentile")
    kind = CounterMetricFamily if series.kind == "counter" else GaugeMetricFamily
    return kind(PREFIX + series.name, series.help, labels=labels)


def _dashboard_families(snap: Snapshot, now: float) -> Iterator[Metric]:
    hub = snap.hub
    yield GaugeMetricFamily(
        PREFIX + "dashboard_daemons",
        "Daemons whose liveliness token is up.",
        value=len(snap.statuses),
    )
    yield GaugeMetricFamily(
        PREFIX + "dashboard_poll_age_seconds",
        "Seconds since the dashboard's last poll that saw the fleet (a poll that failed, or "
        "found no router or peer, saw nothing; before the first: since the start).",
        value=max(0.0, now - snap.polled_at),
    )
    for name, help, key in (
        ("dashboard_predictions_received", "Ticks the dashboard read.", "received"),
        ("dashboard_ticks_skipped", "Ticks replaced by a newer one before read.", "skipped"),
        ("dashboard_ticks_repeated", "Ticks not after one read (a handover).", "repeated"),
        ("dashboard_scenes_evicted", "Scenes dropped from the list for room.", "scenes_evicted"),
    ):
        yield CounterMetricFamily(PREFIX + name, help, value=hub[key])
    yield GaugeMetricFamily(
        PREFIX + "dashboard_streams", "Browsers streaming now.", value=hub["streams"]
    )
    refused = CounterMetricFamily(
        PREFIX + "dashboard_requests_refused", "Requests refused, by reason.", labels=["reason"]
    )
    for reason, n in sorted(hub["refused"].items()):
        refused.add_metric([reason], n)
    yield refused
    tracks = GaugeMetricFamily(
        PREFIX + "scene_tracks", "Tracks in a scene's newest tick.", labels=["scene"]
    )
    age = GaugeMetricFamily(
        PREFIX + "scene_tick_age_seconds",
        "Seconds since a scene's newest tick came.",
        labels=["scene"],
    )
    rate = GaugeMetricFamily(
        PREFIX + "scene_ticks_per_second", "A scene's ticks a second, lately.", labels=["scene"]
    )
    for row in snap.scenes:
        tracks.add_metric([row["scene"]], row["tracks"])
        age.add_metric([row["scene"]], row["age_s"])
        rate.add_metric([row["scene"]], row["rate_hz"])
    yield from (tracks, age, rate)


class _SnapshotCollector(Collector):
    def __init__(self, snapshot):
        self.snapshot = snapshot

    def collect(self) -> Iterator[Metric]:
        return families(self.snapshot())


def exposition(snapshot, accept: str | None) -> tuple[bytes, str]:
    """(body, content type) of one scrape: ``snapshot()`` -> Snapshot, in the format the
    Accept header asks for (OpenMetrics or the text format)."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(_SnapshotCollector(snapshot))
    encoder, content_type = choose_encoder(accept or "")
    return encoder(registry), content_type
