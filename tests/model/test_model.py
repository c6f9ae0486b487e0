from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from starnetd.config import ModelConfig
from starnetd.engine.noise import sample_noise
from starnetd.model.checkpoint import CheckpointError, load_model, save_model
from starnetd.model.starnet import CrowdLayout, StarNet, neighbour_pairs
from starnetd.research import data
from starnetd.research.batch import collate


def _predict(model, b, samples=4, pred_len=12, seed=0):
    z = sample_noise(seed, b.agent_key, b.agent_tick, samples, model.cfg.noise_dim)
    with torch.no_grad():
        return model(b, z, pred_len)


def test_shapes_and_parameter_count(random_model, zara1_test):
    b = collate(data.windows(zara1_test)[:7])
    out = _predict(random_model, b, samples=5, pred_len=12)
    assert out.shape == (5, 12, b.agent_ped.shape[0], 2)
    assert torch.isfinite(out).all()
    # Table 1's shapes with torch LSTM cells (two bias vectors each); see model.py.
    assert random_model.count_parameters() == 88_834
    assert StarNet(ModelConfig(interaction=False)).count_parameters() == 69_890


def test_absent_pedestrian_never_changes_the_pooled_max(random_model):
    pos = torch.tensor([[0.0, 0.0], [1.0, 2.0], [1e4, -1e4]])
    valid = torch.tensor([True, True, False])
    pooled = random_model.crowd_max(pos, CrowdLayout.single(3), valid)
    alone = random_model.crowd_max(pos[:2], CrowdLayout.single(2))
    assert torch.equal(pooled, alone)
    # and an empty crowd pools to zeros, not -inf
    empty = random_model.crowd_max(pos, CrowdLayout.single(3), torch.zeros(3, dtype=torch.bool))
    assert torch.equal(empty, torch.zeros_like(empty))


def test_absent_pedestrian_in_a_window_does_not_change_predictions(random_model, zara1_test):
    w = next(w for w in data.windows(zara1_test) if (~w.observed).any())
    b = collate([w])
    ref = _predict(random_model, b)
    b.obs[~b.observed] = 1e3  # garbage where nobody was observed
    assert torch.equal(_predict(random_model, b), ref)


def test_translating_a_scene_translates_its_predictions(random_model, zara1_test):
    b = collate(data.windows(zara1_test)[10:20])
    ref = _predict(random_model, b)
    shift = torch.tensor([7.5, -3.25])
    b.obs = b.obs + shift * b.observed.unsqueeze(-1)
    moved = _predict(random_model, b)
    torch.testing.assert_close(moved, ref + shift, atol=2e-5, rtol=0)


def test_batch_composition_does_not_change_a_window(random_model, zara1_test):
    ws = data.windows(zara1_test)[40:52]
    together = _predict(random_model, collate(ws))
    b0 = collate(ws[:1])
    alone = _predict(random_model, b0)
    torch.testing.assert_close(together[:, :, : b0.agent_ped.shape[0]], alone, atol=1e-5, rtol=0)


def test_checkpoint_round_trip_with_weights_only(tmp_path, random_model, zara1_test):
    path = tmp_path / "m.pt"
    save_model(
        path,
        random_model,
        dt_s=0.4,
        obs_len=8,
        pred_len=12,
        min_obs=2,
        train_sets=["zara1"],
        val_metrics={"ade": 1.0},
    )
    model, meta = load_model(path)
    assert meta["dt_s"] == 0.4 and meta["obs_len"] == 8 and meta["parameters"] == 88_834
    b = collate(data.windows(zara1_test)[:3])
    assert torch.equal(_predict(model, b), _predict(random_model, b))
    raw = torch.load(path, weights_only=True)  # plain tensors and primitives only
    assert raw["format"] == "starnetd-checkpoint/1"


def test_unsafe_or_foreign_checkpoints_are_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    bad = tmp_path / "evil.pt"
    torch.save({"format": "starnetd-checkpoint/1", "x": Evil()}, bad)
    with pytest.raises(CheckpointError, match="cannot be loaded safely") as info:
        load_model(bad)
    # why, without torch's advice to load it with weights_only=False
    assert "Unsupported global" in str(info.value) and "weights_only" not in str(info.value)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match="not a starnetd"):
        load_model(other)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_model(tmp_path / "missing.pt")


