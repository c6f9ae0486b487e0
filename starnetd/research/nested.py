"""The nested leave-one-scene-out check: does a fold's interaction help on a place it never saw?

A fold's stage two is selected on the val splits of the scenes it trains on, so validation cannot
say whether what the interaction learned carries over to a new place, which is what the test
set asks. Here, for each place (data.SCENES) in the fold's training files, the shipped stage two
is retrained by its own recipe (the checkpoint's train config, the same frozen stage one, the
same budget) without that place's files, and both it and the stage one alone are scored on the
held-out place's train and val files, spread apart by s = 1, 2, 4, 8 as in the transfer test
(data.dilate). The held-out place is unseen by the interaction; the frozen host saw its train
files, in both columns alike.

The rule, fixed before any inner run was trained (issue 12): a fold keeps its interaction
(ships its validation-selected stage two) only if, on every held-out place and at every s, the
inner StarNet is no worse than the stage one by more than TOLERANCE in ADE and in FDE, and
its FDE at s = 1, averaged over the held-out places, is lower. Otherwise the fold ships stage
two's epoch-0 candidate: its stage one with the interaction untrained (exactly the LSTM).
"""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np

from starnetd.config import ModelConfig, TrainConfig
from starnetd.model.checkpoint import load_model
from starnetd.research import data
from starnetd.research.evaluate import evaluate_windows, model_predictor
from starnetd.research.train import train

log = logging.getLogger(__name__)

DILATIONS = (1.0, 2.0, 4.0, 8.0)
TOLERANCE = 0.005  # m: the transfer test's "no worse" (issue 12)


def fold_scenes(root: Path, fold: str) -> list[str]:
    """The places in a fold's training files."""
    return sorted({data.scene_of(f.name) for f in data.split_files(root, fold, "train")})


def inner_config(starnet_path: Path, scene: str, init_from: Path, threads: int) -> TrainConfig:
    """The shipped stage two's own training config, without ``scene``'s files, started from
    ``init_from`` (the fold's stage one: the checkpoint records where it was when trained)."""
    _, meta = load_model(starnet_path)
    saved = dict(meta["train_config"])
    model = ModelConfig.from_dict(saved.pop("model"))
    saved["datasets"] = tuple(saved["datasets"])
    cfg = TrainConfig(**saved, model=model)
    if not cfg.init_from or not cfg.freeze_init:
        raise ValueError(f"{starnet_path} is not a stage two (init_from with freeze_init)")
    return replace(cfg, exclude_scenes=(scene,), init_from=str(init_from), threads=threads)


def held_out_windows(root: Path, fold: str, scene: str, dilate: float) -> list[data.Window]:
    """The windows of ``scene``'s train and val files in the fold's folders, spread by s."""
    recordings = [
        data.dilate(r, dilate)
        for split in ("train", "val")
        for r in data.load_split(root, fold, split, only_scene=scene)
    ]
    return data.windows(recordings, obs_len=8, pred_len=12)


def score(model_path: Path, windows: list[data.Window]) -> dict:
    model, _ = load_model(model_path)
    model.eval()
    samples = model.cfg.hypotheses or 20
    m = evaluate_windows(windows, model_predictor(model, seed=0), samples, 12)
    return {"ade": m["ade"], "fde": m["fde"], "agents": m["agents"]}


def decide(rows: list[dict]) -> dict:
    """The rule above over rows {scene, s, starnet: {ade, fde}, lstm: {ade, fde}}."""
    worse = [
        r
        for r in rows
        if r["starnet"]["ade"] - r["lstm"]["ade"] > TOLERANCE
        or r["starnet"]["fde"] - r["lstm"]["fde"] > TOLERANCE
    ]
    at_one = [r for r in rows if r["s"] == 1.0]
    gain = float(np.mean([r["lstm"]["fde"] - r["starnet"]["fde"] for r in at_one]))
    keep = not worse and gain > 0
    return {
        "keep_interaction": keep,
        "mean_fde_gain_s1": gain,
        "worse_than_tolerance": [f"{r['scene']} s={r['s']:g}" for r in worse],
    }


def run_check(
    fold: str,
    starnet_path: Path,
    lstm_path: Path,
    out_dir: Path,
    data_root=None,
    scenes: list[str] | None = None,
    threads: int = 1,
    train_only: bool = False,
) -> dict | None:
    """Train (or resume) the fold's inner runs into ``out_dir``, then score and decide; writes
    and returns ``<out_dir>/<fold>.json``. ``scenes``: train only these (one lane of several);
    ``train_only``: stop before scoring (the other lanes' runs may still be training)."""
    root = data.resolve_data_root(data_root)
    every = fold_scenes(root, fold)
    for scene in scenes or every:
        if scene not in every:
            raise ValueError(f"{scene!r} is not in fold {fold}'s training files ({every})")
        name = f"starnet-{fold}-without-{scene}"
        cfg = inner_config(starnet_path, scene, lstm_path, threads)
        log.info("%s: training without %s", fold, scene)
        train(cfg, root, out_dir / f"{name}.pt", out_dir / name, progress=False)
    if train_only:
        return None
    rows: list[dict] = []
    for scene in every:
        inner = out_dir / f"starnet-{fold}-without-{scene}.pt"
        for s in DILATIONS:
            windows = held_out_windows(root, fold, scene, s)
            rows.append(
                {
                    "scene": scene,
                    "s": s,
                    "starnet": score(inner, windows),
                    "lstm": score(lstm_path, windows),
                }
            )
            log.info(
                "%s without %s, s = %g: StarNet %.4f / %.4f, LSTM %.4f / %.4f",
                fold,
                scene,
                s,
                rows[-1]["starnet"]["ade"],
                rows[-1]["starnet"]["fde"],
                rows[-1]["lstm"]["ade"],
                rows[-1]["lstm"]["fde"],
            )
    result = {
        "fold": fold,
        "starnet": str(starnet_path),
        "lstm": str(lstm_path),
        "rows": rows,
        **decide(rows),
    }
    (out_dir / f"{fold}.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
