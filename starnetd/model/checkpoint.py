"""Checkpoints: plain tensors and primitives only, loaded with ``weights_only=True``."""

from __future__ import annotations

import hashlib
import io
import os
import zipfile
from pathlib import Path

import torch

from starnetd.config import ConfigError, EngineConfig, ModelConfig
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
    """The checkpoint's payload, plus ``sha256`` of the bytes read; raises CheckpointError for
    anything but a well-formed one."""
    path = Path(path)
    name = repr(str(path))
    try:
        raw = path.read_bytes()  # once: what is hashed is what is loaded
    except OSError as exc:
        reason = "does not exist" if not path.exists() else f"cannot be read: {exc.strerror}"
        raise CheckpointError(f"model file {name} {reason}") from exc
    if not zipfile.is_zipfile(io.BytesIO(raw)):  # torch.save writes a zip archive
        what = (
            "is truncated or corrupt (a zip archive without its end)"
            if raw.startswith(b"PK\x03\x04")
            else f"is not a checkpoint (torch.save's zip archive): it starts {raw[:8]!r}"
        )
        raise CheckpointError(f"model file {name} {what}")
    try:
        payload = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as exc:  # objects other than tensors and primitives, or a corrupt archive
        # torch's message is a page that suggests weights_only=False; its last line says why
        why = next(
            (line.strip() for line in str(exc).splitlines() if "WeightsUnpickler" in line),
            str(exc),
        )
        raise CheckpointError(f"model file {name} cannot be loaded safely: {why}") from exc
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
    try:  # the engine runs at the checkpoint's time base: it must be one the engine accepts
        EngineConfig(dt_s=payload["dt_s"], obs_len=payload["obs_len"], pred_len=payload["pred_len"])
    except ConfigError as exc:
        raise CheckpointError(f"model file {name}: metadata: {exc}") from exc
    if not isinstance(payload.get("train_sets", []), list):
        raise CheckpointError(f"model file {name}: metadata 'train_sets' is not a list")
    payload["sha256"] = hashlib.sha256(raw).hexdigest()
    return payload


def load_model(path: str | os.PathLike) -> tuple[StarNet, dict]:
    """-> (model in eval mode, checkpoint metadata without the weights, with ``sha256``).

    Every way a file can fail (missing, truncated, pickled objects, foreign format, missing or
    invalid metadata, an invalid model config, missing or extra weights, wrong shapes, a dtype
    other than float32) is a CheckpointError, so the daemon exits with EXIT_MODEL and is not
    restarted into the same failure.
    """
    payload = read_checkpoint(path)
    name = repr(str(path))
    try:
        cfg = ModelConfig.from_dict(payload["model_config"])
    except (TypeError, ValueError) as exc:  # ConfigError is a ValueError
        raise CheckpointError(f"model file {name}: model_config: {exc}") from exc
    state = payload["state_dict"]
    for key, tensor in state.items():
        if not isinstance(key, str):
            raise CheckpointError(f"model file {name}: weight name {key!r} is not a string")
        if not isinstance(tensor, torch.Tensor) or tensor.dtype != torch.float32:
            what = tensor.dtype if isinstance(tensor, torch.Tensor) else type(tensor).__name__
            raise CheckpointError(f"model file {name}: weight {key!r} is {what}; expected float32")
    model = StarNet(cfg)  # ModelConfig bounds the sizes: this allocation is small
    try:
        model.load_state_dict(state)  # strict: missing, unexpected and misshapen keys all fail
    except (RuntimeError, TypeError, ValueError) as exc:
        raise CheckpointError(f"model file {name} does not fit {cfg}: {exc}") from exc
    if payload["parameters"] != model.count_parameters():
        raise CheckpointError(
            f"model file {name}: metadata says {payload['parameters']} "
            f"parameters, the weights have {model.count_parameters()}"
        )
    model.eval()
    meta = {k: v for k, v in payload.items() if k != "state_dict"}
    return model, meta