def _short_training(model, zara1_test, losses_of) -> np.ndarray:
    """30 Adam steps on 16 of zara1's first 48 test windows, randomly rotated;
    losses_of(model, batch) -> the loss terms summed into the step. -> [30, terms]."""
    from starnetd.research.batch import rotation_matrices

    optim = torch.optim.Adam(model.parameters(), lr=3e-3)
    ws = data.windows(zara1_test)[:48]
    rng = np.random.default_rng(0)
    losses = []
    for _ in range(30):
        group = [ws[i] for i in rng.choice(len(ws), 16, replace=False)]
        b = collate(group, rotation_matrices(rng.uniform(0, 2 * np.pi, len(group))))
        terms = losses_of(model, b)
        optim.zero_grad()
        sum(terms).backward()
        optim.step()
        losses.append([t.item() for t in terms])
    return np.array(losses)


def test_short_training_lowers_the_loss(zara1_test):
    from starnetd.research.train import variety_loss

    torch.manual_seed(0)
    losses = _short_training(
        StarNet(),
        zara1_test,
        lambda m, b: [variety_loss(m(b, torch.randn(4, b.agent_ped.shape[0], 8), 12), b, "agent")],
    )[:, 0]
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])


@pytest.mark.slow
def test_rotation_invariance_is_learned(data_root):
    """Measured, not built in: rotated test scenes score like the unrotated ones.

    Reference (zara1, K=20): seed-to-seed spread of the unrotated figures is about 0.006 ADE and
    0.012 FDE (seeds 0-3); rotations of 90 and 217 degrees moved them by up to 0.008 / 0.024.
    The bounds below are a few times that spread (the invariance is learned, so approximate).
    """
    from starnetd.research.evaluate import run_evaluation

    kw = dict(dataset="zara1", model_path="models/starnet-zara1.pt", data_root=data_root)
    ref = run_evaluation(**kw)
    for deg in (90.0, 217.0):
        rot = run_evaluation(rotation_deg=deg, **kw)
        assert abs(rot["ade"] - ref["ade"]) < 0.02, (deg, rot["ade"], ref["ade"])
        assert abs(rot["fde"] - ref["fde"]) < 0.04, (deg, rot["fde"], ref["fde"])


def _saved(tmp_path, model, name="m.pt", **overrides) -> dict:
    """A valid checkpoint's payload, to be broken by a test and saved again."""
    path = tmp_path / name
    save_model(path, model, dt_s=0.4, obs_len=8, pred_len=12, min_obs=2)
    payload = torch.load(path, weights_only=True)
    payload.update(overrides)
    return payload


def _break(payload: dict, how: str) -> dict:
    state = payload["state_dict"]
    if how == "wrong_shapes":
        state["head.weight"] = torch.zeros(3, 64)
    elif how == "wrong_dtype":
        state["head.weight"] = state["head.weight"].double()
    elif how == "missing_weight":
        del state["encoder.weight_ih"]
    elif how == "extra_weight":
        state["stray.weight"] = torch.zeros(2)
    elif how == "missing_metadata":
        del payload["dt_s"]
    elif how == "bad_metadata":
        payload["obs_len"] = "eight"
    elif how == "bad_model_config":
        payload["model_config"] = {**payload["model_config"], "host_hidden": -4}
    elif how == "unknown_model_config":
        payload["model_config"] = {**payload["model_config"], "depth": 3}
    elif how == "model_config_disagrees":
        payload["model_config"] = {**payload["model_config"], "host_hidden": 32}
    elif how == "parameter_count":
        payload["parameters"] = 1
    elif how == "infinite_dt":
        payload["dt_s"] = float("inf")
    elif how == "short_history":
        payload["obs_len"] = 1
    elif how == "weight_name":
        state[7] = torch.zeros(2)
    elif how == "train_sets":
        payload["train_sets"] = 5
    return payload


