"""EVALUATION.md and the README's generated blocks come from measured results only."""

import json

from starnetd.research import nested, report
from starnetd.research.docs import replace_block


def test_replace_block_rewrites_only_between_its_markers(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- BEGIN accuracy -->\nold\n<!-- END accuracy -->\noutro\n")
    assert replace_block(readme, "accuracy", "| new |")
    assert (
        readme.read_text()
        == "intro\n<!-- BEGIN accuracy -->\n| new |\n<!-- END accuracy -->\noutro\n"
    )
    assert not replace_block(readme, "benchmarks", "x")  # no markers: untouched
    assert "x" not in readme.read_text()


def test_report_reruns_a_cell_whose_checkpoint_changed(tmp_path, data_root, monkeypatch):
    calls = []

    def fake_evaluation(**kw):
        calls.append(kw)
        return {
            "ade": 0.5,
            "fde": 1.0,
            "ade_joint": 0.6,
            "fde_joint": 1.2,
            "windows": 1,
            "agents": 2,
        }

    monkeypatch.setattr(report, "run_evaluation", fake_evaluation)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "models" / "noise").mkdir(parents=True)
    ckpt = tmp_path / "models" / "starnet-eth.pt"
    ckpt.write_bytes(b"first")
    (tmp_path / "models" / "noise" / "starnet-eth.pt").write_bytes(b"noise")
    results, md = tmp_path / "results.json", tmp_path / "EVALUATION.md"
    columns = {"starnet", "noise/starnet"}
    run = dict(data_root=data_root, columns=columns, datasets={"eth"}, readme=tmp_path / "R.md")

    report.run_report(results, md, **run)
    first = len(calls)
    starnet = [c for c in calls if c["model_path"] == "models/starnet-eth.pt"]
    noise = [c for c in calls if c["model_path"] == "models/noise/starnet-eth.pt"]
    # StarNet: 12 and 8 steps, obs 2 and 4, two rotations, dilations 2, 4, 8 and the
    # bfloat16 step GEMM; the latent-noise model: 12 and 8 steps and 7 (N, noise) pairs
    assert (len(starnet), len(noise), first) == (10, 9, 19)
    assert sorted(c["dilate"] for c in starnet) == [1.0] * 7 + [2.0, 4.0, 8.0]
    assert [c["decoder_gemm"] for c in starnet].count("bfloat16") == 1
    assert all(c["samples"] == 20 for c in starnet)  # a hypotheses model predicts its 20
    assert sorted((c["samples"], c["noise"]) for c in noise if c["samples"] != 20) == sorted(
        (n, k) for n in (50, 100, 200) for k in ("gaussian", "sobol")
    )
    report.run_report(results, md, **run)
    assert len(calls) == first  # nothing changed: nothing re-run
    ckpt.write_bytes(b"second")
    report.run_report(results, md, **run)
    assert len(calls) == first + len(starnet)  # a new checkpoint: its cells are re-run
    stored = json.loads(results.read_text())
    assert all(r["model_sha256"] for r in stored.values())
    assert "| ADE | eth | – | – | – | 0.50 | 0.50 |" in md.read_text()


def test_report_leaves_an_ablation_row_that_is_still_training_empty(
    tmp_path, data_root, monkeypatch
):
    """scripts/ablate_issue12.sh writes a row's best epoch so far as it trains: while its run
    dir says the run goes on (here: no epoch's last.pt yet), that checkpoint is no result."""
    calls = []
    fake = {"ade": 0.5, "fde": 1.0, "ade_joint": 0.6, "fde_joint": 1.2, "windows": 1, "agents": 2}
    monkeypatch.setattr(report, "run_evaluation", lambda **kw: calls.append(kw) or fake)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "models" / "ablation").mkdir(parents=True)
    (tmp_path / "models" / "ablation" / "lstm-zara1.pt").write_bytes(b"epoch 3 of 40")
    (tmp_path / "runs" / "ablation" / "lstm-zara1").mkdir(parents=True)
    results, md = tmp_path / "results.json", tmp_path / "EVALUATION.md"
    run = dict(
        data_root=data_root,
        columns={"ablation/lstm"},
        datasets={"zara1"},
        readme=tmp_path / "R.md",
    )
    report.run_report(results, md, **run)
    assert calls == [] and not (results.exists() and json.loads(results.read_text()))
    (tmp_path / "runs" / "ablation" / "lstm-zara1").rmdir()  # trained elsewhere: committed
    report.run_report(results, md, **run)
    assert {c["model_path"] for c in calls} == {"models/ablation/lstm-zara1.pt"}


