"""Training from the command line: a few batches of the per-agent variant, resumed, evaluated."""

import json
import re
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from starnetd.cli import main
from starnetd.config import ModelConfig, TrainConfig
from starnetd.engine.cpu import cpu_description
from starnetd.model.checkpoint import load_model
from starnetd.research.train import _config_dict, _identity, fold_config, run_finished

VARIANT = [
    "--model-config",
    "host_frame=agent",
    "--model-config",
    "hub_input=bump",
    "--model-config",
    "agent_feature=bump",
    "--model-config",
    "agent_embed=16",
    "--train-config",
    "dilate_prob=0.5",
    "--train-config",
    "dilate_max=8",
    "--train-config",
    "interaction_dropout=0.3",
    "--train-config",
    "scale_prob=0.5",
    "--train-config",
    "scale_max=1.6",
]


@pytest.fixture
def tiny_root(tmp_path, data_root) -> Path:
    """A zara1 fold of one 500-line slice (42 windows) as train, val and test split."""
    lines = (data_root / "zara1" / "train" / "crowds_zara03_train.txt").read_text().splitlines()
    for split in ("train", "val", "test"):
        (tmp_path / "zara1" / split).mkdir(parents=True)
        (tmp_path / "zara1" / split / "slice.txt").write_text("\n".join(lines[:500]) + "\n")
    return tmp_path


@pytest.fixture
def restore_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _cli(*args) -> dict:
    result = CliRunner().invoke(main, [*args], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)  # the logs go to stderr


@pytest.mark.slow
def test_the_variant_trains_checkpoints_resumes_and_evaluates(tiny_root, restore_threads):
    out, run_dir = tiny_root / "variant.pt", tiny_root / "run"
    train = [
        "train",
        "--test-set",
        "zara1",
        "--data-root",
        str(tiny_root),
        "--out",
        str(out),
        "--run-dir",
        str(run_dir),
        "--batch-windows",
        "16",
        "--samples",
        "4",
        "--threads",
        "1",
        "--no-progress",
        *VARIANT,
    ]
    assert run_finished(run_dir) is None  # no run there yet
    first = _cli(*train, "--max-epochs", "1")
    assert first["epochs"] == 1 and first["best_epoch"] == 1
    # its one epoch done, the run has stopped for good; with more to go its checkpoint is the
    # best epoch so far, not the run's result (starnetd report leaves such a cell empty)
    assert run_finished(run_dir) is True
    saved = torch.load(run_dir / "last.pt", weights_only=True)
    saved["train_config"]["max_epochs"] = 5
    torch.save(saved, run_dir / "last.pt")
    assert run_finished(run_dir) is False
    model, meta = load_model(out)  # weights_only, the variant rebuilt from its meta
    assert model.cfg == ModelConfig(
        host_frame="agent", hub_input="bump", agent_feature="bump", agent_embed=16
    )
    assert meta["train_config"]["interaction_dropout"] == 0.3
    assert meta["train_config"]["dilate_max"] == 8.0
    assert meta["train_config"]["scale_max"] == 1.6
    assert meta["trained_on"] == [cpu_description()]  # the CPU the budget was spent on
    assert float(model.agent_out.weight.detach().abs().max()) > 0  # Wm starts at 0: trained

    # a run resumed on another CPU: the checkpoint names both (the first epoch's as if
    # recorded elsewhere; the second, better on the tiny set or not, then saves the best)
    saved = torch.load(run_dir / "last.pt", weights_only=True)
    saved["state"]["history"][-1]["cpu"] = "another CPU, AVX2"
    saved["state"]["best_ade"] = float("inf")  # epoch 2 is saved as the best whatever it gives
    torch.save(saved, run_dir / "last.pt")
    second = _cli(*train, "--max-epochs", "2")  # resumes at epoch 1
    assert second["epochs"] == 2
    assert load_model(out)[1]["trained_on"] == sorted(["another CPU, AVX2", cpu_description()])

    # budget stop: a run whose next epoch would pass the budget stops before it
    saved = torch.load(run_dir / "last.pt", weights_only=True)
    saved["state"]["seconds"] = saved["state"]["cpu_seconds"] = 0.0
    for h in saved["state"]["history"]:
        h["cpu_seconds"] = 1e4  # "an epoch takes 3 CPU hours" (the budget is CPU time)
    torch.save(saved, run_dir / "last.pt")
    third = _cli(*train, "--max-epochs", "3", "--max-minutes", "1")
    assert third["epochs"] == 2 and run_finished(run_dir) is True  # stopped by its budget

    evaluate = ["eval", "--model", str(out), "--dataset", "zara1", "--data-root", str(tiny_root)]
    # the tiny fold's test file is its train file: a check of the pipeline, not a score
    evaluate += ["--allow-trained-on-test", "--samples", "4", "--threads", "1", "--json"]
    batch = _cli(*evaluate)
    stream = _cli(*evaluate, "--streaming")
    assert batch["trained_on_test"] == ["slice"]
    assert batch["agents"] == stream["agents"] > 0
    for key in ("ade", "fde", "ade_joint", "fde_joint"):
        assert stream[key] == pytest.approx(batch[key], abs=1e-6), key


