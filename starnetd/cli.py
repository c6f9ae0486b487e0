"""The ``starnetd`` command line: each command builds its config and calls one function."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import sys
import time
from pathlib import Path

import click

from starnetd import __version__
from starnetd.config import NOISE_KINDS  # stdlib only: the CLI starts without numpy or torch
from starnetd.serve.lifecycle import (  # stdlib only
    EXIT_CONFIG,
    EXIT_TRANSPORT,
    exit_without_teardown,
    run_until_signalled,
)

DATASETS = ["eth", "hotel", "univ", "zara1", "zara2"]  # data.DATASETS, without importing numpy

log = logging.getLogger("starnetd")

# eval and plot: a hypotheses model predicts its own K (engine/noise.py model_samples)
SAMPLES_OPTION = click.option(
    "--samples",
    default=None,
    type=click.IntRange(1),
    help="K (default: 20, or the model's K learned hypotheses).",
)
DATA_ROOT_HELP = (
    "ETH/UCY root (<set>/<split>/*.txt); default $STARNET_DATA, else ../shared/data/eth_ucy"
)


class _JsonLines(logging.Formatter):
    """One JSON object a line (--log-format json), for log stores that index fields (Loki,
    Elasticsearch, journald's JSON export): a message with a newline or a traceback stays one
    record, where the text format splits it into lines that read as records of their own."""

    converter = time.gmtime  # ts is UTC (its Z)

    def format(self, record: logging.LogRecord) -> str:
        line = {
            "ts": self.formatTime(record, "%Y-%m-%dT%H:%M:%S") + f".{int(record.msecs):03d}Z",
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            line["exception"] = self.formatException(record.exc_info)
        if record.stack_info:
            line["stack"] = self.formatStack(record.stack_info)
        return json.dumps(line, ensure_ascii=False, default=str)


def _setup_logging(level: str, fmt: str = "text") -> None:
    handler = logging.StreamHandler(sys.stderr)
    if fmt == "json":
        handler.setFormatter(_JsonLines())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=getattr(logging, level.upper()), handlers=[handler])


class _Finite(click.FloatRange):
    """A FloatRange of finite numbers: nan passes every comparison of FloatRange's (each is
    false), and inf passes one with no upper bound."""

    def convert(self, value, param, ctx):
        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return number


_SECONDS = _Finite(min=0, min_open=True, max=86_400.0)  # a wait: > 0, at most a day


def _transport_error() -> type[Exception]:
    """session.TransportError, imported only when an exception is being matched: the CLI
    starts without zenoh."""
    from starnetd.session import TransportError

    return TransportError


def _data_error() -> type[Exception]:
    from starnetd.research.data import DataError

    return DataError


class _Commands(click.Group):
    """Every command's Zenoh failure is one line and exit 4, not a traceback."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except _transport_error() as exc:  # evaluated only once an exception propagates
            log.error("%s", exc)
            sys.exit(EXIT_TRANSPORT)
        except _data_error() as exc:  # a recording or data root that cannot be read
            log.error("%s", exc)
            sys.exit(2)


@click.group(cls=_Commands)
@click.version_option(__version__)
@click.option(
    "--log-level",
    default="info",
    show_default=True,
    type=click.Choice(["debug", "info", "warning", "error"]),
    help="Logging level.",
)
@click.option(
    "--log-format",
    default="text",
    show_default=True,
    envvar="STARNETD_LOG_FORMAT",
    type=click.Choice(["text", "json"]),
    help="Log lines on stderr: text, or one JSON object a line (ts, level, logger, message, "
    "exception) for log stores that index fields. Also $STARNETD_LOG_FORMAT.",
)
def main(log_level: str, log_format: str) -> None:
    """starnetd: StarNet pedestrian trajectory prediction (ETH/UCY) and its streaming engine."""
    _setup_logging(log_level, log_format)


@main.command()
@click.option(
    "--test-set",
    type=click.Choice([*DATASETS, "all"]),
    required=True,
    help="Leave-one-out fold to train (its <set>/train split), or 'all' "
    "for the deployment model (every set's train split).",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="Where the best-validation checkpoint is written.",
)
@click.option(
    "--run-dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Resume state (last.pt); default runs/<out stem>.",
)
@click.option("--data-root", default=None, help=DATA_ROOT_HELP)
@click.option("--no-interaction", is_flag=True, help="Train the plain LSTM baseline (no hub).")
@click.option("--max-epochs", default=60, show_default=True, type=click.IntRange(1))
@click.option(
    "--patience",
    default=8,
    show_default=True,
    type=click.IntRange(1),
    help="Epochs without a better validation ADE before stopping.",
)
@click.option(
    "--max-minutes",
    default=120.0,
    show_default=True,
    type=_Finite(0.1),
    help="CPU-time budget (all threads; counted across resumes): the run stops before an "
    "epoch that would pass it.",
)
@click.option("--batch-windows", default=64, show_default=True, type=click.IntRange(1))
@click.option(
    "--samples",
    default=20,
    show_default=True,
    type=click.IntRange(1),
    help="K of the best-of-K loss.",
)
@click.option(
    "--loss",
    type=click.Choice(["agent", "scene"]),
    default="agent",
    show_default=True,
    help="agent: per-pedestrian best-of-K ADE; scene: eq. 10 as printed.",
)
@click.option("--lr", default=1e-3, show_default=True, type=float)
@click.option("--threads", default=2, show_default=True, type=click.IntRange(1))
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--progress/--no-progress", default=True, show_default=True)
@click.option(
    "--model-config",
    "model_options",
    multiple=True,
    metavar="KEY=VALUE",
    help="Set a ModelConfig key (config.py), e.g. host_frame=agent; repeatable.",
)
@click.option(
    "--train-config",
    "train_options",
    multiple=True,
    metavar="KEY=VALUE",
    help="Set a TrainConfig key (config.py), e.g. dilate_prob=0.5; repeatable; wins over "
    "the flags above.",
)
def train(
    test_set,
    out,
    run_dir,
    data_root,
    no_interaction,
    max_epochs,
    patience,
    max_minutes,
    batch_windows,
    samples,
    loss,
    lr,
    threads,
    seed,
    progress,
    model_options,
    train_options,
) -> None:
    """Train StarNet (or the LSTM baseline) on one leave-one-out fold; resumable."""
    from starnetd.config import ConfigError, ModelConfig, TrainConfig, parse_overrides
    from starnetd.research.train import fold_config
    from starnetd.research.train import train as run_training

    try:
        model_keys = parse_overrides(ModelConfig, model_options)
        train_keys = parse_overrides(TrainConfig, train_options)
        if "datasets" in train_keys:
            raise ConfigError("datasets: chosen by --test-set")
        cfg = fold_config(
            None if test_set == "all" else test_set,
            **{
                "max_epochs": max_epochs,
                "patience": patience,
                "max_minutes": max_minutes,
                "batch_windows": batch_windows,
                "samples": samples,
                "loss": loss,
                "lr": lr,
                "threads": threads,
                "seed": seed,
                **train_keys,
            },
            model={"interaction": not no_interaction, **model_keys},
        )
    except ConfigError as exc:
        raise click.UsageError(str(exc)) from exc
    result = run_training(
        cfg, data_root, out, run_dir or Path("runs") / out.stem, progress=progress
    )
    click.echo(json.dumps(result, indent=2))


