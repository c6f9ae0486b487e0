"""The demo's parts: the social-force crowd, the figure, and the whole demo over loopback Zenoh."""

from __future__ import annotations

import shlex
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from starnetd.cli import main as cli_main
from starnetd.tools.sim import Crowd, SimConfig

PROJECT = Path(__file__).resolve().parents[2]
MODELS = PROJECT / "models"


def run_crowd(seed: int, duration_s: float = 60.0):
    crowd = Crowd(SimConfig(), seed=seed)
    frames = list(crowd.frames(duration_s, 10.0))
    return crowd, frames


def test_crowd_is_deterministic_for_a_seed():
    _, a = run_crowd(3, 20.0)
    _, b = run_crowd(3, 20.0)
    _, c = run_crowd(4, 20.0)
    assert len(a) == len(b) == 200
    for (sa, ia, xa), (sb, ib, xb) in zip(a, b, strict=True):
        assert sa == sb and ia == ib
        np.testing.assert_array_equal(xa, xb)
    assert any(
        ia != ic or not np.array_equal(xa, xc)
        for (_, ia, xa), (_, ic, xc) in zip(a, c, strict=True)
    )


def test_frames_are_stamped_at_the_rate_and_ids_churn():
    _, frames = run_crowd(0)
    stamps = np.array([s for s, _, _ in frames])
    np.testing.assert_allclose(np.diff(stamps), 0.1, atol=1e-9)
    assert stamps[0] == 0.0
    seen = set().union(*(ids for _, ids, _ in frames))
    assert len(seen) > 3 * max(len(ids) for _, ids, _ in frames)  # people leave, others come
    for _, ids, xy in frames:
        assert xy.shape == (len(ids), 2) and len(set(ids)) == len(ids)
        assert ((xy > 0) & (xy < [16.0, 12.0])).all()  # the walls hold


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_people_avoid_each_other_and_reach_their_goals(seed):
    crowd, frames = run_crowd(seed)
    # Closest approach over every internal step, not only the emitted frames.
    assert crowd.stats.min_distance_m > 0.3, crowd.stats
    for _, _, xy in frames[::5]:
        if len(xy) > 1:
            d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
            assert d[np.triu_indices(len(xy), 1)].min() > 0.3
    left = crowd.stats.spawned - len(crowd.people)
    assert left > 50
    assert crowd.stats.reached >= 0.9 * left, crowd.stats


def test_plot_scene_writes_a_png_with_something_drawn(tmp_path):
    import matplotlib.image

    from starnetd.tools.plot import plot_scene

    rng = np.random.default_rng(0)
    t = np.arange(8)[:, None] * 0.4
    observed = {1: np.hstack([t, 0.1 * t]), 2: np.hstack([5 - t, 2 + 0 * t])}
    samples = {
        tid: past[-1] + np.cumsum(rng.normal([0.4, 0.0], 0.1, (20, 12, 2)), axis=1)
        for tid, past in observed.items()
    }
    actual = {1: observed[1][-1] + np.arange(1, 13)[:, None] * [0.4, 0.04]}
    path = plot_scene(tmp_path / "scene.png", observed, samples, actual, "scene test, tick 7")
    assert path.stat().st_size > 10_000
    pixels = matplotlib.image.imread(path)
    assert pixels.ndim == 3 and pixels.shape[0] > 200
    assert np.ptp(pixels[..., :3].reshape(-1, 3), axis=0).max() > 0.5  # not one colour
    # Coloured (non-grey) pixels: the trajectories, not only axes and text.
    rgb = pixels[..., :3]
    assert ((rgb.max(axis=-1) - rgb.min(axis=-1)) > 0.3).mean() > 0.001


@pytest.mark.slow
def test_run_demo_end_to_end(tmp_path):
    from starnetd.tools.demo import run_demo

    model = MODELS / "best.pt"
    if not model.exists():
        model = MODELS / "starnet-zara1.pt"
    lines = []
    result = run_demo(
        model_path=model,
        duration_s=6.0,
        rate_hz=10.0,
        out_png=tmp_path / "demo.png",
        record=tmp_path / "demo.rec",
        echo=lines.append,
    )
    assert result["ticks"] > 0
    assert result["frames_sent"] == 60
    assert result["frames_rejected"] == 0 and result["status"]["frames_rejected"] == 0, result
    assert result["status"]["frames_received"] == 60
    assert result["tracks_seen"] > 0
    assert Path(result["png"]).stat().st_size > 10_000
    assert 5 <= len(lines) <= 15  # a line a second, not a line a frame
    # the command the demo suggests, as a user runs it
    hint = next(line for line in lines if line.startswith("recorded "))
    argv = shlex.split(hint[hint.index("(starnetd plot ") + 1 : hint.rindex(")")])[1:]
    again = tmp_path / "again.png"
    r = CliRunner().invoke(cli_main, [*argv, "--out", str(again)])
    assert r.exit_code == 0, r.output
    assert again.stat().st_size > 10_000


@pytest.mark.parametrize(
    "model, seen", [("best.pt", ["crowds_zara01"]), ("starnet-zara1.pt", [])], ids=["best", "fold"]
)
def test_a_replay_says_when_the_model_trained_on_its_file(tmp_path, data_root, model, seen):
    """models/best.pt trains on every set's train files, crowds_zara01_train among them:
    its live errors on the zara1 test file are no test scores, and the demo says so."""
    from starnetd.tools.demo import run_demo

    lines = []
    result = run_demo(
        model_path=MODELS / model,
        duration_s=2.0,
        out_png=tmp_path / "demo.png",
        data_root=data_root,
        dataset="zara1",
        echo=lines.append,
    )
    assert result["trained_on_test"] == seen
    assert any("these are no test scores" in line for line in lines) == bool(seen), lines
