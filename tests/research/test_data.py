import numpy as np
import pytest

from starnetd.research import data

# shared/data/eth_ucy README: Social-GAN windowing, 8 + 12 frames, >= 2 targets per window.
EXPECTED_TARGETS = {"eth": 181, "hotel": 1053, "univ": 24334, "zara1": 2253, "zara2": 5833}
EXPECTED_WINDOWS = {"eth": 70, "hotel": 301, "univ": 947, "zara1": 602, "zara2": 921}


@pytest.mark.parametrize("dataset", data.DATASETS)
def test_standard_test_counts(data_root, dataset):
    windows = data.windows(data.load_split(data_root, dataset, "test"), obs_len=8, pred_len=12)
    assert len(windows) == EXPECTED_WINDOWS[dataset]
    assert sum(int(w.target.sum()) for w in windows) == EXPECTED_TARGETS[dataset]


def test_decoded_agents_follow_the_streaming_rule(zara1_test):
    rec = zara1_test[0]
    for w in data.windows(zara1_test)[::25]:
        assert w.observed[-1, w.agents].all()  # observed at the decision tick
        run = 8 - w.agent_start
        assert (run >= 2).all()
        for a, start in zip(w.agents, w.agent_start, strict=True):
            assert w.observed[start:, a].all()  # contiguous up to the tick
            if start > 0:
                assert not w.observed[start - 1, a]  # and not longer
        # targets are exactly the agents present in all 20 frames
        first = int(np.searchsorted(rec.frames, w.first_frame))
        full = rec.present[first : first + 20].all(0)
        full_ids = set(rec.ped_ids[full].tolist())
        assert set(w.ped_ids[w.agents][w.target].tolist()) == full_ids
        assert (w.agent_start[w.target] == 0).all()


def test_context_includes_pedestrians_who_leave_before_the_horizon(zara1_test):
    windows = data.windows(zara1_test)
    # Somewhere a pedestrian observed at the decision tick is not a target (the future does
    # not decide who is context), and somewhere one leaves inside the observed window.
    assert any((~w.target).any() for w in windows)
    assert any((w.observed.any(0) & ~w.observed[-1]).any() for w in windows)


def test_truncated_history_keeps_agents_and_targets(zara1_test):
    full = data.windows(zara1_test)
    short = data.windows(zara1_test, eval_obs_len=3)
    assert len(full) == len(short)
    for a, b in zip(full[::30], short[::30], strict=True):
        assert b.obs_len == 3 and a.last_tick == b.last_tick
        np.testing.assert_array_equal(a.ped_ids[a.agents], b.ped_ids[b.agents])
        np.testing.assert_array_equal(a.target, b.target)
        np.testing.assert_array_equal(a.future, b.future)
        np.testing.assert_array_equal(a.obs[-3:, a.agents], b.obs[:, b.agents])


def test_bad_data_root_names_the_path(tmp_path):
    with pytest.raises(data.DataError, match=str(tmp_path)):
        data.resolve_data_root(tmp_path)


def test_dilate_keeps_each_persons_motion_and_spreads_the_crowd(zara1_test):
    rec = zara1_test[0]
    wide = data.dilate(rec, 4.0)
    assert data.dilate(rec, 1.0) is rec
    assert np.array_equal(np.isnan(wide.positions), np.isnan(rec.positions))
    # displacements of every person, frame to frame, are unchanged
    np.testing.assert_allclose(
        np.diff(wide.positions, axis=0), np.diff(rec.positions, axis=0), atol=1e-3, equal_nan=True
    )
    first = rec.present.argmax(axis=0)
    starts = rec.positions[first, np.arange(len(rec.ped_ids))]
    wide_starts = wide.positions[first, np.arange(len(rec.ped_ids))]
    mean = np.nanmean(rec.positions.reshape(-1, 2), axis=0)
    np.testing.assert_allclose(wide_starts - mean, 4.0 * (starts - mean), atol=1e-3)


def test_dilate_window_keeps_each_persons_motion(zara1_test):
    w = data.windows(zara1_test)[40]
    wide = data.dilate_window(w, 4.0)
    assert data.dilate_window(w, 1.0) is w
    for a, b in ((w.obs, wide.obs), (w.future, wide.future)):
        np.testing.assert_allclose(np.diff(b, axis=0), np.diff(a, axis=0), atol=1e-3)
    first = w.observed.argmax(axis=0)
    cols = np.arange(w.obs.shape[1])
    starts, wide_starts = w.obs[first, cols], wide.obs[first, cols]
    np.testing.assert_allclose(
        wide_starts - starts.mean(0), 4.0 * (starts - starts.mean(0)), atol=1e-3
    )
    # each agent's future moves with its own observed track
    tgt = w.target  # present at every future step
    np.testing.assert_allclose(
        (wide.future - w.future)[:, tgt],
        (wide.obs - w.obs)[-1:, w.agents[tgt]].repeat(w.future.shape[0], 0),
        atol=1e-4,
    )


def test_scale_window_scales_every_speed_and_distance(zara1_test):
    w = data.windows(zara1_test)[40]
    fast = data.scale_window(w, 1.6)
    assert data.scale_window(w, 1.0) is w
    for a, b in ((w.obs, fast.obs), (w.future, fast.future)):
        np.testing.assert_allclose(np.diff(b, axis=0), 1.6 * np.diff(a, axis=0), atol=1e-3)
    # distances between people scale too, about the observed mean (which stays put)
    np.testing.assert_allclose(
        np.nanmean(fast.obs.reshape(-1, 2), 0), np.nanmean(w.obs.reshape(-1, 2), 0), atol=1e-3
    )
    assert np.array_equal(np.isnan(fast.obs), np.isnan(w.obs))
    assert np.array_equal(np.isnan(fast.future), np.isnan(w.future))
