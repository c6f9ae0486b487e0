"""Configuration as frozen dataclasses, one per concern (stdlib only), validated when built.

Every field's type comes from its annotation and its range from ``field(metadata=...)``
(``min``/``max``: inclusive bounds, ``above``: a strict lower bound, ``choices``). Building a
config with a wrong value raises ``ConfigError`` naming the key, the value and what was
expected, whether it came from a TOML file, a flag or code (``dataclasses.replace`` builds anew).
"""

from __future__ import annotations

import itertools
import json
import math
import re
import types
import typing
from dataclasses import asdict, dataclass, field, fields, is_dataclass


class ConfigError(ValueError):
    """A config file or flag names an unknown key or a value of the wrong type or range."""


def _range(default, **limits):
    """A field with a default and the limits ``_validate`` checks."""
    return field(default=default, metadata=limits)


def _expected(hint, limits: dict) -> str:
    names = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}
    what = names.get(hint, str(hint))
    if typing.get_origin(hint) is tuple:
        what = "a list of strings"
    elif typing.get_origin(hint) in (typing.Union, types.UnionType):
        what = "a string or nothing"
    bounds = []
    if "above" in limits:
        bounds.append(f"> {limits['above']}")
    if "min" in limits:
        bounds.append(f">= {limits['min']}")
    if "max" in limits:
        bounds.append(f"<= {limits['max']}")
    if "choices" in limits:
        named = ", ".join(repr(c) for c in limits["choices"] if c is not None)
        return f"one of {named}" + (" (or unset)" if None in limits["choices"] else "")
    return what + (" " + " and ".join(bounds) if bounds else "")


def _check_value(name: str, value, hint, limits: dict):
    """-> the value (ints widened to float, lists to tuples) or raise ConfigError."""
    ok = True
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif hint is float:
        ok = (
            isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        )
        value = float(value) if ok else value
    elif hint is str:
        ok = isinstance(value, str)
    elif typing.get_origin(hint) is tuple:
        ok = isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)
        value = tuple(value) if ok else value
    elif str in typing.get_args(hint) and type(None) in typing.get_args(hint):
        ok = value is None or isinstance(value, str)
    if ok and isinstance(value, (int, float)) and not isinstance(value, bool):
        ok = (
            ("min" not in limits or value >= limits["min"])
            and ("max" not in limits or value <= limits["max"])
            and ("above" not in limits or value > limits["above"])
        )
    if ok and "choices" in limits:
        ok = value in limits["choices"]
    if not ok:
        raise ConfigError(f"{name} = {value!r}: expected {_expected(hint, limits)}")
    return value


def _validate(obj) -> None:
    """Type- and range-check every field of a config dataclass (in its __post_init__)."""
    hints = typing.get_type_hints(type(obj))
    for f in fields(obj):
        value = getattr(obj, f.name)
        if is_dataclass(hints[f.name]):
            if not isinstance(value, hints[f.name]):
                raise ConfigError(f"{f.name}: expected a [{f.name}] table, got {value!r}")
            continue
        checked = _check_value(f.name, value, hints[f.name], dict(f.metadata))
        if checked is not value:
            object.__setattr__(obj, f.name, checked)  # frozen: normalise in place, once


def parse_overrides(cls, pairs) -> dict:
    """Command-line ``KEY=VALUE`` strings -> {key: value} for the config dataclass ``cls``, each
    value read as its field's type (true/false, an integer, a number, a string; a list of
    strings comma-separated). Unknown keys and unreadable values raise ConfigError; ranges are
    checked when the config is built from the result."""
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls) if not is_dataclass(hints[f.name])}
    out: dict = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip()
        if not sep or key not in known:
            raise ConfigError(
                f"{pair!r}: expected KEY=VALUE with KEY one of {', '.join(sorted(known))}"
            )
        hint, value = hints[key], text.strip()
        try:
            if hint is bool:
                value = {"true": True, "false": False}[value.lower()]
            elif hint is int:
                value = int(value)
            elif hint is float:
                value = float(value)
            elif typing.get_origin(hint) is tuple:
                value = tuple(v.strip() for v in value.split(",") if v.strip())
        except (KeyError, ValueError):
            raise ConfigError(f"{key} = {text!r}: expected {_expected(hint, {})}") from None
        out[key] = value
    return out


