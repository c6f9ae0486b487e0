"""Configuration as frozen dataclasses, one per concern (stdlib only)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields


@dataclass(frozen=True)
class ModelConfig:
    """StarNet sizes; defaults are the paper's Table 1.

    ``interaction=False`` turns StarNet into the paper's plain "LSTM" baseline: no hub, each
    agent normalised by its own first observed position, r = 1.
    """

    crowd_embed: int = 64       # W1: 2 -> 64, no bias; max-pooled over the crowd
    hub_hidden: int = 32        # W3: hub LSTM 64 -> 32
    host_hidden: int = 64       # W6 / W7: encoder and decoder LSTMs
    noise_dim: int = 8          # z ~ N(0, I)
    interaction: bool = True

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown model config keys: {sorted(unknown)}")
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class TrainConfig:
    # Folders whose train/val splits are used: ("zara1",) is the zara1 leave-one-out fold (that
    # folder holds the other four sets); all five is the deployment model.
    datasets: tuple[str, ...] = ("eth", "hotel", "univ", "zara1", "zara2")
    obs_len: int = 8
    min_obs: int = 2            # shortest history trained on (variable obs length 2..obs_len)
    pred_len: int = 12
    samples: int = 20           # K of the variety loss
    loss: str = "agent"         # "agent": per-agent best-of-K ADE; "scene": eq. 10 as printed
    batch_windows: int = 64
    lr: float = 1e-3
    grad_clip: float = 1.0
    max_epochs: int = 60
    patience: int = 8           # epochs without a better validation ADE before stopping
    max_minutes: float = 120.0  # wall-clock budget; the run stops cleanly and can be resumed
    val_every: int = 1
    seed: int = 0
    threads: int = 2
    full_history_fraction: float = 0.5  # share of batches at obs_len; the rest draw 2..obs_len-1
    model: ModelConfig = field(default_factory=ModelConfig)


@dataclass(frozen=True)
class EngineConfig:
    """One scene's streaming engine. dt_s / obs_len / pred_len come from the checkpoint."""

    dt_s: float = 0.4
    obs_len: int = 8
    pred_len: int = 12
    samples: int = 20
    min_obs: int = 2             # observations before a track gets predictions
    track_timeout_s: float = 2.0  # unseen this long: the track is dropped and its state freed
    max_gap_ticks: int = 2       # missed ticks bridged by interpolation; longer restarts its history
    max_tracks: int = 1000       # live tracks per scene; a frame that would exceed it is rejected
    max_abs_coord_m: float = 1.0e5  # |x| or |y| beyond this is rejected as absurd
    reset_backward_s: float = 10.0  # a timestamp this far back resets the scene (a replay restart)
    seed: int = 0
    tick_tolerance_s: float = 1e-4  # a frame this close to a tick time is taken as on the tick

    def __post_init__(self):
        if self.dt_s <= 0 or self.obs_len < 2 or self.pred_len < 1 or self.samples < 1:
            raise ValueError(f"invalid engine config {self}")
        if not 2 <= self.min_obs <= self.obs_len:
            raise ValueError(f"min_obs must be in [2, obs_len], got {self.min_obs}")
        if self.max_gap_ticks < 0 or self.track_timeout_s <= 0 or self.max_tracks < 1:
            raise ValueError(f"invalid engine config {self}")


@dataclass(frozen=True)
class ZenohConfig:
    """How the daemon and the tools reach Zenoh (mirrors Zenoh's own tools' flags)."""

    mode: str = "peer"                       # peer | client | router
    connect: tuple[str, ...] = ()            # e.g. ("tcp/10.0.0.5:7447",)
    listen: tuple[str, ...] = ()             # e.g. ("tcp/127.0.0.1:7447",); () = zenoh default
    config_file: str | None = None           # a Zenoh JSON5 config; the fields above override it
    multicast_scouting: bool = False         # off by default: explicit endpoints are reliable


