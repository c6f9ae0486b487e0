"""The nested leave-one-scene-out check: places, the rule, and a whole check on a tiny fold."""

import fcntl
import json
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from starnetd.cli import main
from starnetd.config import TrainConfig
from starnetd.model.checkpoint import load_model
from starnetd.research import data, nested
from starnetd.research.evaluate import DILATIONS, TRANSFER_TOLERANCE_M
from starnetd.research.train import _load_windows, train


def test_every_file_of_the_data_has_its_place(data_root):
    names = {
        f.name
        for ds in data.DATASETS
        for s in data.SPLITS
        for f in data.split_files(data_root, ds, s)
    }
    places = {n: data.scene_of(n) for n in names}
    assert set(places.values()) == set(data.SCENES)
    assert places["crowds_zara03_train.txt"] == "zara"  # training-only, the same street
    assert places["uni_examples_val.txt"] == "univ"
    with pytest.raises(data.DataError, match="no scene"):
        data.scene_of("atc_station.txt")


def test_a_split_without_a_place_or_of_one_place_only(data_root):
    every = {r.name for r in data.load_split(data_root, "hotel", "train")}
    without = {
        r.name for r in data.load_split(data_root, "hotel", "train", exclude_scenes=("univ",))
    }
    only = {r.name for r in data.load_split(data_root, "hotel", "train", only_scene="univ")}
    assert only == {n for n in every if n.startswith(("students", "uni_examples"))} != set()
    assert without == every - only
    assert {data.scene_of(n) for n in without} == {"eth", "zara"}
    with pytest.raises(data.DataError, match="unknown scene 'zara1'"):
        data.load_split(data_root, "hotel", "train", exclude_scenes=("zara1",))
    with pytest.raises(data.DataError, match="no train files"):
        data.load_split(data_root, "hotel", "train", only_scene="hotel")  # the fold's test place


def _row(scene, s, d_ade, d_fde):
    return {
        "scene": scene,
        "s": s,
        "lstm": {"ade": 0.3, "fde": 0.6},
        "starnet": {"ade": 0.3 + d_ade, "fde": 0.6 + d_fde},
    }


def test_the_rule_keeps_an_interaction_only_where_every_place_and_spread_holds():
    good = [_row(p, s, -0.002, -0.004) for p in ("eth", "univ") for s in DILATIONS]
    assert nested.decide(good) == {
        "keep_interaction": True,
        "mean_fde_gain_s1": pytest.approx(0.004),
        "worse_than_tolerance": [],
    }
    # within the tolerance it holds; past it, at one spread of one place, it does not
    edge = [*good[:-1], _row("univ", 8.0, 0.0, TRANSFER_TOLERANCE_M - 1e-9)]
    assert nested.decide(edge)["keep_interaction"]
    bad = [*good[:-1], _row("univ", 8.0, 0.0, TRANSFER_TOLERANCE_M + 1e-4)]
    assert nested.decide(bad)["keep_interaction"] is False
    assert nested.decide(bad)["worse_than_tolerance"] == ["univ s=8"]
    # within the tolerance everywhere, but no FDE gain on average at s = 1: no
    flat = [
        _row(p, s, 0.001, 0.001 if p == "eth" else -0.0005)
        for p in ("eth", "univ")
        for s in DILATIONS
    ]
    assert nested.decide(flat)["keep_interaction"] is False
    with pytest.raises(ValueError, match="s = 1"):
        nested.decide([_row("eth", 2.0, 0, 0)])


@pytest.fixture
def two_place_root(tmp_path, data_root) -> Path:
    """A hotel fold of two places, 400-line slices of a Zara and a univ file, as its train and
    val splits (the fold's own test place is not needed)."""
    for source, name in (
        ("crowds_zara03_train.txt", "crowds_zara03"),
        ("uni_examples_train.txt", "uni_examples"),
    ):
        lines = (data_root / "hotel" / "train" / source).read_text().splitlines()[:400]
        for split in ("train", "val"):
            (tmp_path / "hotel" / split).mkdir(parents=True, exist_ok=True)
            (tmp_path / "hotel" / split / f"{name}_{split}.txt").write_text("\n".join(lines) + "\n")
    (tmp_path / "zara1" / "test").mkdir(parents=True)  # what resolve_data_root looks for
    return tmp_path


def _cli(*args) -> dict:
    result = CliRunner().invoke(main, [*args], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)  # the logs go to stderr