@dataclass(frozen=True)
class ModelConfig:
    """StarNet sizes; defaults are the paper's Table 1.

    ``interaction=False`` turns StarNet into the paper's plain "LSTM" baseline: no hub, each
    agent normalised by its own first observed position, r = 1.
    """

    crowd_embed: int = _range(
        64, min=1, max=4096
    )  # W1: 2 -> 64, no bias; max-pooled over the crowd
    hub_hidden: int = _range(32, min=1, max=4096)  # W3: hub LSTM 64 -> 32
    host_hidden: int = _range(64, min=1, max=4096)  # W6 / W7: encoder and decoder LSTMs
    noise_dim: int = _range(8, min=1, max=4096)  # z ~ N(0, I)
    interaction: bool = True
    # Transfer (issue 12; model/starnet.py explains each). The defaults are the model above.
    # host_frame: the host's position u is relative to its hub stream's centroid ("stream",
    # eq. 1) or to the agent's own first observed position ("agent", as the LSTM baseline).
    host_frame: str = _range("stream", choices=("stream", "agent"))
    # hub_input: the hub reads the centred crowd max-pool x as is ("linear") or as
    # bump(x) = x exp((1 - x^2) / 2) ("bump": bounded, 0 for a lone person and far crowds).
    hub_input: str = _range("linear", choices=("linear", "bump"))
    # agent_feature: "none", the host reads q = r * W5 u (eq. 6); "bump", the per-agent fading
    # interaction q = W5 u + Wm (bump(max_i W1' p_i - W1' p_a) * r'); "bump-gated", the same
    # feature also scaled by a Gaussian fade in the crowd's distance (untrained so far);
    # "local", f_a pooled over the neighbours within neighbour_radius_m only
    # (model/starnet.py local_feature).
    agent_feature: str = _range("none", choices=("none", "bump", "bump-gated", "local"))
    # F: W1' 2 -> F ("local": 4 -> F, with a bias) and the hub's message r'
    agent_embed: int = _range(32, min=1, max=4096)
    neighbour_radius_m: float = _range(3.0, above=0.0, max=100.0)  # agent_feature "local"
    # Coverage (issue 12): 0 = the decoder reads latent noise z ~ N(0, I) (the paper); K > 0 =
    # it reads one of K learned hypothesis codes instead (z_k, trained winner-takes-all), and a
    # weight head gives each agent a probability per hypothesis. Samples are then the K codes.
    hypotheses: int = _range(0, min=0, max=1024)
    # The decoder's frame (issue 12, eth): "world", it reads and predicts displacements in
    # metres, world axes; "heading", in each agent's frame at the decision tick: x along its
    # last observed displacement, one unit = that displacement's length (at least
    # frame_min_speed metres per tick). Walking on at the same speed is then (1, 0) at every
    # step whatever the person's direction and speed (model/starnet.py decoder_frame).
    decoder_frame: str = _range("world", choices=("world", "heading"))
    frame_min_speed: float = _range(0.1, above=0.0, max=10.0)

    def __post_init__(self):
        _validate(self)
        if self.agent_feature != "none" and not (self.interaction and self.host_frame == "agent"):
            raise ConfigError(
                f"agent_feature = {self.agent_feature!r}: expected interaction = true and "
                f"host_frame = 'agent' (got {self.interaction}, {self.host_frame!r})"
            )

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ConfigError(f"unknown model config keys: {sorted(unknown)}")
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class TrainConfig:
    # Folders whose train/val splits are used: ("zara1",) is the zara1 leave-one-out fold (that
    # folder holds the other four sets); all five is the deployment model.
    datasets: tuple[str, ...] = ("eth", "hotel", "univ", "zara1", "zara2")
    # Places (research/data.py SCENES) whose files are left out of the train and val splits:
    # the nested leave-one-scene-out check trains without one to test on it (research/nested.py)
    exclude_scenes: tuple[str, ...] = ()
    obs_len: int = _range(8, min=2, max=100)
    # shortest history trained on (variable obs length min_obs..obs_len)
    min_obs: int = _range(2, min=2, max=100)
    pred_len: int = _range(12, min=1, max=100)
    samples: int = _range(20, min=1, max=1000)  # K of the variety loss
    # "agent": per-agent best-of-K ADE; "scene": eq. 10 as printed
    loss: str = _range("agent", choices=("agent", "scene"))
    batch_windows: int = _range(64, min=1, max=100_000)
    lr: float = _range(1e-3, above=0, max=10.0)
    grad_clip: float = _range(1.0, above=0)
    max_epochs: int = _range(60, min=0)  # 0: no epoch (a resumed run that is done)
    patience: int = _range(8, min=1)  # epochs without a better validation ADE before stopping
    # CPU budget (process time, all threads: 2 threads spend it twice as fast); the run stops
    # cleanly before an epoch that would pass it, and can be resumed
    max_minutes: float = _range(120.0, above=0)
    seed: int = _range(0, min=0, max=2**62)  # numpy's generators take no negative seed
    threads: int = _range(2, min=1, max=1024)
    # share of batches at obs_len; the rest draw min_obs..obs_len-1
    full_history_fraction: float = _range(0.5, min=0.0, max=1.0)
    # Dilation augmentation (research/data.py dilate_window): with probability dilate_prob a
    # training window is spread apart by s, log-uniform in [1, dilate_max]. A no-op for the
    # LSTM baseline (each person's own motion is unchanged). 0 draws nothing from the RNG.
    dilate_prob: float = _range(0.0, min=0.0, max=1.0)
    dilate_max: float = _range(1.0, min=1.0, max=1000.0)
    # agent_feature models: with this probability a training window's per-agent features are
    # 0 (its agents predicted by the host alone). Drawn from a generator of its own (seed + 1),
    # so the data order stays that of the same-seed run without it.
    interaction_dropout: float = _range(0.0, min=0.0, max=1.0)
    # Speed-scaling augmentation (research/data.py scale_window): with probability scale_prob
    # a training window is scaled by f, log-uniform in [1 / scale_max, scale_max] (speeds and
    # distances alike). 0 draws nothing from the RNG (earlier runs stay as they were).
    scale_prob: float = _range(0.0, min=0.0, max=1.0)
    scale_max: float = _range(1.0, min=1.0, max=10.0)
    # Learning-rate schedule: lr * lr_decay ** (epoch // lr_decay_every); 0 = constant lr.
    # A function of the epoch alone, so a resumed run continues on the same schedule.
    lr_decay_every: int = _range(0, min=0, max=10_000)
    lr_decay: float = _range(0.5, above=0, max=1.0)
    # Two-stage training (research/train.py): start from the weights of this checkpoint that
    # the model shares (by name and shape; e.g. a no-interaction LSTM's host) and, with
    # freeze_init, train only the others. "" = random initialisation.
    init_from: str = ""
    freeze_init: bool = False
    # Learned hypotheses (ModelConfig.hypotheses): the winner-takes-all loss gives this share
    # of its weight to the mean over all K hypotheses ("relaxed" WTA), so a code that never
    # wins early still learns to move towards the data instead of staying where it was drawn.
    hypothesis_relax: float = _range(0.05, min=0.0, max=1.0)
    model: ModelConfig = field(default_factory=ModelConfig)

    def __post_init__(self):
        _validate(self)
        if self.min_obs > self.obs_len:
            raise ConfigError(f"min_obs = {self.min_obs}: expected <= obs_len ({self.obs_len})")
        if self.interaction_dropout > 0 and self.model.agent_feature == "none":
            raise ConfigError(
                f"interaction_dropout = {self.interaction_dropout}: expected 0 for a model "
                "without an agent_feature (it silences that feature)"
            )
        if self.model.hypotheses and self.loss != "agent":
            raise ConfigError(
                f"loss = {self.loss!r}: learned hypotheses are trained on the per-agent "
                "winner (loss = 'agent')"
            )
        if self.freeze_init and not self.init_from:
            raise ConfigError("freeze_init = true: expected init_from (a checkpoint to freeze)")
        if self.model.hypotheses and self.samples != self.model.hypotheses:
            raise ConfigError(
                f"samples = {self.samples}: a model with {self.model.hypotheses} learned "
                "hypotheses is trained and validated on all of them; expected samples = "
                f"{self.model.hypotheses}"
            )


