"""The fused inference decoder (model/fused.py) against the reference step functions."""

from pathlib import Path

import pytest
import torch

from starnetd.config import ModelConfig
from starnetd.engine.noise import decoder_latent, sample_noise
from starnetd.model import fused as fused_module
from starnetd.model.checkpoint import load_model
from starnetd.model.fused import (
    REFERENCE_ENV,
    FusedRollout,
    FusedUnsupported,
    fused_rollout,
    select_rollout,
)
from starnetd.model.starnet import StarNet
from starnetd.research import data
from starnetd.research.batch import collate

MODELS = Path(__file__).resolve().parents[2] / "models"


@pytest.fixture(params=["aten", "native", "native-other-activation"])
def kernels(request):
    """Each fused test on every path of the elementwise stages: ATen ops, model/native, and
    model/native with the cells' activation on the loops its build does not default to."""
    if request.param == "aten":
        return None
    if request.param == "native":
        return request.getfixturevalue("native_kernels")
    return request.getfixturevalue("other_activation")


def _both(model, b, samples=6, pred_len=12, seed=0, kernels=None):
    """-> (fused, reference) predictions [K, T, A, 2] of the same batch and noise; kernels:
    the fused decoder's native module (None: its ATen path)."""
    z = decoder_latent(model, seed, b.agent_key, b.agent_tick, samples)
    with torch.no_grad():
        fused = model(b, z, pred_len, rollout=select_rollout(model, True, kernels=kernels))
        reference = model(b, z, pred_len, rollout=select_rollout(model, fused=False))
    return fused, reference


@pytest.mark.parametrize(
    "chunk_rows,one_hot_streams,interaction",
    [(1024, 8, True), (7, 8, True), (1024, 1000, True), (1024, 8, False)],
)
def test_fused_matches_the_reference_however_it_is_chunked(
    zara1_test, monkeypatch, chunk_rows, one_hot_streams, interaction, kernels
):
    """Whatever the sample chunking and whichever way the per-stream gate terms are added
    (gathered for these 15 windows' streams, or by one-hot rows when the limit is raised)."""
    monkeypatch.setattr(fused_module, "ROLLOUT_CHUNK_ROWS", chunk_rows)
    monkeypatch.setattr(fused_module, "ONE_HOT_STREAMS", one_hot_streams)
    torch.manual_seed(2)
    model = StarNet(ModelConfig(interaction=interaction)).eval()
    fused, reference = _both(model, collate(data.windows(zara1_test)[30:45]), kernels=kernels)
    torch.testing.assert_close(fused, reference, atol=1e-5, rtol=0)


# starnet-eth.pt ships its LSTM (its nested check rejected the interaction: Wm = 0); the
# ablation's eth stage two of the same recipe keeps a trained interaction from that fold here
@pytest.mark.parametrize(
    "name",
    [
        "best.pt",
        "starnet-zara1.pt",
        "ablation/twostage-hypotheses-heading-speed-eth.pt",
        "starnet-eth.pt",
        "lstm-zara1.pt",
    ],
)
def test_fused_matches_the_reference_on_the_shipped_checkpoints(zara1_test, name, kernels):
    model, _ = load_model(MODELS / name)
    b = collate(data.windows(zara1_test)[:40])
    fused, reference = _both(model, b, samples=20, kernels=kernels)
    torch.testing.assert_close(fused, reference, atol=1e-4, rtol=0)
    # trained weights: the distance is float rounding, the same order as the reference's own
    # distance from float64 (measured 4e-6 to 1.2e-5 m); 1e-4 leaves room, 1 cm would be a bug
    assert float((fused - reference).abs().max()) < 5e-5


@pytest.mark.parametrize(
    "cfg",
    [
        ModelConfig(crowd_embed=32, hub_hidden=16, host_hidden=48, noise_dim=4),
        ModelConfig(crowd_embed=96, hub_hidden=40, host_hidden=80, noise_dim=12),
        ModelConfig(crowd_embed=16, hub_hidden=8, host_hidden=24, noise_dim=2, interaction=False),
        # a hidden width of no whole 8-lane vector: the activation's scalar tails, with the
        # step's base and stream term, and with the per-agent u term
        ModelConfig(crowd_embed=32, hub_hidden=12, host_hidden=20, noise_dim=4),
        ModelConfig(
            crowd_embed=32,
            hub_hidden=12,
            host_hidden=20,
            noise_dim=4,
            host_frame="agent",
            agent_feature="bump",
        ),
    ],
)
def test_fused_matches_the_reference_at_other_sizes(zara1_test, cfg, kernels):
    torch.manual_seed(3)
    model = StarNet(cfg).eval()
    b = collate(data.windows(zara1_test)[50:60])
    fused, reference = _both(model, b, pred_len=8, kernels=kernels)
    assert fused.shape == (6, 8, reference.shape[2], 2)
    torch.testing.assert_close(fused, reference, atol=1e-5, rtol=0)