@main.command("eval")
@click.option(
    "--model",
    "model_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Checkpoint to evaluate (or use --baseline).",
)
@click.option(
    "--baseline",
    type=click.Choice(["cvm", "cvm-s"]),
    default=None,
    help="Evaluate a constant-velocity baseline instead of a model.",
)
@click.option(
    "--dataset", type=click.Choice(DATASETS), required=True, help="Test set (its <set>/test split)."
)
@click.option("--data-root", default=None, help=DATA_ROOT_HELP)
@SAMPLES_OPTION
@click.option(
    "--pred-len",
    default=12,
    show_default=True,
    type=click.IntRange(1),
    help="Predicted steps of 0.4 s (12 standard; 8 = the horizon of the paper's Table 2).",
)
@click.option(
    "--obs-len",
    default=8,
    show_default=True,
    type=click.IntRange(2, 8),
    help="Observed ticks shown to the model (same windows and targets as 8).",
)
@click.option("--seed", default=0, show_default=True, type=int, help="Noise seed.")
@click.option(
    "--streaming",
    is_flag=True,
    help="Replay each test file frame by frame through the streaming engine.",
)
@click.option(
    "--rotate",
    "rotation_deg",
    default=0.0,
    show_default=True,
    type=float,
    help="Rotate every test scene by this many degrees first (invariance check).",
)
@click.option(
    "--dilate",
    default=1.0,
    show_default=True,
    type=_Finite(min=0.0, min_open=True),
    help="Spread each test file's people apart by this factor first, each one's own motion "
    "unchanged (transfer test; research/data.py dilate).",
)
@click.option(
    "--noise",
    type=click.Choice(NOISE_KINDS),
    default="gaussian",
    show_default=True,
    help="Latent noise: i.i.d. draws or quasi-random (engine/noise.py); a model only.",
)
@click.option(
    "--decoder-gemm",
    type=click.Choice(["float32", "bfloat16", "auto"]),
    default="float32",
    show_default=True,
    help="dtype of the decoder's step GEMM (EngineConfig.decoder_gemm); auto: bfloat16 on a "
    "CPU with AMX or AVX-512 BF16.",
)
@click.option(
    "--allow-trained-on-test",
    is_flag=True,
    help="Score a model that trained on (part of) a test recording (models/best.pt trains on "
    "every set's train files): the result names them, its scores are no test scores.",
)
@click.option("--threads", default=2, show_default=True, type=click.IntRange(1))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def eval_command(
    model_path,
    baseline,
    dataset,
    data_root,
    samples,
    pred_len,
    obs_len,
    seed,
    streaming,
    rotation_deg,
    dilate,
    noise,
    decoder_gemm,
    allow_trained_on_test,
    threads,
    as_json,
) -> None:
    """Best-of-K ADE/FDE (per agent and Social-GAN joint) on a test set."""
    import torch

    from starnetd.research.evaluate import run_evaluation

    if (model_path is None) == (baseline is None):
        raise click.UsageError("give exactly one of --model or --baseline")
    if noise != "gaussian" and baseline:
        raise click.UsageError("--noise is a model's latent noise; a baseline has its own")
    if streaming and baseline:
        raise click.UsageError("--streaming runs a model; baselines have no streaming engine")
    if streaming and (rotation_deg or obs_len != 8):
        raise click.UsageError("--streaming replays the files as they are: drop --rotate/--obs-len")
    torch.set_num_threads(threads)
    result = run_evaluation(
        dataset=dataset,
        model_path=model_path,
        baseline=baseline,
        data_root=data_root,
        samples=samples,
        pred_len=pred_len,
        obs_len=obs_len,
        seed=seed,
        streaming=streaming,
        rotation_deg=rotation_deg,
        progress=not as_json,
        dilate=dilate,
        noise=noise,
        decoder_gemm=decoder_gemm,
        allow_trained_on_test=allow_trained_on_test,
    )
    if as_json:
        click.echo(json.dumps(result))
    else:
        click.echo(format_result(result))