# Latent noise of the engine and of evaluation (engine/noise.py explains both).
NOISE_KINDS = ("gaussian", "sobol")


@dataclass(frozen=True)
class EngineConfig:
    """One scene's streaming engine. dt_s / obs_len / pred_len come from the checkpoint."""

    dt_s: float = _range(0.4, above=0)
    obs_len: int = _range(8, min=2, max=1000)
    pred_len: int = _range(12, min=1, max=1000)
    samples: int = _range(20, min=1, max=1000)
    min_obs: int = _range(2, min=2)  # observations before a track gets predictions
    # unseen this long: the track is dropped and its state freed
    track_timeout_s: float = _range(2.0, above=0)
    # missed ticks bridged by interpolation; longer restarts its history
    max_gap_ticks: int = _range(2, min=0)
    # live tracks per scene; a frame that would exceed it is rejected
    max_tracks: int = _range(1000, min=1, max=100_000)
    max_abs_coord_m: float = _range(1.0e5, above=0)  # |x| or |y| beyond this is absurd
    # a timestamp this far back may restart the scene's clock (a replay restarting; see below)
    reset_backward_s: float = _range(10.0, above=0)
    # A frame more than this ahead of the scene's clock is held, not taken ...
    max_forward_jump_s: float = _range(60.0, above=0)
    # ... as is one whose stamp ran this much further ahead than the time that passed since
    # the scene's last frame came (where the caller gives arrival times: the daemon, but in
    # lossless mode; a tracker back after a silence ran ahead by nothing; default: the span
    # the engine bridges, (max_gap_ticks + 1) dt_s at the defaults) ...
    max_clock_lead_s: float = _range(1.2, above=0)
    # ... and one more than reset_backward_s behind it, until this many such frames in a row
    # agree with each other (each at most max_forward_jump_s after the one before): a tracker
    # whose clock jumped, or one restarted with a new clock (the scene resets to it); then the
    # run is taken, its frames in order. A frame on the scene's clock refuses the held ones
    # (future_timestamp, stale_timestamp). One spoofed frame moves no scene's clock.
    jump_confirm_frames: int = _range(3, min=1)
    seed: int = 0
    # latent noise (engine/noise.py): "gaussian" i.i.d. draws, "sobol" quasi-random
    noise: str = _range("gaussian", choices=NOISE_KINDS)
    # the decoder's step GEMM: "auto" = bfloat16 on a CPU with AMX or AVX-512 BF16 (about
    # 3.5x faster there; engine/cpu.py), else float32; or either one forced
    decoder_gemm: str = _range("auto", choices=("auto", "float32", "bfloat16"))
    # the fused decoder's rollout, the engine's hub and encoder tick and its keyed noise:
    # "native" = model/native's kernels, built for this CPU (one call per rollout chunk and one
    # per tick where ATen takes ~30 ops a decoder step and ~100 a tick: the small-crowd tick is
    # op overhead); "aten" = torch ops from Python; "auto" = native where it builds
    decoder_kernels: str = _range("auto", choices=("auto", "native", "aten"))
    # a frame this close to a tick time is taken as on the tick
    tick_tolerance_s: float = _range(1e-4, min=0)

    def __post_init__(self):
        _validate(self)
        if not 2 <= self.min_obs <= self.obs_len:
            raise ConfigError(
                f"min_obs = {self.min_obs}: expected 2 <= min_obs <= obs_len ({self.obs_len})"
            )
        if self.max_gap_ticks > self.obs_len:
            # a bridged track reads the hub's output at each missed tick from a ring of the
            # last obs_len ticks
            raise ConfigError(
                f"max_gap_ticks = {self.max_gap_ticks}: expected <= obs_len ({self.obs_len})"
            )
        if self.tick_tolerance_s >= self.dt_s / 2:
            raise ConfigError(
                f"tick_tolerance_s = {self.tick_tolerance_s}: expected < dt_s / 2 ({self.dt_s / 2})"
            )


