"""PNG figures of predictions, in the style of the StarNet paper's Figure 3.

One scene at one tick: each pedestrian's observed past (solid, dots), its K predicted samples
(thin translucent lines in the same colour) and, where known, what it actually did (dashed,
triangles). Three sources: plain arrays (``plot_scene``), a standard ETH/UCY test window run
through a checkpoint (``plot_window``) and a recorded prediction stream (``plot_recording``).

Recordings (``starnetd demo --record``) are read through ``recording.py``, which defines the
format; their detections give the observed past and the actual future of each prediction.

matplotlib is used through ``Figure`` and its Agg canvas (no pyplot): no global backend, no
window, safe in threads and tests.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from starnetd.config import KeysConfig
from starnetd.tools.recording import GroundTruth, complete_futures, future_stamps, read_recording
from starnetd.wire.messages import Predictions, decode_detections, decode_predictions


def pick_prediction(
    predictions: list[dict], truth: GroundTruth, tail_fraction: float = 1 / 3
) -> dict | None:
    """A prediction near the end worth drawing.

    Among the last ``tail_fraction`` of ticks, the one with the most tracks whose whole future
    is known (the newest of equals), unless the tail has far fewer such tracks than the best
    tick overall (a recording that stops with the demo knows no future for its last ticks):
    then the newest of the best ticks overall.
    """
    if not predictions:
        return None
    ordered = sorted(predictions, key=lambda p: p.tick)
    scored = [(complete_futures(p, truth), len(p.ids), p.tick, i) for i, p in enumerate(ordered)]
    tail = scored[int(len(scored) * (1 - tail_fraction)) :] or scored[-1:]
    best_all, best_tail = max(scored), max(tail)
    chosen = best_tail if best_tail[0] >= max(1, math.ceil(0.75 * best_all[0])) else best_all
    return ordered[chosen[3]]


def prediction_views(p: Predictions, truth: GroundTruth, max_tracks: int = 12):
    """A decoded prediction (with trajectories) -> (observed, samples, actual) for plot_scene.

    observed[id] [L, 2]: the track at the history_len ticks the model used; samples[id] [K, T, 2];
    actual[id] [<=T, 2]: its known future. At most max_tracks tracks, those with the longest
    known future and history first, so a busy scene stays readable.
    """
    if p.samples is None:
        raise ValueError(f"prediction of tick {p.tick} is a summary: it has no samples")
    dt, tick, stamps = p.dt_s, p.tick, future_stamps(p)
    rows = []
    for i, tid in enumerate(p.ids):
        h = int(p.history_len[i])
        past = truth.path(tid, [(tick - h + 1 + k) * dt for k in range(h)])
        if len(past) == 0:
            past = p.positions[i : i + 1]
        rows.append((tid, past, p.samples[i], truth.path(tid, stamps, prefix=True)))
    rows.sort(key=lambda r: (-len(r[3]), -len(r[1])))
    rows = rows[:max_tracks]
    observed = {tid: past for tid, past, _, _ in rows}
    samples = {tid: s for tid, _, s, _ in rows}
    actual = {tid: fut for tid, _, _, fut in rows if len(fut)}
    return observed, samples, actual


# ---- drawing ------------------------------------------------------------------------------


def plot_scene(
    path,
    observed: dict,
    samples: dict,
    actual: dict | None = None,
    title: str = "",
    *,
    bounds: tuple[float, float, float, float] | None = None,
) -> Path:
    """Write one scene as a PNG; -> the path.

    observed: {track_id: [L, 2]} metres; samples: {track_id: [K, T, 2]}; actual: {track_id:
    [T', 2]} or None when the future is unknown (T' < T: known only that far). bounds (x0, y0,
    x1, y1) draws the plaza's outline. Samples and futures start at the last observed point.
    """
    import matplotlib
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Rectangle

    actual = actual or {}
    ids = sorted(set(observed) | set(samples), key=str)
    palette = matplotlib.colormaps["tab10" if len(ids) <= 10 else "tab20"]
    # tab20 pairs a dark and a light shade of each hue: all dark ones first, then the light.
    shade = (lambda n: n % 10) if palette.N == 10 else (lambda n: (2 * n) % 20 + (n // 10) % 2)
    fig = Figure(figsize=(8, 6.5), dpi=120)
    ax = fig.add_subplot()
    k_max = 0
    for n, tid in enumerate(ids):
        colour = palette(shade(n))
        past = np.asarray(observed.get(tid, np.zeros((0, 2))), dtype=np.float64).reshape(-1, 2)
        anchor = past[-1:] if len(past) else np.zeros((0, 2))
        if tid in samples:
            s = np.asarray(samples[tid], dtype=np.float64)  # [K, T, 2]
            k_max = max(k_max, s.shape[0])
            alpha = float(np.clip(6.0 / max(s.shape[0], 1), 0.15, 0.5))
            for traj in s:
                line = np.concatenate([anchor, traj])
                ax.plot(line[:, 0], line[:, 1], "-", color=colour, lw=0.8, alpha=alpha, zorder=2)
        if tid in actual and len(actual[tid]):
            line = np.concatenate([anchor, np.asarray(actual[tid], dtype=np.float64)])
            ax.plot(line[:, 0], line[:, 1], "--", color=colour, lw=1.4, zorder=3)
            ax.plot(line[1:, 0], line[1:, 1], "^", color=colour, ms=4, mfc="white", zorder=4)
        if len(past):
            ax.plot(past[:, 0], past[:, 1], "-o", color=colour, lw=2.0, ms=3.5, zorder=5)
            ax.annotate(
                str(tid),
                past[-1],
                textcoords="offset points",
                xytext=(4, 4),
                fontsize=7,
                color=colour,
                zorder=6,
            )
    if bounds is not None:
        x0, y0, x1, y1 = bounds
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="0.6", lw=1.0))
    if not ids:
        ax.text(0.5, 0.5, "no predicted tracks", transform=ax.transAxes, ha="center", color="0.4")
    grey = "0.25"
    handles = [
        Line2D([], [], color=grey, marker="o", ms=3.5, lw=2.0, label="observed"),
        Line2D(
            [],
            [],
            color=grey,
            lw=0.8,
            alpha=0.5,
            label=f"predicted ({k_max} samples)" if k_max else "predicted",
        ),
        Line2D(
            [],
            [],
            color=grey,
            ls="--",
            marker="^",
            mfc="white",
            ms=4,
            lw=1.4,
            label="actual future",
        ),
    ]
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.85)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    if path.parent != Path("."):
        path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def plot_window(
    path,
    model_path,
    dataset: str,
    data_root,
    index: int,
    samples: int | None = None,
    seed: int = 0,
) -> Path:
    """A standard ETH/UCY test window (``starnetd eval``'s windows, in order) through a
    checkpoint: observed ticks, K samples and the ground-truth future of every decoded agent."""
    import torch

    from starnetd.engine.noise import decoder_latent, model_samples
    from starnetd.model.checkpoint import load_model
    from starnetd.model.fused import select_rollout
    from starnetd.research import data
    from starnetd.research.batch import collate

    model, meta = load_model(model_path)
    root = data.resolve_data_root(data_root)
    windows = data.windows(
        data.load_split(root, dataset, "test"), obs_len=meta["obs_len"], pred_len=meta["pred_len"]
    )
    if not 0 <= index < len(windows):
        raise IndexError(
            f"index: {dataset} has {len(windows)} test windows (0..{len(windows) - 1}), got {index}"
        )
    w = windows[index]
    batch = collate([w])
    samples = model_samples(model, samples)  # None: 20, or the model's K hypotheses
    z = decoder_latent(model, seed, batch.agent_key, batch.agent_tick, samples)
    with torch.no_grad():
        pred = model(
            batch, z, meta["pred_len"], rollout=select_rollout(model, True)
        ).numpy()  # [K, T, A, 2]
    observed, predicted, actual = {}, {}, {}
    for a, (col, start) in enumerate(zip(w.agents, w.agent_start, strict=True)):
        tid = int(w.ped_ids[col])
        past = w.obs[start:, col]
        observed[tid] = past[~np.isnan(past[:, 0])]
        predicted[tid] = pred[:, :, a]
        future = w.future[:, a]
        known = np.isnan(future[:, 0])
        actual[tid] = future[: np.argmax(known)] if known.any() else future
    title = (
        f"{dataset} test window {index}/{len(windows)}: {w.recording}, frames "
        f"{w.first_frame}-{w.first_frame + (w.obs_len - 1) * data.FRAME_STEP} observed, "
        f"tick {w.last_tick} ({Path(model_path).name}, K={samples})"
    )
    return plot_scene(path, observed, predicted, actual, title)


def plot_recording(
    path, stream_file, scene: str, tick: int | None = None, keys: KeysConfig | None = None
) -> Path:
    """One tick of one scene from a recording (tick None: one near the end with known futures)."""
    keys = keys or KeysConfig()
    det_key, pred_key = keys.detection_key(scene), keys.prediction_key(scene)
    truth, predictions = GroundTruth(), []
    for key, payload in read_recording(stream_file):
        if key == det_key:
            det = decode_detections(payload)
            truth.add(det.stamp_s, det.ids, det.xy)
        elif key == pred_key:
            p = decode_predictions(payload)
            if p.samples is not None:
                predictions.append(p)
    if not predictions:
        raise ValueError(
            f"{os.fspath(stream_file)}: no predictions of scene {scene!r} (on {pred_key})"
        )
    if tick is None:
        p = pick_prediction(predictions, truth)
    else:
        p = next((q for q in predictions if q.tick == tick), None)
        if p is None:
            ticks = sorted(q.tick for q in predictions)
            raise ValueError(
                f"tick: {tick} is not in the recording of scene {scene!r} "
                f"(ticks {ticks[0]}..{ticks[-1]})"
            )
    observed, samples, actual = prediction_views(p, truth)
    title = (
        f"scene {scene}, tick {p.tick} (t = {p.stamp_s:.1f} s), {len(p.ids)} "
        f"tracks, model {p.model}"
    )
    return plot_scene(path, observed, samples, actual, title)