@pytest.mark.parametrize(
    "how,needle",
    [
        ("wrong_shapes", "does not fit"),
        ("wrong_dtype", "float64"),
        ("missing_weight", "does not fit"),
        ("extra_weight", "does not fit"),
        ("missing_metadata", "'dt_s'"),
        ("bad_metadata", "'obs_len'"),
        ("bad_model_config", "host_hidden"),
        ("unknown_model_config", "depth"),
        ("model_config_disagrees", "does not fit"),
        ("parameter_count", "parameters"),
        ("infinite_dt", "dt_s"),
        ("short_history", "obs_len"),
        ("weight_name", "not a string"),
        ("train_sets", "train_sets"),
    ],
)
def test_every_broken_checkpoint_is_a_checkpoint_error(tmp_path, random_model, how, needle):
    path = tmp_path / f"{how}.pt"
    torch.save(_break(_saved(tmp_path, random_model), how), path)
    with pytest.raises(CheckpointError, match=needle):
        load_model(path)


def test_a_truncated_checkpoint_is_a_checkpoint_error(tmp_path, random_model):
    path = tmp_path / "whole.pt"
    save_model(path, random_model, dt_s=0.4, obs_len=8, pred_len=12)
    data_bytes = path.read_bytes()
    for keep in (0, 100, len(data_bytes) // 2, len(data_bytes) - 10):
        cut = tmp_path / f"cut{keep}.pt"
        cut.write_bytes(data_bytes[:keep])
        expected = "truncated or corrupt" if keep else "is not a checkpoint"
        with pytest.raises(CheckpointError, match=expected):
            load_model(cut)
    readme = tmp_path / "README.md"
    readme.write_text("# not a model\n")
    with pytest.raises(CheckpointError, match=r"is not a checkpoint.*# not a"):
        load_model(readme)


# ---- transfer variants (issue 12): host_frame, hub_input, agent_feature ----------------------

PER_AGENT = ModelConfig(host_frame="agent", hub_input="bump", agent_feature="bump")


def test_checkpoints_written_before_the_variants_read_as_the_default_variant():
    models = Path(__file__).resolve().parents[2] / "models" / "noise"  # the previous shipped
    for name in ("starnet-zara1.pt", "starnet-eth.pt"):
        model, meta = load_model(models / name)
        assert "host_frame" not in meta["model_config"]  # written before the keys existed
        assert (model.cfg.host_frame, model.cfg.hub_input) == ("stream", "linear")
        assert model.cfg.agent_feature == "none" and not model.per_agent


def test_the_shipped_checkpoints_are_the_recipe():
    """models/ as scripts/train_all.sh ships it: every StarNet the per-agent variant and every
    LSTM baseline its no-interaction host, both with 20 hypotheses in the heading frame."""
    models = Path(__file__).resolve().parents[2] / "models"
    for path in [models / "best.pt", *sorted(models.glob("starnet-*.pt"))]:
        cfg = load_model(path)[0].cfg
        assert (cfg.interaction, cfg.host_frame, cfg.agent_feature) == (True, "agent", "bump")
        assert (cfg.hypotheses, cfg.decoder_frame) == (20, "heading"), path
    for path in sorted(models.glob("lstm-*.pt")):
        cfg = load_model(path)[0].cfg
        assert not cfg.interaction and (cfg.hypotheses, cfg.decoder_frame) == (20, "heading")
    assert len(list(models.glob("starnet-*.pt"))) == len(list(models.glob("lstm-*.pt"))) == 5


def test_a_variant_round_trips_through_its_checkpoint(tmp_path, zara1_test):
    torch.manual_seed(4)
    model = StarNet(PER_AGENT).eval()
    with torch.no_grad():
        model.agent_out.weight.normal_(0, 0.3)
    path = tmp_path / "v.pt"
    save_model(path, model, dt_s=0.4, obs_len=8, pred_len=12)
    loaded, meta = load_model(path)
    assert meta["model_config"]["agent_feature"] == "bump" and loaded.cfg == PER_AGENT
    b = collate(data.windows(zara1_test)[:3])
    assert torch.equal(_predict(loaded, b), _predict(model, b))


def test_variant_keys_are_validated():
    with pytest.raises(ValueError, match="hub_input = 'cubic': expected one of 'linear', 'bump'"):
        ModelConfig(hub_input="cubic")
    with pytest.raises(ValueError, match="agent_feature = 'bump': expected interaction = true"):
        ModelConfig(agent_feature="bump")  # host_frame "stream"
    with pytest.raises(ValueError, match="expected interaction = true"):
        ModelConfig(host_frame="agent", agent_feature="bump", interaction=False)


def test_parse_overrides_reads_each_key_as_its_type():
    from starnetd.config import ConfigError, TrainConfig, parse_overrides

    got = parse_overrides(ModelConfig, ["host_frame=agent", "agent_embed=8", "interaction=false"])
    assert got == {"host_frame": "agent", "agent_embed": 8, "interaction": False}
    assert parse_overrides(TrainConfig, ["dilate_max=8"]) == {"dilate_max": 8.0}
    with pytest.raises(ConfigError, match="agent_embed = 'x': expected an integer"):
        parse_overrides(ModelConfig, ["agent_embed=x"])
    with pytest.raises(ConfigError, match="KEY one of"):
        parse_overrides(TrainConfig, ["model=x"])  # a table, not a key


def test_agent_frame_bump_model_is_exactly_local_when_far_apart(zara1_test):
    """hub_input "bump", host_frame "agent": a window spread apart by a huge factor predicts as
    the same model whose hub reads 0 (a lone person's input) at every tick."""
    torch.manual_seed(3)
    model = StarNet(ModelConfig(host_frame="agent", hub_input="bump")).eval()
    b = collate([data.dilate_window(data.windows(zara1_test)[40], 100.0)])
    far = _predict(model, b)
    with torch.no_grad():
        model.crowd_embed.weight.zero_()  # every pooled input 0, whatever the positions
    torch.testing.assert_close(far, _predict(model, b), atol=1e-4, rtol=0)


def test_per_agent_feature_model_starts_as_the_same_seed_lstm(zara1_test):
    """Same host weights, same torch RNG after construction, Wm = 0: the same predictions."""
    torch.manual_seed(5)
    lstm = StarNet(ModelConfig(interaction=False)).eval()
    after_lstm = torch.get_rng_state()
    torch.manual_seed(5)
    model = StarNet(PER_AGENT).eval()
    assert torch.equal(after_lstm, torch.get_rng_state())
    b = collate(data.windows(zara1_test)[30:40])
    torch.testing.assert_close(_predict(model, b), _predict(lstm, b), atol=1e-5, rtol=0)


@pytest.mark.parametrize("kind", ["bump", "bump-gated"])
def test_per_agent_feature_is_zero_for_a_lone_agent_and_fades_with_distance(kind):
    torch.manual_seed(6)
    model = StarNet(ModelConfig(host_frame="agent", agent_feature=kind))

    @torch.no_grad()
    def feature(pos):
        crowd = model.crowd_max(pos, CrowdLayout.single(len(pos)), embed=model.agent_embed)
        return model.agent_feature(crowd, torch.zeros(len(pos), dtype=torch.long), pos)

    assert torch.equal(feature(torch.tensor([[3.0, -2.0]])), torch.zeros(1, 32))
    size = [float(feature(torch.tensor([[0.0, 0.0], [d, d]])).abs().max()) for d in (1, 10, 1e3)]
    assert size[0] > 0.1 and size[2] < 1e-3, size


@pytest.mark.parametrize("feature", ["bump", "local"])
def test_interaction_dropout_reads_the_host_alone(zara1_test, feature):
    """feature_keep = 0 for every agent predicts as the same model with Wm = 0."""
    torch.manual_seed(8)
    model = StarNet(replace(PER_AGENT, agent_feature=feature)).eval()
    with torch.no_grad():
        model.agent_out.weight.normal_(0, 0.3)
    b = collate(data.windows(zara1_test)[30:34])
    full = _predict(model, b)
    b.feature_keep = torch.zeros(b.agent_ped.shape[0])
    dropped = _predict(model, b)  # the reference rollout: dropout is for training
    b.feature_keep = None
    with torch.no_grad():
        model.agent_out.weight.zero_()
    torch.testing.assert_close(dropped, _predict(model, b), atol=1e-6, rtol=0)
    assert float((dropped - full).abs().max()) > 1e-3


# ---- learned hypotheses (issue 12: coverage) --------------------------------------------------


def test_learned_hypotheses_decode_their_codes_with_weights_that_are_a_distribution(
    zara1_test,
):
    from starnetd.engine.noise import decoder_latent

    torch.manual_seed(12)
    model = StarNet(ModelConfig(hypotheses=6, host_frame="agent", agent_feature="bump")).eval()
    with torch.no_grad():
        model.weight_head[-1].weight.normal_(0, 2.0)
    b = collate(data.windows(zara1_test)[30:40])
    agents = b.agent_ped.shape[0]
    z = decoder_latent(model, 0, b.agent_key, b.agent_tick, 6)
    assert z.shape == (6, agents, model.cfg.noise_dim)
    assert torch.equal(z[:, 0], model.codes.detach()) and torch.equal(z[:, -1], z[:, 0])
    with torch.no_grad():
        encoded = model.encode(b)
        weights = model.hypothesis_weights(encoded.enc_state[0])  # [A, K]
        pred = encoded.decode(model.rollout, z, 12)
    assert weights.shape == (agents, 6) and float(weights.min()) >= 0
    torch.testing.assert_close(weights.sum(1), torch.ones(agents), atol=1e-6, rtol=0)
    assert float(weights.max()) > 0.5  # not 1 / K: the head decides
    # K codes, K different trajectories for every agent
    spread = (pred[1:] - pred[:1]).abs().amax(dim=(1, 3))  # [K-1, A]
    assert float(spread.min()) > 1e-4
    with pytest.raises(ValueError, match="learned hypotheses; set samples = 6"):
        decoder_latent(model, 0, b.agent_key, b.agent_tick, 20)


@pytest.mark.parametrize("model_of", ["world", "heading", "lstm-zara1.pt"])
def test_the_lstm_with_hypotheses_is_still_exactly_dilation_invariant(zara1_test, model_of):
    """Learned hypotheses do not read positions: the no-interaction path stays local, in
    either decoder frame, and so does the shipped LSTM (heading frame: the one the shipped
    models decode in)."""
    torch.manual_seed(13)
    if model_of.endswith(".pt"):
        model, _ = load_model(Path(__file__).resolve().parents[2] / "models" / model_of)
        assert not model.cfg.interaction and model.cfg.decoder_frame == "heading"
    else:
        cfg = ModelConfig(interaction=False, hypotheses=5, decoder_frame=model_of)
        model = StarNet(cfg).eval()
    rec = zara1_test[0]
    near = collate(data.windows([rec])[20:30])
    far = collate(data.windows([data.dilate(rec, 8.0)])[20:30])
    shift = (far.obs[-1] - near.obs[-1])[near.agent_ped]  # [A, 2] each agent's translation
    with torch.no_grad():
        a, b = (model(x, model.hypothesis_latent(x.agent_ped.shape[0]), 12) for x in (near, far))
        wa, wb = (model.hypothesis_weights(model.encode(x).enc_state[0]) for x in (near, far))
    torch.testing.assert_close(b - shift, a, atol=2e-4, rtol=0)
    torch.testing.assert_close(wb, wa, atol=1e-5, rtol=0)


def test_short_training_of_the_hypothesis_loss_lowers_it(zara1_test):
    from starnetd.research.train import hypothesis_loss

    def losses_of(model, b):
        encoded = model.encode(b)
        pred = encoded.decode(model.rollout, model.hypothesis_latent(b.agent_ped.shape[0]), 12)
        return hypothesis_loss(pred, model.hypothesis_logits(encoded.enc_state[0]), b, 0.05)

    torch.manual_seed(0)
    model = StarNet(ModelConfig(hypotheses=4))
    trajectory, ranking = _short_training(model, zara1_test, losses_of).T
    total = trajectory + ranking
    assert np.mean(total[-5:]) < 0.85 * np.mean(total[:5]), (trajectory, ranking)
    assert np.mean(trajectory[-5:]) < 0.75 * np.mean(trajectory[:5]), trajectory


# ---- the heading decoder frame (issue 12: eth) -----------------------------------------------


def test_the_heading_frame_maps_each_last_displacement_to_one_along_x():
    from starnetd.model.starnet import from_frame, heading_frame, to_frame

    dp = torch.tensor([[0.3, 0.4], [-2.0, 0.0], [0.0, 0.01], [0.0, 0.0]])
    frame = heading_frame(dp, min_speed=0.1)
    expected = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.1, 0.0], [0.0, 0.0]])
    torch.testing.assert_close(to_frame(dp, frame), expected, atol=1e-6, rtol=0)
    x = torch.randn(4, 2)
    torch.testing.assert_close(from_frame(to_frame(x, frame), frame), x, atol=1e-5, rtol=0)
    assert torch.equal(frame[3], torch.tensor([0.1, 0.0]))  # standing still: x, min speed


