"""Training with the variety (best-of-K) loss, random rotations and early stopping on val ADE;
a model with learned hypotheses trains them winner-takes-all and their weights
(``hypothesis_loss``).

Resumable: every epoch writes ``<run_dir>/last.pt`` (model, optimiser, RNG states, history), so a
session stopped at any moment loses at most one epoch; the best-validation model is written to
``out`` as a deployable checkpoint.
"""

from __future__ import annotations

import fcntl
import logging
import math
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from starnetd.config import ModelConfig, TrainConfig
from starnetd.engine.cpu import cpu_description
from starnetd.model.checkpoint import load_model, save_model
from starnetd.model.starnet import StarNet
from starnetd.research import data
from starnetd.research.batch import collate, rotation_matrices
from starnetd.research.evaluate import evaluate_windows, model_predictor

log = logging.getLogger(__name__)


def variety_loss(pred: torch.Tensor, batch, mode: str) -> torch.Tensor:
    """Best-of-K loss over target agents. pred [K, T, A, 2].

    "agent": mean over targets of min_k ADE (what the per-agent metric scores).
    "scene": eq. 10 as printed: per window, min_k of the squared error summed over its targets.
    """
    tgt = batch.target
    pred_len = pred.shape[1]
    diff = pred[:, :, tgt] - batch.future[:pred_len, tgt]  # [K, T, At, 2]
    if mode == "agent":
        ade = torch.linalg.vector_norm(diff, dim=-1).mean(1)  # [K, At]
        return ade.min(0).values.mean()
    if mode == "scene":
        sq = diff.pow(2).sum(-1).sum(1)  # [K, At]
        per_window = sq.new_zeros(sq.shape[0], batch.num_windows)
        per_window.index_add_(1, batch.agent_window[tgt], sq)  # [K, B]
        return per_window.min(0).values.sum() / (tgt.sum() * pred_len)
    raise ValueError(f"unknown loss {mode!r}; expected 'agent' or 'scene'")


def hypothesis_loss(
    pred: torch.Tensor, logits: torch.Tensor, batch, relax: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Relaxed winner-takes-all over K learned hypotheses, and their weights' cross-entropy.

    pred [K, T, A, 2], logits [A, K] (``StarNet.hypothesis_logits``). Per target agent the
    winner is the hypothesis of least ADE; it gets (1 - relax) of the trajectory loss, the
    mean over all K the rest. The weight head learns to give the winner the most probability
    (its input is detached, and train() clips its gradients apart: this term trains the head
    alone). -> (trajectory, ranking); the loss trained is their sum.
    """
    tgt = batch.target
    diff = pred[:, :, tgt] - batch.future[: pred.shape[1], tgt]  # [K, T, At, 2]
    ade = torch.linalg.vector_norm(diff, dim=-1).mean(1)  # [K, At]
    best, winner = ade.min(0)  # [At], [At]
    trajectory = (1 - relax) * best.mean() + relax * ade.mean()
    return trajectory, torch.nn.functional.cross_entropy(logits[tgt], winner)


def _load_windows(root: Path, cfg: TrainConfig, split: str) -> list[data.Recording]:
    return data.load_split(root, list(cfg.datasets), split, exclude_scenes=cfg.exclude_scenes)


def train(cfg: TrainConfig, data_root, out: Path, run_dir: Path, progress: bool = True) -> dict:
    """Train (or resume) one model; returns the final validation metrics of the best model.

    One process at a time per run dir (a lock file): two resuming one last.pt would each
    overwrite the other's epochs."""
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"another process is training {run_dir}") from None
        return _train(cfg, data_root, out, run_dir, progress)