@pytest.mark.slow
def test_learned_hypotheses_train_and_evaluate_with_their_most_likely_one(
    tiny_root, restore_threads
):
    out = tiny_root / "hypotheses.pt"
    _cli(
        *("train", "--test-set", "zara1", "--data-root", str(tiny_root), "--out", str(out)),
        *("--run-dir", str(tiny_root / "run"), "--batch-windows", "16", "--samples", "4"),
        *("--threads", "1", "--no-progress", "--max-epochs", "1"),
        *("--model-config", "interaction=false", "--model-config", "hypotheses=4"),
    )
    model, _ = load_model(out)
    assert model.cfg.hypotheses == 4 and model.codes.shape == (4, model.cfg.noise_dim)
    evaluate = ["eval", "--model", str(out), "--dataset", "zara1", "--data-root", str(tiny_root)]
    evaluate += ["--allow-trained-on-test", "--samples", "4", "--threads", "1", "--json"]
    batch = _cli(*evaluate)
    # the most likely hypothesis alone can't beat the best of all four
    assert batch["ade_top1"] >= batch["ade"] and batch["fde_top1"] >= batch["fde"]
    result = CliRunner().invoke(main, [*evaluate[:-3], "--samples", "20"])
    assert result.exit_code != 0 and "set samples = 4" in str(result.exception), result.output


def test_a_bad_model_config_flag_is_a_usage_error(tiny_root):
    for flag, message in [
        ("host_frame=sideways", "host_frame = 'sideways': expected one of 'stream', 'agent'"),
        ("agent_embed=wide", "agent_embed = 'wide': expected an integer"),
        ("colour=red", "expected KEY=VALUE with KEY one of"),
        ("agent_feature=bump", "expected interaction = true and host_frame = 'agent'"),
    ]:
        result = CliRunner().invoke(
            main,
            [
                *("train", "--test-set", "zara1", "--out", str(tiny_root / "x.pt")),
                *("--data-root", str(tiny_root), "--model-config", flag),
            ],
        )
        assert result.exit_code == 2 and message in result.output, (flag, result.output)


def test_a_run_written_before_the_new_keys_resumes_under_their_defaults():
    old = _config_dict(fold_config("zara1"))
    for key in ("dilate_prob", "dilate_max", "interaction_dropout"):
        del old[key]
    for key in ("host_frame", "hub_input", "agent_feature", "agent_embed"):
        del old["model"][key]
    assert _identity(old) == _identity(_config_dict(fold_config("zara1", max_epochs=3)))
    variant = fold_config("zara1", model={"host_frame": "agent"})
    assert _identity(old) != _identity(_config_dict(variant))
    # a key no run read, recorded by runs before its removal: the same run
    assert _identity({**old, "val_every": 1}) == _identity(old)


