"""EVALUATION.md: every number with the command that reproduces it.

``starnetd report`` runs each evaluation through the same ``run_evaluation`` that
``starnetd eval`` calls, stores the raw results in ``results/evaluation.json`` and renders the
tables from that file only.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from pathlib import Path

import numpy as np

from starnetd.research import data
from starnetd.research.docs import replace_block
from starnetd.research.evaluate import DILATIONS, TRANSFER_TOLERANCE_M, run_evaluation
from starnetd.research.train import run_finished

log = logging.getLogger(__name__)

# StarNet, Table 2 of the paper, as printed (ADE, FDE). Its horizon is most likely 8 steps:
# shared/notes/accuracy-anchors.md, caveat C1.
PAPER_STARNET = {
    "eth": (0.31, 0.54),
    "hotel": (0.46, 0.91),
    "univ": (0.21, 0.40),
    "zara1": (0.25, 0.47),
    "zara2": (0.26, 0.53),
}

COLUMNS = (
    ("lstm", "LSTM (ours)"),
    ("cvm", "CVM"),
    ("cvm-s", "CVM-S"),
    ("starnet", "StarNet (ours)"),
    ("noise/starnet", "StarNet, latent noise (models/noise/)"),
)
# The StarNet models that sample latent noise (models/noise/, the ones shipped before the
# learned hypotheses): the coverage curve is theirs, a hypotheses model predicts its K only.
NOISE_COLUMN = "noise/starnet"


# scripts/ablate_issue12.sh's --run-dir of each row and set: runs/ablation/<row>-<set>
ABLATION_RUNS = Path("runs/ablation")


def _still_training(column: str, dataset: str) -> Path | None:
    """The run dir of an ablation row that this machine is still training (its checkpoint is
    that run's best epoch so far, not its result), else None (finished, or trained elsewhere:
    a clean checkout has only the finished checkpoints that were committed)."""
    if not column.startswith("ablation/"):
        return None
    run_dir = ABLATION_RUNS / f"{column.removeprefix('ablation/')}-{dataset}"
    return run_dir if run_finished(run_dir) is False else None


def _unready(model_path: str, column: str, dataset: str) -> str | None:
    """Why a cell's checkpoint is no result to evaluate yet, or None."""
    if not Path(model_path).exists():
        return "does not exist yet"
    training = _still_training(column, dataset)
    return None if training is None else f"is still training ({training})"


def _source(column: str, dataset: str) -> dict:
    if column in ("cvm", "cvm-s"):
        return {"baseline": column}
    return {"model_path": f"models/{column}-{dataset}.pt"}


def command(
    column: str,
    dataset: str,
    pred_len: int,
    obs_len: int = 8,
    rotation_deg: float = 0.0,
    streaming: bool = False,
    dilate: float = 1.0,
    samples: int = 20,
    noise: str = "gaussian",
    decoder_gemm: str = "float32",
) -> str:
    src = _source(column, dataset)
    what = f"--baseline {src['baseline']}" if "baseline" in src else f"--model {src['model_path']}"
    extra = (
        (f" --obs-len {obs_len}" if obs_len != 8 else "")
        + (f" --rotate {rotation_deg:g}" if rotation_deg else "")
        + (" --streaming" if streaming else "")
        + (f" --dilate {dilate:g}" if dilate != 1.0 else "")
        + (f" --noise {noise}" if noise != "gaussian" else "")
        + (f" --decoder-gemm {decoder_gemm}" if decoder_gemm != "float32" else "")
    )
    return (
        f"starnetd eval {what} --dataset {dataset} --samples {samples} --pred-len {pred_len}"
        f" --seed 0{extra} --json"
    )


def plan() -> list[dict]:
    cells = []
    for pred_len in (12, 8):
        for column, _ in COLUMNS:
            for ds in data.DATASETS:
                cells.append({"column": column, "dataset": ds, "pred_len": pred_len})
    for obs_len in (2, 4):
        for ds in data.DATASETS:
            cells.append({"column": "starnet", "dataset": ds, "pred_len": 12, "obs_len": obs_len})
    for rot in (90.0, 217.0):
        for ds in data.DATASETS:
            cells.append({"column": "starnet", "dataset": ds, "pred_len": 12, "rotation_deg": rot})
    for s in DILATIONS[1:]:
        for column in ("starnet", "lstm"):
            for ds in data.DATASETS:
                cells.append({"column": column, "dataset": ds, "pred_len": 12, "dilate": s})
    for n in COVERAGE_SAMPLES:
        for noise in ("gaussian", "sobol"):
            if (n, noise) != (20, "gaussian"):  # that one is the first table's cell
                for ds in data.DATASETS:
                    cell = {"column": NOISE_COLUMN, "dataset": ds, "pred_len": 12}
                    cells.append({**cell, "samples": n, "noise": noise})
    for row, _ in ABLATION_ROWS:  # scripts/ablate_issue12.sh's checkpoints, where they exist
        for ds in ABLATION_SETS:
            for noise in _ablation_noises(row):
                cells.append(
                    {"column": f"ablation/{row}", "dataset": ds, "pred_len": 12, "noise": noise}
                )
    for row in ABLATION_DILATED:  # what dilation augmentation is for: people spread apart
        for ds in ABLATION_SETS:
            cells.append(
                {"column": f"ablation/{row}", "dataset": ds, "pred_len": 12, "dilate": 8.0}
            )
    for ds in data.DATASETS:  # issue 16: does accuracy hold with the step GEMM in bfloat16?
        cells.append(
            {"column": "starnet", "dataset": ds, "pred_len": 12, "decoder_gemm": "bfloat16"}
        )
    return cells


