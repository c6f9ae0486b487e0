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