def format_result(r: dict) -> str:
    lines = [
        f"{r['model']} on {r['dataset']} (pred_len {r['pred_len']}, obs_len {r['obs_len']}, "
        f"K={r['samples']}, seed {r['seed']}{', streaming' if r['streaming'] else ''})",
        f"  windows {r['windows']}, target agents {r['agents']}",
        f"  {'':12}{'ADE':>8}{'FDE':>8}",
        f"  {'per agent':12}{r['ade']:8.4f}{r['fde']:8.4f}",
        f"  {'joint':12}{r['ade_joint']:8.4f}{r['fde_joint']:8.4f}",
    ]
    if "ade_top1" in r:
        lines.append(f"  {'most likely':12}{r['ade_top1']:8.4f}{r['fde_top1']:8.4f}")
    if r.get("trained_on_test"):
        lines.append(f"  not test scores: the model trained on {', '.join(r['trained_on_test'])}")
    elif "trained_on_test" in r and r["trained_on_test"] is None:
        lines.append("  the checkpoint records no training files: what it has seen is unknown")
    return "\n".join(lines)


@main.command("nested-check")
@click.option(
    "--fold",
    type=click.Choice([*DATASETS, "all"]),
    required=True,
    help="Leave-one-out fold, or 'all' (best.pt: give --model and --lstm).",
)
@click.option(
    "--model",
    "starnet_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="The fold's stage two, whose recipe is retrained; default models/starnet-<fold>.pt.",
)
@click.option(
    "--lstm",
    "lstm_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Its stage one (frozen host); default models/lstm-<fold>.pt.",
)
@click.option(
    "--out-dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("runs/nested"),
    show_default=True,
)
@click.option("--data-root", default=None, help=DATA_ROOT_HELP)
@click.option(
    "--scene",
    "scenes",
    multiple=True,
    help="Train only the runs without these places, and score nothing (one lane of several); "
    "repeatable; default: every place, then score.",
)
@click.option("--threads", default=1, show_default=True, type=click.IntRange(1))
@click.option(
    "--ship",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the checkpoint the fold ships here: --model if it keeps its interaction, "
    "else stage two's epoch-0 candidate (its LSTM).",
)
def nested_check(fold, starnet_path, lstm_path, out_dir, data_root, scenes, threads, ship) -> None:
    """Retrain a fold's stage two without each place in turn and score it there against its
    stage one (research/nested.py): whether the fold's interaction transfers. Resumable."""
    from starnetd.research.nested import run_check, ship_fold

    if fold == "all" and not (starnet_path and lstm_path):
        raise click.UsageError("--fold all: give --model and --lstm (best.pt's stage one)")
    starnet_path = starnet_path or Path(f"models/starnet-{fold}.pt")
    lstm_path = lstm_path or Path(f"models/lstm-{fold}.pt")
    if ship and ship.resolve() == starnet_path.resolve():
        raise click.UsageError("--ship: another file than --model (it is what the check reads)")
    result = run_check(fold, starnet_path, lstm_path, out_dir, data_root, list(scenes), threads)
    if result is None:
        return
    if ship:
        ship_fold(result, starnet_path, lstm_path, ship, out_dir, data_root)
    click.echo(json.dumps({k: v for k, v in result.items() if k != "rows"}))


@main.command()
@click.option(
    "--results",
    default="results/evaluation.json",
    show_default=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="Raw results (kept, resumable).",
)
@click.option(
    "--out",
    default="EVALUATION.md",
    show_default=True,
    type=click.Path(dir_okay=False, path_type=Path),
)
@click.option("--data-root", default=None, help=DATA_ROOT_HELP)
@click.option("--rerun", is_flag=True, help="Re-run every cell, not only the missing ones.")
@click.option("--threads", default=2, show_default=True, type=click.IntRange(1))
@click.option(
    "--column",
    "columns",
    multiple=True,
    type=click.Choice(["lstm", "cvm", "cvm-s", "starnet"]),
    help="Only these columns (repeatable); default all.",
)
@click.option(
    "--dataset",
    "datasets",
    multiple=True,
    type=click.Choice(DATASETS),
    help="Only these test sets (repeatable); default all.",
)
def report(results, out, data_root, rerun, threads, columns, datasets) -> None:
    """Run every evaluation of EVALUATION.md and render it (accuracy tables with commands).

    Cells already computed from the checkpoint now on disk are kept; a cell whose checkpoint
    changed is re-run."""
    import torch

    from starnetd.research.report import run_report

    torch.set_num_threads(threads)
    run_report(
        results,
        out,
        data_root=data_root,
        only_missing=not rerun,
        columns=set(columns),
        datasets=set(datasets),
    )
    click.echo(f"wrote {out}")