# scripts/ablate_issue12.sh: (row, what it is); every row the same CPU budget per fold.
ABLATION_ROWS = (
    ("lstm", "LSTM, constant lr"),
    ("lstm-schedule", "LSTM, lr halved every 8 epochs"),
    ("lstm-schedule-speed", "LSTM, schedule + speed scaling"),
    ("starnet-onestage", "StarNet per-agent, one stage (all weights), schedule + dilation"),
    ("stage1", "two-stage, stage one alone (the LSTM it starts from)"),
    ("twostage", "two-stage: interaction on the frozen stage-one host, dilation"),
    ("twostage-nodilation", "two-stage without dilation augmentation"),
    ("twostage-speed", "two-stage, speed scaling in both stages"),
    ("stage1-hypotheses", "two-stage, stage one alone, 20 learned hypotheses"),
    ("twostage-hypotheses", "two-stage, 20 learned hypotheses in both stages, dilation"),
    ("stage1-hypotheses-heading", "stage one, 20 hypotheses, heading / speed decoder frame"),
    (
        "stage1-hypotheses-heading-speed",
        "stage one, 20 hypotheses, heading / speed decoder frame, speed scaling",
    ),
    (
        "twostage-hypotheses-heading-speed",
        "the shipped recipe: interaction on the frozen stage one above, dilation",
    ),
    (
        "lstm-hypotheses-heading-speed",
        "the recipe's stage one given the whole budget (no interaction)",
    ),
    (
        "twostage-joint-hypotheses-heading-speed",
        "the recipe's stage two trained jointly: host and interaction, half the lr",
    ),
    (
        "twostage-local-hypotheses-heading-speed",
        "the recipe's stage two, the local neighbour feature (within 3 m) for bump's",
    ),
)
# scripts/ablate_issue12.sh splits a two-stage row's budget (MINUTES, 40) as the recipe does
OWN_STAGE_ONE = "its own stage one, given 25/60 of the budget (16 of the 40 minutes)"
# (StarNet row, a no-interaction row, which budgets): the 5 % bar is at the same budget;
# against its own stage one a two-stage row has had the stage-two minutes more
ABLATION_GAINS = (
    ("twostage", "stage1", OWN_STAGE_ONE),
    ("twostage", "lstm-schedule", "the same budget, the same lr schedule"),
    ("starnet-onestage", "lstm-schedule", "the same budget, the same lr schedule, one stage"),
    ("twostage-hypotheses", "stage1-hypotheses", OWN_STAGE_ONE),
    ("twostage-hypotheses-heading-speed", "lstm-hypotheses-heading-speed", "the same budget"),
    ("twostage-joint-hypotheses-heading-speed", "lstm-hypotheses-heading-speed", "the same budget"),
    ("twostage-local-hypotheses-heading-speed", "lstm-hypotheses-heading-speed", "the same budget"),
)
ABLATION_SETS = ("zara1", "eth")
# rows also evaluated with the crowd spread apart (s = 8): with and without dilation in training
ABLATION_DILATED = ("twostage", "twostage-nodilation")


def _ablation_noises(row: str) -> tuple[str, ...]:
    """A learned-hypotheses row decodes its codes: there is no noise to vary."""
    return ("gaussian",) if "hypotheses" in row else ("gaussian", "sobol")


# Coverage (issue 12): best-of-N as N grows; a curve still falling at 200 says the 20 outputs
# miss where people go (coverage), not that the model cannot predict it.
COVERAGE_SAMPLES = (20, 50, 100, 200)


def _key(cell: dict) -> str:
    key = "|".join(
        f"{k}={cell.get(k, d)}"
        for k, d in (
            ("column", ""),
            ("dataset", ""),
            ("pred_len", 12),
            ("obs_len", 8),
            ("rotation_deg", 0.0),
        )
    )
    # keys of the options added later only where they differ from the default, so that the
    # results written before them keep their keys
    for name, default in (
        ("dilate", 1.0),
        ("samples", 20),
        ("noise", "gaussian"),
        ("decoder_gemm", "float32"),
    ):
        value = cell.get(name, default)
        if value != default:
            key += f"|{name}={float(value) if name == 'dilate' else value}"
    return key