def test_fused_layout_follows_weight_updates(zara1_test):
    torch.manual_seed(1)
    model = StarNet().eval()
    b = collate(data.windows(zara1_test)[:3])
    before, _ = _both(model, b)
    with torch.no_grad():
        model.head.bias.add_(1.0)  # an optimiser step is also in place
    after, reference = _both(model, b)
    torch.testing.assert_close(after[:, 0], before[:, 0] + 1.0, atol=1e-5, rtol=0)
    torch.testing.assert_close(after, reference, atol=1e-5, rtol=0)


def test_the_environment_switch_forces_the_reference(monkeypatch, random_model):
    assert select_rollout(random_model, fused=True).__self__ is fused_rollout(random_model)
    monkeypatch.setenv(REFERENCE_ENV, "1")
    assert select_rollout(random_model, fused=True) == random_model.rollout
    assert select_rollout(random_model, fused=False) == random_model.rollout


def test_the_environment_switch_decodes_a_streaming_engine_with_its_default_kernels(
    monkeypatch, zara1_model, data_root, native_kernels
):
    """The switch made every decode of an engine whose kernels load (the default "auto",
    wherever g++ is) raise FusedUnsupported: the engine asked for the reference with the
    fused decoder's kernels. Now it runs the reference, as the fused engine predicts."""
    from starnetd.config import EngineConfig
    from starnetd.engine.streaming import SceneEngine
    from starnetd.tools.commands import replay_frames

    path = sorted((data_root / "zara1" / "test").glob("*.txt"))[0]
    frames = [f for f in replay_frames(data.read_recording(path)) if len(f[1])][:40]
    cfg = EngineConfig(decoder_kernels="auto")

    def predictions() -> list:
        engine, out = SceneEngine(zara1_model, cfg), []
        for stamp, ids, xy in frames:
            tracks = [(t, float(x), float(y)) for t, (x, y) in zip(ids, xy, strict=True)]
            out += engine.push(stamp, tracks, decode="all").predictions
        return out

    fused = predictions()
    assert fused and select_rollout(zara1_model, True, kernels=native_kernels) is not None
    monkeypatch.setenv(REFERENCE_ENV, "1")
    reference = predictions()
    assert [p.scene_tick for p in reference] == [p.scene_tick for p in fused]
    for r, f in zip(reference, fused, strict=True):
        assert r.track_ids == f.track_ids
        torch.testing.assert_close(torch.as_tensor(r.samples), torch.as_tensor(f.samples),
                                   atol=1e-4, rtol=0)  # fmt: skip


def test_its_assumptions_are_checked(zara1_test):
    b = collate(data.windows(zara1_test)[:2])
    torch.manual_seed(0)
    model = StarNet()
    z = sample_noise(0, b.agent_key, b.agent_tick, 2, model.cfg.noise_dim)
    with pytest.raises(FusedUnsupported, match="no backward"):
        model(b, z, 12, rollout=select_rollout(model, fused=True))  # autograd on
    with pytest.raises(FusedUnsupported, match="float32"), torch.no_grad():
        model(b, z.double(), 12, rollout=select_rollout(model, fused=True))
    biased = StarNet()
    biased.host_embed = torch.nn.Linear(2, biased.cfg.crowd_embed)  # W5 with a bias
    with pytest.raises(FusedUnsupported, match="no bias"):
        FusedRollout(biased)
    with pytest.raises(FusedUnsupported, match="float64"):
        FusedRollout(StarNet().double())


VARIANTS = {
    "agent-linear": ModelConfig(host_frame="agent"),
    "agent-bump": ModelConfig(host_frame="agent", hub_input="bump"),
    "stream-bump": ModelConfig(hub_input="bump"),
    "per-agent": ModelConfig(host_frame="agent", hub_input="bump", agent_feature="bump"),
    "per-agent-linear-hub": ModelConfig(host_frame="agent", agent_feature="bump"),
    "bump-gated": ModelConfig(
        host_frame="agent", hub_input="bump", agent_feature="bump-gated", agent_embed=8
    ),
    "heading-lstm": ModelConfig(interaction=False, decoder_frame="heading"),
    "heading-stream": ModelConfig(decoder_frame="heading", frame_min_speed=0.3),
    "heading-per-agent-hypotheses": ModelConfig(
        host_frame="agent", agent_feature="bump", decoder_frame="heading", hypotheses=6
    ),
    "local": ModelConfig(host_frame="agent", hub_input="bump", agent_feature="local"),
    # the shipped recipe's: learned hypotheses, heading frame, a narrower phi, a smaller R
    "local-heading-hypotheses": ModelConfig(
        host_frame="agent",
        hub_input="bump",
        agent_feature="local",
        decoder_frame="heading",
        hypotheses=6,
        agent_embed=12,
        neighbour_radius_m=1.5,
    ),
}


