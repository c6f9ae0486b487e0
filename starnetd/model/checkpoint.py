"""Checkpoints: plain tensors and primitives only, loaded with ``weights_only=True``."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from starnetd.config import ModelConfig
from starnetd.model.starnet import StarNet

FORMAT = "starnetd-checkpoint/1"
# The one normalisation this code implements (model/starnet.py); stored so a reader can check it.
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


# Metadata every deployable checkpoint carries, with the type it must have.
REQUIRED_META = {
    "dt_s": float,
    "obs_len": int,
    "pred_len": int,
    "parameters": int,
    "model_config": dict,
    "state_dict": dict,
}


def read_checkpoint(path: str | os.PathLike) -> dict:
    """The checkpoint's payload; raises CheckpointError for anything but a well-formed one."""
    path = Path(path)
    name = repr(str(path))
    if not path.is_file():
        raise CheckpointError(f"model file {name} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # unpickling refused, truncated or corrupt file: say which
        raise CheckpointError(f"model file {name} cannot be loaded safely: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"model file {name} is not a {FORMAT} checkpoint")
    if payload.get("normalisation") != NORMALISATION:
        raise CheckpointError(
            f"model file {name} uses normalisation "
            f"{payload.get('normalisation')!r}; this build implements {NORMALISATION!r}"
        )
    for key, kind in REQUIRED_META.items():
        value = payload.get(key)
        if kind in (int, float):
            number = int if kind is int else (int, float)
            ok = isinstance(value, number) and not isinstance(value, bool) and value > 0
        else:
            ok = isinstance(value, kind)
        if not ok:
            raise CheckpointError(
                f"model file {name}: metadata {key!r} is {value!r}; "
                f"expected {'a positive ' if kind in (int, float) else 'a '}"
                f"{kind.__name__}"
            )
    return payload


def load_model(path: str | os.PathLike) -> tuple[StarNet, dict]:
    """-> (model in eval mode, checkpoint metadata without the weights).

    Every way a file can fail (missing, truncated, pickled objects, foreign format, missing
    metadata, an invalid model config, missing or extra weights, wrong shapes, a dtype other
    than float32) is a CheckpointError, so the daemon exits with EXIT_MODEL and is not
    restarted into the same failure.
    """
    payload = read_checkpoint(path)
    name = repr(str(path))
    try:
        cfg = ModelConfig.from_dict(payload["model_config"])
    except (TypeError, ValueError) as exc:  # ConfigError is a ValueError
        raise CheckpointError(f"model file {name}: model_config: {exc}") from exc
    model = StarNet(cfg)
    state = payload["state_dict"]
    for key, tensor in state.items():
        if not isinstance(tensor, torch.Tensor) or tensor.dtype != torch.float32:
            what = tensor.dtype if isinstance(tensor, torch.Tensor) else type(tensor).__name__
            raise CheckpointError(f"model file {name}: weight {key!r} is {what}; expected float32")
    try:
        model.load_state_dict(state)  # strict: missing, unexpected and misshapen keys all fail
    except RuntimeError as exc:
        raise CheckpointError(f"model file {name} does not fit {cfg}: {exc}") from exc
    if payload["parameters"] != model.count_parameters():
        raise CheckpointError(
            f"model file {name}: metadata says {payload['parameters']} "
            f"parameters, the weights have {model.count_parameters()}"
        )
    model.eval()
    meta = {k: v for k, v in payload.items() if k != "state_dict"}
    return model, meta