def run_report(
    results_path: Path,
    out_md: Path,
    data_root=None,
    only_missing: bool = True,
    progress: bool = True,
    columns=None,
    datasets=None,
    readme: Path = Path("README.md"),
) -> None:
    """columns / datasets: run only those cells (None = all); the others are kept as they are."""
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    for cell in plan():
        key = _key(cell)
        if (columns and cell["column"] not in columns) or (
            datasets and cell["dataset"] not in datasets
        ):
            continue
        src = _source(cell["column"], cell["dataset"])
        digest = None
        if "model_path" in src:
            unready = _unready(src["model_path"], cell["column"], cell["dataset"])
            if unready:
                log.warning("%s: %s %s; its cell stays empty", key, src["model_path"], unready)
                results.pop(key, None)
                continue
            digest = hashlib.sha256(Path(src["model_path"]).read_bytes()).hexdigest()
        # A cell is current when it was computed from the checkpoint now on disk.
        if only_missing and key in results and results[key].get("model_sha256") == digest:
            continue
        t0 = time.monotonic()
        r = run_evaluation(
            dataset=cell["dataset"],
            data_root=data_root,
            pred_len=cell["pred_len"],
            obs_len=cell.get("obs_len", 8),
            rotation_deg=cell.get("rotation_deg", 0.0),
            dilate=cell.get("dilate", 1.0),
            samples=cell.get("samples", 20),
            noise=cell.get("noise", "gaussian"),
            decoder_gemm=cell.get("decoder_gemm", "float32"),
            **src,
        )
        r["seconds"] = time.monotonic() - t0
        r["command"] = command(**cell)
        r["model_sha256"] = digest
        results[key] = r
        results_path.parent.mkdir(parents=True, exist_ok=True)
        results_path.write_text(json.dumps(results, indent=1, sort_keys=True))
        log.info("%s: ADE %.3f FDE %.3f (%.0f s)", key, r["ade"], r["fde"], r["seconds"])
    out_md.write_text(render(results, nested_results()))
    replace_block(readme, "accuracy", readme_summary(results))
    runs = training_runs()
    if runs:
        replace_block(readme, "training", training_table(runs))


def _cell(results: dict, **cell) -> dict | None:
    return results.get(_key(cell))


def _fmt(r: dict | None, metric: str) -> str:
    return "–" if r is None else f"{r[metric]:.2f}"


def render(results: dict, nested: list[dict] | None = None) -> str:
    """EVALUATION.md from the eval cells and the nested checks' results (nested_results)."""
    out = [
        "# Evaluation",
        "",
        "Generated by `starnetd report` from `results/evaluation.json`; every cell is one "
        "`starnetd eval` run, listed under each table. Best-of-20, seed 0, Social-GAN "
        "leave-one-out splits, 8 observed steps of 0.4 s; minimum over samples per target "
        "pedestrian, min-ADE and min-FDE taken independently (the Social-STGCNN convention; "
        "the Social-GAN joint variant is the last table). Averages are unweighted over the "
        "five sets. Test agents: 181 / 1053 / 24334 / 2253 / 5833 at 12 steps.",
        "",
        "Selection: every checkpoint is the epoch with the best ADE on its fold's validation "
        "windows (the train sets' val splits); no training step and no epoch selection reads a "
        "test set (which design choices saw test figures: the disclosures below). No factor "
        "differs by test set (one was taken from a test recording's time base: the first "
        "disclosure). The recipe's components (learned hypotheses, the heading "
        "/ speed decoder frame, speed scaling, dilation) are the ones issue 12 named before "
        "any was trained; its CPU budgets, the nested check's retraining included (stage one 20 "
        "CPU-minutes of one core, stage two 15, and the check's three or four more stage twos "
        "of 15: at most 95 per fold), are within the issue's 60 minutes per fold on 2 cores. "
        "Four disclosures. Speed scaling's range, up to × 1.6, is 0.67 s / 0.4 s: eth's "
        "annotations are about 0.67 s apart where the files say 0.4 s (the data's README), a "
        "fact about the eth recording, the eth fold's test set; it was taken from there, not "
        "fit to a test figure, and every fold trains with it alike. "
        "The eth ablation rows' test figures (the Ablation table) "
        "were seen before the shipped recipe was started, and speed scaling, which they favour, "
        "is in it although validation does not separate the two rows. The local neighbour "
        "feature (its Ablation row) gained more than bump on the five folds' validation, "
        "which a rule set before the last three folds were trained said would make it "
        "replace bump; its five leave-one-out models were evaluated on the test sets before "
        "it would have shipped, and were not shipped when they came out worse than the "
        "shipped models on eth and zara2 (and below the Transfer table's bar there at s = 1): "
        "that choice read the test sets, and the shipped models are the ones shipped before. "
        "The nested check (its table) was added after the Transfer table had shown hotel "
        "failing at s = 2; its rule was committed before any of its runs trained, it reads "
        "no test file, and what it ships is the Transfer table's StarNet.",
        "",
    ]
    out += targets_table(results)
    for pred_len in (12, 8):
        out += [f"## Prediction horizon {pred_len} steps ({pred_len * 0.4:.1f} s)", ""]
        out += horizon_table(results, pred_len)
        out += [
            "",
            "The paper's StarNet column is the same in both tables: the paper prints one "
            "set of numbers, most likely at 8 steps (shared/notes/accuracy-anchors.md, C1).",
            "",
            "<details><summary>Commands</summary>",
            "",
        ]
        for c, _ in COLUMNS:
            for ds in data.DATASETS:
                out.append(f"    {command(c, ds, pred_len)}")
        out += ["", "</details>", ""]

    out += [
        "## StarNet by observed length (12 steps)",
        "",
        "Same windows and targets; the model sees only the last N observed steps.",
        "",
        "| observed steps | " + " | ".join(data.DATASETS) + " | average |",
        "|---|" + "---|" * (len(data.DATASETS) + 1),
    ]
    for obs_len in (2, 4, 8):
        cells = [
            _cell(results, column="starnet", dataset=ds, pred_len=12, obs_len=obs_len)
            for ds in data.DATASETS
        ]
        out.append(_pair_row(str(obs_len), cells))
    out += ["", "Commands: `" + command("starnet", "<set>", 12, obs_len=2) + "` (and 4).", ""]

    out += [
        "## Rotation invariance (learned), 12 steps",
        "",
        "Every test scene rotated about the world origin before prediction.",
        "",
        "| rotation | " + " | ".join(data.DATASETS) + " | average |",
        "|---|" + "---|" * (len(data.DATASETS) + 1),
    ]
    for rot in (0.0, 90.0, 217.0):
        cells = [
            _cell(results, column="starnet", dataset=ds, pred_len=12, rotation_deg=rot)
            for ds in data.DATASETS
        ]
        out.append(_pair_row(f"{rot:g}°", cells))
    out += [
        "",
        "Commands: `" + command("starnet", "<set>", 12, rotation_deg=90) + "` (and 217).",
        "",
    ]

    out += transfer_table(results)
    out += nested_table(nested or [])
    out += coverage_table(results)
    out += hypotheses_table(results)
    out += bfloat16_table(results)
    out += ablation_table(results)

    out += [
        "## Social-GAN joint (scene-level) best-of-20, 12 steps",
        "",
        "| dataset | " + " | ".join(name for _, name in COLUMNS) + " |",
        "|---|" + "---|" * len(COLUMNS),
    ]
    for ds in data.DATASETS:
        cells = [_cell(results, column=c, dataset=ds, pred_len=12) for c, _ in COLUMNS]
        out.append(
            f"| {ds} | "
            + " | ".join(
                "–" if r is None else f"{r['ade_joint']:.2f} / {r['fde_joint']:.2f}" for r in cells
            )
            + " |"
        )
    out.append("")
    return "\n".join(out)