@main.command()
@click.option(
    "--quick",
    is_flag=True,
    help="Fewer sizes and repeats: a few minutes on 2 cores, against some 20 for the whole.",
)
@click.option("--threads", default=2, show_default=True, type=click.IntRange(1))
@click.option("--no-zenoh", is_flag=True, help="Skip the end-to-end and capacity runs.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option(
    "--write",
    "write_md",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write this Markdown file (BENCHMARKS.md) from the figures.",
)
@click.option(
    "--tiers",
    "tiers_only",
    is_flag=True,
    help="Only the prediction tiers: bytes per tick, codec µs, the compact tier's error "
    "(with --write: README.md's tiers table alone).",
)
@click.option(
    "--dashboard",
    "dashboard_only",
    is_flag=True,
    help="Only the dashboard: 20 scenes x 50 tracks at 2.5 Hz through `starnetd dashboard` "
    "(with --write: README.md's dashboard table alone).",
)
@click.option(
    "--ros2",
    "ros2_only",
    is_flag=True,
    help="Only the ROS 2 side: the encode ms and bytes of a MarkerArray and a planner message "
    "at 10 and 100 tracks (with --write: README.md's ros2 table alone; needs the ros2 extra).",
)
@click.option(
    "--fleet",
    "fleet_only",
    is_flag=True,
    help="Only the fleet: capacity of 1 instance x N threads vs N instances x 1 thread, and "
    "the failover gap over 10 kills (with --write: README.md's fleet table alone).",
)
@click.option(
    "--neighbours",
    "neighbours_only",
    is_flag=True,
    help="Only a small scene's end to end beside a heavy one: alone, beside 1,000 tracks in "
    "real time and at 8 x real time on its worker, beside them pinned to another worker (with "
    "--write: README.md's neighbours table alone).",
)
@click.option(
    "--baselines",
    "baselines_only",
    is_flag=True,
    help="Only our tick against Social GAN at N = 10, 100, 200, 500, its samples from one "
    "encoding and from the authors' loop (with --write: README.md's baselines table alone).",
)
@click.option(
    "--checkpoint",
    "checkpoints",
    multiple=True,
    type=click.Path(exists=True, dir_okay=False),
    help="Only the per-tick cost of these checkpoints side by side (give two or more, the "
    "reference first; with --write: README.md's checkpoints table alone).",
)
@click.option(
    "--setting",
    "settings",
    multiple=True,
    help="Only the end to end of one scene through the daemon, once per setting (a top-level "
    'line of its TOML config, "helpers_sched_idle = false"; "" for the defaults), the settings '
    "taking turns --runs times.",
)
@click.option(
    "--tracks", default=100, show_default=True, type=click.IntRange(1), help="With --setting."
)
@click.option(
    "--runs", default=3, show_default=True, type=click.IntRange(1), help="With --setting."
)
def bench(
    quick,
    threads,
    no_zenoh,
    as_json,
    write_md,
    tiers_only,
    dashboard_only,
    ros2_only,
    fleet_only,
    neighbours_only,
    baselines_only,
    checkpoints,
    settings,
    tracks,
    runs,
) -> None:
    """Per-tick cost vs this machine's compute floor and a pairwise baseline; Zenoh latency."""
    from starnetd.config import DaemonConfig
    from starnetd.engine.cpu import keep_freed_heap
    from starnetd.research.docs import has_block, replace_block
    from starnetd.tools.bench import (
        benchmarks_markdown,
        cpu_kind_key,
        format_table,
        format_tiers,
        run_bench,
        tier_figures,
    )

    # The engines timed here run under the daemon's heap (a fresh daemon's, whatever sizes ran
    # before): with glibc's own thresholds a size's ticks faulted their buffers in or not
    # depending on the largest size timed before it.
    keep_freed_heap(DaemonConfig().heap_keep_mb)

    def one_part(block: str, flag: str, measure, render) -> None:
        """A part measured alone (measure() -> its figures): its block of the --write file,
        checked before measuring (README.md holds them all), then JSON or the table."""
        if write_md and not has_block(write_md, block):
            raise click.UsageError(
                f"{write_md} has no <!-- BEGIN {block} --> block to write (README.md holds "
                f"{flag}'s table)",
                ctx=click.get_current_context(),
            )
        figures = measure()
        if write_md:
            replace_block(
                write_md,
                block,
                f"Measured by `starnetd bench {flag} --write {write_md}`:\n\n" + render(figures),
            )
        click.echo(json.dumps(figures) if as_json else render(figures))

    if settings:
        if write_md or no_zenoh:
            raise click.UsageError("--setting measures through the daemon and writes nothing")
        from starnetd.engine.cpu import cpu_info
        from starnetd.tools.bench import cpu_line
        from starnetd.tools.bench_zenoh import format_settings_e2e, settings_e2e

        rows = settings_e2e(settings, threads, tracks, runs, ticks=30 if quick else 100)
        info = cpu_info()
        if as_json:
            click.echo(json.dumps({"cpu": info, "threads": threads, "runs": rows}))
        else:
            click.echo(f"{cpu_line(info)}; {threads} torch threads, {tracks} tracks at 2.5 Hz\n")
            click.echo(format_settings_e2e(rows))
        return
    if checkpoints:
        from starnetd.tools.bench import checkpoint_figures, format_checkpoints

        if len(checkpoints) < 2:
            raise click.UsageError("--checkpoint: give two or more (the reference first)")
        flag = " ".join(f"--checkpoint {c}" for c in checkpoints)
        return one_part(
            "checkpoints",
            flag,
            lambda: checkpoint_figures(checkpoints, measured=10 if quick else 40, threads=threads),
            format_checkpoints,
        )
    if fleet_only:
        from starnetd.tools.bench_fleet import fleet_figures, format_fleet

        flag = "--fleet --quick" if quick else "--fleet"
        return one_part("fleet", flag, lambda: fleet_figures(threads, quick), format_fleet)
    if neighbours_only:
        from starnetd.tools.bench_neighbours import (
            default_cases,
            format_neighbours,
            neighbour_figures,
        )

        flag = "--neighbours --quick" if quick else "--neighbours"
        return one_part(
            "neighbours",
            flag,
            lambda: neighbour_figures(threads, 30 if quick else 100, default_cases(quick)),
            format_neighbours,
        )
    if baselines_only:
        from starnetd.tools.bench import baseline_figures, format_baseline_figures

        flag = "--baselines --quick" if quick else "--baselines"
        return one_part(
            "baselines", flag, lambda: baseline_figures(threads, quick), format_baseline_figures
        )
    if ros2_only:
        from starnetd.tools.bench_ros2 import format_ros2, ros2_figures

        return one_part("ros2", "--ros2", ros2_figures, format_ros2)
    if dashboard_only:
        from starnetd.tools.bench_dashboard import dashboard_figures, format_dashboard

        return one_part("dashboard", "--dashboard", dashboard_figures, format_dashboard)
    if tiers_only:
        import torch

        torch.set_num_threads(threads)
        return one_part("tiers", "--tiers", tier_figures, format_tiers)
    result = run_bench(
        quick=quick,
        threads=threads,
        with_zenoh=not no_zenoh,
        progress=lambda msg: log.info("%s", msg),
    )
    if write_md:
        cmd = (
            "starnetd bench"
            + (" --quick" if quick else "")
            + f" --threads {threads}"
            + (" --no-zenoh" if no_zenoh else "")
            + f" --write {write_md}"
        )
        old = write_md.read_text() if write_md.exists() else ""
        write_md.write_text(benchmarks_markdown(old, result, cmd, os.cpu_count()))
        kind = cpu_kind_key(result.get("cpu", {}))
        replace_block(
            Path("README.md"),
            f"benchmarks-{kind}",
            f"Measured by `{cmd}` ({os.cpu_count()} CPUs; full figures in "
            f"[{write_md}]({write_md})):\n\n{format_table(result)}",
        )
    click.echo(json.dumps(result) if as_json else format_table(result))