@pytest.mark.slow
def test_a_fold_is_checked_on_each_place_it_never_saw_and_ships_by_the_rule(
    two_place_root, monkeypatch
):
    threads = torch.get_num_threads()
    root = two_place_root
    common = [
        *("train", "--test-set", "hotel", "--data-root", str(root), "--batch-windows", "16"),
        *("--samples", "4", "--threads", "1", "--no-progress", "--max-epochs", "1"),
    ]
    lstm, star = root / "lstm.pt", root / "star.pt"
    _cli(*common, "--out", str(lstm), "--run-dir", str(root / "a"), "--no-interaction")
    _cli(
        *common,
        *("--out", str(star), "--run-dir", str(root / "b")),
        *("--model-config", "host_frame=agent", "--model-config", "hub_input=bump"),
        *("--model-config", "agent_feature=bump", "--model-config", "agent_embed=16"),
        *("--train-config", f"init_from={lstm}", "--train-config", "freeze_init=true"),
        *("--train-config", "dilate_prob=0.5", "--train-config", "dilate_max=8"),
    )
    raw = torch.load(star, weights_only=True)
    torch.save({**raw, "epoch": 1}, star)  # as if epoch 1 won (the tiny set may pick 0)
    check = [
        *("nested-check", "--fold", "hotel", "--model", str(star), "--lstm", str(lstm)),
        *("--out-dir", str(root / "nested"), "--data-root", str(root)),
    ]
    # one lane trains only its place and scores nothing
    assert CliRunner().invoke(main, [*check, "--scene", "univ"]).stdout == ""
    assert not (root / "nested" / "hotel.json").exists()
    assert not (root / "nested" / "starnet-hotel-without-zara").exists()
    summary = _cli(*check, "--ship", str(root / "shipped.pt"))
    torch.set_num_threads(threads)
    result = json.loads((root / "nested" / "hotel.json").read_text())
    assert summary == {k: v for k, v in result.items() if k != "rows"}
    assert [(r["scene"], r["s"]) for r in result["rows"]] == [
        (p, s) for p in ("univ", "zara") for s in DILATIONS
    ]
    assert {k: result[k] for k in nested.decide(result["rows"])} == nested.decide(result["rows"])
    for place, files in (("univ", "uni_examples"), ("zara", "crowds_zara03")):
        _, meta = load_model(root / "nested" / f"starnet-hotel-without-{place}.pt")
        assert meta["train_config"]["exclude_scenes"] == [place]
        assert not any(f.startswith(files) for f in meta["train_files"])  # never trained on it
        assert any(f.startswith(files) for f in meta["learned_from"])  # but its frozen host did
        assert meta["train_files"]  # on the other place's
        assert meta["train_config"]["dilate_max"] == 8.0  # the fold's own recipe
        cfg = nested.stage_two_config(star, lstm, exclude_scenes=(place,))
        val = [r.name for r in _load_windows(root, cfg, "val")]  # nor selected on it
        assert val and not any(n.startswith(files) for n in val)
        # scored on exactly the held-out place's train and val recordings
        scored = {w.recording for w in nested.held_out_windows(root, "hotel", place, 1.0)}
        assert scored == {f"{files}_train", f"{files}_val"}
        rows = [r for r in result["rows"] if r["scene"] == place]
        # the LSTM reads nobody else: spreading the crowd leaves it where it was (to float32's
        # rounding of the moved positions)
        for r in rows:
            assert r["lstm"] == pytest.approx(rows[0]["lstm"], abs=1e-5), r["s"]
        assert rows[0]["lstm"]["agents"] > 0

    # both ways the rule can go, forced: a kept interaction ships the stage two as trained;
    # a rejected one its epoch-0 candidate, which predicts exactly as the LSTM, with its log
    windows = nested.held_out_windows(root, "hotel", "zara", 4.0)
    for keep in (True, False):
        verdict = {"keep_interaction": keep, "mean_fde_gain_s1": 0.0, "worse_than_tolerance": []}
        monkeypatch.setattr(nested, "decide", lambda rows, v=verdict: v)
        _cli(*check, "--ship", str(root / "shipped.pt"))
        torch.set_num_threads(threads)
        shipped, meta = load_model(root / "shipped.pt")
        log = root / "shipped.log"
        if keep:
            assert (root / "shipped.pt").read_bytes() == star.read_bytes() and not log.exists()
        else:
            assert meta["epoch"] == 0 and shipped.cfg.agent_feature == "bump"
            assert nested.score(root / "shipped.pt", windows) == nested.score(lstm, windows)
            assert json.loads(log.read_text())["best_epoch"] == 0  # report.training_runs reads it
    monkeypatch.undo()
    with pytest.raises(ValueError, match="is not the stage one of"):
        nested.stage_two_config(star, root / "nested" / "starnet-hotel-without-zara.pt")
    bad = CliRunner().invoke(main, [*check, "--ship", str(star)])
    assert bad.exit_code == 2 and "another file than --model" in bad.output

    # a stage two whose best epoch is 0 is its LSTM already: nothing to check or train
    zero = root / "shipped.pt"
    skipped = _cli(*check[:4], str(zero), *check[5:], "--ship", str(root / "again.pt"))
    assert skipped["keep_interaction"] is False and "skipped" in skipped
    assert (root / "again.pt").read_bytes() == zero.read_bytes()


def test_one_run_dir_is_trained_by_one_process_at_a_time(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    with open(run_dir / "lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as another process training it
        with pytest.raises(RuntimeError, match="another process is training"):
            train(TrainConfig(), tmp_path, tmp_path / "out.pt", run_dir)