# Issue 12's targets for the StarNet column (five-set averages, best-of-20): horizon -> the
# (ADE, FDE) it must not exceed; and the interaction's least FDE gain over its own LSTM.
TARGETS_M = {12: (0.25, 0.45), 8: (0.19, 0.33)}
INTERACTION_GAIN = 0.05


def targets_table(results: dict) -> list[str]:
    """Issue 12's targets, each measured from the cells below or '–' where one is missing:
    the five-set averages, no set worse than the models shipped before (models/noise/), and
    what the interaction buys over the no-interaction LSTM it was trained from."""

    def cells(column: str, pred_len: int = 12) -> list:
        return [
            _cell(results, column=column, dataset=ds, pred_len=pred_len) for ds in data.DATASETS
        ]

    def verdict(ok: bool | None) -> str:
        return "–" if ok is None else ("met" if ok else "**not met**")

    out = [
        "## Issue 12's targets",
        "",
        "The StarNet column against the bars issue 12 sets (12 and 8 steps, best-of-20, seed 0), "
        "computed from the tables below.",
        "",
        "| target | measured | |",
        "|---|---|---|",
    ]
    for pred_len, (ade_max, fde_max) in TARGETS_M.items():
        row = cells("starnet", pred_len)
        mean = None
        if all(r is not None for r in row):
            mean = {m: float(np.mean([r[m] for r in row])) for m in ("ade", "fde")}
        ok = None if mean is None else mean["ade"] <= ade_max and mean["fde"] <= fde_max
        out.append(
            f"| {pred_len} steps, five-set average ≤ {ade_max:.2f} / {fde_max:.2f} | "
            f"{_pair(mean)} | {verdict(ok)} |"
        )
    for ds, new, old in zip(data.DATASETS, cells("starnet"), cells(NOISE_COLUMN), strict=True):
        ok = None
        if new is not None and old is not None:
            ok = new["ade"] <= old["ade"] and new["fde"] <= old["fde"]
        out.append(
            f"| {ds}: no worse than before (models/noise/: {_pair(old)}) | {_pair(new)} | "
            f"{verdict(ok)} |"
        )
    for ds, star, lstm in zip(data.DATASETS, cells("starnet"), cells("lstm"), strict=True):
        if star is None or lstm is None:
            out.append(f"| {ds}: the interaction lowers FDE ≥ 5 % against its LSTM | – | – |")
            continue
        gain = 1 - star["fde"] / lstm["fde"]
        out.append(
            f"| {ds}: the interaction lowers FDE ≥ 5 % against its LSTM | "
            f"{100 * gain:+.1f} % ({star['fde']:.3f} vs {lstm['fde']:.3f}) | "
            f"{verdict(gain >= INTERACTION_GAIN)} |"
        )
    out += [
        "",
        "The last rows compare each shipped StarNet with the LSTM baseline of its fold, the "
        "stage one it was trained from (README, Training): StarNet is that LSTM plus the "
        "stage-two budget, so this is not the issue's same-budget comparison, which the "
        "Ablation table makes where its rows are trained.",
        "",
    ]
    return out