@main.command()
@click.option(
    "--messages", default=20_000, show_default=True, type=click.IntRange(1), help="Hostile ones."
)
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the fuzzer.")
@click.option("--model", "model_path", default="models/best.pt", show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def soak(messages, seed, model_path, as_json) -> None:
    """Hostile messages through a real daemon while a good scene streams (issue 11).

    Exits 1 when the daemon died or did not account for every message.
    """
    from starnetd.tools.soak import SoakConfig, format_summary, run_soak

    result = run_soak(
        SoakConfig(messages=messages, seed=seed, model_path=model_path),
        progress=lambda msg: log.info("%s", msg),
    )
    click.echo(json.dumps(result) if as_json else format_summary(result))
    checks = result["targets"]
    sys.exit(0 if checks["alive"] and checks["accepted + rejected + held = messages"] else 1)


@main.command()
@click.option("--model", "model_path", default="models/best.pt", show_default=True)
@click.option(
    "--duration",
    "duration_s",
    default=20.0,
    show_default=True,
    type=_Finite(min=1.0),
    help="Seconds to run before stopping by itself.",
)
@click.option(
    "--rate",
    "rate_hz",
    default=10.0,
    show_default=True,
    type=_Finite(min=0.5),
    help="Detection frames per second published by the simulated tracker.",
)
@click.option(
    "--out",
    "out_png",
    default="demo.png",
    show_default=True,
    help="PNG of observed, predicted (samples) and actual trajectories.",
)
@click.option(
    "--record",
    default=None,
    help="Also record every message to this file (for `starnetd plot --stream`).",
)
@click.option(
    "--data-root",
    default=None,
    help="Replay a real ETH/UCY test file instead of the simulated crowd, and report live ADE/FDE.",
)
@click.option("--dataset", default="zara1", show_default=True, type=click.Choice(DATASETS))
@click.option(
    "--speed",
    default=4.0,
    show_default=True,
    type=_Finite(min=0.1),
    help="Replay speed factor (with --data-root).",
)
@click.option("--seed", default=0, show_default=True, type=int)
@click.option(
    "--dashboard",
    "dashboard_at",
    default=None,
    is_flag=False,
    flag_value="127.0.0.1:8080",
    metavar="HOST:PORT",
    help="Serve the fleet dashboard on the demo (alone: 127.0.0.1:8080); open it in a browser.",
)
def demo(
    model_path, duration_s, rate_hz, out_png, record, data_root, dataset, speed, seed, dashboard_at
) -> None:
    """Daemon, simulated crowd and a robot on loopback: a first look, then a PNG."""
    from starnetd.model.checkpoint import CheckpointError
    from starnetd.tools.demo import run_demo

    try:
        result = run_demo(
            model_path=model_path,
            duration_s=duration_s,
            rate_hz=rate_hz,
            out_png=out_png,
            record=record,
            data_root=data_root,
            dataset=dataset,
            speed=speed,
            seed=seed,
            echo=click.echo,
            dashboard=dashboard_at,
        )
    except CheckpointError as exc:
        raise click.BadParameter(str(exc), param_hint="--model") from exc
    # the figures, not the bulky status and per-track lists (trained_on_test is short)
    shown = {
        k: v for k, v in result.items() if k == "trained_on_test" or not isinstance(v, (list, dict))
    }
    click.echo(json.dumps(shown))
    if not result["ticks"]:  # a demo that shows nothing has failed, whatever it ran
        status = result["status"]
        raise click.ClickException(
            f"the robot received no prediction ({result['daemon_ticks']} daemon ticks, "
            f"{result['frames_rejected']} frames rejected: {status['rejected_by_reason']}, "
            f"{status.get('internal_errors', 0)} internal errors): see the log above"
        )


@main.command()
@click.option("--out", "out_png", default="window.png", show_default=True)
@click.option(
    "--model",
    "model_path",
    default="models/starnet-zara1.pt",
    show_default=True,
    help="Model for a dataset window.",
)
@click.option("--dataset", default="zara1", show_default=True, type=click.Choice(DATASETS))
@click.option(
    "--index",
    default=0,
    show_default=True,
    type=click.IntRange(0),
    help="Which standard test window.",
)
@click.option("--data-root", default=None, help=DATA_ROOT_HELP)
@click.option(
    "--stream",
    "stream_file",
    default=None,
    help="Render from a recorded stream (starnetd demo --record) instead.",
)
@click.option("--scene", default="demo/plaza", show_default=True, help="Scene in the stream.")
@click.option("--tick", default=None, type=int, help="Tick in the stream [default: late].")
@SAMPLES_OPTION
@click.option("--seed", default=0, show_default=True, type=int)
def plot(out_png, model_path, dataset, index, data_root, stream_file, scene, tick, samples, seed):
    """Figure-3-style PNG of a dataset window or of a recorded prediction stream."""
    from starnetd.tools.plot import plot_recording, plot_window

    if stream_file:
        path = plot_recording(out_png, stream_file, scene, tick=tick)
    else:
        path = plot_window(
            out_png, model_path, dataset, data_root, index, samples=samples, seed=seed
        )
    click.echo(f"wrote {path}")


def zenoh_options(f):
    """--mode/--connect/--listen/--zenoh-config, as in Zenoh's own tools."""
    f = click.option(
        "--zenoh-config",
        type=click.Path(exists=True, dir_okay=False),
        default=None,
        help="Zenoh JSON5 config file; --mode, --connect and --listen override its keys.",
    )(f)
    f = click.option(
        "--listen",
        "-l",
        multiple=True,
        metavar="ENDPOINT",
        help="Endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable).",
    )(f)
    f = click.option(
        "--connect",
        "-e",
        multiple=True,
        metavar="ENDPOINT",
        help="Endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable).",
    )(f)
    f = click.option(
        "--mode",
        "-m",
        type=click.Choice(["peer", "client", "router"]),
        default=None,
        help=(
            "Zenoh session mode [default: peer, or the --zenoh-config file's; query and "
            "status given one --connect alone: client]."
        ),
    )(f)
    return f


def _question_zenoh_config(mode, connect, listen, zenoh_config):
    """The session of a question (query, status): a client when it is told one endpoint and
    nothing else names a mode, as Client(connect=...). A peer reaches the daemons it is
    connected to, and those of a peer fleet it learns of (gossip) some time after its open: a
    query at once got a part of a peer fleet's scenes, and said nothing; a client's queries
    are routed by the peer it connects to. Not with several endpoints (a client connects to
    one of them), nor for the streams (replay, watch, dashboard), which may start before
    what they connect to: a client's open fails at once where nobody listens yet, a peer's
    goes on trying."""
    if mode is None and len(connect) == 1 and not listen and zenoh_config is None:
        mode = "client"
    return _zenoh_config(None, mode, connect, listen, zenoh_config)


def _zenoh_config(base, mode, connect, listen, zenoh_config):
    from dataclasses import replace

    from starnetd.config import ZenohConfig

    base = base or ZenohConfig()
    return replace(
        base,
        mode=mode or base.mode,
        connect=tuple(connect) or base.connect,
        listen=tuple(listen) or base.listen,
        config_file=zenoh_config or base.config_file,
    )


@main.command()
@click.option(
    "--model",
    "model_path",
    default=None,
    metavar="FILE",
    help="Checkpoint to serve [default: the config's model_path, models/best.pt].",
)
@click.option(
    "--config",
    "config_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="starnetd TOML config (see deploy/starnetd.toml).",
)
@click.option("--instance", default=None, help="Instance name [default: <hostname>-<pid>].")
@click.option(
    "--samples",
    default=None,
    type=click.IntRange(1),
    help="K samples per track (default: the config's [engine] samples, 20).",
)
@click.option(
    "--seed", default=None, type=int, help="Noise seed (default: the config's [engine] seed, 0)."
)
@click.option(
    "--fleet",
    "fleet_name",
    default=None,
    help="Share the scenes with the other daemons of this fleet name (config [fleet] name).",
)
@click.option(
    "--fleet-weight",
    default=None,
    type=_Finite(min=0, min_open=True),
    help="This member's share of the scenes, relative to the others' [default: 1].",
)
@zenoh_options
def run(
    model_path,
    config_path,
    instance,
    samples,
    seed,
    fleet_name,
    fleet_weight,
    mode,
    connect,
    listen,
    zenoh_config,
) -> None:
    """Run the prediction daemon: subscribe to detections, publish predictions."""

    def start(stop, loaded, manager) -> int:
        # a signal while the daemon's modules import (torch: seconds) or its config is
        # checked raises LoadingInterrupted here: exit 0, as at every later stage
        from starnetd.serve.daemon import serve

        cfg = _daemon_config(
            model_path, config_path, instance, samples, seed, fleet_name, fleet_weight,
            (mode, connect, listen, zenoh_config),
        )  # fmt: skip
        return serve(cfg, stop, loaded, manager) if cfg is not None else EXIT_CONFIG

    exit_without_teardown(run_until_signalled(start))


def _daemon_config(
    model_path, config_path, instance, samples, seed, fleet_name, fleet_weight, zenoh_flags
):
    """run's config: the file's, with the flags over it, checked (None: refused, logged)."""
    from dataclasses import replace

    from starnetd.config import ConfigError, load_daemon_config
    from starnetd.serve.daemon import check_config

    try:
        cfg = load_daemon_config(config_path)
        engine = replace(
            cfg.engine,
            samples=samples or cfg.engine.samples,
            seed=cfg.engine.seed if seed is None else seed,
        )
        fleet = replace(
            cfg.fleet,
            name=cfg.fleet.name if fleet_name is None else fleet_name,
            weight=fleet_weight or cfg.fleet.weight,
        )
        cfg = replace(
            cfg,
            model_path=model_path or cfg.model_path,
            instance=instance or cfg.instance,
            engine=engine,
            zenoh=_zenoh_config(cfg.zenoh, *zenoh_flags),
            fleet=fleet,
        )
        check_config(cfg)
    except ConfigError as exc:
        log.error("%s", exc)
        return None
    return cfg


@main.group()
def config() -> None:
    """Daemon configuration files: check one before deploying it."""


@config.command("check")
@click.argument("file", type=click.Path(dir_okay=False))
def config_check(file) -> None:
    """Validate a starnetd TOML config and print the effective config (every key, defaults
    filled in) as TOML; exit 2 naming the key, the value and what was expected if it is bad."""
    from starnetd.config import ConfigError, load_daemon_config, to_toml
    from starnetd.serve.daemon import check_config
    from starnetd.session import security_warnings

    try:
        cfg = load_daemon_config(file)
        check_config(cfg)
    except ConfigError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_CONFIG)
    for warning in security_warnings(cfg.zenoh):  # what run logs at start
        click.echo(f"warning: {warning}", err=True)
    click.echo(
        "# effective config; [engine] dt_s, obs_len and pred_len are the checkpoint's at run time"
    )
    click.echo(to_toml(cfg), nl=False)