def test_a_heading_frame_decoder_that_always_says_one_along_x_is_constant_velocity(zara1_test):
    """The frame's point: "walk on as now" is one output for every heading and speed."""
    torch.manual_seed(14)
    model = StarNet(ModelConfig(interaction=False, decoder_frame="heading")).eval()
    with torch.no_grad():
        model.head.weight.zero_()
        model.head.bias.copy_(torch.tensor([1.0, 0.0]))
    b = collate(data.windows(zara1_test)[40:60])
    pred = _predict(model, b)  # [K, T, A, 2]
    last = b.obs[-1, b.agent_ped]  # [A, 2]
    dp = last - b.obs[-2, b.agent_ped]
    steps = torch.arange(1, 13, dtype=torch.float32).view(1, 12, 1, 1)
    cvm = last + steps * dp  # [1, T, A, 2]
    walking = torch.linalg.vector_norm(dp, dim=-1) >= model.cfg.frame_min_speed
    assert int(walking.sum()) > 20
    torch.testing.assert_close(
        pred[:, :, walking], cvm[:, :, walking].expand_as(pred[:, :, walking]), atol=1e-4, rtol=0
    )


LOCAL = ModelConfig(host_frame="agent", hub_input="bump", agent_feature="local")


def test_local_feature_is_the_max_over_the_neighbours_within_the_radius():
    """The sparse pairs and their scatter-max against a loop over every pair: a neighbour
    beyond R, an absent member and the agent itself give nothing; a lone agent reads 0."""
    torch.manual_seed(7)
    model = StarNet(LOCAL)
    radius = model.cfg.neighbour_radius_m
    first = [[0, 0, 0.4, 0], [1, 0.5, 0.3, 0.1], [2.5, -1, 0, 0.4], [9, 9, 0, 0]]
    second = [[50, 50, 0.1, 0], [50.5, 51, 0, -0.2]]
    # [M, 4]: position, displacement; two crowds of 4 and 2
    members = torch.tensor([*first, *second], dtype=torch.float32)
    present = torch.tensor([True, True, False, True, True, True])
    layout = CrowdLayout.of(torch.tensor([0, 0, 0, 0, 1, 1]), 2)
    agents = torch.tensor([0, 1, 3, 5])  # the members that are agents
    with torch.no_grad():
        got = model.local_feature(
            members, layout, present, layout.group[agents], agents, members[agents]
        )
        want = torch.zeros(len(agents), model.cfg.agent_embed)
        for row, a in enumerate(agents.tolist()):
            for i in range(len(members)):
                d = members[i] - members[a]
                dist2 = float(d[:2].square().sum())
                if i == a or not present[i] or layout.group[i] != layout.group[a]:
                    continue
                if dist2 >= radius * radius:
                    continue
                x = torch.cat([d[:2] / radius, d[2:]])
                phi = torch.relu(model.agent_embed(x)) * (1 - dist2 / radius**2) ** 2
                want[row] = torch.maximum(want[row], phi)
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)
    assert torch.equal(got[2], torch.zeros(model.cfg.agent_embed))  # 11.7 m from anyone
    assert got[0].abs().max() > 0 and got[3].abs().max() > 0
    # samples as a leading dim (the rollout's [K, A, 4]): each sample as if alone
    shifted = members + torch.tensor([0.8, -0.3, 0.0, 0.1])
    shifted[1] = members[1]  # sample 1 moves everyone but member 1: other pairs, other rows
    both = torch.stack([members, shifted])  # [2, M, 4]
    with torch.no_grad():
        batched = model.local_feature(
            both, layout, present, layout.group[agents], agents, both[:, agents]
        )
        alone = model.local_feature(
            shifted, layout, present, layout.group[agents], agents, shifted[agents]
        )
        nobody = model.local_feature(
            both[:, :0],
            CrowdLayout.of(torch.zeros(0, dtype=torch.long), 1),
            None,
            torch.zeros(0, dtype=torch.long),
            torch.zeros(0, dtype=torch.long),
            both[:, :0],
        )
    torch.testing.assert_close(batched, torch.stack([got, alone]), atol=1e-6, rtol=0)
    assert (alone - got).abs().max() > 1e-3
    assert nobody.shape == (2, 0, model.cfg.agent_embed)