def transfer_table(results: dict) -> list[str]:
    """StarNet against its no-interaction LSTM on dilated test sets (issue 12's done-when:
    no worse at every s and on every set, ADE and FDE within TRANSFER_TOLERANCE_M)."""
    out = [
        "## Transfer: people spread apart (dilation), 12 steps",
        "",
        "Every test track moved away from its recording's mean position by (s − 1) · (its first "
        "position − that mean): each person's own motion is unchanged, so CVM and the "
        "no-interaction LSTM score the same at every s (tests hold both to that); only what "
        "StarNet reads of where the others are changes. ETH/UCY crowds stand within 6–8 m of "
        "their centre; s = 8 is a plaza or a station hall. 'holds': StarNet no worse than the "
        f"LSTM by more than {TRANSFER_TOLERANCE_M} m in ADE and in FDE.",
        "",
        "| s | dataset | StarNet (ours) | LSTM (ours) | StarNet − LSTM | holds |",
        "|---|---|---|---|---|---|",
    ]
    for s in DILATIONS:
        for ds in data.DATASETS:
            star, lstm = (
                _cell(results, column=c, dataset=ds, pred_len=12, dilate=s)
                for c in ("starnet", "lstm")
            )
            if star is None or lstm is None:
                out.append(f"| {s:g} | {ds} | {_pair(star)} | {_pair(lstm)} | – | – |")
                continue
            d_ade, d_fde = star["ade"] - lstm["ade"], star["fde"] - lstm["fde"]
            holds = max(d_ade, d_fde) <= TRANSFER_TOLERANCE_M
            out.append(
                f"| {s:g} | {ds} | {_pair(star)} | {_pair(lstm)} | "
                f"{d_ade:+.3f} / {d_fde:+.3f} | {'yes' if holds else '**no**'} |"
            )
    out += [
        "",
        "Commands: `" + command("starnet", "<set>", 12, dilate=4) + "` (s = 2, 4, 8; and the "
        "same with `models/lstm-<set>.pt`); s = 1 is the first table's cell.",
        "",
    ]
    return out


NESTED_RESULTS = Path("results/nested")


def nested_results(folder: Path = NESTED_RESULTS) -> list[dict]:
    """The folds' nested-check results (research/nested.py), in DATASETS order, then "all"."""
    order = [*data.DATASETS, "all"]
    found = [json.loads(f.read_text()) for f in folder.glob("*.json")]
    return sorted(found, key=lambda r: order.index(r["fold"]))


def nested_table(checks: list[dict]) -> list[str]:
    """Each fold's stage two retrained without each place it trains on, against its LSTM there,
    and what the fold ships by the rule (research/nested.py)."""
    out = [
        "## Nested check: the interaction on places it never saw, 12 steps",
        "",
        "Validation reads the val splits of the places a fold trains on, so it cannot say "
        "whether the interaction carries over to a new place, which is what a test set asks. "
        "`starnetd nested-check` (research/nested.py) retrains a fold's stage two by its own "
        "recipe and budget without one place's files at a time (eth, hotel, univ, Zara: "
        "zara1, zara2 and zara03 are one street), and scores it and the fold's LSTM on that "
        "place's train and val files, spread apart as in the Transfer table. The interaction "
        "never saw the place; the frozen host trained on its train files and was selected on "
        "its val files, in both columns alike. The rule, fixed before any inner run "
        "trained: a fold keeps its interaction only if at "
        f"every place and every s it is no worse than the LSTM by more than "
        f"{TRANSFER_TOLERANCE_M} m (ADE and FDE) and lowers the places' mean FDE at s = 1; "
        "otherwise it ships its stage two's epoch-0 candidate, exactly its LSTM. No test "
        "file is read. A fold that ships its epoch-0 candidate replaces the checked stage two "
        "in models/ (git keeps it; `scripts/train_all.sh` checks its runs/ copy), so a "
        "check rerun on models/ finds epoch 0 and skips. Cells: StarNet − LSTM, ADE / FDE (m).",
        "",
        "| fold | held out | agents | LSTM at s = 1 | "
        + " | ".join(f"s = {s:g}" for s in DILATIONS)
        + " |",
        "|---|---|---|---|" + "---|" * len(DILATIONS),
    ]
    missing = [f for f in (*data.DATASETS, "all") if f not in {c["fold"] for c in checks}]
    verdicts = [f"- {', '.join(missing)}: not run yet."] if missing else []
    for check in checks:
        fold = check["fold"]
        if "skipped" in check:
            verdicts.append(f"- {fold}: not checked, {check['skipped']}.")
            continue
        for place in sorted({r["scene"] for r in check["rows"]}):
            rows = {r["s"]: r for r in check["rows"] if r["scene"] == place}
            base = rows[1.0]["lstm"]
            deltas = [
                f"{rows[s]['starnet']['ade'] - rows[s]['lstm']['ade']:+.3f} / "
                f"{rows[s]['starnet']['fde'] - rows[s]['lstm']['fde']:+.3f}"
                for s in DILATIONS
            ]
            out.append(
                f"| {fold} | {place} | {base['agents']} | {base['ade']:.3f} / {base['fde']:.3f} | "
                + " | ".join(deltas)
                + " |"
            )
        worse = ", ".join(check["worse_than_tolerance"]) or "none"
        verdict = (
            "keeps its interaction"
            if check["keep_interaction"]
            else "**ships its LSTM** (stage two's epoch 0)"
        )
        verdicts.append(
            f"- {fold}: mean FDE gain at s = 1 {check['mean_fde_gain_s1']:+.4f} m; worse than "
            f"{TRANSFER_TOLERANCE_M} m at: {worse}. It {verdict}."
        )
    return [*out, "", *verdicts, ""]