@main.command()
@click.argument("file", type=click.Path(exists=True, dir_okay=False))
@click.option("--scene", required=True, help="Scene name: frames go to starnet/det/<scene>.")
@click.option(
    "--speed",
    default="1.0",
    show_default=True,
    help="Playback speed factor, or 'max' for as fast as possible.",
)
@click.option(
    "--rate",
    "rate_hz",
    default=None,
    type=_Finite(min=0.1, max=1000.0),
    help="Publish at this rate (Hz), upsampling the 2.5 Hz file by interpolation (to a "
    "whole number of frames a 0.4 s step: 1 and 3 Hz both give 2.5).",
)
@zenoh_options
def replay(file, scene, speed, rate_hz, mode, connect, listen, zenoh_config) -> None:
    """Publish an ETH/UCY-format file (frame ped x y) as detection frames."""
    from starnetd.config import KeysConfig, scene_error
    from starnetd.tools.commands import replay as run_replay

    if (why := scene_error(scene)) is not None:  # the daemon's bad_scene
        raise click.BadParameter(f"{scene!r}: {why}", param_hint="--scene")
    if speed == "max":
        factor = None
    else:
        try:
            factor = float(speed)
        except ValueError:
            raise click.BadParameter(
                f"{speed!r} is neither a number nor 'max'", param_hint="--speed"
            ) from None
        if not factor > 0 or not math.isfinite(factor):  # nan fails the first
            raise click.BadParameter("must be a finite number > 0", param_hint="--speed")
    run_replay(
        _zenoh_config(None, mode, connect, listen, zenoh_config),
        KeysConfig(),
        file,
        scene,
        factor,
        rate_hz,
    )


