"""StarNet (Zhu et al., IROS 2019): a hub LSTM over a max-pooled crowd, one host LSTM per person.

The reference implementation, read like the paper. The batch ``forward`` used for training and
evaluation is built from the same step functions (``crowd_max``, ``hub_step``, ``host_input``,
``encode_step``, ``rollout``) that the streaming engine calls one tick at a time, so the two agree
by construction. Evaluation and streaming decode through ``fused.FusedRollout`` instead, chosen
by the caller (``fused.select_rollout``): the same function with its algebra rearranged so that a
decoder step multiplies only the hidden state; tests hold it to ``StarNet.rollout`` within 1e-5.
This module holds no per-track state.

Choices where the paper is ambiguous (also in README "Model"):

* Normalisation (causal). The paper centres on the crowd centroid at the *last* observed frame
  (eq. 1), which moves with every new frame and cannot be stepped incrementally. We centre each
  *hub stream* on the centroid of everyone observed at the stream's first tick. A stream is one
  (scene, start tick) pair: an agent with a run of L observations ending at the decision tick is
  encoded from tick T - L + 1 and reads the stream that started there. Every input at tick t
  depends only on frames <= t. Rotation invariance is learned (random rotations in training).
* First decoder input. Eq. 8 feeds q^t, which needs the not-yet-predicted position. We feed the
  last known q (from the last observed tick), dp^T = p^T - p^{T-1} (eq. 9) and z; step j then
  feeds the q and dp of the position predicted at step j - 1.
* Hub while decoding. For each of the K samples, the hub pools the predicted positions of the
  whole decoded crowd of that sample (everyone who gets a prediction at this tick), in the
  stream's frame, and continues from its state at the last observed tick.
* Biases. W1 and W5 have none (the max-pool of W1 p is then the crowd's support function, and a
  zero displacement embeds to zero); W2, W4, W8 and the LSTM cells have torch's usual biases.
* Transfer (issue 12; ModelConfig.host_frame / hub_input, opt-in, defaults = the above).
  host_frame "agent": the host's u in q = r * W5 u is the agent's position relative to its own
  first observed position (as in the LSTM baseline), not to its stream's centroid, so u no
  longer depends on where the others are. hub_input "bump": the hub reads bump(x) of the
  centred max-pool x (``bump``): bounded, 0 for a lone person and -> 0 as the crowd spreads
  apart, so a far crowd drives the hub towards its lone-person input, never to values it was
  not trained on. The hub still steps once per stream and tick; the cost stays linear in N.
* Per-agent fading interaction (ModelConfig.agent_feature "bump", with host_frame "agent").
  The host reads q_a = W5 u_a + Wm (f_a * r'_s): r'_s = W4 h_hub + b4 the hub's message of a's
  stream (F = agent_embed wide) and f_a = bump(max_i W1' p_i - W1' p_a) = bump(max_i W1' (p_i -
  p_a)), one max-pool per crowd and one subtraction per agent (O(N)). f_a = 0 for a lone agent
  (its own term is the max) and -> 0 as the others move away, so an agent far from everyone
  reads exactly the LSTM's q = W5 u. Wm starts at 0 and the interaction modules are drawn from
  a forked RNG: at step 0 the model *is* the same-seed LSTM (same host weights, same torch RNG
  after construction). "bump-gated" also scales f_a by exp(-mean_e d_a[e]^2 / 2), a Gaussian
  fade (bump alone fades as 1/D along directions nearly perpendicular to a far neighbour).
* Local neighbour feature (ModelConfig.agent_feature "local", ``local_feature``).
  bump's f_a reads max_i W1' (p_i - p_a): along each direction of W1', the crowd's member
  farthest out from a (the max along a direction is its extreme member), so it says where a
  stands in the crowd's hull, not who walks next to it, and spreading a crowd moves exactly
  those extremes. "local" pools only the neighbours within R = neighbour_radius_m:
  f_a = max(0, max_i phi(p_i - p_a, v_i - v_a)), phi = relu(W1' [d / R, dv] + b)
  (1 - |d|^2 / R^2)^2, 0 for a lone agent and for anyone beyond R, in the same
  q = W5 u + Wm (f_a * r'). The pairs within R come from a cell search (``neighbour_pairs``,
  linear in the people), in training as in the fused decoder and the streaming engine. At an
  agent's first tick every displacement reads 0, the neighbours' too: a streaming row that
  starts now cannot know how long the history decoded from it will be, so neither does the
  batch.
* Learned hypotheses (ModelConfig.hypotheses = K). The decoder's z is one of K learned codes
  instead of a noise draw, so every agent gets the same K hypotheses, each a trajectory of its
  own; a weight head (an MLP on the encoder's detached hidden state at the decision tick) gives
  each agent a probability per hypothesis. Trained winner-takes-all (research/train.py).
  The codes and the head are part of the host: a no-interaction model shares them.
* Decoder frame (ModelConfig.decoder_frame "heading"). The decoder reads and predicts each
  agent's displacements in its frame at the decision tick: rotated so that its last observed
  displacement dp^T points along x, scaled so that dp^T has length 1 (a person slower than
  frame_min_speed per tick is scaled by that instead; one standing still keeps its dp's
  direction, or x when dp^T = 0). Its first input is then (1, 0) for anyone walking, and
  predicting "on at the same speed" is the same output for a slow walker heading north and a
  fast one heading west: speed and heading no longer have to be learned from the data's
  speeds and from random rotations. The encoder, the hub and the positions stay in the world
  frame; only the decoder's dp inputs and outputs are mapped (two 2-D products per step).
* Parameter count. Table 1's shapes with standard LSTM cells give 88,834 parameters, not the
  31.90K printed; ``count_parameters`` reports what we actually build.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn

from starnetd.config import ModelConfig

State = tuple[torch.Tensor, torch.Tensor]
# A decoder with StarNet.rollout's signature: (enc_state, q, dp, pos, hub_state, origin,
# agent_stream, stream_group, crowd, z, pred_len, *, host_origin=None, feature_keep=None)
# -> [K, pred_len, A, 2]
Rollout = Callable[..., torch.Tensor]


def _expand_samples(x: torch.Tensor, samples: int) -> torch.Tensor:
    """[N, ...] -> [samples * N, ...], sample-major (row k * N + n)."""
    return x.unsqueeze(0).expand(samples, *x.shape).reshape(samples * x.shape[0], *x.shape[1:])


def sample_offsets(index: torch.Tensor, size: int, samples: int) -> torch.Tensor:
    """[Q] indices into a block of ``size`` -> [samples * Q] indices into samples blocks."""
    k = torch.arange(samples, device=index.device).unsqueeze(1) * size
    return (index.unsqueeze(0) + k).reshape(-1)


class StarNet(nn.Module):
    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        e = cfg.crowd_embed
        self.host_embed = nn.Linear(2, e, bias=False)  # W5
        self.encoder = nn.LSTMCell(e + 2, cfg.host_hidden)  # W6
        self.decoder = nn.LSTMCell(e + 2 + cfg.noise_dim, cfg.host_hidden)  # W7
        self.head = nn.Linear(cfg.host_hidden, 2)  # W8
        if cfg.hypotheses:
            # Part of the host (drawn before the interaction modules, as W5..W8 are): a
            # no-interaction model and its StarNet share them, and two-stage training freezes
            # them with the host.
            self.codes = nn.Parameter(torch.randn(cfg.hypotheses, cfg.noise_dim))  # [K, Z]
            self.weight_head = nn.Sequential(
                nn.Linear(cfg.host_hidden, cfg.host_hidden),
                nn.ReLU(),
                nn.Linear(cfg.host_hidden, cfg.hypotheses),
            )
        # agent_feature: q = W5 u + Wm (f * r') instead of q = r * W5 u (module docstring)
        self.per_agent = cfg.interaction and cfg.agent_feature != "none"
        if self.per_agent:
            # Drawn from a forked RNG: the host (W5..W8) and the torch RNG after construction
            # are those of the same-seed LSTM baseline, and with Wm = 0 the model starts as it.
            with torch.random.fork_rng():
                self.crowd_embed = nn.Linear(2, e, bias=False)  # W1
                self.hub_embed = nn.Linear(e, e)  # W2
                self.hub_lstm = nn.LSTMCell(e, cfg.hub_hidden)  # W3
                self.hub_out = nn.Linear(cfg.hub_hidden, cfg.agent_embed)  # W4: r'
                if cfg.agent_feature == "local":
                    # phi: a neighbour's offset / R and relative displacement, 4 -> F
                    self.agent_embed = nn.Linear(4, cfg.agent_embed)
                else:
                    self.agent_embed = nn.Linear(2, cfg.agent_embed, bias=False)  # W1'
                self.agent_out = nn.Linear(cfg.agent_embed, e, bias=False)  # Wm
                nn.init.zeros_(self.agent_out.weight)
        elif cfg.interaction:
            self.crowd_embed = nn.Linear(2, e, bias=False)  # W1
            self.hub_embed = nn.Linear(e, e)  # W2
            self.hub_lstm = nn.LSTMCell(e, cfg.hub_hidden)  # W3
            self.hub_out = nn.Linear(cfg.hub_hidden, e)  # W4
            if cfg.host_frame == "agent":
                # r starts near 1, not near 0: q = r * W5 u then starts as the LSTM's W5 u,
                # the hub modulating it (an initialisation only)
                with torch.no_grad():
                    self.hub_out.bias.add_(1.0)

    def count_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # ---- learned hypotheses (ModelConfig.hypotheses) ----------------------------------------

    def hypothesis_latent(self, agents: int) -> torch.Tensor:
        """The decoder's z for K learned hypotheses: code k for every agent, [K, A, Z]."""
        return self.codes.unsqueeze(1).expand(-1, agents, -1)

    def hypothesis_logits(self, enc_h: torch.Tensor) -> torch.Tensor:
        """enc_h [A, Hd] encoder hidden state at the last observed tick -> [A, K] logits.

        The head reads a detached state: its loss ranks the hypotheses and never bends the
        trajectories the winner-takes-all loss trains."""
        return self.weight_head(enc_h.detach())

    def hypothesis_weights(self, enc_h: torch.Tensor) -> torch.Tensor:
        """[A, Hd] -> [A, K]: each agent's probability of each hypothesis (rows sum to 1)."""
        return torch.softmax(self.hypothesis_logits(enc_h), dim=-1)

    # ---- step functions (shared with the streaming engine) ---------------------------------

    def crowd_max(
        self,
        pos: torch.Tensor,
        layout: CrowdLayout,
        valid: torch.Tensor | None = None,
        embed: nn.Linear | None = None,
    ) -> torch.Tensor:
        """Max-pool of W1 p over each crowd (eq. 3-4, before centring).

        pos [..., M, 2]; layout places member m at (group, slot); valid [..., M] bool or None
        -> [..., G, E]. A crowd with nobody valid pools to zeros; no decoded agent ever reads
        one (every agent is observed at each tick of its own stream). embed: another linear
        map in place of W1 (the per-agent feature's W1', -> [..., G, F]).
        """
        emb = (self.crowd_embed if embed is None else embed)(pos)  # [..., M, E]
        if valid is not None:
            emb = emb.masked_fill(~valid.unsqueeze(-1), -math.inf)
        pooled = max_by_group(emb, layout)  # [..., G, E]
        return torch.where(torch.isfinite(pooled), pooled, torch.zeros_like(pooled))

    def centre_pooled(
        self, crowd: torch.Tensor, stream_group: torch.Tensor, origin: torch.Tensor
    ) -> torch.Tensor:
        """Eq. 1 + 4: max_i W1 (p_i - c) = max_i W1 p_i - W1 c, W1 being linear without bias.

        crowd [..., G, E], stream_group [H], origin [H, 2] -> [..., H, E]
        """
        return crowd[..., stream_group, :] - self.crowd_embed(origin)

    def hub_step(self, pooled: torch.Tensor, state: State | None) -> tuple[torch.Tensor, State]:
        """pooled [H, E] (centred), state ([H, Hh], [H, Hh]) -> r [H, E], new state.

        With hub_input "bump" the hub reads bump(pooled); with an agent_feature r is the
        message r' [H, F]."""
        if self.cfg.hub_input == "bump":
            pooled = bump(pooled)
        h, c = self.hub_lstm(self.hub_embed(pooled), state)
        return self.hub_out(h), (h, c)

    def host_input(
        self, r: torch.Tensor | None, rel_pos: torch.Tensor, feature: torch.Tensor | None = None
    ) -> torch.Tensor:
        """q = r * W5 p (eq. 6). r [A, E] or None (no interaction), rel_pos [A, 2] -> [A, E].

        With an agent_feature: q = W5 p + Wm (feature * r), r [A, F] the hub's message r',
        feature [A, F] (``agent_feature``)."""
        emb = self.host_embed(rel_pos)
        if r is None:
            return emb
        if self.per_agent:
            assert feature is not None, "an agent_feature model reads each agent's feature"
            return emb + self.agent_out(feature * r)
        return r * emb

    def agent_feature(
        self, crowd: torch.Tensor, agent_group: torch.Tensor, pos: torch.Tensor
    ) -> torch.Tensor:
        """f_a = bump(max_i W1' p_i - W1' p_a): how far the crowd extends beyond agent a along
        each direction of W1', faded; 0 for a lone agent (the max is its own term).

        crowd [..., G, F] (``crowd_max`` with embed=agent_embed), agent_group [A] its crowd,
        pos [..., A, 2] -> [..., A, F]"""
        d = crowd[..., agent_group, :] - self.agent_embed(pos)
        if self.cfg.agent_feature == "bump-gated":
            return bump(d) * gaussian_fade(d)
        return bump(d)

    def local_feature(
        self,
        members: torch.Tensor,
        layout: CrowdLayout,
        present: torch.Tensor | None,
        agent_group: torch.Tensor,
        agent_member: torch.Tensor | None,
        agents: torch.Tensor,
    ) -> torch.Tensor:
        """agent_feature "local" (``local_feature`` with this model's phi and radius).

        members [..., M, 4] (position, displacement) in the crowds of ``layout``, present [M]
        bool or None (all); agents [..., A, 4] in crowds agent_group [A]; agent a is member
        agent_member[a] (not its own neighbour), or None: no agent is a member -> [..., A, F]
        """
        return local_feature(
            members,
            layout.group,
            present,
            agents,
            agent_group,
            agent_member,
            layout.groups,
            self.agent_embed.weight,
            self.agent_embed.bias,
            self.cfg.neighbour_radius_m,
        )

    def encode_step(self, q: torch.Tensor, dp: torch.Tensor, state: State | None) -> State:
        """Eq. 7: q [A, E], dp [A, 2] (0 at an agent's first tick) -> ([A, Hd], [A, Hd])."""
        return self.encoder(torch.cat([q, dp], dim=1), state)

    def decode_step(
        self, q: torch.Tensor, dp: torch.Tensor, z: torch.Tensor, state: State
    ) -> tuple[torch.Tensor, State]:
        """Eq. 8: -> predicted displacement [R, 2], new state."""
        h, c = self.decoder(torch.cat([q, dp, z], dim=1), state)
        return self.head(h), (h, c)

    def rollout(
        self,
        enc_state: State,
        q: torch.Tensor,
        dp: torch.Tensor,
        pos: torch.Tensor,
        hub_state: State | None,
        origin: torch.Tensor,
        agent_stream: torch.Tensor,
        stream_group: torch.Tensor,
        crowd: CrowdLayout | None,
        z: torch.Tensor,
        pred_len: int,
        *,
        host_origin: torch.Tensor | None = None,
        feature_keep: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Decode K samples for every agent, the hub following each sample's predicted crowd.

        The reference: the step functions, differentiable (training). ``fused.FusedRollout``
        computes the same for inference, and is what evaluation and streaming select.

        enc_state: ([A, Hd], [A, Hd]) encoder state at the last observed tick
        q, dp, pos: [A, E], [A, 2], [A, 2] last observed q, displacement and world position
        hub_state:  ([H, Hh], [H, Hh]) state of each hub stream, or None without interaction
        origin:     [H, 2] world origin of each stream; agent_stream [A] its stream
        stream_group: [H] the crowd (window / scene) of each stream
        crowd:      which agents make up each crowd (window or scene)
        z:          [K, A, Z] latent noise
        host_origin: [A, 2] world origin of each agent's host position u = p - host_origin;
                    None = its stream's origin (host_frame "stream")
        feature_keep: [A] float, 0 silences an agent's feature (interaction dropout, training)
        returns     [K, pred_len, A, 2] world positions
        """
        samples, agents = z.shape[:2]
        streams = origin.shape[0]
        frame = None
        if self.cfg.decoder_frame == "heading":
            frame = heading_frame(dp, self.cfg.frame_min_speed)  # [A, 2]
            dp = to_frame(dp, frame)
        state = (_expand_samples(enc_state[0], samples), _expand_samples(enc_state[1], samples))
        q, dp, pos = (_expand_samples(x, samples) for x in (q, dp, pos))  # [K*A, .]
        z = z.reshape(samples * agents, -1)  # [K*A, Z]
        stream_k = sample_offsets(agent_stream, streams, samples)  # [K*A]
        if host_origin is None:
            host_origin = origin[agent_stream]
        agent_origin = _expand_samples(host_origin, samples)  # [K*A, 2]
        keep = None if feature_keep is None else _expand_samples(feature_keep, samples)
        hub = None
        if hub_state is not None:
            hub = (_expand_samples(hub_state[0], samples), _expand_samples(hub_state[1], samples))
        if frame is not None:
            frame = _expand_samples(frame, samples)  # [K*A, 2]
        out = []
        for j in range(pred_len):
            step, state = self.decode_step(q, dp, z, state)  # in the decoder's frame
            world_step = step if frame is None else from_frame(step, frame)
            pos = pos + world_step
            out.append(pos)
            if j + 1 == pred_len:
                break
            r = None
            if hub is not None:
                assert crowd is not None, "a hub state comes with its crowd layout"
                pooled = self.centre_pooled(
                    self.crowd_max(pos.view(samples, agents, 2), crowd), stream_group, origin
                )  # [K, H, E]
                r_stream, hub = self.hub_step(pooled.reshape(samples * streams, -1), hub)
                r = r_stream[stream_k]
            feature = None
            if self.per_agent:
                assert crowd is not None
                if self.cfg.agent_feature == "local":
                    moving = torch.cat([pos, world_step], 1).view(samples, agents, 4)
                    feature = self.local_feature(
                        moving, crowd, None, crowd.group, torch.arange(agents), moving
                    ).reshape(samples * agents, -1)  # [K*A, F]
                else:
                    kpos = pos.view(samples, agents, 2)
                    feature = self.agent_feature(
                        self.crowd_max(kpos, crowd, embed=self.agent_embed), crowd.group, kpos
                    ).reshape(samples * agents, -1)  # [K*A, F]
                if keep is not None:
                    feature = feature * keep.unsqueeze(1)
            q = self.host_input(r, pos - agent_origin, feature)
            dp = step
        # pred_len x [K*A, 2] -> [pred_len, K, A, 2] -> [K, pred_len, A, 2]
        return torch.stack(out).reshape(pred_len, samples, agents, 2).transpose(0, 1)

    # ---- batch forward ---------------------------------------------------------------------

    def forward(
        self, batch, z: torch.Tensor, pred_len: int, rollout: Rollout | None = None
    ) -> torch.Tensor:
        """batch: SceneBatch; z [K, A, Z] -> [K, pred_len, A, 2] world positions.

        rollout: the decoder to run, with ``StarNet.rollout``'s signature; None = the reference
        (``fused.select_rollout`` gives the inference one).
        """
        return self.encode(batch).decode(rollout or self.rollout, z, pred_len)

    def encode(self, batch) -> Encoded:
        """Run the observed ticks; returns the arguments of ``rollout`` except z and pred_len.

        batch.feature_keep [A] (optional, training only): interaction dropout's 0 / 1 per agent.
        """
        obs, observed = batch.obs, batch.observed  # [L, P, 2], [L, P]
        feature_keep = getattr(batch, "feature_keep", None)
        length = obs.shape[0]
        agent_ped, agent_start = batch.agent_ped, batch.agent_start
        agents = agent_ped.shape[0]

        if self.cfg.interaction:
            stream_key = batch.agent_window * length + agent_start
            keys, agent_stream = torch.unique(stream_key, return_inverse=True)
            stream_window, stream_start = keys // length, keys % length
            streams = keys.shape[0]
            origin = _centroids(obs, observed, batch.ped_window, batch.num_windows)[
                stream_window, stream_start
            ]  # [H, 2]
            crowd = CrowdLayout.of(batch.agent_window, batch.num_windows)
            ped_layout = CrowdLayout.of(batch.ped_window, batch.num_windows)
            context = self.crowd_max(obs, ped_layout, observed)  # [L, B, E]
            pooled = self.centre_pooled(context, stream_window, origin)  # [L, H, E]
            if self.per_agent and self.cfg.agent_feature != "local":
                agent_context = self.crowd_max(
                    obs, ped_layout, observed, embed=self.agent_embed
                )  # [L, B, F]
            hub = (
                obs.new_zeros(streams, self.cfg.hub_hidden),
                obs.new_zeros(streams, self.cfg.hub_hidden),
            )
        else:
            agent_stream = torch.arange(agents)
            origin = obs[agent_start, agent_ped]  # each agent's first position
            stream_window, crowd = torch.zeros(0, dtype=torch.long), None
            hub = None

        enc = (
            obs.new_zeros(agents, self.cfg.host_hidden),
            obs.new_zeros(agents, self.cfg.host_hidden),
        )
        if self.cfg.interaction and self.cfg.host_frame == "agent":
            agent_origin = obs[agent_start, agent_ped]  # each agent's first position
        else:
            agent_origin = origin[agent_stream]  # its stream's (without a hub: its own first)
        for t in range(length):
            r = None
            if hub is not None:
                r_stream, new_hub = self.hub_step(pooled[t], hub)
                live = (stream_start <= t).unsqueeze(1)
                hub = (torch.where(live, new_hub[0], hub[0]), torch.where(live, new_hub[1], hub[1]))
                r = r_stream[agent_stream]
            pos = obs[t, agent_ped]
            started = agent_start < t
            prev = obs[t - 1, agent_ped] if t > 0 else pos
            dp = torch.where(started.unsqueeze(1), pos - prev, torch.zeros_like(pos))
            feature = None
            if self.cfg.agent_feature == "local":
                ped_dp = (  # [P, 2]: 0 for a member not observed the tick before
                    (obs[t] - obs[t - 1]) * observed[t - 1].unsqueeze(1)
                    if t > 0
                    else torch.zeros_like(obs[t])
                )
                # At an agent's first tick nobody's displacement is in its history: the others'
                # read 0 as its own does (as in the streaming engine, whose row starting now
                # cannot know how long the history decoded from it will be).
                both = self.local_feature(
                    and_still(torch.cat([obs[t], ped_dp], 1)),
                    ped_layout,
                    observed[t],
                    batch.agent_window,
                    agent_ped,
                    and_still(torch.cat([pos, dp], 1)),
                )  # [2, A, F]: as observed, then with every displacement 0
                feature = torch.where(started.unsqueeze(1), both[0], both[1])  # [A, F]
            elif self.per_agent:
                feature = self.agent_feature(agent_context[t], batch.agent_window, pos)  # [A, F]
            if feature is not None and feature_keep is not None:
                feature = feature * feature_keep.unsqueeze(1)
            q = self.host_input(r, pos - agent_origin, feature)
            new_enc = self.encode_step(q, dp, enc)
            live = (agent_start <= t).unsqueeze(1)
            enc = (torch.where(live, new_enc[0], enc[0]), torch.where(live, new_enc[1], enc[1]))
        return Encoded(
            enc,
            q,
            dp,
            pos,
            hub,
            origin,
            agent_stream,
            stream_window,
            crowd,
            agent_origin,
            feature_keep,
        )


class Encoded(NamedTuple):
    """What the observed ticks leave for the decoder: ``rollout``'s leading arguments."""

    enc_state: State  # ([A, Hd], [A, Hd])
    q: torch.Tensor  # [A, E] last observed host input
    dp: torch.Tensor  # [A, 2] last observed displacement
    pos: torch.Tensor  # [A, 2] last observed world position
    hub_state: State | None  # ([H, Hh], [H, Hh]); None without interaction
    origin: torch.Tensor  # [H, 2] world origin of each stream (of each agent without a hub)
    agent_stream: torch.Tensor  # [A] long
    stream_group: torch.Tensor  # [H] long: the window of each stream
    crowd: CrowdLayout | None  # which agents make up each window's decoded crowd
    host_origin: torch.Tensor  # [A, 2] world origin of each agent's host position u
    feature_keep: torch.Tensor | None  # [A] interaction dropout (training), else None

    def decode(self, rollout: Rollout, z: torch.Tensor, pred_len: int) -> torch.Tensor:
        """Run a decoder with ``StarNet.rollout``'s signature on these leftovers."""
        *leading, host_origin, feature_keep = self
        return rollout(*leading, z, pred_len, host_origin=host_origin, feature_keep=feature_keep)


def heading_frame(dp: torch.Tensor, min_speed: float) -> torch.Tensor:
    """ModelConfig.decoder_frame "heading": each agent's frame as f = v (cos a, sin a), a the
    direction of its last displacement dp [A, 2] (x where dp = 0) and v = max(|dp|,
    min_speed) the length of one unit of the frame. -> [A, 2]"""
    speed = torch.linalg.vector_norm(dp, dim=-1, keepdim=True)  # [A, 1]
    unit = torch.where(speed > 1e-9, dp / speed.clamp(min=1e-9), torch.tensor([1.0, 0.0]))
    return unit * speed.clamp(min=min_speed)


def to_frame(x: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """World vectors x [R, 2] into the frames f [R, 2]: R(a)^T x / v = (f . x, f x x) / v^2."""
    fx, fy = frame[:, :1], frame[:, 1:]
    scale = (fx * fx + fy * fy).reciprocal()
    return torch.cat([fx * x[:, :1] + fy * x[:, 1:], fx * x[:, 1:] - fy * x[:, :1]], 1) * scale


def from_frame(s: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """Frame vectors s [R, 2] back to the world: v R(a) s, the inverse of ``to_frame``."""
    fx, fy = frame[:, :1], frame[:, 1:]
    return torch.cat([fx * s[:, :1] - fy * s[:, 1:], fy * s[:, :1] + fx * s[:, 1:]], 1)


def bump(x: torch.Tensor) -> torch.Tensor:
    """x exp((1 - x^2) / 2): odd, |bump| <= 1 (at |x| = 1), bump(0) = 0, -> 0 as |x| -> inf.

    A lone person (x = 0) and a crowd spread far apart (|x| -> inf) give the same input, 0.
    x is clamped to [-BUMP_CLAMP, BUMP_CLAMP] first (bump(9) = 9 e^-40, 4e-17): the exp of a far
    crowd's very negative arguments otherwise runs through float32 denormals, measured 20x
    slower (exp12: 4 ms per 64k elements, most of a per-agent tick)."""
    x = x.clamp(-BUMP_CLAMP, BUMP_CLAMP)
    return x * torch.exp(0.5 - 0.5 * x * x)


BUMP_CLAMP = 9.0


def gaussian_fade(d: torch.Tensor) -> torch.Tensor:
    """agent_feature "bump-gated": exp(-mean_e d[e]^2 / 2) per agent, d [..., F] -> [..., 1]
    (the exponent clamped at -40, as bump's, to stay out of float32 denormals)."""
    return torch.exp((-0.5 * (d * d).mean(-1, keepdim=True)).clamp(min=-40.0))


def and_still(x: torch.Tensor) -> torch.Tensor:
    """[n, 4] (position, displacement) -> [2, n, 4]: x, then x with its displacements 0 (the
    local feature at a row's first tick)."""
    return torch.stack([x, torch.cat([x[:, :2], torch.zeros_like(x[:, 2:])], 1)])


def local_feature(
    members: torch.Tensor,
    member_group: torch.Tensor,
    present: torch.Tensor | None,
    agents: torch.Tensor,
    agent_group: torch.Tensor,
    agent_member: torch.Tensor | None,
    groups: int,
    weight: torch.Tensor,
    bias: torch.Tensor,
    radius: float,
) -> torch.Tensor:
    """agent_feature "local": f_a = max(0, max_i phi(p_i - p_a, v_i - v_a)) over a's
    neighbours i within the radius R, phi(d, dv) = relu(W [d / R, dv] + b) (1 - |d|^2 / R^2)^2:
    0 for a lone agent and for anyone beyond R, fading to 0 at R. Only the pairs within R
    (``neighbour_pairs``, linear in the people) are embedded.

    members [..., M, 4] (position, displacement) in crowds member_group [M] (of ``groups``),
    present [M] bool or None (all); agents [..., A, 4] in crowds agent_group [A]; agent a is
    member agent_member[a] (not its own neighbour), or None (no agent is a member); W [F, 4],
    b [F] -> [..., A, F]
    """
    lead, width = agents.shape[:-2], weight.shape[0]
    flat_members = members.reshape(lead.numel(), members.shape[-2], 4)  # [B, M, 4]
    flat_agents = agents.reshape(lead.numel(), agents.shape[-2], 4)  # [B, A, 4]
    agent_row, member_row = neighbour_pairs(
        flat_agents[..., :2],
        agent_group,
        flat_members[..., :2],
        member_group,
        groups,
        radius,
        present,
        agent_member,
    )  # [P] each, into [B * A] and [B * M]
    d = flat_members.reshape(-1, 4)[member_row] - flat_agents.reshape(-1, 4)[agent_row]  # [P, 4]
    dist2 = d[:, :2].square().sum(1)  # [P]
    fade = (1.0 - dist2 / (radius * radius)).square()
    phi = torch.relu(torch.addmm(bias, torch.cat([d[:, :2] / radius, d[:, 2:]], 1), weight.t()))
    phi = phi * fade.unsqueeze(1)  # [P, F]
    out = phi.new_zeros(flat_agents.shape[0] * flat_agents.shape[1], width)
    out = out.scatter_reduce(
        0, agent_row.unsqueeze(1).expand_as(phi), phi, "amax", include_self=True
    )
    return out.view(*lead, agents.shape[-2], width)  # not -1: A may be 0


def neighbour_pairs(
    query: torch.Tensor,
    query_group: torch.Tensor,
    points: torch.Tensor,
    point_group: torch.Tensor,
    groups: int,
    radius: float,
    point_valid: torch.Tensor | None = None,
    query_self: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every (query, point) pair of one sample and one group closer than ``radius``, in time
    linear in the people: points are sorted into square cells of side R, and each query reads
    the 3 x 3 cells around its own (anyone within R is in one of them).

    query [B, Q, 2] in groups query_group [Q], points [B, M, 2] in point_group [M], both of
    ``groups``; point_valid [M] bool or None (all); query q is point query_self[q] (skipped;
    -1: no point), or None -> (query rows [P] into B * Q, point rows [P] into B * M), grouped
    by query row.
    """
    samples, queries, count = query.shape[0], query.shape[1], points.shape[1]
    empty = torch.zeros(0, dtype=torch.long)
    if samples * queries == 0 or count == 0:
        return empty, empty
    with torch.no_grad():
        cell_q = torch.floor(query / radius).long()  # [B, Q, 2]
        cell_p = torch.floor(points / radius).long()  # [B, M, 2]
        low = torch.minimum(cell_q.amin((0, 1)), cell_p.amin((0, 1))) - 1  # [2]
        cell_q, cell_p = cell_q - low, cell_p - low  # >= 1: a neighbour cell is >= 0
        span = torch.maximum(cell_q.amax((0, 1)), cell_p.amax((0, 1))) + 2  # [2]
        span_x, span_y = int(span[0]), int(span[1])
        if samples * groups * span_x * span_y >= 2**62:
            raise ValueError(
                f"neighbour search: {samples * groups} crowds over {span_x} x {span_y} cells "
                f"of {radius} m overflow a 64-bit cell key"
            )
        sample = torch.arange(samples).unsqueeze(1)  # [B, 1]

        def key(cell: torch.Tensor, group: torch.Tensor) -> torch.Tensor:  # -> [B, n]
            return ((sample * groups + group) * span_x + cell[..., 0]) * span_y + cell[..., 1]

        point_key = key(cell_p, point_group)  # [B, M]
        if point_valid is not None:  # an absent point's key matches no query's cells
            point_key = point_key.masked_fill(~point_valid, -1)
        sorted_key, order = torch.sort(point_key.reshape(-1))
        centre = key(cell_q, query_group).reshape(-1, 1)  # [B * Q, 1]
        column = centre + torch.tensor([-span_y, 0, span_y])  # [B * Q, 3]: cells x - 1, x, x + 1
        first = torch.searchsorted(sorted_key, column - 1)  # y - 1 .. y + 1 of each column
        stop = torch.searchsorted(sorted_key, column + 1, right=True)
        lengths = (stop - first).reshape(-1)  # [B * Q * 3]
        run = torch.repeat_interleave(torch.arange(lengths.shape[0]), lengths)  # [C]
        offset = torch.arange(run.shape[0]) - (torch.cumsum(lengths, 0) - lengths)[run]
        point_row = order[first.reshape(-1)[run] + offset]  # [C] candidates
        query_row = run // 3
        d = points.reshape(-1, 2)[point_row] - query.reshape(-1, 2)[query_row]
        keep = d.square().sum(1) < radius * radius
        if query_self is not None:
            own_point = query_self[query_row % queries]  # [C]
            keep &= (point_row != (query_row // queries) * count + own_point) | (own_point < 0)
        return query_row[keep], point_row[keep]


def max_by_group(emb: torch.Tensor, layout: CrowdLayout) -> torch.Tensor:
    """emb [..., M, E] -> [..., G, E]: the max over each group's members, -inf for an empty one."""
    if layout.groups == 1 and emb.shape[-2] > 0:
        return emb.amax(dim=-2, keepdim=True)
    # Scatter into a padded [..., G, S, E] grid and take a dense max: its backward is a
    # gather, where a gather-then-max would backpropagate through a slow index_put.
    dense = emb.new_full((*emb.shape[:-2], layout.groups, layout.width, emb.shape[-1]), -math.inf)
    dense[..., layout.group, layout.slot, :] = emb
    return dense.amax(dim=-2)


def _centroids(
    obs: torch.Tensor, observed: torch.Tensor, ped_window: torch.Tensor, num_windows: int
) -> torch.Tensor:
    """Centroid of the observed pedestrians of each window at each tick: [B, L, 2]."""
    length = obs.shape[0]
    weight = observed.to(obs.dtype)  # [L, P]
    sums = obs.new_zeros(num_windows, length, 2)
    counts = obs.new_zeros(num_windows, length)
    sums.index_add_(0, ped_window, (obs * weight.unsqueeze(2)).transpose(0, 1))
    counts.index_add_(0, ped_window, weight.transpose(0, 1))
    return sums / counts.clamp(min=1).unsqueeze(2)


@dataclass(frozen=True)
class CrowdLayout:
    """Member m of a flat list belongs to crowd ``group[m]`` at position ``slot[m]``."""

    group: torch.Tensor  # [M] long
    slot: torch.Tensor  # [M] long
    groups: int
    width: int

    @staticmethod
    def of(member_group: torch.Tensor, groups: int) -> CrowdLayout:
        """From [M] non-decreasing group ids (members of a group are contiguous)."""
        counts = torch.bincount(member_group, minlength=groups)
        first = torch.cumsum(counts, 0) - counts
        slot = torch.arange(member_group.shape[0]) - first[member_group]
        return CrowdLayout(
            member_group, slot, groups, max(1, int(counts.max()) if len(counts) else 1)
        )

    @staticmethod
    def single(members: int) -> CrowdLayout:
        """Everyone in one crowd (one scene in the streaming engine)."""
        return CrowdLayout(
            torch.zeros(members, dtype=torch.long), torch.arange(members), 1, max(1, members)
        )