def test_neighbour_pairs_are_every_close_pair_of_one_sample_and_crowd():
    """The cell search against all pairs: samples and crowds apart, absent points and a query's
    own point skipped, pairs just inside and just outside R, negative coordinates, and each
    pair once."""
    gen = torch.Generator().manual_seed(3)
    samples, groups, radius = 3, 4, 1.5
    point_group = torch.arange(groups).repeat_interleave(10)  # [40]
    points = torch.rand(samples, 40, 2, generator=gen) * 8 - 6  # cells of both signs
    points[0, 1] = points[0, 0] + torch.tensor([radius - 1e-4, 0.0])  # just inside
    points[0, 2] = points[0, 0] + torch.tensor([0.0, radius + 1e-4])  # just outside
    valid = torch.rand(40, generator=gen) > 0.2
    valid[:3] = True
    picked = torch.tensor([0, 1, 2, 5, 17, 33, 39])  # queries: these points and two strangers
    query = torch.cat([points[:, picked], torch.rand(samples, 2, 2, generator=gen) * 8], 1)
    query_group = torch.cat([point_group[picked], torch.tensor([0, 3])])  # 0: point 0's crowd
    query_self = torch.cat([picked, torch.tensor([-1, -1])])  # strangers are no point
    rows, cols = neighbour_pairs(
        query, query_group, points, point_group, groups, radius, valid, query_self
    )
    want = set()
    for b in range(samples):
        for q in range(query.shape[1]):
            for m in range(40):
                same = query_group[q] == point_group[m] and (q >= len(picked) or m != picked[q])
                close = float((points[b, m] - query[b, q]).square().sum()) < radius**2
                if same and close and valid[m]:
                    want.add((b * query.shape[1] + q, b * 40 + m))
    got = list(zip(rows.tolist(), cols.tolist(), strict=True))
    assert len(got) == len(set(got)) and set(got) == want and len(want) > 10
    assert (0, 1) in want and (0, 2) not in want
    assert rows.tolist() == sorted(rows.tolist())  # grouped by query row
    empty = neighbour_pairs(query[:, :0], query_group[:0], points, point_group, groups, radius)
    assert [t.numel() for t in empty] == [0, 0]


