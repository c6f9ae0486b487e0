"""EVALUATION.md and the README's generated blocks come from measured results only."""

import json

from starnetd.research import report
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
    (tmp_path / "models").mkdir()
    ckpt = tmp_path / "models" / "starnet-eth.pt"
    ckpt.write_bytes(b"first")
    results, md = tmp_path / "results.json", tmp_path / "EVALUATION.md"
    run = dict(data_root=data_root, columns={"starnet"}, datasets={"eth"}, readme=tmp_path / "R.md")

    report.run_report(results, md, **run)
    first = len(calls)
    assert first == 6  # 12 and 8 steps, obs 2 and 4, two rotations
    report.run_report(results, md, **run)
    assert len(calls) == first  # nothing changed: nothing re-run
    ckpt.write_bytes(b"second")
    report.run_report(results, md, **run)
    assert len(calls) == 2 * first  # a new checkpoint: its cells are re-run
    stored = json.loads(results.read_text())
    assert all(r["model_sha256"] for r in stored.values())
    assert "| ADE | eth | – | – | – | 0.50 |" in md.read_text()
