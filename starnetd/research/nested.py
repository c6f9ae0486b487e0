"""The nested leave-one-scene-out check: does a fold's interaction help on a place it never saw?

A fold's stage two is selected on the val splits of the places it trains on, so validation
cannot say whether what the interaction learned carries over to a new place, which is what the
test set asks. Here, for each place (data.SCENES) in the fold's training files, the fold's
stage two is retrained by its own recipe (the checkpoint's train config, the same frozen stage
one, the same budget) without that place's files, and both it and the stage one alone are
scored on the held-out place's train and val files, spread apart by s = 1, 2, 4, 8 as in the
transfer test (data.dilate). The held-out place is unseen by the interaction; the frozen host
trained on its train files and was selected on its val files, in both columns alike.

The rule, fixed before any inner run was trained (issue 12): a fold keeps its interaction
(ships its validation-selected stage two) only if, on every held-out place and at every s, the
inner StarNet is no worse than the stage one by more than TRANSFER_TOLERANCE_M in ADE and in
FDE, and its FDE at s = 1, averaged over the held-out places, is lower. Otherwise the fold ships
stage two's epoch-0 candidate (``epoch_zero``): its stage one with the interaction untrained,
which predicts exactly as the LSTM. A stage two whose best epoch already is 0 needs no check.
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from starnetd.config import ModelConfig, TrainConfig
from starnetd.model.checkpoint import load_model
from starnetd.research import data
from starnetd.research.evaluate import (
    DILATIONS,
    TRANSFER_TOLERANCE_M,
    evaluate_windows,
    model_predictor,
)
from starnetd.research.train import WEIGHT_HEAD, train, without_retired

log = logging.getLogger(__name__)


def folders(fold: str) -> list[str]:
    """The data folders a fold reads: its own, or every set's for "all" (best.pt)."""
    return list(data.DATASETS) if fold == "all" else [fold]


def fold_scenes(root: Path, fold: str) -> list[str]:
    """The places in a fold's training files."""
    return sorted(
        {data.scene_of(f.name) for d in folders(fold) for f in data.split_files(root, d, "train")}
    )


def stage_two_config(starnet_path: Path, init_from: Path, **changes) -> TrainConfig:
    """The training config a stage-two checkpoint records, started from ``init_from`` (the
    fold's stage one: the checkpoint records where that was when it trained), with ``changes``."""
    star, meta = load_model(starnet_path)
    saved = without_retired(meta["train_config"])
    model = ModelConfig.from_dict(saved.pop("model"))
    for key in ("datasets", "exclude_scenes"):  # lists in a checkpoint's config
        saved[key] = tuple(saved.get(key, ()))
    cfg = TrainConfig(**saved, model=model)
    if not cfg.init_from or not cfg.freeze_init:
        raise ValueError(f"{starnet_path} is not a stage two (init_from with freeze_init)")
    _check_host(star.state_dict(), starnet_path, init_from)
    return replace(cfg, init_from=str(init_from), **changes)


def _check_host(star: dict, starnet_path: Path, lstm_path: Path) -> None:
    """``lstm_path`` must be the stage two's own stage one (``star``: the stage two's state
    dict): its frozen host, tensor for tensor (the weight head trains in stage two, so it may
    differ), or both columns are another model's."""
    for name, tensor in load_model(lstm_path)[0].state_dict().items():
        if name.startswith(WEIGHT_HEAD):
            continue
        if name not in star or not torch.equal(star[name], tensor):
            raise ValueError(f"{lstm_path} is not the stage one of {starnet_path} ({name})")


def held_out_windows(root: Path, fold: str, scene: str, dilate: float) -> list[data.Window]:
    """The windows of ``scene``'s train and val files in the fold's folders, spread by s."""
    recordings = [
        data.dilate(r, dilate)
        for split in ("train", "val")
        for r in data.load_split(root, folders(fold), split, only_scene=scene)
    ]
    return data.windows(recordings, obs_len=8, pred_len=12)


def score(model_path: Path, windows: list[data.Window]) -> dict:
    model, _ = load_model(model_path)
    model.eval()
    m = evaluate_windows(windows, model_predictor(model, seed=0), model.cfg.hypotheses or 20, 12)
    return {"ade": m["ade"], "fde": m["fde"], "agents": m["agents"]}