def coverage_table(results: dict) -> list[str]:
    out = [
        "## Coverage: best-of-N as N grows, 12 steps",
        "",
        "The latent-noise StarNet models (`models/noise/`) with N samples instead of 20, "
        "i.i.d. Gaussian noise and quasi-random noise (`--noise sobol`: one scrambled Sobol "
        "sequence, shifted per track and tick; engine/noise.py). A curve still falling at "
        "N = 200 means the model can predict where people go but its 20 outputs do not cover "
        "it. The last row is the StarNet column: 20 learned hypotheses, trained "
        "winner-takes-all (model/starnet.py), in place of 20 draws.",
        "",
        "| N | noise | " + " | ".join(data.DATASETS) + " | average |",
        "|---|---|" + "---|" * (len(data.DATASETS) + 1),
    ]
    for n in COVERAGE_SAMPLES:
        for noise in ("gaussian", "sobol"):
            cells = [
                _cell(results, column=NOISE_COLUMN, dataset=ds, pred_len=12, samples=n, noise=noise)
                for ds in data.DATASETS
            ]
            out.append(_pair_row(f"{n} | {noise}", cells))
    # a cell with ade_top1 is a weighted (learned-hypotheses) model's
    learned = [_cell(results, column="starnet", dataset=ds, pred_len=12) for ds in data.DATASETS]
    learned = [r if r is not None and "ade_top1" in r else None for r in learned]
    out.append(_pair_row("20 | learned hypotheses", learned))
    out += [
        "",
        "Commands: `" + command(NOISE_COLUMN, "<set>", 12, samples=200, noise="sobol") + "`.",
        "",
    ]
    return out


def hypotheses_table(results: dict) -> list[str]:
    """A model with learned hypotheses weights them: best-of-20 against its most probable
    hypothesis alone (what a planner reading only the top one gets), where measured."""
    cells = [_cell(results, column="starnet", dataset=ds, pred_len=12) for ds in data.DATASETS]
    if not any(r is not None and "ade_top1" in r for r in cells):
        return []
    top1 = [
        None if r is None or "ade_top1" not in r else {"ade": r["ade_top1"], "fde": r["fde_top1"]}
        for r in cells
    ]
    return [
        "## Learned hypotheses: the best of 20 and the most probable one, 12 steps",
        "",
        "The StarNet column's weights (`weights` [N, K] on the wire) rank its 20 hypotheses; "
        "'most probable' scores each target's highest-weight hypothesis alone.",
        "",
        "| hypotheses scored | " + " | ".join(data.DATASETS) + " | average |",
        "|---|" + "---|" * (len(data.DATASETS) + 1),
        _pair_row("best of 20", cells),
        _pair_row("most probable", top1),
        "",
        "Commands: the first table's (`--json` prints `ade_top1`, `fde_top1`).",
        "",
    ]


def ablation_table(results: dict) -> list[str]:
    out = [
        "## Ablation (issue 12), 12 steps",
        "",
        "`scripts/ablate_issue12.sh`: every row trained with the same CPU budget per fold "
        "(a two-stage row splits it 25 : 35 between its stages), selected on validation ADE; "
        "ADE / FDE with i.i.d. and with quasi-random (`--noise sobol`) noise.",
        "",
        "| row | " + " | ".join(f"{ds} | {ds} sobol" for ds in ABLATION_SETS) + " |",
        "|---|" + "---|" * (2 * len(ABLATION_SETS)),
    ]
    for row, what in ABLATION_ROWS:
        cells = [
            _pair(_cell(results, column=f"ablation/{row}", dataset=ds, pred_len=12, noise=noise))
            if noise in _ablation_noises(row)
            else "(no noise)"
            for ds in ABLATION_SETS
            for noise in ("gaussian", "sobol")
        ]
        out.append(f"| {what} | " + " | ".join(cells) + " |")
    for star_row, host_row, budgets in ABLATION_GAINS:  # the bar: 5 % of FDE or more
        for ds in ABLATION_SETS:
            star, host = (
                _cell(results, column=f"ablation/{row}", dataset=ds, pred_len=12)
                for row in (star_row, host_row)
            )
            if star is not None and host is not None:
                gain = 1 - star["fde"] / host["fde"]
                verdict = "meets" if gain >= 0.05 else "does **not** meet"
                change = "lowers" if gain >= 0 else "raises"
                out += [
                    "",
                    f"{ds}, {star_row} against {host_row} ({budgets}): the interaction "
                    f"{change} FDE by {abs(100 * gain):.1f} %: it {verdict} the issue's 5 %.",
                ]
    for ds in ABLATION_SETS:  # dilation in training is for the crowd spread apart
        spread = [
            _cell(results, column=f"ablation/{row}", dataset=ds, pred_len=12, dilate=8.0)
            for row in ABLATION_DILATED
        ]
        if all(r is not None for r in spread):
            figures = ", ".join(
                f"{row} {_pair(r)}" for row, r in zip(ABLATION_DILATED, spread, strict=True)
            )
            out += ["", f"{ds} at s = 8 (the Transfer table's dilation): {figures}."]
    if any(
        _cell(results, column=f"ablation/{row}", dataset=ds, pred_len=12, dilate=8.0)
        for row in ABLATION_DILATED
        for ds in ABLATION_SETS
    ):
        spread_cmd = command(f"ablation/{ABLATION_DILATED[0]}", "<set>", 12, dilate=8.0)
        out += ["", f"Commands at s = 8: `{spread_cmd}` (and `{ABLATION_DILATED[1]}`)."]
    # A budget of CPU time buys more epochs where GEMMs are faster (AMX against AVX2: about
    # 3 x): which CPU each row ran on says how far two rows' budgets compare.
    cpus = {}
    for row, _ in ABLATION_ROWS:
        for ds in ABLATION_SETS:
            r = _cell(results, column=f"ablation/{row}", dataset=ds, pred_len=12)
            if r is not None:
                cpus.setdefault(", ".join(r.get("trained_on") or ["not recorded"]), []).append(
                    f"{row}-{ds}"
                )
    if cpus:
        out += [
            "",
            "The CPUs each row's budget was spent on (a checkpoint records them since 2026-12-17):",
        ]
        out += [""] + [f"- {cpu}: {', '.join(names)}" for cpu, names in cpus.items()]
    out += ["", "Commands: `" + command("ablation/twostage", "<set>", 12) + "`.", ""]
    return out


