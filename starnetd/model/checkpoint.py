"""Checkpoints: plain tensors and primitives only, loaded with ``weights_only=True``."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from starnetd.config import ModelConfig
from starnetd.model.starnet import StarNet

FORMAT = "starnetd-checkpoint/1"
# The one normalisation this code implements (see model.py); stored so a reader can check it.
NORMALISATION = "stream-start-centroid"


class CheckpointError(ValueError):
    """A checkpoint file is missing, unsafe, or not a starnetd checkpoint."""


def save_model(path: str | os.PathLike, model: StarNet, **meta) -> None:
    payload = {
        "format": FORMAT,
        "model_config": model.cfg.to_dict(),
        "normalisation": NORMALISATION,
        "parameters": model.count_parameters(),
        "state_dict": model.state_dict(),
        **meta,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)  # atomic: a stop mid-write never leaves a half checkpoint


def read_checkpoint(path: str | os.PathLike) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"model file {str(path)!r} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # unpickling refused or corrupt file: say which
        raise CheckpointError(f"model file {str(path)!r} cannot be loaded safely: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"model file {str(path)!r} is not a {FORMAT} checkpoint")
    if payload.get("normalisation") != NORMALISATION:
        raise CheckpointError(f"model file {str(path)!r} uses normalisation "
                              f"{payload.get('normalisation')!r}; this build implements {NORMALISATION!r}")
    return payload


def load_model(path: str | os.PathLike) -> tuple[StarNet, dict]:
    """-> (model in eval mode, checkpoint metadata without the weights)."""
    payload = read_checkpoint(path)
    model = StarNet(ModelConfig.from_dict(payload["model_config"]))
    model.load_state_dict(payload["state_dict"])
    model.eval()
    meta = {k: v for k, v in payload.items() if k != "state_dict"}
    return model, meta