def decide(rows: list[dict]) -> dict:
    """The rule above, over rows {scene, s, starnet: {ade, fde}, lstm: {ade, fde}}."""
    worse = [
        r
        for r in rows
        if r["starnet"]["ade"] - r["lstm"]["ade"] > TRANSFER_TOLERANCE_M
        or r["starnet"]["fde"] - r["lstm"]["fde"] > TRANSFER_TOLERANCE_M
    ]
    at_one = [r["lstm"]["fde"] - r["starnet"]["fde"] for r in rows if r["s"] == 1.0]
    if not at_one:
        raise ValueError("no held-out place scored at s = 1")
    gain = float(np.mean(at_one))
    return {
        "keep_interaction": not worse and gain > 0,
        "mean_fde_gain_s1": gain,
        "worse_than_tolerance": [f"{r['scene']} s={r['s']:g}" for r in worse],
    }


def inner_name(fold: str, scene: str) -> str:
    return f"starnet-{fold}-without-{scene}"


def run_check(
    fold: str,
    starnet_path: Path,
    lstm_path: Path,
    out_dir: Path,
    data_root=None,
    scenes: list[str] | None = None,
    threads: int = 1,
) -> dict | None:
    """Train (or resume) the fold's inner runs into ``out_dir``, then score and decide; writes
    and returns ``<out_dir>/<fold>.json``. ``scenes``: train only these and score nothing (one
    lane of several; None once they are all done: the call without them trains what is left,
    each run to its end, and a run another lane is training is refused by train's lock)."""
    root = data.resolve_data_root(data_root)
    every = fold_scenes(root, fold)
    out_dir.mkdir(parents=True, exist_ok=True)
    result: dict = {"fold": fold, "starnet": str(starnet_path), "lstm": str(lstm_path)}
    if load_model(starnet_path)[1]["epoch"] == 0:
        result.update(keep_interaction=False, skipped="its best epoch is 0: it is its LSTM")
    else:
        recipe = stage_two_config(starnet_path, lstm_path, threads=threads)
        for scene in scenes or every:
            if scene not in every:
                raise ValueError(f"{scene!r} is not in fold {fold}'s training files ({every})")
            log.info("%s: training without %s", fold, scene)
            name = inner_name(fold, scene)
            cfg = replace(recipe, exclude_scenes=(scene,))
            train(cfg, root, out_dir / f"{name}.pt", out_dir / name, progress=False)
        if scenes:
            return None
        rows = [
            {"scene": scene, "s": s, **_scored(root, fold, scene, s, out_dir, lstm_path)}
            for scene in every
            for s in DILATIONS
        ]
        result.update(rows=rows, **decide(rows))
    (out_dir / f"{fold}.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def _scored(root: Path, fold: str, scene: str, s: float, out_dir: Path, lstm: Path) -> dict:
    windows = held_out_windows(root, fold, scene, s)
    star = score(out_dir / f"{inner_name(fold, scene)}.pt", windows)
    base = score(lstm, windows)
    log.info(
        "%s without %s, s = %g: StarNet %.4f / %.4f, LSTM %.4f / %.4f",
        *(fold, scene, s, star["ade"], star["fde"], base["ade"], base["fde"]),
    )
    return {"starnet": star, "lstm": base}


def epoch_zero(starnet_path: Path, lstm_path: Path, out: Path, run_dir: Path, data_root=None):
    """Stage two's epoch-0 candidate under ``starnet_path``'s own config: the stage one with
    the interaction as initialised (zero: exactly the LSTM's predictions), what a fold whose
    check rejects its interaction ships. Validated on the fold's val windows like any epoch; it
    trains none, so its run dir keeps no last.pt (a rerun validates it again)."""
    cfg = stage_two_config(starnet_path, lstm_path, max_epochs=0)
    if not (cfg.model.interaction and cfg.model.agent_feature != "none"):
        # the classic hub's r = hub_out(...) only starts near 1: not exactly the LSTM
        raise ValueError(f"{starnet_path}: epoch 0 is its LSTM only for a per-agent model")
    return train(cfg, data_root, out, run_dir, progress=False)


def ship_fold(
    result: dict, starnet_path: Path, lstm_path: Path, ship: Path, out_dir: Path, data_root=None
) -> None:
    """Write what a checked fold ships to ``ship``: the stage two as trained where it keeps
    its interaction (or was not checked), else its epoch-0 candidate, whose summary goes
    beside it as its training log (report.training_runs reads it; the stage two's own log
    stays the log of a stage two shipped as trained). ``ship`` is another file than
    ``starnet_path`` (the CLI refuses that before the check runs)."""
    zero_log = ship.with_suffix(".log")
    zero_log.unlink(missing_ok=True)
    if result["keep_interaction"] or "skipped" in result:
        shutil.copyfile(starnet_path, ship)
        return
    summary = epoch_zero(starnet_path, lstm_path, ship, out_dir / f"{ship.stem}-epoch0", data_root)
    zero_log.write_text("\n" + json.dumps(summary, indent=2) + "\n")