def test_the_local_feature_model_is_the_same_seed_lstm_when_nobody_is_within_reach(zara1_test):
    """Spread apart beyond the radius, with a trained-looking Wm: exactly the LSTM's
    predictions; at the recording's own spacing the interaction changes them."""
    torch.manual_seed(5)
    lstm = StarNet(ModelConfig(interaction=False)).eval()
    torch.manual_seed(5)
    model = StarNet(LOCAL).eval()
    with torch.no_grad():
        model.agent_out.weight.normal_(0, 0.5)
    windows = data.windows(zara1_test)[30:40]
    far = collate([data.dilate_window(w, 1000.0) for w in windows])
    assert torch.equal(_predict(model, far), _predict(lstm, far))
    near = collate(windows)
    assert (_predict(model, near) - _predict(lstm, near)).abs().max() > 1e-3


def test_the_local_feature_trains_through_the_encoder_and_the_decoder(zara1_test):
    """Gradients reach phi through the encoder (one predicted step reads no decoder feature)
    and through the decoder (twelve)."""
    torch.manual_seed(8)
    model = StarNet(LOCAL)
    with torch.no_grad():
        model.agent_out.weight.normal_(0, 0.1)
    b = collate(data.windows(zara1_test)[30:34])
    z = torch.randn(2, b.agent_ped.shape[0], 8)
    grads = []
    for pred_len in (1, 12):
        model.zero_grad()
        model(b, z, pred_len).square().mean().backward()
        grads.append(model.agent_embed.weight.grad.clone())
        assert grads[-1].abs().sum() > 0, pred_len
    assert not torch.allclose(grads[0], grads[1])
