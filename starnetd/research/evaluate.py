"""Best-of-K ADE/FDE on the standard ETH/UCY test windows.

Two conventions (shared/data/eth_ucy README, caveat 3):
* ``ade``/``fde``: minimum over the K samples per target pedestrian, min-ADE and min-FDE taken
  independently, averaged over all target pedestrians of the set (Social-STGCNN and most later
  code).
* ``ade_joint``/``fde_joint``: per window, the sample with the smallest error summed over that
  window's targets (Social-GAN ``evaluate_model.py``), summed over windows, divided by targets.
* ``ade_top1``/``fde_top1``, for a model that weights its samples (learned hypotheses): the
  error of each target's most probable sample alone, what a planner reading only the top
  hypothesis would get.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from starnetd.engine.cpu import resolve_gemm_dtype
from starnetd.engine.noise import decoder_latent, model_samples
from starnetd.model import native
from starnetd.model.fused import select_rollout
from starnetd.research import data
from starnetd.research.batch import SceneBatch, collate, rotation_matrices

# The transfer test (issue 12): every person's track moved away from the recording's mean
# position by (s - 1) (first position - mean), each one's own motion unchanged (data.dilate).
DILATIONS = (1.0, 2.0, 4.0, 8.0)
# "StarNet is no worse than its no-interaction LSTM": within this much, ADE and FDE (m).
TRANSFER_TOLERANCE_M = 0.005

# (batch, samples, pred_len) -> [K, T, A, 2], or with weights: ([K, T, A, 2], [A, K])
Predictor = Callable[[SceneBatch, int, int], torch.Tensor | tuple[torch.Tensor, torch.Tensor]]


@dataclass
class ErrorSums:
    """Running sums; ``result()`` turns them into the averages."""

    windows: int = 0
    agents: int = 0
    ade: float = 0.0
    fde: float = 0.0
    ade_joint: float = 0.0
    fde_joint: float = 0.0
    weighted_agents: int = 0
    ade_top1: float = 0.0
    fde_top1: float = 0.0

    def add(
        self, pred: torch.Tensor, batch: SceneBatch, weights: torch.Tensor | None = None
    ) -> None:
        """pred [K, T, A, 2] world positions for the batch's agents; weights [A, K] or None."""
        pred_len = pred.shape[1]
        tgt = batch.target
        gt = batch.future[:pred_len, tgt]  # [T, At, 2]
        err = torch.linalg.vector_norm(pred[:, :, tgt] - gt, dim=-1).double()  # [K, T, At]
        ade_k, fde_k = err.mean(1), err[:, -1]  # [K, At]
        self.ade += float(ade_k.min(0).values.sum())
        self.fde += float(fde_k.min(0).values.sum())
        window = batch.agent_window[tgt]
        for sums, name in ((ade_k, "ade_joint"), (fde_k, "fde_joint")):
            per_window = sums.new_zeros(sums.shape[0], batch.num_windows)
            per_window.index_add_(1, window, sums)  # [K, B]
            setattr(self, name, getattr(self, name) + float(per_window.min(0).values.sum()))
        self.windows += batch.num_windows
        self.agents += int(tgt.sum())
        if weights is not None:
            top = weights[tgt].argmax(1).unsqueeze(0)  # [1, At]
            self.ade_top1 += float(ade_k.gather(0, top).sum())
            self.fde_top1 += float(fde_k.gather(0, top).sum())
            self.weighted_agents += int(tgt.sum())

    def result(self) -> dict:
        n = max(self.agents, 1)
        out = {
            "windows": self.windows,
            "agents": self.agents,
            "ade": self.ade / n,
            "fde": self.fde / n,
            "ade_joint": self.ade_joint / n,
            "fde_joint": self.fde_joint / n,
        }
        if self.weighted_agents:
            out["ade_top1"] = self.ade_top1 / self.weighted_agents
            out["fde_top1"] = self.fde_top1 / self.weighted_agents
        return out


def chunks(items: list, size: int):
    for i in range(0, len(items), size):
        yield items[i : i + size]


def evaluate_windows(
    windows: list[data.Window],
    predict: Predictor,
    samples: int,
    pred_len: int,
    batch_windows: int = 128,
    progress: bool = False,
    desc: str = "",
    rotation_deg: float = 0.0,
) -> dict:
    """Score ``predict`` on windows; ``rotation_deg`` rotates every scene about the world origin
    first (to measure the rotation invariance StarNet learns from random rotations)."""
    sums = ErrorSums()
    rot = (
        rotation_matrices(np.full(batch_windows, np.deg2rad(rotation_deg)))
        if rotation_deg
        else None
    )
    bar = tqdm(total=len(windows), desc=desc, unit="win", disable=not progress, leave=False)
    with torch.no_grad():
        for group in chunks(windows, batch_windows):
            b = collate(group, None if rot is None else rot[: len(group)])
            out = predict(b, samples, pred_len)
            pred, weights = out if isinstance(out, tuple) else (out, None)
            sums.add(pred, b, weights)
            bar.update(len(group))
    bar.close()
    return sums.result()