@dataclass(frozen=True)
class ZenohConfig:
    """How the daemon and the tools reach Zenoh (mirrors Zenoh's own tools' flags)."""

    # None: the config_file's mode, else peer (so a client JSON5 file stays a client)
    mode: str | None = _range(None, choices=(None, "peer", "client", "router"))
    connect: tuple[str, ...] = ()  # e.g. ("tcp/10.0.0.5:7447",)
    listen: tuple[str, ...] = ()  # e.g. ("tcp/127.0.0.1:7447",); () = zenoh default
    config_file: str | None = None  # a Zenoh JSON5 config; the fields above override it
    multicast_scouting: bool = False  # off by default: explicit endpoints are reliable

    def __post_init__(self):
        _validate(self)


# The tiers of predictions, each on its own key (wire.messages.TIERS, schemas/README.md).
PREDICTION_TIERS = ("full", "compact", "summary")


@dataclass(frozen=True)
class KeysConfig:
    """The key space, and the one place that turns scenes and instances into keys and back."""

    detections: str = "starnet/det/**"  # subscribed; the rest of the key is the scene
    predictions: str = "starnet/pred"  # full tier, published as <predictions>/<scene>
    compact: str = "starnet/compact"  # samples as float16 offsets, <compact>/<scene>
    summaries: str = "starnet/summary"  # mean and covariance only, <summaries>/<scene>
    alive: str = "starnet/alive"  # liveliness token <alive>/<instance>
    fleet: str = "starnet/fleet"  # members' tokens <fleet>/<name>/<instance>/<weight>
    status: str = "starnet/status"  # status queryable <status>/<instance>

    def __post_init__(self):
        _validate(self)
        for f in fields(self):
            key = getattr(self, f.name)
            if not key or key.startswith("/") or key.endswith("/"):
                raise ConfigError(
                    f"{f.name} = {key!r}: expected a key expression without leading or trailing '/'"
                )
        tiers = [self.predictions, self.compact, self.summaries]
        if len(set(tiers)) < len(tiers):
            raise ConfigError(
                f"predictions, compact, summaries = {tiers}: expected three distinct keys"
            )
        prefix = self.detections_prefix
        if not prefix or self.detections not in (f"{prefix}/**", f"{prefix}/*"):
            raise ConfigError(
                f"detections = {self.detections!r}: expected a key prefix and /** (scenes of "
                "any depth) or /* (one chunk): a scene is the rest of the key after the "
                "prefix (allowed_scenes chooses among them)"
            )
        owned = [(f.name, getattr(self, f.name)) for f in fields(self) if f.name != "detections"]
        for (a, key_a), (b, key_b) in itertools.combinations(owned, 2):
            if key_a == key_b or key_a.startswith(key_b + "/") or key_b.startswith(key_a + "/"):
                raise ConfigError(
                    f"{a} = {key_a!r} and {b} = {key_b!r} overlap: one's keys would be the "
                    "other's (a scene's full tier its compact one, say)"
                )
        for name, key in [("detections", self.detections), *owned]:
            if (chunk := verbatim_chunk(key)) is not None:
                raise ConfigError(f"{name} = {key!r}: {chunk}")

    @property
    def detections_prefix(self) -> str:
        """The literal part of ``detections``: ``starnet/det/**`` -> ``starnet/det``."""
        return literal_prefix(self.detections)

    def detection_key(self, scene: str) -> str:
        return f"{self.detections_prefix}/{scene}"

    def prediction_key(self, scene: str) -> str:
        return f"{self.predictions}/{scene}"

    def tier_prefix(self, tier: str) -> str:
        """The key prefix of a prediction tier: "full", "compact" or "summary"."""
        try:
            return {"full": self.predictions, "compact": self.compact, "summary": self.summaries}[
                tier
            ]
        except KeyError:
            raise ValueError(f"tier must be one of {PREDICTION_TIERS}, got {tier!r}") from None

    def tier_key(self, tier: str, scene: str) -> str:
        return f"{self.tier_prefix(tier)}/{scene}"

    def alive_key(self, instance: str) -> str:
        return f"{self.alive}/{instance}"

    def status_key(self, instance: str) -> str:
        return f"{self.status}/{instance}"

    def scene_of_detection(self, key: str) -> str:
        return strip_prefix(key, self.detections_prefix)

    def scene_of_prediction(self, key: str, tier: str = "full") -> str:
        return strip_prefix(key, self.tier_prefix(tier))

    def instance_of_alive(self, key: str) -> str:
        return strip_prefix(key, self.alive)