# 15 windows: crowds of many groups (evaluation); one window: a single crowd, the streaming
# engine's case (its own code path in _AgentTerm)
@pytest.mark.parametrize("windows", [slice(30, 45), slice(40, 41)], ids=["windows", "one"])
@pytest.mark.parametrize("chunk_rows,one_hot_streams", [(1024, 8), (7, 1000)])
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_fused_matches_the_reference_for_the_transfer_variants(
    zara1_test, monkeypatch, chunk_rows, one_hot_streams, variant, windows, kernels
):
    monkeypatch.setattr(fused_module, "ROLLOUT_CHUNK_ROWS", chunk_rows)
    monkeypatch.setattr(fused_module, "ONE_HOT_STREAMS", one_hot_streams)
    torch.manual_seed(2)
    model = StarNet(VARIANTS[variant]).eval()
    if model.per_agent:  # Wm starts at 0: give the feature a say
        with torch.no_grad():
            model.agent_out.weight.normal_(0, 0.3)
    b = collate(data.windows(zara1_test)[windows])
    assert b.num_windows == windows.stop - windows.start
    fused, reference = _both(model, b, kernels=kernels)
    assert fused.shape[2] > 1  # a crowd, not a lone agent, in the one window too
    torch.testing.assert_close(fused, reference, atol=1e-5, rtol=0)
    if model.per_agent:  # the decoder's feature is not 0 here (people within local's R)
        z = decoder_latent(model, 0, b.agent_key, b.agent_tick, 6)
        with torch.no_grad():
            encoded = model.encode(b)  # the encoder's features read, then the decoder's off
            model.agent_out.weight.zero_()
            silent = encoded.decode(select_rollout(model, fused=False), z, 12)
        assert (silent - reference).abs().max() > 1e-3


def test_interaction_dropout_is_refused_by_the_fused_rollout(zara1_test):
    torch.manual_seed(0)
    model = StarNet(VARIANTS["per-agent"]).eval()
    b = collate(data.windows(zara1_test)[:2])
    b.feature_keep = torch.ones(b.agent_ped.shape[0])
    z = sample_noise(0, b.agent_key, b.agent_tick, 2, model.cfg.noise_dim)
    with pytest.raises(FusedUnsupported, match="interaction dropout"), torch.no_grad():
        model(b, z, 12, rollout=select_rollout(model, fused=True))


@pytest.mark.parametrize("name", ["best.pt", "starnet-zara1.pt"])
def test_a_bfloat16_step_gemm_stays_within_centimetres_of_float32(zara1_test, name, kernels):
    """bfloat16 is emulated on a CPU without AMX / AVX-512 BF16, with the same rounding: the
    path is checked on every machine, its speed only where it is fast (starnetd bench)."""
    model, _ = load_model(MODELS / name)
    b = collate(data.windows(zara1_test)[:40])
    z = sample_noise(0, b.agent_key, b.agent_tick, 20, model.cfg.noise_dim)
    with torch.no_grad():
        exact = model(b, z, 12, rollout=select_rollout(model, True))
        low = model(b, z, 12, rollout=select_rollout(model, True, torch.bfloat16, kernels))
    assert fused_rollout(model, torch.bfloat16).step_low.dtype == torch.bfloat16
    error = (low - exact).norm(dim=-1)  # [K, T, A] metres
    assert float(error.max()) > 0  # it did run in bfloat16
    # measured: mean 1.2-1.5 mm, worst 1.3 cm after 12 steps (4.8 s)
    assert float(error.mean()) < 0.01 and float(error.max()) < 0.1, (error.mean(), error.max())
    with pytest.raises(FusedUnsupported, match="a fused rollout's option"):
        select_rollout(model, False, torch.bfloat16)
    if kernels is not None:
        with torch.no_grad():
            aten_low = model(b, z, 12, rollout=select_rollout(model, True, torch.bfloat16))
        if kernels.bfloat16_gemm() == "mkl":  # its product float32, where ATen's rounds it
            # measured (AMX): mean 0.28 mm from float32 against ATen's 0.31, worst 3.5 against 4.1
            aten_error = (aten_low - exact).norm(dim=-1)
            assert float(error.mean()) <= 1.1 * float(aten_error.mean()), (error, aten_error)
            kernels.use_bfloat16_gemm("aten")  # and the fallback, as a torch without MKL runs
            try:
                with torch.no_grad():
                    rollout = select_rollout(model, True, torch.bfloat16, kernels)
                    low = model(b, z, 12, rollout=rollout)
            finally:
                kernels.use_bfloat16_gemm("mkl")
        # ATen's bfloat16 GEMM called natively: held to the ATen path tightly
        apart = (low - aten_low).norm(dim=-1)
        # measured: mean 6e-7 m, worst 5e-4 (one bfloat16 rounding flipped and carried)
        assert float(apart.mean()) < 1e-5 and float(apart.max()) < 5e-3, apart.max()
        with pytest.raises(FusedUnsupported, match="a fused rollout's option"):
            select_rollout(model, False, kernels=kernels)