def model_predictor(
    model,
    seed: int,
    fused: bool = True,
    noise: str = "gaussian",
    decoder_gemm: str = "float32",
    kernels=None,
) -> Predictor:
    """A Predictor running the model, decoding through the fused inference path unless
    ``fused=False`` (the reference step functions); noise: engine/noise.py NOISES;
    decoder_gemm: as EngineConfig's (evaluation is float32 unless asked); kernels: model/native's
    module for the fused rollout (None: its ATen path)."""
    step_dtype = resolve_gemm_dtype(decoder_gemm)

    def predict(b: SceneBatch, samples: int, pred_len: int):
        z = decoder_latent(model, seed, b.agent_key, b.agent_tick, samples, noise)
        encoded = model.encode(b)
        pred = encoded.decode(select_rollout(model, fused, step_dtype, kernels), z, pred_len)
        if not model.cfg.hypotheses:
            return pred
        return pred, model.hypothesis_weights(encoded.enc_state[0])

    return predict


def test_windows(
    root, dataset: str, pred_len: int = 12, obs_len: int = 8, eval_obs_len: int | None = None
) -> list[data.Window]:
    recs = data.load_split(root, dataset, "test")
    return data.windows(recs, obs_len=obs_len, pred_len=pred_len, eval_obs_len=eval_obs_len)


def replay_recording(engine, rec: data.Recording) -> dict[int, object]:
    """Feed a recording frame by frame; -> {tick: TickPrediction}."""
    stamps = rec.timestamps_s()
    out = {}
    for f in range(len(rec.frames)):
        cols = np.flatnonzero(rec.present[f])
        dets = [
            (int(rec.ped_ids[c]), float(rec.positions[f, c, 0]), float(rec.positions[f, c, 1]))
            for c in cols
        ]
        result = engine.push(float(stamps[f]), dets)
        if not result.accepted:
            raise RuntimeError(f"{rec.name}: frame {rec.frames[f]} rejected: {result.detail}")
        for pred in result.predictions:
            out[pred.scene_tick] = pred
    return out


def evaluate_streaming(
    model,
    recordings: list[data.Recording],
    windows: list[data.Window],
    engine_cfg,
    progress: bool = False,
) -> dict:
    """Score the streaming engine's predictions at each standard window's decision tick.

    Raises if the engine decoded a different set of pedestrians than the window says: that
    would mean streaming and batch disagree on who is predicted.
    """
    from starnetd.engine.streaming import SceneEngine

    by_rec: dict[str, list[data.Window]] = {}
    for w in windows:
        by_rec.setdefault(w.recording, []).append(w)
    sums = ErrorSums()
    bar = tqdm(total=len(windows), desc="streaming", unit="win", disable=not progress, leave=False)
    for rec in recordings:
        preds = replay_recording(SceneEngine(model, engine_cfg), rec)
        for w in by_rec.get(rec.name, []):
            samples = torch.from_numpy(streamed_samples(preds, w))  # checks who is decoded
            weights = streamed_weights(preds, w)
            sums.add(samples, collate([w]), None if weights is None else torch.from_numpy(weights))
            bar.update(1)
    bar.close()
    return sums.result()


def streamed_samples(preds: dict, w: data.Window) -> np.ndarray:
    """[K, T, A, 2] of the window's agents, in the window's agent order."""
    pred = preds.get(w.last_tick)
    want = [int(p) for p in w.ped_ids[w.agents]]
    if pred is None or sorted(pred.track_ids) != sorted(want):
        got = None if pred is None else sorted(pred.track_ids)
        raise RuntimeError(
            f"{w.recording} tick {w.last_tick}: streaming decoded {got}, "
            f"the window decodes {sorted(want)}"
        )
    return pred.samples[:, :, _columns(pred, w)]


def streamed_weights(preds: dict, w: data.Window) -> np.ndarray | None:
    """[A, K] weights of the window's agents (``streamed_samples``'s order), or None."""
    pred = preds[w.last_tick]
    return None if pred.weights is None else pred.weights[_columns(pred, w)]


def _columns(pred, w: data.Window) -> list[int]:
    column = {tid: i for i, tid in enumerate(pred.track_ids)}
    return [column[int(p)] for p in w.ped_ids[w.agents]]