def literal_prefix(keyexpr: str) -> str:
    """The chunks of a key expression before its first wildcard or DSL chunk."""
    parts = []
    for chunk in keyexpr.split("/"):
        if _is_wildcard(chunk):
            break
        parts.append(chunk)
    return "/".join(parts)


def verbatim_chunk(key: str) -> str | None:
    """Why a key with a verbatim chunk ('@...') names nothing a watcher finds, or None: no
    wildcard matches a verbatim chunk, so starnet/status/** or a fleet's watch would never
    see it."""
    for chunk in key.split("/"):
        if chunk.startswith("@"):
            return f"chunk {chunk!r} is verbatim ('@'): no wildcard matches it"
    return None


def _is_wildcard(chunk: str) -> bool:
    """A key expression chunk that matches more than itself: *, ** or a $* DSL chunk."""
    return "*" in chunk or "$" in chunk


def strip_prefix(key: str, prefix: str) -> str:
    """``starnet/det/site-a/cam3`` with prefix ``starnet/det`` -> ``site-a/cam3``; a key that
    does not continue the prefix (``starnet/det`` itself, which ``starnet/det/**`` matches) ->
    "", which names no scene or instance."""
    return key[len(prefix) + 1 :] if key.startswith(prefix + "/") else ""


# A scene name's length: it is in every key, log line, status entry and ROS 2 topic of its
# scene (a 20,000-character name was taken and published on before).
MAX_SCENE_BYTES = 256
# Unicode's control characters (category Cc: C0, DEL, C1), searched in C: scene_error runs on
# Zenoh's thread for every frame.
_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f]")


def scene_error(scene: str) -> str | None:
    """Why ``scene`` cannot name a scene, or None. A scene is a concrete key: a put on
    ``starnet/det/*`` reaches the daemon with its wildcard, and a scene named ``*`` would
    publish on ``starnet/pred/*``, which every scene's subscribers and queries match."""
    if not scene:
        return "is empty"
    if len(scene.encode("utf-8", "surrogatepass")) > MAX_SCENE_BYTES:
        return f"is over {MAX_SCENE_BYTES} UTF-8 bytes"
    if _CONTROL.search(scene):
        return "has a control character (a newline, a tab...)"
    for chunk in scene.split("/"):
        if not chunk:
            return "has an empty chunk (a '/' at an end, or '//'): no key has one"
        if _is_wildcard(chunk):
            return f"chunk {chunk!r} is a wildcard: a scene is one concrete key"
    return verbatim_chunk(scene)


def _ros_name_error(name: str, *, absolute_ok: bool, relative_ok: bool) -> str | None:
    """Why ``name`` is not a ROS 2 name (design.ros2.org "Topic and Service names"), or None.

    Tokens are ASCII letters, digits and '_', not starting with a digit, with no '__'; '/'
    separates tokens; a "{scene}" placeholder counts as a token.
    """
    if not name:
        return "is empty"
    if name.startswith("/") and not absolute_ok:
        return "must be relative (no leading '/')"
    if not name.startswith("/") and not relative_ok:
        return "must be absolute (start with '/')"
    if name == "/":
        return None
    if name.endswith("/") or "//" in name:
        return "has an empty token ('//' or a trailing '/')"
    for token in name.strip("/").split("/"):
        token = token.replace("{scene}", "scene")
        if token[0].isdigit() or "__" in token:
            return f"token {token!r} starts with a digit or holds '__'"
        if not all(c.isascii() and (c.isalnum() or c == "_") for c in token):
            return f"token {token!r} holds a character other than A-Z, a-z, 0-9 and '_'"
    return None