def test_dilation_and_dropout_keys_are_validated():
    assert TrainConfig().dilate_prob == 0.0 and TrainConfig().interaction_dropout == 0.0
    with pytest.raises(ValueError, match=re.escape("dilate_max = 0.5: expected a number >= 1.0")):
        TrainConfig(dilate_max=0.5)
    with pytest.raises(ValueError, match=r"interaction_dropout = 0\.3: expected 0 for a model"):
        TrainConfig(interaction_dropout=0.3)


@pytest.mark.slow
def test_stage_two_starts_from_the_lstm_keeps_its_host_and_never_ends_worse(
    tiny_root, restore_threads
):
    """Two-stage training: an LSTM, then the per-agent model from it with the host frozen."""
    common = [
        *("train", "--test-set", "zara1", "--data-root", str(tiny_root)),
        *("--batch-windows", "16", "--samples", "4", "--threads", "1", "--no-progress"),
    ]
    lstm = tiny_root / "lstm.pt"
    _cli(
        *common,
        "--out",
        str(lstm),
        "--run-dir",
        str(tiny_root / "a"),
        "--no-interaction",
        "--max-epochs",
        "1",
    )
    raw = torch.load(lstm, weights_only=True)  # stage one as if trained on another CPU
    torch.save({**raw, "trained_on": ["stage one's CPU"]}, lstm)
    star = tiny_root / "star.pt"
    stage_two = [
        *common,
        *("--out", str(star), "--run-dir", str(tiny_root / "b"), "--max-epochs", "2"),
        *VARIANT[:8],  # the per-agent model, no dropout
        *("--train-config", f"init_from={lstm}", "--train-config", "freeze_init=true"),
        *("--train-config", "lr_decay_every=1", "--train-config", "lr_decay=0.5"),
    ]
    result = _cli(*stage_two)
    assert result["epochs"] == 2
    saved = torch.load(tiny_root / "b" / "last.pt", weights_only=True)
    history = saved["state"]["history"]
    assert [h["epoch"] for h in history] == [0, 1, 2]
    assert [h["lr"] for h in history[1:]] == [1e-3, 5e-4]  # the step schedule
    source, _ = load_model(lstm)
    # the best model is never worse on validation than the LSTM it started from
    assert result["best_val"]["ade"] <= history[0]["val_ade"]
    model, meta = load_model(star)
    assert meta["train_config"]["init_from"] == str(lstm)
    # stage one's CPU, and this one's where a trained epoch (not the init, epoch 0) was best
    here = [cpu_description()] if meta["epoch"] > 0 else []
    assert meta["trained_on"] == sorted(["stage one's CPU", *here])
    for name, param in source.state_dict().items():  # the host did not move
        assert torch.equal(model.state_dict()[name], param), name
    trained = saved["model"]["agent_out.weight"]
    assert float(trained.abs().max()) > 0  # Wm started at 0 and was trained


def test_init_from_a_checkpoint_that_is_not_a_part_of_the_model_is_an_error(tmp_path):
    from starnetd.model.checkpoint import save_model
    from starnetd.model.starnet import StarNet
    from starnetd.research.train import _init_from

    other = tmp_path / "wide.pt"
    narrow = StarNet(ModelConfig(interaction=False, host_hidden=8, crowd_embed=4))
    save_model(other, narrow, dt_s=0.4, obs_len=8, pred_len=12, min_obs=2)
    with pytest.raises(ValueError, match=r"not a part of this model: decoder.bias_hh \(32,\), "):
        _init_from(StarNet(ModelConfig()), other, freeze=True)
    with pytest.raises(ValueError, match="freeze_init = true: expected init_from"):
        TrainConfig(freeze_init=True)
