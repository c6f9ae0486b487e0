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
# agent_stream, stream_group, crowd, z, pred_len) -> [K, pred_len, A, 2]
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
        if cfg.interaction:
            self.crowd_embed = nn.Linear(2, e, bias=False)  # W1
            self.hub_embed = nn.Linear(e, e)  # W2
            self.hub_lstm = nn.LSTMCell(e, cfg.hub_hidden)  # W3
            self.hub_out = nn.Linear(cfg.hub_hidden, e)  # W4

    def count_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # ---- step functions (shared with the streaming engine) ---------------------------------

    def crowd_max(
        self, pos: torch.Tensor, layout: CrowdLayout, valid: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Max-pool of W1 p over each crowd (eq. 3-4, before centring).

        pos [..., M, 2]; layout places member m at (group, slot); valid [..., M] bool or None
        -> [..., G, E]. A crowd with nobody valid pools to zeros; no decoded agent ever reads
        one (every agent is observed at each tick of its own stream).
        """
        emb = self.crowd_embed(pos)  # [..., M, E]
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
        """pooled [H, E], state ([H, Hh], [H, Hh]) -> r [H, E], new state."""
        h, c = self.hub_lstm(self.hub_embed(pooled), state)
        return self.hub_out(h), (h, c)

    def host_input(self, r: torch.Tensor | None, rel_pos: torch.Tensor) -> torch.Tensor:
        """q = r * W5 p (eq. 6). r [A, E] or None (no interaction), rel_pos [A, 2] -> [A, E]."""
        emb = self.host_embed(rel_pos)
        return emb if r is None else r * emb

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
        returns     [K, pred_len, A, 2] world positions
        """
        samples, agents = z.shape[:2]
        streams = origin.shape[0]
        state = (_expand_samples(enc_state[0], samples), _expand_samples(enc_state[1], samples))
        q, dp, pos = (_expand_samples(x, samples) for x in (q, dp, pos))  # [K*A, .]
        z = z.reshape(samples * agents, -1)  # [K*A, Z]
        stream_k = sample_offsets(agent_stream, streams, samples)  # [K*A]
        agent_origin = _expand_samples(origin[agent_stream], samples)  # [K*A, 2]
        hub = None
        if hub_state is not None:
            hub = (_expand_samples(hub_state[0], samples), _expand_samples(hub_state[1], samples))
        out = []
        for j in range(pred_len):
            step, state = self.decode_step(q, dp, z, state)
            pos = pos + step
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
            q = self.host_input(r, pos - agent_origin)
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
        enc = self.encode(batch)
        return (rollout or self.rollout)(*enc, z, pred_len)

    def encode(self, batch) -> Encoded:
        """Run the observed ticks; returns the arguments of ``rollout`` except z and pred_len."""
        obs, observed = batch.obs, batch.observed  # [L, P, 2], [L, P]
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
            context = self.crowd_max(
                obs, CrowdLayout.of(batch.ped_window, batch.num_windows), observed
            )  # [L, B, E]
            pooled = self.centre_pooled(context, stream_window, origin)  # [L, H, E]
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
        agent_origin = origin[agent_stream]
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
            q = self.host_input(r, pos - agent_origin)
            new_enc = self.encode_step(q, dp, enc)
            live = (agent_start <= t).unsqueeze(1)
            enc = (torch.where(live, new_enc[0], enc[0]), torch.where(live, new_enc[1], enc[1]))
        return Encoded(enc, q, dp, pos, hub, origin, agent_stream, stream_window, crowd)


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
