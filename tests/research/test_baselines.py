import pytest

from starnetd.research import data
from starnetd.research.baselines import predict_baseline
from starnetd.research.evaluate import evaluate_windows

# shared/notes/accuracy-anchors.md, "CVM / CVM-S, SGAN protocol (ours)": ADE, FDE per set.
ANCHORS = {
    (12, "cvm"): {
        "eth": (1.00, 2.23),
        "hotel": (0.32, 0.62),
        "univ": (0.52, 1.17),
        "zara1": (0.43, 0.96),
        "zara2": (0.33, 0.73),
    },
    (12, "cvm-s"): {
        "eth": (0.86, 1.89),
        "hotel": (0.25, 0.46),
        "univ": (0.39, 0.82),
        "zara1": (0.31, 0.62),
        "zara2": (0.23, 0.48),
    },
    (8, "cvm"): {
        "eth": (0.67, 1.36),
        "hotel": (0.26, 0.48),
        "univ": (0.31, 0.67),
        "zara1": (0.25, 0.54),
        "zara2": (0.21, 0.45),
    },
    (8, "cvm-s"): {
        "eth": (0.52, 0.98),
        "hotel": (0.18, 0.32),
        "univ": (0.23, 0.45),
        "zara1": (0.18, 0.34),
        "zara2": (0.14, 0.29),
    },
}


@pytest.mark.parametrize("pred_len,name", list(ANCHORS))
def test_baselines_match_reference_figures(data_root, pred_len, name):
    for dataset, (ade, fde) in ANCHORS[(pred_len, name)].items():
        windows = data.windows(data.load_split(data_root, dataset, "test"), pred_len=pred_len)
        r = evaluate_windows(
            windows, lambda b, k, t: predict_baseline(name, b, k, t, 0), 20, pred_len
        )
        assert r["ade"] == pytest.approx(ade, abs=0.01), (dataset, r)
        assert r["fde"] == pytest.approx(fde, abs=0.01), (dataset, r)


def test_cvm_is_deterministic_and_cvm_s_is_not(zara1_test):
    from starnetd.research.batch import collate

    b = collate(data.windows(zara1_test)[:5])
    cvm = predict_baseline("cvm", b, 3, 12, 0)
    assert (cvm[0] == cvm[2]).all()
    cvms = predict_baseline("cvm-s", b, 3, 12, 0)
    assert not (cvms[0] == cvms[2]).all()


def test_dilation_leaves_cvm_unchanged(data_root):
    """CVM reads only a person's own track: spreading the crowd cannot move its figures."""
    from starnetd.research.evaluate import run_evaluation

    ref = run_evaluation("zara1", baseline="cvm", data_root=data_root)
    for s in (2.0, 8.0):
        wide = run_evaluation("zara1", baseline="cvm", data_root=data_root, dilate=s)
        assert (wide["windows"], wide["agents"]) == (ref["windows"], ref["agents"])
        for key in ("ade", "fde", "ade_joint", "fde_joint"):
            assert wide[key] == pytest.approx(ref[key], abs=1e-4), (s, key)


def test_the_most_likely_sample_is_scored_alone():
    """ErrorSums' top-1 metric: each target's highest-weight sample, not its best one."""
    import torch

    from starnetd.research.batch import collate
    from starnetd.research.evaluate import ErrorSums

    w = data.windows(data.load_split(data.resolve_data_root(None), "zara1", "test"))[5]
    b = collate([w])
    truth = b.future[:12].unsqueeze(0)  # [1, T, A, 2]
    pred = torch.cat([truth, truth + 1.0, truth + 3.0])  # errors 0, sqrt 2, 3 sqrt 2
    agents = b.agent_ped.shape[0]
    weights = torch.tensor([0.2, 0.7, 0.1]).expand(agents, 3)
    sums = ErrorSums()
    sums.add(pred, b, weights)
    r = sums.result()
    assert r["ade"] == pytest.approx(0.0, abs=1e-6)
    assert r["ade_top1"] == pytest.approx(2**0.5, abs=1e-5)
    assert r["fde_top1"] == pytest.approx(2**0.5, abs=1e-5)
    plain = ErrorSums()
    plain.add(pred, b)
    assert "ade_top1" not in plain.result()