def _train(cfg: TrainConfig, data_root, out: Path, run_dir: Path, progress: bool) -> dict:
    torch.set_num_threads(cfg.threads)
    root = data.resolve_data_root(data_root)
    train_recs = _load_windows(root, cfg, "train")
    val_recs = _load_windows(root, cfg, "val")
    by_len = {
        n: data.training_windows(train_recs, n, cfg.pred_len, cfg.min_obs)
        for n in range(cfg.min_obs, cfg.obs_len + 1)
    }
    val_windows = data.windows(val_recs, cfg.obs_len, cfg.pred_len, cfg.min_obs)
    log.info(
        "train windows by obs_len: %s; val windows: %d",
        {n: len(w) for n, w in by_len.items()},
        len(val_windows),
    )

    torch.manual_seed(cfg.seed)
    model = StarNet(cfg.model)
    if cfg.init_from:
        _init_from(model, Path(cfg.init_from), freeze=cfg.freeze_init)
    optim = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    trained = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    clip_groups = [
        group
        for group in (
            [p for n, p in trained if not n.startswith(WEIGHT_HEAD)],
            [p for n, p in trained if n.startswith(WEIGHT_HEAD)],
        )
        if group
    ]
    rng = np.random.default_rng(cfg.seed)
    drop_rng = np.random.default_rng(cfg.seed + 1)  # interaction dropout only
    state = {
        "epoch": 0,
        "best_ade": math.inf,
        "best_epoch": -1,
        "history": [],
        "seconds": 0.0,
        "bad_epochs": 0,
    }
    last = run_dir / "last.pt"
    if last.is_file():
        saved = torch.load(last, map_location="cpu", weights_only=True)
        if _identity(saved["train_config"]) != _identity(_config_dict(cfg)):
            raise ValueError(
                f"{last} was written with another training config; use a new --run-dir or delete it"
            )
        model.load_state_dict(saved["model"])
        optim.load_state_dict(saved["optim"])
        torch.set_rng_state(saved["torch_rng"])
        rng.bit_generator.state = saved["numpy_rng"]
        if "drop_rng" in saved:  # absent from runs written before interaction dropout
            drop_rng.bit_generator.state = saved["drop_rng"]
        state = saved["state"]
        log.info(
            "resumed %s at epoch %d (best val ADE %.4f)", last, state["epoch"], state["best_ade"]
        )
    log.info("model: %d parameters", model.count_parameters())

    def save_best(val: dict) -> None:
        save_model(
            out,
            model,
            dt_s=data.DT_S,
            obs_len=cfg.obs_len,
            pred_len=cfg.pred_len,
            min_obs=cfg.min_obs,
            train_sets=list(cfg.datasets),
            train_files=sorted(r.name for r in train_recs),
            learned_from=learned_from(train_recs, cfg.init_from),
            val_metrics=val,
            epoch=state["epoch"],
            train_config=_config_dict(cfg),
            trained_on=trained_on(state["history"], cfg.init_from),
        )

    def validate() -> dict:
        model.eval()
        return evaluate_windows(
            val_windows, model_predictor(model, seed=0), cfg.samples, cfg.pred_len, progress=False
        )

    if cfg.init_from and not state["history"]:
        # The initial model is a candidate too: stage two ends no worse on validation than
        # the model it started from (with freeze_init and a zero-initialised interaction
        # that is exactly the init checkpoint's model).
        val = validate()
        state.update(best_ade=val["ade"], best_epoch=0, best_val=val)
        state["history"].append(
            {"epoch": 0, "loss": None, "val_ade": val["ade"], "val_fde": val["fde"], "seconds": 0}
        )
        log.info("epoch 0 (from %s): val ADE %.4f FDE %.4f", cfg.init_from, val["ade"], val["fde"])
        save_best(val)

    # The budget is CPU time (this process, all its threads), not wall time: a run sharing the
    # machine with others gets the same work done, only later. Runs written before count their
    # wall seconds as CPU seconds.
    started, cpu_started = time.monotonic(), time.process_time()
    spent_before = state["seconds"]
    cpu_before = state.get("cpu_seconds", state["seconds"])
    full_len = by_len[cfg.obs_len]
    batches_per_epoch = max(1, len(full_len) // cfg.batch_windows)
    while True:
        spent = cpu_before + time.process_time() - cpu_started
        reason = stop_reason(state, cfg.max_epochs, cfg.patience, cfg.max_minutes, spent)
        if reason is not None:
            log.info("stopping: %s (a resume with the same command stops here too)", reason)
            break
        epoch_start, epoch_cpu = time.monotonic(), time.process_time()
        for group in optim.param_groups:
            group["lr"] = learning_rate(cfg, state["epoch"])
        model.train()
        orders = {n: rng.permutation(len(w)) for n, w in by_len.items()}
        cursor = {n: 0 for n in by_len}
        bar = tqdm(
            range(batches_per_epoch),
            desc=f"epoch {state['epoch'] + 1}",
            disable=not progress,
            leave=False,
            unit="batch",
        )
        running = 0.0
        for i in bar:
            n = (
                cfg.obs_len
                if rng.random() < cfg.full_history_fraction
                else int(rng.integers(cfg.min_obs, cfg.obs_len))
            )
            pool = by_len[n]
            if cursor[n] + cfg.batch_windows > len(pool):
                orders[n], cursor[n] = rng.permutation(len(pool)), 0
            idx = orders[n][cursor[n] : cursor[n] + cfg.batch_windows]
            cursor[n] += len(idx)
            group = [pool[j] for j in idx]
            if cfg.dilate_prob > 0 and cfg.dilate_max > 1:
                spread = rng.random(len(group)) < cfg.dilate_prob
                factor = np.exp(rng.uniform(0, np.log(cfg.dilate_max), len(group)))
                group = [
                    data.dilate_window(w, f) if d else w
                    for w, f, d in zip(group, factor, spread, strict=True)
                ]
            if cfg.scale_prob > 0 and cfg.scale_max > 1:
                scaled = rng.random(len(group)) < cfg.scale_prob
                factor = np.exp(
                    rng.uniform(-np.log(cfg.scale_max), np.log(cfg.scale_max), len(group))
                )
                group = [
                    data.scale_window(w, f) if d else w
                    for w, f, d in zip(group, factor, scaled, strict=True)
                ]
            batch = collate(group, rotation_matrices(rng.uniform(0, 2 * np.pi, len(group))))
            if cfg.interaction_dropout > 0:
                keep = drop_rng.random(len(group)) >= cfg.interaction_dropout  # per window
                batch.feature_keep = torch.from_numpy(keep.astype(np.float32))[batch.agent_window]
            agents = batch.agent_ped.shape[0]
            if cfg.model.hypotheses:
                encoded = model.encode(batch)
                pred = encoded.decode(model.rollout, model.hypothesis_latent(agents), cfg.pred_len)
                logits = model.hypothesis_logits(encoded.enc_state[0])
                loss = sum(hypothesis_loss(pred, logits, batch, cfg.hypothesis_relax))
            else:
                z = torch.randn(cfg.samples, agents, cfg.model.noise_dim)
                loss = variety_loss(model(batch, z, cfg.pred_len), batch, cfg.loss)
            optim.zero_grad()
            loss.backward()
            # apart: the weights' cross-entropy (log K at first) must not shrink the
            # trajectories' step through a shared norm
            for group in clip_groups:
                torch.nn.utils.clip_grad_norm_(group, cfg.grad_clip)
            optim.step()
            running = 0.98 * running + 0.02 * loss.item() if i else loss.item()
            bar.set_postfix(loss=f"{running:.4f}")
        bar.close()
        state["epoch"] += 1
        val = validate()
        epoch_s, epoch_cpu_s = time.monotonic() - epoch_start, time.process_time() - epoch_cpu
        state["history"].append(
            {
                "epoch": state["epoch"],
                "loss": running,
                "val_ade": val["ade"],
                "val_fde": val["fde"],
                "seconds": epoch_s,
                "cpu_seconds": epoch_cpu_s,
                "lr": learning_rate(cfg, state["epoch"] - 1),
                "cpu": cpu_description(),  # what the epoch's CPU seconds bought
                # the most probable hypothesis alone (learned hypotheses): is the head learning?
                **{k: val[k] for k in ("ade_top1", "fde_top1") if k in val},
            }
        )
        improved = val["ade"] < state["best_ade"]
        if improved:
            state.update(best_ade=val["ade"], best_epoch=state["epoch"], bad_epochs=0)
            state["best_val"] = val
        else:
            state["bad_epochs"] += 1
        state["seconds"] = spent_before + time.monotonic() - started
        state["cpu_seconds"] = cpu_before + time.process_time() - cpu_started
        log.info(
            "epoch %d: loss %.4f, val ADE %.4f FDE %.4f (%s), %.1f s",
            state["epoch"],
            running,
            val["ade"],
            val["fde"],
            "best" if improved else f"{state['bad_epochs']} without gain",
            epoch_s,
        )
        if improved:
            save_best(val)
        torch.save(
            {
                "model": model.state_dict(),
                "optim": optim.state_dict(),
                "torch_rng": torch.get_rng_state(),
                "numpy_rng": rng.bit_generator.state,
                "drop_rng": drop_rng.bit_generator.state,
                "state": state,
                "train_config": _config_dict(cfg),
            },
            last.with_suffix(".tmp"),
        )
        last.with_suffix(".tmp").replace(last)
    return {
        "best_epoch": state["best_epoch"],
        "best_val": state.get("best_val"),
        "epochs": state["epoch"],
        "seconds": state["seconds"],
        "cpu_seconds": state.get("cpu_seconds", state["seconds"]),
        "seconds_per_epoch": float(np.mean(trained))
        if (trained := [h["seconds"] for h in state["history"] if h["epoch"]])
        else None,
    }


def stop_reason(
    state: dict, max_epochs: int, patience: int, max_minutes: float, spent_cpu_s: float
) -> str | None:
    """Why a run with this state trains no further epoch, or None while it would: its epochs
    or its patience used up, or its CPU budget (the next epoch, at its typical length, would
    end past it: a run stops before, not after)."""
    if state["epoch"] >= max_epochs:
        return f"{max_epochs} epochs"
    if state["bad_epochs"] >= patience:
        return f"{patience} epochs without a better validation ADE"
    epochs = [h.get("cpu_seconds", h["seconds"]) for h in state["history"] if h["epoch"]]
    typical = float(np.mean(epochs)) if epochs else 0.0
    if spent_cpu_s + typical > max_minutes * 60:
        return (
            f"CPU budget of {max_minutes:.1f} min spent, or the next epoch (about "
            f"{typical:.0f} CPU s) would pass it"
        )
    return None


def run_finished(run_dir: Path) -> bool | None:
    """Whether the run in ``run_dir`` (its last.pt) has stopped for good under its own config
    (stop_reason), False while it would train on (a resume is due; also before its first
    epoch's last.pt, when a stage two has already written its starting model), None: no run
    there. Its --out checkpoint is the best epoch so far, not yet the run's result, until it
    has."""
    if not run_dir.is_dir():
        return None
    last = run_dir / "last.pt"
    if not last.is_file():
        return False
    saved = torch.load(last, map_location="cpu", weights_only=True)
    config, state = {**_config_dict(TrainConfig()), **saved["train_config"]}, saved["state"]
    spent = state.get("cpu_seconds", state["seconds"])
    budget = (config["max_epochs"], config["patience"], config["max_minutes"])
    return stop_reason(state, *budget, spent) is not None


def learned_from(recordings, init_from: str | None) -> list[str]:
    """The files a checkpoint's weights learned from: its own training recordings
    (``train_files``) and what the checkpoint it started from learned from (stage one's, a
    frozen host's), which `starnetd eval` checks against the test recordings."""
    names = {r.name for r in recordings}
    if init_from:
        _, meta = load_model(init_from)
        names.update(meta.get("learned_from") or meta.get("train_files") or ())
    return sorted(names)


def trained_on(history: list[dict], init_from: str | None) -> list[str]:
    """The CPUs a checkpoint's training ran on: its epochs' (a run resumed elsewhere has
    several) and those of the checkpoint it started from (stage one's); "not recorded" for
    epochs or checkpoints from before this was kept."""
    cpus = {h.get("cpu", "not recorded") for h in history if h["epoch"]}
    if init_from:
        _, meta = load_model(init_from)
        cpus.update(meta.get("trained_on", ["not recorded"]))
    return sorted(cpus)


def learning_rate(cfg: TrainConfig, epoch: int) -> float:
    """The step schedule: lr halved (lr_decay) every lr_decay_every epochs, counted from 0."""
    if not cfg.lr_decay_every:
        return cfg.lr
    return cfg.lr * cfg.lr_decay ** (epoch // cfg.lr_decay_every)


def _init_from(model: StarNet, path: Path, freeze: bool) -> None:
    """Copy every parameter of the checkpoint at ``path`` into ``model`` (a no-interaction
    LSTM's are exactly StarNet's host); with ``freeze`` those are not trained, but for the
    hypotheses' weight head: the interaction changes the encoder states it reads and which
    hypothesis wins, and it bends no trajectory (its input is detached). The checkpoint
    must be a part of the model: a parameter it has that the model lacks, or of another shape,
    is an error, not a silently partial start."""
    source, _ = load_model(path)
    theirs = source.state_dict()
    mine = dict(model.named_parameters())
    foreign = sorted(
        f"{n} {tuple(p.shape)}"
        for n, p in theirs.items()
        if n not in mine or mine[n].shape != p.shape
    )
    if foreign:
        raise ValueError(f"{path}: not a part of this model: {', '.join(foreign)}")
    with torch.no_grad():
        for name, value in theirs.items():
            mine[name].copy_(value)
            mine[name].requires_grad_(not freeze or name.startswith(WEIGHT_HEAD))
    log.info(
        "initialised %d of %d parameter tensors from %s%s",
        len(theirs),
        len(mine),
        path,
        " (frozen)" if freeze else "",
    )


WEIGHT_HEAD = "weight_head."


# Budget knobs may change between resumes; everything else defines the run.
_BUDGET_KEYS = ("max_epochs", "patience", "max_minutes", "threads")


# Keys of TrainConfig that older runs and checkpoints record and no run ever read: val_every
# (every epoch was validated whatever it said) was removed so that no one sets it in vain.
RETIRED_KEYS = frozenset({"val_every"})


def without_retired(config: dict) -> dict:
    """A recorded training config less RETIRED_KEYS (TrainConfig refuses them now)."""
    return {k: v for k, v in config.items() if k not in RETIRED_KEYS}


def _identity(config: dict) -> dict:
    """The keys that define a run. A key missing from a config written before it existed
    reads as its default, so such a run resumes under a config that leaves it there."""
    defaults = _config_dict(TrainConfig())
    full = {**defaults, **without_retired(config)}
    full["model"] = {**defaults["model"], **config.get("model", {})}
    # a list written as a tuple (exclude_scenes before _config_dict listed it) is the same run
    return {
        k: list(v) if isinstance(v, tuple) else v for k, v in full.items() if k not in _BUDGET_KEYS
    }


def _config_dict(cfg: TrainConfig) -> dict:
    d = asdict(cfg)
    d["datasets"] = list(cfg.datasets)
    d["exclude_scenes"] = list(cfg.exclude_scenes)
    return d


def fold_config(test_set: str | None, **overrides) -> TrainConfig:
    """Leave-one-out: the ``<set>/train`` folder holds the other four sets' training files.

    test_set None = every set's train split (the deployment model, ``best.pt``).
    """
    datasets = (test_set,) if test_set else data.DATASETS
    model = ModelConfig(**overrides.pop("model", None) or {})  # first: TrainConfig checks it
    return replace(TrainConfig(), datasets=tuple(datasets), model=model, **overrides)