def bfloat16_table(results: dict) -> list[str]:
    """The decoder's step GEMM in bfloat16 (EngineConfig.decoder_gemm; "auto" picks it on a
    CPU with AMX or AVX-512 BF16) against float32: issue 16 asks for 0.003 m at most."""
    out = [
        "## The decoder's step GEMM in bfloat16, 12 steps",
        "",
        "Same models, the decoder's step GEMM in bfloat16 (the state and the nonlinearities "
        'stay float32). The daemon\'s `decoder_gemm = "auto"` uses it only on a CPU with AMX '
        "or AVX-512 BF16, where that GEMM is several times faster (the README's bfloat16 "
        "benchmark block, `starnetd bench` on such a CPU); elsewhere bfloat16 is "
        "emulated (slower) with the same roundings, so this table can be made anywhere. The "
        "bfloat16 row runs the rollout as the daemon does: through the native kernels where "
        "they build (MKL's bfloat16 GEMM, its product kept in float32, where torch has it), "
        "else ATen's bfloat16 GEMM, its product rounded to bfloat16 (the two differ by "
        "tenths of a millimetre; the line under the table says which ran).",
        "",
        "| step GEMM | " + " | ".join(data.DATASETS) + " | average |",
        "|---|" + "---|" * (len(data.DATASETS) + 1),
    ]
    rows = {}
    for gemm in ("float32", "bfloat16"):
        rows[gemm] = [
            _cell(results, column="starnet", dataset=ds, pred_len=12, decoder_gemm=gemm)
            for ds in data.DATASETS
        ]
        out.append(_pair_row(gemm, rows[gemm], digits=3))
    if all(r is not None for r in rows["float32"] + rows["bfloat16"]):
        worst = max(
            abs(
                np.mean([r[m] for r in rows["bfloat16"]]) - np.mean([r[m] for r in rows["float32"]])
            )
            for m in ("ade", "fde")
        )
        ran = sorted(
            {
                f"{r.get('decoder_kernels', 'aten')} / {r.get('bfloat16_gemm', 'aten')}"
                for r in rows["bfloat16"]
            }
        )
        out += [
            "",
            f"Five-set average moved by at most {1000 * worst:.2f} mm (ADE or FDE), before "
            "the table's rounding to the millimetre (an average on a rounding boundary shows "
            "a step of 0.001 for less). The bfloat16 row's kernels / bfloat16 GEMM: "
            f"{', '.join(ran)}.",
        ]
    out += [
        "",
        "Commands: `" + command("starnet", "<set>", 12, decoder_gemm="bfloat16") + "`.",
        "",
    ]
    return out


def _pair(r: dict | None, digits: int = 3) -> str:
    """ "ADE / FDE" of one result, "–" where it was not computed."""
    return "–" if r is None else f"{r['ade']:.{digits}f} / {r['fde']:.{digits}f}"