@dataclass(frozen=True)
class Ros2Config:
    """Speaking ROS 2 through rmw_zenoh (starnetd/ros2; deploy/ros2.md says how to deploy it).

    Topic templates hold ``{scene}``, replaced by the scene's ROS name: ``scene_topics``
    entries ``"<scene>=<ros name>"`` first, else the scene itself if it is a ROS name, else
    the scene with every character ROS names do not allow turned into '_' and a suffix of its
    own (``site-a/cam3`` -> ``site_a/cam3_<8 hex digits>``: ros2/naming.py). A template
    without a leading '/' is relative to ``namespace``, as in ROS.
    """

    enabled: bool = False
    # which rmw_zenoh the robot runs: it decides the type hash in keys and tokens
    # (humble: "TypeHashNotSupported"; jazzy: RIHS01 hashes)
    distro: str = _range("jazzy", choices=("humble", "jazzy"))
    domain_id: int = _range(0, min=0, max=232)  # ROS_DOMAIN_ID of the robot
    namespace: str = "/"  # the node's namespace, e.g. "/robot1"
    node_name: str = "starnetd"  # a fleet member's: <node_name>_<instance> (naming.py)
    enclave: str = "/"  # SROS enclave; "/" = none
    frame_id: str = "map"  # header.frame_id when the detections name no frame
    markers_topic: str = "starnet/{scene}/markers"  # visualization_msgs/MarkerArray, for RViz
    # trajectory_msgs/MultiDOFJointTrajectory, for planners (mean paths, one joint per track)
    planner_topic: str = "starnet/{scene}/predicted_paths"
    people_topic: str = "starnet/{scene}/people"  # tf2_msgs/TFMessage in, one per tracked person
    people_scenes: tuple[str, ...] = ()  # scenes whose people_topic is subscribed
    scene_topics: tuple[str, ...] = ()  # "<scene>=<ros name>" overrides, e.g. "site-a/cam3=lab"
    # markers expire this long after RViz receives them: longer than a tick, so they do not
    # flicker, short enough that a track the daemon dropped disappears by itself
    marker_lifetime_s: float = _range(1.0, min=0.001, max=3600.0)  # 0 in RViz: forever
    samples_drawn: int = _range(5, min=0, max=100)  # sample paths drawn per track (<= K)
    qos_depth: int = _range(10, min=1, max=10_000)  # KEEP_LAST depth advertised in the tokens
    # Jazzy <= 0.2.3 and Humble <= 0.1.1 of rmw_zenoh used a string-keyed attachment; later
    # releases (rmw_zenoh PR #601, April 2025) use the 33-byte positional one
    legacy_attachment: bool = False

    def __post_init__(self):
        _validate(self)
        checks = [
            ("namespace", self.namespace, True, False),
            ("enclave", self.enclave, True, False),
        ]
        checks += [("node_name", self.node_name, False, True)]
        checks += [
            (f.name, getattr(self, f.name), True, True)
            for f in fields(self)
            if f.name.endswith("_topic")
        ]
        for name, value, absolute_ok, relative_ok in checks:
            why = _ros_name_error(value, absolute_ok=absolute_ok, relative_ok=relative_ok)
            if why is None and name == "node_name" and "/" in value:
                why = "must be one token (no '/')"
            if why is None and name.endswith("_topic") and value.count("{scene}") != 1:
                why = "must hold {scene} once (each scene gets its own topic)"
            if why is not None:
                raise ConfigError(f"{name} = {value!r}: {why}")
        for scene in self.people_scenes:
            if (why := scene_error(scene)) is not None:
                raise ConfigError(f"people_scenes: {scene!r} {why}")
        if len(set(self.people_scenes)) < len(self.people_scenes):
            raise ConfigError(f"people_scenes: a scene is named twice in {self.people_scenes}")
        for entry in self.scene_topics:
            scene, sep, ros_name = entry.partition("=")
            why = _ros_name_error(ros_name, absolute_ok=False, relative_ok=True) if sep else None
            if not sep or not scene or why is not None:
                raise ConfigError(
                    f"scene_topics: {entry!r}: expected '<scene>=<relative ROS name>'"
                    + (f" (the name {why})" if why else "")
                )
        pairs = [entry.split("=", 1) for entry in self.scene_topics]
        for what, values in (("scene", [p[0] for p in pairs]), ("ROS name", [p[1] for p in pairs])):
            if len(set(values)) < len(values):  # last-wins, or two scenes on one topic
                twice = next(v for v in values if values.count(v) > 1)
                raise ConfigError(f"scene_topics: the {what} {twice!r} is given twice")

    @property
    def scene_names(self) -> dict[str, str]:
        """``scene_topics`` as {scene: ROS name}."""
        return dict(entry.split("=", 1) for entry in self.scene_topics)


@dataclass(frozen=True)
class FleetConfig:
    """Daemons started with the same fleet name share the scenes (serve/fleet.py)."""

    name: str = ""  # "" = no fleet: this daemon serves every scene it receives
    weight: float = _range(1.0, min=1e-3, max=1e3)  # this member's share, relative
    # a member that loses a scene serves it until the new owner took it, at most this long
    # (a member that stops waits this long first: keep it + shutdown_timeout_s + 0.5 below the
    # service manager's stop timeout, 5 s in deploy/starnetd.service)
    handover_timeout_s: float = _range(2.0, above=0, max=10.0)
    # scenes whose recent frames a member keeps for a takeover (all the fleet's scenes reach
    # every member, so this is the fleet's size, not one member's max_scenes)
    standby_scenes: int = _range(4096, min=1)
    # ... and at most this much memory of their frames (MiB; about 1 KiB per 10-track frame)
    standby_mib: int = _range(1024, min=1, max=1 << 20)

    def __post_init__(self):
        _validate(self)
        if self.name and not all(c.isalnum() or c in "-_." for c in self.name):
            raise ConfigError(
                f"name = {self.name!r}: expected letters, digits, '-', '_' or '.' (one key chunk)"
            )