def test_the_transfer_table_says_where_starnet_is_worse_than_its_lstm():
    def cell(ade, fde):
        return {"ade": ade, "fde": fde}

    results = {}
    for s in report.DILATIONS:
        for ds in ("eth", "zara1"):
            results[report._key({"column": "lstm", "dataset": ds, "dilate": s})] = cell(0.3, 0.5)
            star = (0.28, 0.5049) if ds == "eth" else (0.29, 0.5 + 0.01 * s)
            results[report._key({"column": "starnet", "dataset": ds, "dilate": s})] = cell(*star)
    assert report._key({"column": "lstm", "dataset": "eth"}) == report._key(
        {"column": "lstm", "dataset": "eth", "dilate": 1.0}
    )  # s = 1 is the plain cell: results written before dilation keep their keys
    rows = report.transfer_table(results)
    assert "| 8 | eth | 0.280 / 0.505 | 0.300 / 0.500 | -0.020 / +0.005 | yes |" in rows
    assert "| 1 | zara1 | 0.290 / 0.510 | 0.300 / 0.500 | -0.010 / +0.010 | **no** |" in rows
    assert "| 2 | hotel | – | – | – | – |" in rows


def test_the_ablation_table_says_whether_the_interaction_buys_five_percent():
    results = {
        report._key({"column": "ablation/stage1", "dataset": "zara1"}): {"ade": 0.3, "fde": 0.5},
        report._key({"column": "ablation/twostage", "dataset": "zara1"}): {
            "ade": 0.29,
            "fde": 0.49,
        },
        report._key({"column": "ablation/stage1", "dataset": "eth"}): {"ade": 0.6, "fde": 1.0},
        report._key({"column": "ablation/lstm-schedule", "dataset": "zara1"}): {
            "ade": 0.27,
            "fde": 0.45,
        },
        report._key({"column": "ablation/twostage", "dataset": "eth"}): {"ade": 0.5, "fde": 0.9},
    }
    results[report._key({"column": "ablation/lstm-hypotheses-heading-speed", "dataset": "eth"})] = {
        "ade": 0.45,
        "fde": 0.80,
        "trained_on": ["Xeon, AVX512 + AMX", "Xeon, AVX2"],  # a run resumed on another CPU
    }
    joint = "twostage-joint-hypotheses-heading-speed"
    results[report._key({"column": f"ablation/{joint}", "dataset": "eth"})] = {
        "ade": 0.48,
        "fde": 0.84,
    }
    for row, fde in (("twostage", 0.55), ("twostage-nodilation", 0.75)):  # zara1 only
        cell = {"column": f"ablation/{row}", "dataset": "zara1", "dilate": 8.0}
        results[report._key(cell)] = {"ade": 0.3, "fde": fde}
    text = "\n".join(report.ablation_table(results))
    assert (
        "zara1 at s = 8 (the Transfer table's dilation): twostage 0.300 / 0.550, "
        "twostage-nodilation 0.300 / 0.750." in text
    )
    assert "eth at s = 8" not in text
    own = "(its own stage one, given 25/60 of the budget (16 of the 40 minutes))"
    assert (
        f"zara1, twostage against stage1 {own}: the interaction lowers FDE by 2.0 %: it does "
        "**not**" in text
    )
    assert (
        f"eth, {joint} against lstm-hypotheses-heading-speed (the same budget): the interaction "
        "raises FDE by 5.0 %: it does **not** meet" in text
    )
    assert (
        f"eth, twostage against stage1 {own}: the interaction lowers FDE by 10.0 %: it meets"
        in (text)
    )
    # the same budget and schedule without the interaction: 0.49 against 0.45
    assert (
        "zara1, twostage against lstm-schedule (the same budget, the same lr schedule): the "
        "interaction raises FDE by 8.9 %: it does **not** meet" in text
    )
    assert "zara1, twostage-joint" not in text  # neither of that pair is trained here
    assert "| LSTM, constant lr | – | – | – | – |" in text
    assert "- Xeon, AVX512 + AMX, Xeon, AVX2: lstm-hypotheses-heading-speed-eth" in text
    assert "- not recorded: lstm-schedule-zara1, stage1-zara1, stage1-eth, twostage-zara1, " in text


def test_the_hypotheses_table_scores_the_most_probable_one_where_measured():
    assert report.hypotheses_table({}) == []  # latent-noise models: no weights, no table
    results = {}
    for i, ds in enumerate(report.data.DATASETS):
        r = {"ade": 0.2 + 0.01 * i, "fde": 0.4, "ade_top1": 0.5, "fde_top1": 1.0 + 0.1 * i}
        results[report._key({"column": "starnet", "dataset": ds, "pred_len": 12})] = r
    rows = report.hypotheses_table(results)
    best = " | ".join(f"0.{20 + i} / 0.40" for i in range(5))
    top1 = " | ".join(f"0.50 / {1 + 0.1 * i:.2f}" for i in range(5))
    assert f"| best of 20 | {best} | 0.22 / 0.40 |" in rows
    assert f"| most probable | {top1} | 0.50 / 1.20 |" in rows