@dataclass(frozen=True)
class KeysConfig:
    """The key space, and the one place that turns scenes and instances into keys and back."""

    detections: str = "starnet/det/**"       # subscribed; the rest of the key is the scene
    predictions: str = "starnet/pred"        # published as <predictions>/<scene>
    alive: str = "starnet/alive"             # liveliness token <alive>/<instance>
    status: str = "starnet/status"           # status queryable <status>/<instance>

    @property
    def detections_prefix(self) -> str:
        """The literal part of ``detections``: ``starnet/det/**`` -> ``starnet/det``."""
        return literal_prefix(self.detections)

    def detection_key(self, scene: str) -> str:
        return f"{self.detections_prefix}/{scene}"

    def prediction_key(self, scene: str) -> str:
        return f"{self.predictions}/{scene}"

    def alive_key(self, instance: str) -> str:
        return f"{self.alive}/{instance}"

    def status_key(self, instance: str) -> str:
        return f"{self.status}/{instance}"

    def scene_of_detection(self, key: str) -> str:
        return strip_prefix(key, self.detections_prefix)

    def scene_of_prediction(self, key: str) -> str:
        return strip_prefix(key, self.predictions)

    def instance_of_alive(self, key: str) -> str:
        return strip_prefix(key, self.alive)


def literal_prefix(keyexpr: str) -> str:
    """The chunks of a key expression before its first wildcard or DSL chunk."""
    parts = []
    for chunk in keyexpr.split("/"):
        if "*" in chunk or "$" in chunk:
            break
        parts.append(chunk)
    return "/".join(parts)


def strip_prefix(key: str, prefix: str) -> str:
    """``starnet/det/site-a/cam3`` with prefix ``starnet/det`` -> ``site-a/cam3``."""
    return key[len(prefix) + 1:] if key.startswith(prefix + "/") else key


@dataclass(frozen=True)
class DaemonConfig:
    model_path: str = "models/best.pt"
    instance: str = ""                       # "" = <hostname>-<pid>
    engine: EngineConfig = field(default_factory=EngineConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    keys: KeysConfig = field(default_factory=KeysConfig)
    max_message_bytes: int = 1 << 20         # larger detection payloads are rejected
    max_scenes: int = 256                    # new scenes beyond this are rejected
    inbox_frames: int = 4096                 # frames waiting for the workers, all scenes together
    scene_idle_s: float = 60.0               # a scene with no frames this long is forgotten
    log_every_s: float = 10.0                # rate limit of per-reason rejection log lines
    shutdown_timeout_s: float = 2.0
    # Intra-op threads of each worker. 1 by default: at tens of tracks a step is too small to
    # split, and spinning OpenMP threads on a busy host cost far more than they give.
    torch_threads: int = 1
    # Inference workers, each owning the scenes hashed to it (daemon.worker_of): a slow scene
    # delays only the scenes of its own worker. workers x torch_threads should not exceed the
    # cores. Which split of the cores sustains more tracks is measured by `starnetd bench`
    # (capacity_by_split); on our 2-core machine the two splits tied.
    workers: int = 1

    def __post_init__(self):
        if self.workers < 1 or self.torch_threads < 1 or self.inbox_frames < self.workers:
            raise ValueError(f"need workers >= 1, torch_threads >= 1 and inbox_frames >= workers; "
                             f"got {self.workers}, {self.torch_threads}, {self.inbox_frames}")


class ConfigError(ValueError):
    """A config file or flag names an unknown key or a value of the wrong type."""


def _build(cls, values: dict, where: str):
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; "
                          f"known: {', '.join(sorted(known))}")
    kwargs = {}
    for name, value in values.items():
        sub = _SECTIONS.get((cls, name))
        if sub is not None:
            if not isinstance(value, dict):
                raise ConfigError(f"{where}.{name}: expected a table, got {value!r}")
            value = _build(sub, value, f"{where}.{name}")
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc


_SECTIONS = {(DaemonConfig, "engine"): EngineConfig, (DaemonConfig, "zenoh"): ZenohConfig,
             (DaemonConfig, "keys"): KeysConfig}


def load_daemon_config(path: str | None = None) -> DaemonConfig:
    """DaemonConfig from a TOML file (top-level keys, [engine], [zenoh], [keys] tables)."""
    if not path:
        return DaemonConfig()
    import tomllib
    try:
        with open(path, "rb") as f:
            values = tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"config file {path!r}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path!r}: {exc}") from exc
    return _build(DaemonConfig, values, str(path))