@dataclass(frozen=True)
class DaemonConfig:
    model_path: str = "models/best.pt"
    instance: str = ""  # "" = <hostname>-<pid>
    engine: EngineConfig = field(default_factory=EngineConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    keys: KeysConfig = field(default_factory=KeysConfig)
    ros2: Ros2Config = field(default_factory=Ros2Config)  # off unless [ros2] enabled = true
    fleet: FleetConfig = field(default_factory=FleetConfig)  # off unless [fleet] name is set
    # larger detection payloads are rejected in the Zenoh callback, before they are copied
    max_message_bytes: int = _range(1 << 20, min=64)
    # scenes held at once (split evenly between the workers); a new scene beyond them evicts
    # the scene that has been idle longest
    max_scenes: int = _range(256, min=1)
    # frames and bytes waiting for the workers, all scenes together (split between them)
    inbox_frames: int = _range(4096, min=1)
    inbox_bytes: int = _range(64 << 20, min=1 << 16)
    scene_idle_s: float = _range(60.0, above=0)  # a scene with no frames this long is forgotten
    # key expressions a scene name must match (e.g. "site-a/**"); empty: every scene
    allowed_scenes: tuple[str, ...] = ()
    # frames per second one scene may send (a burst of one second's worth is allowed); 0: off
    max_scene_rate_hz: float = _range(100.0, min=0)
    # Replays and tests: every frame decoded and a full inbox blocks Zenoh's delivery (so the
    # publisher, with BLOCK congestion control) instead of refusing frames; no rate limit. A
    # live tracker wants the default: stay current, skip stale decodes, never stall the bus.
    lossless: bool = False
    log_every_s: float = _range(10.0, above=0)  # rate limit of per-reason log lines
    shutdown_timeout_s: float = _range(2.0, above=0, max=3600.0)
    # a worker with work that makes no progress this long: the daemon withdraws its token and
    # exits with EXIT_WORKER, for systemd or compose to restart it
    stall_timeout_s: float = _range(30.0, min=0.5)
    # a prediction query's reply: at most this many scenes and bytes (then an error reply says so)
    max_query_scenes: int = _range(64, min=1)
    max_query_bytes: int = _range(16 << 20, min=1 << 10)
    # Intra-op threads of each worker. 1 by default: at tens of tracks a step is too small to
    # split, and spinning OpenMP threads on a busy host cost far more than they give.
    torch_threads: int = _range(1, min=1, max=1024)
    # Inference workers, each owning the scenes hashed to it (daemon.worker_of): a slow scene
    # delays only the scenes of its own worker. workers x torch_threads should not exceed the
    # cores. Which split of the cores sustains more tracks is measured by `starnetd bench`
    # (capacity_by_split); on our 2-core machine the two splits tied.
    workers: int = _range(1, min=1, max=1024)
    # Scenes pinned to a worker, "<key expression>=<worker index>": the first pin that
    # includes a scene decides, and the other scenes are hashed over the workers no pin names
    # (over all of them where every one is named). The worker does not preempt a tick, so a
    # small scene beside a large one waits for its ticks (`starnetd bench --neighbours`):
    # ["plaza/**=0"] with workers = 2 keeps the plaza's cameras off every other scene's worker.
    # Each worker still holds max_scenes / workers scenes (and its part of the inbox).
    worker_scenes: tuple[str, ...] = ()
    # With torch_threads > 1: a worker that has ticked nothing for cold_after_s finds its other
    # threads' cores asleep, and waking them is slow on a VM (measured here, 2 vCPUs: the first
    # two parallel ops after 0.4 s idle took 7 and 4 ms, against 0.02 each back to back). Such
    # a cold tick of fewer than cold_one_thread_below tracks runs on one thread (models/best.pt
    # at 2.5 Hz: 10 tracks 3.5 ms on one thread against 11.6 on two, 50 tracks 9.8 against
    # 17.0, 100 about even); a busy worker's ticks use every thread. 0 turns this off.
    cold_after_s: float = _range(0.05, min=0)
    cold_one_thread_below: int = _range(100, min=0)
    # With torch_threads > 1 and native kernels: from keep_warm_s before the next frame of a
    # scene of keep_warm_tracks tracks or more is due (its frames' mean interval after the
    # last; scenes faster than every 4 keep_warm_s are left out) until keep_warm_s after, an
    # idle worker keeps its threads' cores awake (empty parallel regions, both cores busy
    # meanwhile) instead of letting them sleep. Measured, models/best.pt, 100 tracks at 2.5 Hz,
    # 2 threads, through the daemon: the tick 14 ms against 24 (7.4 back to back). 0 turns
    # this off.
    keep_warm_s: float = _range(0.015, min=0)
    keep_warm_tracks: int = _range(100, min=1)
    # With torch_threads > 1 and native kernels: between a worker's ticks, its OpenMP helper
    # threads run at SCHED_IDLE (their ticks at the normal policy), so that Zenoh's threads take
    # a core that a helper spins on after a tick (libgomp's spin) or during keep-warm at once,
    # not after the scheduler's slice. Needs the right to set a thread back (RLIMIT_NICE >= 20
    # at nice 0, or CAP_SYS_NICE; status says whether it applies). A helper that refuses a
    # policy turns it off for its worker (which moves to one thread if a helper may stay idle).
    # Measured by `starnetd bench --setting "helpers_sched_idle = false" --setting ""
    # --tracks 100 --runs 3` (2 threads, 2.5 Hz): end to end p50 13.2-15.4 ms against
    # 18.0-18.7 off, p99 26.8-30.9 against 39.8-52.1.
    helpers_sched_idle: bool = True
    # Freed memory (MiB) the process keeps mapped, glibc's malloc serving every allocation
    # under 32 MiB from its heap (engine.cpu.keep_freed_heap): a tick's buffers then reuse
    # pages instead of faulting them in afresh each tick (`starnetd bench --setting`, 100 tracks
    # at 2.5 Hz: 700-1,200 minor faults a tick with glibc's defaults, about 125 with this). 0
    # keeps glibc's defaults.
    heap_keep_mb: int = _range(256, min=0, max=2047)
    # Prediction tiers offered, each on its own key; a tier is encoded only on ticks when
    # someone subscribes to it (publisher matching status). Queries answer from any tier.
    tiers: tuple[str, ...] = PREDICTION_TIERS
    # A new publisher learns of its subscribers asynchronously: this long after it is declared,
    # a tier is published even though no subscriber seems to match (a scene's first ticks).
    matching_warmup_s: float = _range(2.0, min=0)

    def __post_init__(self):
        _validate(self)
        unknown = [t for t in self.tiers if t not in PREDICTION_TIERS]
        if unknown or not self.tiers:
            raise ConfigError(
                f"tiers = {list(self.tiers)!r}: expected a non-empty list of "
                f"{', '.join(PREDICTION_TIERS)}"
            )
        if self.inbox_frames < self.workers or self.max_scenes < self.workers:
            raise ConfigError(
                f"inbox_frames = {self.inbox_frames}, max_scenes = "
                f"{self.max_scenes}: expected each >= workers ({self.workers})"
            )
        for pattern in self.allowed_scenes:
            if not pattern or pattern.startswith("/") or pattern.endswith("/"):
                raise ConfigError(f"allowed_scenes: {pattern!r} is not a key expression")
        for pattern, worker in self.worker_pins:
            if not pattern or pattern.startswith("/") or pattern.endswith("/"):
                raise ConfigError(f"worker_scenes: {pattern!r} is not a key expression")
            if not 0 <= worker < self.workers:
                raise ConfigError(
                    f"worker_scenes: {pattern}={worker}: expected a worker index below "
                    f"workers ({self.workers})"
                )

    @property
    def worker_pins(self) -> list[tuple[str, int]]:
        """worker_scenes as (key expression, worker) pairs; ConfigError for an entry that is
        not "<key expression>=<integer>"."""
        pins = []
        for entry in self.worker_scenes:
            pattern, sep, worker = entry.rpartition("=")
            if not sep or not worker.strip().isdecimal() or not worker.strip().isascii():
                raise ConfigError(
                    f"worker_scenes: {entry!r}: expected '<key expression>=<worker index>'"
                )
            pins.append((pattern.strip(), int(worker)))
        return pins


def _build(cls, values: dict, where: str):
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
        )
    kwargs = {}
    for name, value in values.items():
        sub = _SECTIONS.get((cls, name))
        if sub is not None:
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: {name} = {value!r}: expected a [{name}] table")
            value = _build(sub, value, f"{where} [{name}]")
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc


_SECTIONS = {
    (DaemonConfig, "engine"): EngineConfig,
    (DaemonConfig, "zenoh"): ZenohConfig,
    (DaemonConfig, "keys"): KeysConfig,
    (DaemonConfig, "ros2"): Ros2Config,
    (DaemonConfig, "fleet"): FleetConfig,
}


def load_daemon_config(path: str | None = None) -> DaemonConfig:
    """DaemonConfig from a TOML file (top-level keys and its tables: [engine], [zenoh],
    [keys], [ros2], [fleet])."""
    if not path:
        return DaemonConfig()
    import tomllib

    try:
        with open(path, "rb") as f:
            values = tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"config file {path!r}: {exc.strerror}") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:  # TOML is UTF-8
        raise ConfigError(f"config file {path!r}: {exc}") from exc
    return _build(DaemonConfig, values, str(path))


def to_toml(cfg: DaemonConfig) -> str:
    """The config as a TOML document that ``load_daemon_config`` reads back to the same value."""

    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            # JSON's string escapes are TOML's (\n, \t, \uXXXX); it leaves DEL raw, TOML does not
            return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
        return "[" + ", ".join(value(x) for x in v) + "]"

    top, tables = [], []
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        if is_dataclass(v):
            rows = [
                f"{g.name} = {value(getattr(v, g.name))}"
                for g in fields(v)
                if getattr(v, g.name) is not None
            ]
            tables.append(f"\n[{f.name}]\n" + "\n".join(rows))
        elif v is not None:
            top.append(f"{f.name} = {value(v)}")
    return "\n".join(top) + "\n" + "\n".join(tables) + "\n"