def _scenes_argument(scene: str) -> str:
    """SCENE of query and watch: a name or a key expression that Zenoh takes."""
    from starnetd.config import KeysConfig

    _key_argument(KeysConfig().prediction_key(scene), scene, "SCENE")
    return scene


def _key_argument(key: str, value: str, hint: str) -> None:
    """BadParameter naming ``value`` unless ``key`` (made of it) is a key expression that
    Zenoh takes (Zenoh's own error, less the Rust source locations it names)."""
    import zenoh

    from starnetd.session import zenoh_error

    try:
        zenoh.KeyExpr(key)
    except zenoh.ZError as exc:
        raise click.BadParameter(f"{value!r}: {zenoh_error(exc)}", param_hint=hint) from None


_TIER_OPTION = click.option(
    "--tier",
    type=click.Choice(["full", "compact", "summary"]),
    default=None,
    help="full: float32 samples; compact: float16 offsets; summary: mean and covariance only "
    "(default: summary for watch and for a wildcard query, full for one scene's).",
)


@main.command()
@click.argument("scene", default="**")
@_TIER_OPTION
@click.option(
    "--duration",
    default=None,
    type=_SECONDS,
    help="Stop after this many seconds (default: never).",
)
@zenoh_options
def watch(scene, tier, duration, mode, connect, listen, zenoh_config) -> None:
    """Live one-line-per-scene summary of published predictions (SCENE: a name or a key
    expression such as site-a/**; summaries unless --tier says otherwise)."""
    from starnetd.config import KeysConfig
    from starnetd.tools.commands import watch as run_watch

    _scenes_argument(scene)
    run_watch(
        _zenoh_config(None, mode, connect, listen, zenoh_config),
        KeysConfig(),
        scene,
        tier or "summary",
        click.echo,
        duration_s=duration,
    )


@main.command()
@click.argument("scene", default="**")
@click.option("--track", default=None, help="Only this track id.")
@_TIER_OPTION
@click.option(
    "--timeout", default=2.0, show_default=True, type=_SECONDS, help="Seconds to wait for replies."
)
@zenoh_options
def query(scene, track, tier, timeout, mode, connect, listen, zenoh_config) -> None:
    """Latest predictions of every matching scene, as JSON (one object per line), with the
    fields of a decoded Predictions (wire/messages.py): positions, num_samples, samples
    [N, K, T, 2] or null. A wildcard gets summaries and one scene the full message, unless
    --tier says otherwise. Exits 1 when nothing matched."""
    from starnetd.config import KeysConfig
    from starnetd.tools.commands import query as run_query

    _scenes_argument(scene)
    if track is not None and ";" in track:
        raise click.BadParameter(f"{track!r}: a ';' ends a query parameter", param_hint="--track")
    found = run_query(
        _question_zenoh_config(mode, connect, listen, zenoh_config),
        KeysConfig(),
        scene,
        track,
        tier,
        timeout,
    )
    for p in found:
        fields = dataclasses.asdict(p)
        click.echo(
            json.dumps({k: v.tolist() if hasattr(v, "tolist") else v for k, v in fields.items()})
        )
    if not found:  # the daemons' notes, if any, are logged above
        log.error("no predictions for %r%s", scene, "" if track is None else f", track {track}")
        sys.exit(1)