def trained_on_test(meta: dict, names) -> list[str] | None:
    """The test recordings (file stems) a checkpoint's weights learned from, whole or in part
    (``learned_from``: its training files and those of the checkpoint it started from; older
    checkpoints record ``train_files`` alone, which for the shipped folds, trained from their
    own stage one, is the same). A test file is the whole recording, its <name>_train and
    <name>_val parts in other folds' splits (the data's README), so a model that learned from
    any of them has seen it. None: the checkpoint records neither (unknown)."""
    files = meta.get("learned_from", meta.get("train_files"))
    if files is None:
        return None
    seen = set(files)
    return [name for name in names if seen & {name, f"{name}_train", f"{name}_val"}]


def run_evaluation(
    dataset: str,
    model_path=None,
    baseline: str | None = None,
    data_root=None,
    samples: int | None = None,
    pred_len: int = 12,
    obs_len: int = 8,
    seed: int = 0,
    streaming: bool = False,
    rotation_deg: float = 0.0,
    progress: bool = False,
    dilate: float = 1.0,
    noise: str = "gaussian",
    decoder_gemm: str = "float32",
    allow_trained_on_test: bool = False,
) -> dict:
    """One evaluation as the CLI prints it (the JSON contract of ``starnetd eval``).

    ``dilate`` = s applies ``data.dilate`` to every test recording first (the transfer test:
    people spread apart, each one's own motion unchanged); streaming replays the dilated files.
    ``samples`` None: 20, or the model's K learned hypotheses. A model that trained on a test
    recording (trained_on_test) is refused with a DataError, its scores no test scores, unless
    ``allow_trained_on_test``; the result names those recordings (``trained_on_test``; None
    where the checkpoint does not record what it trained on).
    """
    from starnetd.config import EngineConfig
    from starnetd.model.checkpoint import load_model
    from starnetd.research.baselines import predict_baseline

    kernels, precision = None, {}  # which kernels ran a lower-precision step GEMM
    trained_on: dict = {}  # a model's
    root = data.resolve_data_root(data_root)
    recordings = [data.dilate(r, dilate) for r in data.load_split(root, dataset, "test")]
    windows = data.windows(
        recordings, obs_len=8, pred_len=pred_len, eval_obs_len=obs_len if obs_len < 8 else None
    )
    if baseline:
        name = baseline
        samples = samples or 20
        metrics = evaluate_windows(
            windows,
            lambda b, k, t: predict_baseline(baseline, b, k, t, seed),
            samples,
            pred_len,
            progress=progress,
            desc=name,
            rotation_deg=rotation_deg,
        )
    else:
        model, meta = load_model(model_path)
        name = str(model_path)
        seen = trained_on_test(meta, [r.name for r in recordings])
        if seen and not allow_trained_on_test:
            raise data.DataError(
                f"{model_path} trained on (part of) the test recording(s) {', '.join(seen)} of "
                f"{dataset}: its scores there would not be test scores. Score the fold's own "
                f"model (models/starnet-{dataset}.pt), or allow it (--allow-trained-on-test)"
            )
        # the CPUs its training budget was spent on, where the checkpoint records them
        trained_on = {"trained_on": meta.get("trained_on"), "trained_on_test": seen}
        samples = model_samples(model, samples)
        if streaming:
            if rotation_deg:
                raise ValueError("--rotate is for batch evaluation; drop --streaming")
            if obs_len != meta["obs_len"]:
                raise ValueError("--streaming uses the checkpoint's obs_len; drop --obs-len")
            cfg = EngineConfig(
                dt_s=meta["dt_s"],
                obs_len=meta["obs_len"],
                pred_len=pred_len,
                samples=samples,
                seed=seed,
                noise=noise,
                decoder_gemm=decoder_gemm,
                max_tracks=10_000,
            )
            metrics = evaluate_streaming(model, recordings, windows, cfg, progress=progress)
        else:
            # a lower-precision step GEMM as the daemon runs it: the native rollout's where it
            # builds (on AMX, MKL's bfloat16 GEMM with a float32 product), else ATen's
            if resolve_gemm_dtype(decoder_gemm) != torch.float32:
                kernels = native.resolve("auto")
                precision = {
                    "decoder_kernels": "aten" if kernels is None else "native",
                    "bfloat16_gemm": "aten" if kernels is None else kernels.bfloat16_gemm(),
                }
            metrics = evaluate_windows(
                windows,
                model_predictor(
                    model, seed, noise=noise, decoder_gemm=decoder_gemm, kernels=kernels
                ),
                samples,
                pred_len,
                progress=progress,
                desc=dataset,
                rotation_deg=rotation_deg,
            )
    return {
        "dataset": dataset,
        "model": name,
        "pred_len": pred_len,
        "obs_len": obs_len,
        "samples": samples,
        "seed": seed,
        "streaming": streaming,
        "rotation_deg": rotation_deg,
        "dilate": dilate,
        "noise": noise,
        "decoder_gemm": decoder_gemm,
        **precision,
        **trained_on,
        **metrics,
    }