def horizon_table(results: dict, pred_len: int) -> list[str]:
    """Table 2's shape: ADE and FDE rows per set plus the average, one column per method."""
    head = [name for _, name in COLUMNS] + ["StarNet (paper, Table 2)"]
    out = ["| metric | dataset | " + " | ".join(head) + " |", "|---|---|" + "---|" * len(head)]
    for metric in ("ade", "fde"):
        sums = {c: [] for c, _ in COLUMNS}
        for ds in data.DATASETS:
            row = []
            for c, _ in COLUMNS:
                r = _cell(results, column=c, dataset=ds, pred_len=pred_len)
                row.append(_fmt(r, metric))
                if r is not None:
                    sums[c].append(r[metric])
            paper = PAPER_STARNET[ds][0 if metric == "ade" else 1]
            out.append(f"| {metric.upper()} | {ds} | " + " | ".join(row) + f" | {paper:.2f} |")
        avg = [f"**{np.mean(v):.2f}**" if len(v) == 5 else "–" for v in sums.values()]
        paper_avg = np.mean([v[0 if metric == "ade" else 1] for v in PAPER_STARNET.values()])
        out.append(
            f"| {metric.upper()} | **average** | " + " | ".join(avg) + f" | **{paper_avg:.2f}** |"
        )
    return out


def same_as_lstm(results: dict, within_m: float = 1e-6) -> list[str]:
    """The sets whose StarNet cells equal its LSTM's at both horizons, ADE and FDE, to
    ``within_m`` (the order of float32 sums): the folds that ship their LSTM (the nested
    check), whose interaction weight is zero."""
    same = []
    for ds in data.DATASETS:
        pairs = [
            (
                _cell(results, column="starnet", dataset=ds, pred_len=t),
                _cell(results, column="lstm", dataset=ds, pred_len=t),
            )
            for t in (12, 8)
        ]
        if all(a is not None and b is not None for a, b in pairs) and all(
            abs(a[m] - b[m]) <= within_m for a, b in pairs for m in ("ade", "fde")
        ):
            same.append(ds)
    return same


def readme_summary(results: dict) -> str:
    """The README's accuracy block: both horizons, pointing at EVALUATION.md for commands."""
    out = []
    for pred_len in (12, 8):
        out += [f"Best-of-20 at {pred_len} steps ({pred_len * 0.4:.1f} s):", ""]
        out += [*horizon_table(results, pred_len), ""]
    if same := same_as_lstm(results):
        out += [
            f"StarNet (ours) on {', '.join(same)} is its LSTM (the same to 1e-6 m): those folds "
            "ship their LSTM, the interaction off (its weight zero), by validation (the best "
            "epoch is stage two's first) or by the nested check's rule, neither of which reads "
            "a test file (EVALUATION.md, Nested check). Speed scaling's range (up to × 1.6) is "
            "eth's time base, from the data's README (EVALUATION.md's disclosures).",
            "",
        ]
    out.append(
        "Every cell is one `starnetd eval ... --json` run, listed in "
        "[EVALUATION.md](EVALUATION.md) with by-observed-length, rotation, transfer "
        "(dilation), coverage (best-of-N, quasi-random noise), bfloat16, ablation and "
        "Social-GAN joint tables; `starnetd report` reruns them and rewrites this block. A row "
        "of the ablation (`scripts/ablate_issue12.sh`, its checkpoint the best epoch so far "
        "while it trains) stays empty while its run dir here (`runs/ablation/<row>-<set>/`) "
        "says it trains on."
    )
    return "\n".join(out)


def training_runs(logs: Path = Path("models/training-logs")) -> list[dict]:
    """The closing summary (a JSON object) of each training log written by
    scripts/train_all.sh; a run that was resumed has one summary per session, the last counts."""
    runs = []
    for log_path in sorted(logs.glob("*.log")):
        text = log_path.read_text()
        start = text.rfind("\n{\n")
        if start < 0:
            continue
        try:
            summary = json.loads(text[start:])
        except json.JSONDecodeError:
            continue
        runs.append({"name": log_path.stem, **summary})
    return runs


def training_table(runs: list[dict], models: Path = Path("models")) -> str:
    """One row per shipped checkpoint: from its training log where we have it, else from the
    metadata the checkpoint itself stores (epoch and validation metrics, no timing)."""
    from starnetd.model.checkpoint import read_checkpoint

    by_name = {r["name"]: r for r in runs}
    out = [
        "| checkpoint | epochs run | s / epoch | best epoch | val ADE | val FDE |",
        "|---|---|---|---|---|---|",
    ]
    for path in sorted(models.glob("*.pt")):
        r = by_name.get(path.stem)
        if r is not None:
            val = r.get("best_val") or {}
            per_epoch = r["seconds_per_epoch"]  # None: no epoch trained (an epoch-0 candidate)
            out.append(
                f"| {path} | {r['epochs']} | {'–' if per_epoch is None else f'{per_epoch:.0f}'} | "
                f"{r['best_epoch']} | {val['ade']:.3f} | {val['fde']:.3f} |"
            )
        else:
            meta = read_checkpoint(path)
            val = meta.get("val_metrics") or {}
            out.append(
                f"| {path} | – | – (log lost) | {meta.get('epoch', '–')} | "
                f"{val.get('ade', float('nan')):.3f} | {val.get('fde', float('nan')):.3f} |"
            )
    return "\n".join(out)


def _pair_row(label: str, cells: list, digits: int = 2) -> str:
    vals = [_pair(r, digits) for r in cells]
    if all(r is not None for r in cells):
        mean = {m: np.mean([r[m] for r in cells]) for m in ("ade", "fde")}
        avg = _pair(mean, digits)
    else:
        avg = "–"
    return f"| {label} | " + " | ".join(vals) + f" | {avg} |"