@main.command()
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@click.option("--timeout", default=2.0, show_default=True, type=_SECONDS)
@click.option(
    "--instance",
    default=None,
    metavar="NAME",
    help="Only this instance (a key expression: '*' matches one name): exits 1 unless it "
    "answers. A container's health check names its own daemon, which another on the same "
    "router would otherwise stand in for.",
)
@zenoh_options
def status(as_json, timeout, instance, mode, connect, listen, zenoh_config) -> None:
    """Status of every live starnetd instance (or one); exits 1 when none answers."""
    from starnetd.config import KeysConfig
    from starnetd.tools.commands import status as run_status

    keys = KeysConfig()
    if instance is not None:
        _key_argument(keys.status_key(instance), instance, "--instance")
    found = run_status(
        _question_zenoh_config(mode, connect, listen, zenoh_config), keys, timeout, instance
    )
    if not found:
        if instance is None:
            log.error("no starnetd instance answered within %g s", timeout)
        else:
            log.error("instance %r did not answer within %g s", instance, timeout)
    if as_json:
        click.echo(json.dumps(found))
    else:
        for s in found:
            try:
                _echo_status(s)
            except (KeyError, TypeError, ValueError, AttributeError) as exc:
                # another version's status (or a peer's JSON): say so, show the others
                click.echo(f"{s.get('instance')!r}: a status this version cannot show ({exc!r})")
    sys.exit(0 if found else 1)


def _echo_status(s: dict) -> None:
    """One instance's status as lines (a status of another version may lack a field)."""
    lat = {k: "–" if v is None else f"{v:.1f}" for k, v in s["tick_latency_ms"].items()}
    click.echo(
        f"{s['instance']}: model {s['model']}, up {s['uptime_s']:.0f} s, "
        f"scenes {s['scenes']}, tracks {s['tracks']}, ticks {s['ticks']}, "
        f"frames {s['frames_received']} ({s['frames_rejected']} rejected), "
        f"skipped decodes {s['skipped_decodes']}, latency p50 {lat['p50']} ms "
        f"p99 {lat['p99']} ms, internal errors {s.get('internal_errors', 0)}"
    )
    for w in s.get("worker_status", []):
        click.echo(
            f"  worker {w['index']}: {'alive' if w['alive'] else 'DEAD'}, last progress "
            f"{w['last_progress_age_s']:.1f} s ago, scenes {w['scenes']}, inbox "
            f"{w['inbox_depth']}"
        )
    if s.get("fleet"):
        f = s["fleet"]
        served = f["served_scenes"]
        click.echo(
            f"  fleet {f['name']} (epoch {f['epoch']}, members {', '.join(sorted(f['members']))}; "
            f"weight {f['weight']:g}): serves {len(served)} scenes, "
            f"{sum(served.values())} tracks; standby {f['standby_scenes']} scenes, "
            f"{f.get('standby_mib', '?')} MiB ({f.get('standby_scenes_refused', '?')} new "
            f"scenes not kept, {f.get('standby_frames_trimmed', '?')} frames trimmed); "
            f"taken over {f['scenes_taken_over']}, handed over {f['scenes_handed_over']}"
        )
        for scene, tracks in served.items():
            click.echo(f"    {scene}: {tracks} tracks")


@main.command()
@click.option(
    "--http",
    "http_at",
    default="127.0.0.1:8080",
    show_default=True,
    metavar="HOST:PORT",
    help="Where the page is served (0 as the port: a free one).",
)
@click.option("--max-fps", default=5.0, show_default=True, type=_Finite(min=0.2))
@click.option(
    "--allowed-host",
    "allowed_hosts",
    multiple=True,
    metavar="NAME",
    help="A host name the page is reached by (repeatable). It always answers to IP addresses "
    "and localhost; a request for any other Host is refused (403), so that a page elsewhere "
    "cannot read the fleet by making its own name resolve here (DNS rebinding).",
)
@zenoh_options
def dashboard(http_at, max_fps, allowed_hosts, mode, connect, listen, zenoh_config) -> None:
    """A live web page for a fleet: instances, their status, the scenes, and one scene drawn
    (?scene=NAME in the URL; the busiest scene when none is named)."""
    from starnetd.client import Client
    from starnetd.config import KeysConfig
    from starnetd.dashboard import Dashboard, DashboardConfig
    from starnetd.tools.commands import wait_for_signal

    host, _, port = http_at.rpartition(":")
    if not port.isdigit():
        raise click.BadParameter(f"{http_at!r}: expected HOST:PORT", param_hint="--http")
    client = Client(
        zenoh_config=_zenoh_config(None, mode, connect, listen, zenoh_config),
        keys=KeysConfig(),
    )
    try:
        with Dashboard(
            client,
            host or "127.0.0.1",
            int(port),
            DashboardConfig(max_fps=max_fps, allowed_hosts=tuple(allowed_hosts)),
        ) as board:
            click.echo(f"starnetd dashboard on {board.url}")
            wait_for_signal()
    except OSError as exc:
        log.error("cannot serve on %s: %s", http_at, exc)
        sys.exit(2)
    finally:
        client.close()


@main.command()
@zenoh_options
@click.option(
    "--check",
    is_flag=True,
    help="Validate the config and print the endpoints the router would open and any "
    "warnings, without opening it: exit 0, or 2 naming what is wrong.",
)
def router(mode, connect, listen, zenoh_config, check) -> None:
    """A Zenoh router in-process (for tests, the demo and small sites). A config that no
    open could take (access control, auth files, endpoints) exits 2, not 4."""
    if mode not in (None, "router"):
        raise click.BadParameter(f"{mode!r}: a router runs in router mode", param_hint="--mode")
    from starnetd.config import ConfigError
    from starnetd.tools import commands

    zc = _zenoh_config(None, "router", connect, listen, zenoh_config)
    try:
        if not check:
            commands.router(zc)
            return
        opens, warnings = commands.check_router(zc)
    except ConfigError as exc:
        if check:
            click.echo(f"error: {exc}", err=True)
        else:
            log.error("%s", exc)
        sys.exit(EXIT_CONFIG)
    for section in ("listen", "connect"):
        click.echo(f"{section}: {', '.join(opens[section]) or '(none)'}")
    for warning in warnings:
        click.echo(f"warning: {warning}", err=True)


if __name__ == "__main__":
    main()