def test_the_targets_table_judges_every_bar_from_the_cells():
    def put(results, column, ds, ade, fde, pred_len=12):
        key = report._key({"column": column, "dataset": ds, "pred_len": pred_len})
        results[key] = {"ade": ade, "fde": fde}

    results: dict = {}
    sets = ("eth", "hotel", "univ", "zara1", "zara2")
    for ds in sets:
        put(results, "starnet", ds, 0.24, 0.44)  # the 12-step average: 0.24 / 0.44, met
        put(results, "noise/starnet", ds, 0.25, 0.44 if ds != "hotel" else 0.43)
        put(results, "lstm", ds, 0.26, 0.50 if ds != "zara2" else 0.45)
    for ds in sets[:4]:  # one 8-step cell missing: that bar is not judged
        put(results, "starnet", ds, 0.18, 0.30, pred_len=8)
    rows = {line.split(" | ")[0][2:]: line for line in report.targets_table(results)}
    assert rows["12 steps, five-set average ≤ 0.25 / 0.45"].endswith("| 0.240 / 0.440 | met |")
    assert rows["8 steps, five-set average ≤ 0.19 / 0.33"].endswith("| – | – |")
    assert rows["eth: no worse than before (models/noise/: 0.250 / 0.440)"].endswith("| met |")
    assert rows["hotel: no worse than before (models/noise/: 0.250 / 0.430)"].endswith(
        "| **not met** |"
    )
    gain = "the interaction lowers FDE ≥ 5 % against its LSTM"
    assert rows[f"eth: {gain}"].endswith("| +12.0 % (0.440 vs 0.500) | met |")
    assert rows[f"zara2: {gain}"].endswith("| +2.2 % (0.440 vs 0.450) | **not met** |")


def test_the_nested_table_shows_each_place_and_what_each_fold_ships():
    def row(scene, s, d_fde):
        return {
            "scene": scene,
            "s": s,
            "lstm": {"ade": 0.2, "fde": 0.4, "agents": 101},
            "starnet": {"ade": 0.199, "fde": 0.4 + d_fde, "agents": 101},
        }

    rows = [
        row(p, s, 0.006 if (p, s) == ("eth", 2.0) else -0.002)
        for p in ("eth", "univ")
        for s in report.DILATIONS
    ]
    checks = [
        {"fold": "hotel", "rows": rows, **nested.decide(rows)},
        {
            "fold": "univ",
            "keep_interaction": False,
            "skipped": "its best epoch is 0: it is its LSTM",
        },
    ]
    table = report.nested_table(checks)
    assert (
        "| hotel | eth | 101 | 0.200 / 0.400 | -0.001 / -0.002 | -0.001 / +0.006 "
        "| -0.001 / -0.002 | -0.001 / -0.002 |" in table
    )
    assert (
        "- hotel: mean FDE gain at s = 1 +0.0020 m; worse than 0.005 m at: eth s=2. "
        "It **ships its LSTM** (stage two's epoch 0)." in table
    )
    assert "- univ: not checked, its best epoch is 0: it is its LSTM." in table
    assert not any(line.startswith("| univ") for line in table)


def test_the_accuracy_block_names_the_sets_where_starnet_is_its_lstm():
    results = {}
    for ds in ("eth", "hotel", "univ", "zara1", "zara2"):
        for t in (12, 8):
            lstm = {"ade": 0.3, "fde": 0.5}
            star = {"ade": 0.3 + 1e-8, "fde": 0.5} if ds != "zara1" else {"ade": 0.29, "fde": 0.48}
            results[report._key({"column": "lstm", "dataset": ds, "pred_len": t})] = lstm
            results[report._key({"column": "starnet", "dataset": ds, "pred_len": t})] = star
    del results[report._key({"column": "starnet", "dataset": "hotel", "pred_len": 8})]
    assert report.same_as_lstm(results) == ["eth", "univ", "zara2"]  # hotel: a cell missing
    assert "StarNet (ours) on eth, univ, zara2 is its LSTM" in report.readme_summary(results)
    results[report._key({"column": "starnet", "dataset": "eth", "pred_len": 8})]["fde"] = 0.49
    assert report.same_as_lstm(results) == ["univ", "zara2"]
