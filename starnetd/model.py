"""StarNet (Zhu et al., IROS 2019): a hub LSTM over a max-pooled crowd, one host LSTM per person.

The batch ``forward`` used for training and evaluation is built from the same step functions
(``crowd_max``, ``hub_step``, ``host_input``, ``encode_step``, ``rollout``) that the streaming
engine calls one tick at a time, so the two agree by construction. Without autograd, ``rollout``
runs ``FusedRollout``: the same function with its algebra rearranged so that a decoder step
multiplies only the hidden state (tests hold it to the step functions within 1e-5); evaluation
and streaming both use it. This module holds no per-track state.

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
from dataclasses import dataclass

import torch
from torch import nn

from .config import ModelConfig

State = tuple[torch.Tensor, torch.Tensor]


def _expand_samples(x: torch.Tensor, samples: int) -> torch.Tensor:
    """[N, ...] -> [samples * N, ...], sample-major (row k * N + n)."""
    return x.unsqueeze(0).expand(samples, *x.shape).reshape(samples * x.shape[0], *x.shape[1:])


def _sample_offsets(index: torch.Tensor, size: int, samples: int) -> torch.Tensor:
    """[Q] indices into a block of ``size`` -> [samples * Q] indices into samples blocks."""
    k = torch.arange(samples, device=index.device).unsqueeze(1) * size
    return (index.unsqueeze(0) + k).reshape(-1)


class StarNet(nn.Module):
    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        e = cfg.crowd_embed
        self.host_embed = nn.Linear(2, e, bias=False)                        # W5
        self.encoder = nn.LSTMCell(e + 2, cfg.host_hidden)                   # W6
        self.decoder = nn.LSTMCell(e + 2 + cfg.noise_dim, cfg.host_hidden)   # W7
        self.head = nn.Linear(cfg.host_hidden, 2)                            # W8
        if cfg.interaction:
            self.crowd_embed = nn.Linear(2, e, bias=False)                   # W1
            self.hub_embed = nn.Linear(e, e)                                 # W2
            self.hub_lstm = nn.LSTMCell(e, cfg.hub_hidden)                   # W3
            self.hub_out = nn.Linear(cfg.hub_hidden, e)                      # W4

    def count_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def fused(self) -> "FusedRollout":
        """The inference layout of the current weights, rebuilt whenever a weight changes
        (an optimiser step or load_state_dict bumps the parameters' versions)."""
        version = tuple((p.data_ptr(), p._version) for p in self.parameters())
        cached = getattr(self, "_fused", None)
        if cached is None or cached[0] != version:
            cached = (version, FusedRollout(self))
            self._fused = cached
        return cached[1]

    # ---- step functions (shared with the streaming engine) ---------------------------------

    def crowd_max(self, pos: torch.Tensor, layout: "CrowdLayout",
                  valid: torch.Tensor | None = None) -> torch.Tensor:
        """Max-pool of W1 p over each crowd (eq. 3-4, before centring).

        pos [..., M, 2]; layout places member m at (group, slot); valid [..., M] bool or None
        -> [..., G, E]. A crowd with nobody valid pools to zeros; no decoded agent ever reads
        one (every agent is observed at each tick of its own stream).
        """
        emb = self.crowd_embed(pos)                                          # [..., M, E]
        if valid is not None:
            emb = emb.masked_fill(~valid.unsqueeze(-1), -math.inf)
        pooled = _max_by_group(emb, layout)                                  # [..., G, E]
        return torch.where(torch.isfinite(pooled), pooled, torch.zeros_like(pooled))

    def centre_pooled(self, crowd: torch.Tensor, stream_group: torch.Tensor,
                      origin: torch.Tensor) -> torch.Tensor:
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

    def decode_step(self, q: torch.Tensor, dp: torch.Tensor, z: torch.Tensor,
                    state: State) -> tuple[torch.Tensor, State]:
        """Eq. 8: -> predicted displacement [R, 2], new state."""
        h, c = self.decoder(torch.cat([q, dp, z], dim=1), state)
        return self.head(h), (h, c)

    def rollout(self, enc_state: State, q: torch.Tensor, dp: torch.Tensor, pos: torch.Tensor,
                hub_state: State | None, origin: torch.Tensor, agent_stream: torch.Tensor,
                stream_group: torch.Tensor, crowd: "CrowdLayout", z: torch.Tensor,
                pred_len: int) -> torch.Tensor:
        """Decode K samples for every agent, the hub following each sample's predicted crowd.

        Without autograd (evaluation, streaming) this runs ``FusedRollout``, the same arithmetic
        laid out for speed; with autograd (training) the plain step functions below.

        enc_state: ([A, Hd], [A, Hd]) encoder state at the last observed tick
        q, dp, pos: [A, E], [A, 2], [A, 2] last observed q, displacement and world position
        hub_state:  ([H, Hh], [H, Hh]) state of each hub stream, or None without interaction
        origin:     [H, 2] world origin of each stream; agent_stream [A] its stream
        stream_group: [H] the crowd (window / scene) of each stream
        crowd:      which agents make up each crowd (window or scene)
        z:          [K, A, Z] latent noise
        returns     [K, pred_len, A, 2] world positions
        """
        if not torch.is_grad_enabled():
            return self.fused().rollout(enc_state, q, dp, pos, hub_state, origin, agent_stream,
                                        stream_group, crowd, z, pred_len)
        samples, agents = z.shape[:2]
        streams = origin.shape[0]
        state = (_expand_samples(enc_state[0], samples), _expand_samples(enc_state[1], samples))
        q, dp, pos = (_expand_samples(x, samples) for x in (q, dp, pos))  # [K*A, .]
        z = z.reshape(samples * agents, -1)                                 # [K*A, Z]
        stream_k = _sample_offsets(agent_stream, streams, samples)          # [K*A]
        agent_origin = _expand_samples(origin[agent_stream], samples)       # [K*A, 2]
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
                pooled = self.centre_pooled(self.crowd_max(pos.view(samples, agents, 2), crowd),
                                            stream_group, origin)                # [K, H, E]
                r_stream, hub = self.hub_step(pooled.reshape(samples * streams, -1), hub)
                r = r_stream[stream_k]
            q = self.host_input(r, pos - agent_origin)
            dp = step
        # pred_len x [K*A, 2] -> [pred_len, K, A, 2] -> [K, pred_len, A, 2]
        return torch.stack(out).reshape(pred_len, samples, agents, 2).transpose(0, 1)

    # ---- batch forward ---------------------------------------------------------------------

    def forward(self, batch, z: torch.Tensor, pred_len: int) -> torch.Tensor:
        """batch: SceneBatch; z [K, A, Z] -> [K, pred_len, A, 2] world positions."""
        enc = self.encode(batch)
        return self.rollout(*enc, z=z, pred_len=pred_len)

    def encode(self, batch):
        """Run the observed ticks; returns the arguments of ``rollout`` except z and pred_len."""
        obs, observed = batch.obs, batch.observed                  # [L, P, 2], [L, P]
        length = obs.shape[0]
        agent_ped, agent_start = batch.agent_ped, batch.agent_start
        agents = agent_ped.shape[0]

        if self.cfg.interaction:
            stream_key = batch.agent_window * length + agent_start
            keys, agent_stream = torch.unique(stream_key, return_inverse=True)
            stream_window, stream_start = keys // length, keys % length
            streams = keys.shape[0]
            origin = _centroids(obs, observed, batch.ped_window,
                                batch.num_windows)[stream_window, stream_start]   # [H, 2]
            crowd = CrowdLayout.of(batch.agent_window, batch.num_windows)
            context = self.crowd_max(obs, CrowdLayout.of(batch.ped_window, batch.num_windows),
                                     observed)                                   # [L, B, E]
            pooled = self.centre_pooled(context, stream_window, origin)          # [L, H, E]
            hub = (obs.new_zeros(streams, self.cfg.hub_hidden),
                   obs.new_zeros(streams, self.cfg.hub_hidden))
        else:
            agent_stream = torch.arange(agents)
            origin = obs[agent_start, agent_ped]                   # each agent's first position
            stream_window, crowd = torch.zeros(0, dtype=torch.long), None
            hub = None

        enc = (obs.new_zeros(agents, self.cfg.host_hidden),
               obs.new_zeros(agents, self.cfg.host_hidden))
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
        return enc, q, dp, pos, hub, origin, agent_stream, stream_window, crowd


def _max_by_group(emb: torch.Tensor, layout: "CrowdLayout") -> torch.Tensor:
    """emb [..., M, E] -> [..., G, E]: the max over each group's members, -inf for an empty one."""
    if layout.groups == 1 and emb.shape[-2] > 0:
        return emb.amax(dim=-2, keepdim=True)
    # Scatter into a padded [..., G, S, E] grid and take a dense max: its backward is a
    # gather, where a gather-then-max would backpropagate through a slow index_put.
    dense = emb.new_full((*emb.shape[:-2], layout.groups, layout.width, emb.shape[-1]), -math.inf)
    dense[..., layout.group, layout.slot, :] = emb
    return dense.amax(dim=-2)


def _centroids(obs: torch.Tensor, observed: torch.Tensor, ped_window: torch.Tensor,
               num_windows: int) -> torch.Tensor:
    """Centroid of the observed pedestrians of each window at each tick: [B, L, 2]."""
    length = obs.shape[0]
    weight = observed.to(obs.dtype)                                    # [L, P]
    sums = obs.new_zeros(num_windows, length, 2)
    counts = obs.new_zeros(num_windows, length)
    sums.index_add_(0, ped_window, (obs * weight.unsqueeze(2)).transpose(0, 1))
    counts.index_add_(0, ped_window, weight.transpose(0, 1))
    return sums / counts.clamp(min=1).unsqueeze(2)


@dataclass(frozen=True)
class CrowdLayout:
    """Member m of a flat list belongs to crowd ``group[m]`` at position ``slot[m]``."""

    group: torch.Tensor     # [M] long
    slot: torch.Tensor      # [M] long
    groups: int
    width: int

    @staticmethod
    def of(member_group: torch.Tensor, groups: int) -> "CrowdLayout":
        """From [M] non-decreasing group ids (members of a group are contiguous)."""
        counts = torch.bincount(member_group, minlength=groups)
        first = torch.cumsum(counts, 0) - counts
        slot = torch.arange(member_group.shape[0]) - first[member_group]
        return CrowdLayout(member_group, slot, groups, max(1, int(counts.max()) if len(counts) else 1))

    @staticmethod
    def single(members: int) -> "CrowdLayout":
        """Everyone in one crowd (one scene in the streaming engine)."""
        return CrowdLayout(torch.zeros(members, dtype=torch.long), torch.arange(members), 1,
                           max(1, members))


# Most rows of one decoder chunk. Samples are independent during a rollout, so it can run a
# few samples at a time, keeping a chunk's step buffers (gates [rows, 4 * hidden]: 2 MiB at
# 2048 rows) near the cores' 1 MiB L2 caches across the pred_len steps. Each chunk also pays
# the per-step small ops (hub, head) once, so fewer chunks are cheaper until the buffers
# leave the cache. Measured here (engine tick, 2 threads): 2048 and 4096 rows cost the same
# within noise, 1024 was 5-10 % slower at N = 100 to 500 and 20 % at N = 60.
ROLLOUT_CHUNK_ROWS = 2048


def chunk_samples(samples: int, agents: int) -> int:
    """Samples per decoder chunk: at most ROLLOUT_CHUNK_ROWS rows, chunks as even as can be."""
    chunks = -(-samples // max(1, min(samples, ROLLOUT_CHUNK_ROWS // max(agents, 1))))
    return -(-samples // chunks)


class _InferenceCell:
    """An nn.LSTMCell's weights laid out for inference: one addmm per step over a [x | h] buffer.

    Gates are reordered from torch's (i, f, g, o) to (i, f, o, g), and the g rows are doubled so
    that one sigmoid over the whole gate buffer gives i, f, o and sigmoid(2 g'), from which
    tanh(g') = 2 sigmoid(2 g') - 1; tanh(c) is computed the same way. Why: per element, torch's
    CPU tanh costs about twice its sigmoid here (measured: 4.9 vs 2.2 ns), and the gate
    nonlinearities are the largest cost of a step after the GEMM. The identity is exact in real
    arithmetic; in float32 it differs from tanh by about 1e-7 absolute.

    Inputs listed in ``constant`` (trailing columns of the cell's input that do not change during
    a rollout, like the noise z) get weights of their own (``constant_t``), so that their share
    of the gates can be computed once per rollout.
    """

    def __init__(self, cell: nn.LSTMCell, constant: int = 0, before: nn.Linear | None = None):
        """before: a linear layer whose output is the cell's whole input (the hub's W2),
        folded into the input weights: W_ih (W x + b) = (W_ih W) x + W_ih b."""
        hd = cell.hidden_size
        order = torch.cat([torch.arange(0, 2 * hd), torch.arange(3 * hd, 4 * hd),
                           torch.arange(2 * hd, 3 * hd)])
        w_ih, w_hh = cell.weight_ih.detach()[order], cell.weight_hh.detach()[order]
        bias = (cell.bias_ih + cell.bias_hh).detach()[order]
        if before is not None:
            bias = bias + w_ih @ before.bias.detach()
            w_ih = w_ih @ before.weight.detach()
        doubled_g = torch.ones(4 * hd, 1)
        doubled_g[3 * hd:] = 2.0
        w_ih, w_hh, bias = w_ih * doubled_g, w_hh * doubled_g, bias * doubled_g[:, 0]
        varying = w_ih.shape[1] - constant
        self.hidden = hd
        self.weight_t = torch.cat([w_ih[:, :varying], w_hh], 1).t().contiguous()  # [In+Hd, 4Hd]
        self.constant_t = w_ih[:, varying:].t().contiguous()                       # [C, 4Hd]
        self.bias = bias.contiguous()                                              # [4Hd]

    def run(self, xh: torch.Tensor, c: torch.Tensor, base: torch.Tensor | None = None,
            weight_t: torch.Tensor | None = None) -> "_CellRun":
        """Buffers for stepping R rows: xh [R, In+Hd] holds (input, h), c [R, Hd]; weight_t
        replaces the cell's own [In+Hd, 4Hd] layout (the decoder's folded one)."""
        return _CellRun(self.hidden, self.weight_t if weight_t is None else weight_t, xh, c,
                        self.bias if base is None else base)


class _CellRun:
    """One cell stepping the same R rows repeatedly, every view made once."""

    def __init__(self, hd: int, weight_t: torch.Tensor, xh: torch.Tensor, c: torch.Tensor,
                 base: torch.Tensor):
        rows = xh.shape[0]
        self.weight_t, self.xh, self.c, self.base = weight_t, xh, c, base
        self.h = xh[:, xh.shape[1] - hd:]                                          # [R, Hd]
        self.gates = xh.new_empty(rows, 4 * hd)                                    # i f o | g
        self.i, self.f, self.o, self.g = (self.gates[:, k * hd:(k + 1) * hd] for k in range(4))
        self.scratch = xh.new_empty(rows, hd)

    def step(self) -> torch.Tensor:
        """Reads xh, updates c and the h part of xh in place; returns h [R, Hd]."""
        self.multiply()
        return self.activate()

    def multiply(self) -> torch.Tensor:
        """gates = base + xh W: the step's GEMM, before anything else is added to the gates."""
        return torch.addmm(self.base, self.xh, self.weight_t, out=self.gates)

    def activate(self) -> torch.Tensor:
        """The step after its gate pre-activations are in ``gates``."""
        self.gates.sigmoid_()                     # i, f, o and s = sigmoid(2 g')
        # c = f c + i tanh(g') = f c + 2 i s - i
        self.c.mul_(self.f).addcmul_(self.i, self.g, value=2.0).sub_(self.i)
        # h = o tanh(c) = 2 o sigmoid(2 c) - o; x + x rather than 2 * x: a Python scalar
        # operand costs a tensor conversion per call, a fifth of these small ops' time
        torch.add(self.c, self.c, out=self.scratch).sigmoid_()
        h = torch.mul(self.o, self.scratch, out=self.h)
        return h.add_(h).sub_(self.o)


def _folded(product: torch.Tensor) -> torch.Tensor:
    """A weight product computed in float64 and stored in float32: folding must not add error."""
    return product.to(torch.float32).contiguous()


class FusedRollout:
    """``StarNet.rollout`` without autograd, for evaluation and the streaming engine.

    The same function as the step functions (equal to float rounding; a test holds them to 1e-5),
    with its algebra rearranged so that a decoder step after the first multiplies only h:

    * dp = W8 h + b8 is the previous step's head output, so its gate term W_dp dp folds into
      the recurrent weights: (W_hh + W_dp W8) h + W_dp b8;
    * q = r (*) W5 u, u = p - origin being 2-D, so W_q q = u_x G_x + u_y G_y with
      G_c = W_q (r (*) W5[:, c]) = r B_c: per hub stream and sample, not per row. r = W4 h_hub
      + b4, so G = h_hub (W4^T B) + b4 B is one small GEMM over the hub rows (K = hub_hidden);
      each row then adds its stream's two gate vectors scaled by its own u (two fused
      multiply-adds per gate). Without interaction r = 1 and G is a constant.
    * the noise's share of the gates is computed once; the hub's W2 is folded into its LSTM.

    So the per-row GEMM of a step has K = host_hidden (64) instead of E + 2 + Hd (130): about
    half the multiplications of the model as written. The first step, whose q, dp and h are
    observed and so the same for every sample, multiplies the unfolded weights once per agent.
    Sample chunks are sized to stay in cache.
    """

    def __init__(self, model: StarNet):
        def t(linear: nn.Linear) -> torch.Tensor:
            return linear.weight.detach().t().contiguous()

        e, hd = model.cfg.crowd_embed, model.cfg.host_hidden
        self.decoder = _InferenceCell(model.decoder, constant=model.cfg.noise_dim)
        self.head_t, self.head_b = t(model.head), model.head.bias.detach()        # [Hd, 2]
        self.head_w = model.head.weight.detach().contiguous()                    # [2, Hd]
        self.head_b_col = self.head_b.unsqueeze(1).contiguous()                  # [2, 1]
        full = self.decoder.weight_t.double()                                     # [E+2+Hd, 4Hd]
        w_q, w_dp, w_h = full[:e], full[e:e + 2], full[e + 2:]
        self.step_t = _folded(w_h + self.head_t.double() @ w_dp)                  # [Hd, 4Hd]
        self.step_shift = _folded(self.head_b.double() @ w_dp)                    # [4Hd]
        self.step_bias = self.decoder.bias + self.step_shift                      # [4Hd]
        w5 = model.host_embed.weight.detach().double()                            # [E, 2]
        # B_c[e, g] = W5[e, c] W_q[g, e], both coordinates side by side: [E, 2 * 4Hd]
        per_coord = torch.cat([w5[:, c:c + 1] * w_q for c in range(2)], dim=1)
        self.interaction = model.cfg.interaction
        if self.interaction:
            self.crowd_embed_t = t(model.crowd_embed)                             # [2, E]
            self.hub = _InferenceCell(model.hub_lstm, before=model.hub_embed)     # W2 folded in
            w4 = model.hub_out.weight.detach().double()                           # [E, Hh]
            self.stream_gates_t = _folded(w4.t() @ per_coord)                     # [Hh, 8Hd]
            self.stream_gates_b = _folded(model.hub_out.bias.detach().double() @ per_coord)
        else:
            self.constant_gates = _folded(per_coord.sum(0).view(2, 4 * hd))       # [2, 4Hd]

    def rollout(self, enc_state: State, q, dp, pos, hub_state, origin, agent_stream,
                stream_group, crowd, z, pred_len: int) -> torch.Tensor:
        """Arguments as ``StarNet.rollout``; -> [K, pred_len, A, 2] world positions."""
        samples, agents = z.shape[:2]
        out = pos.new_empty(pred_len, samples, agents, 2)
        if agents == 0:
            return out.transpose(0, 1)
        chunk = chunk_samples(samples, agents)
        for k0 in range(0, samples, chunk):
            k1 = min(samples, k0 + chunk)
            self._chunk(enc_state, q, dp, pos, hub_state, origin, agent_stream, stream_group,
                        crowd, z[k0:k1], out[:, k0:k1])
        return out.transpose(0, 1)

    def _crowd_max(self, pos: torch.Tensor, crowd: "CrowdLayout") -> torch.Tensor:
        """As StarNet.crowd_max without a validity mask (every crowd of a rollout has a decoded
        member, so none is empty): pos [S, A, 2] -> [S, G, E]."""
        return _max_by_group(torch.matmul(pos, self.crowd_embed_t), crowd)

    def _chunk(self, enc_state, q, dp, pos, hub_state, origin, agent_stream, stream_group,
               crowd, z, out) -> None:
        """z [S, A, Z]; writes out [pred_len, S, A, 2]."""
        samples, agents = z.shape[:2]
        rows, e, hd = samples * agents, q.shape[1], self.decoder.hidden
        streams = origin.shape[0]
        # Step 1 reads the observed q, dp and the encoder's h: the same for every sample, so
        # its share of the gates is one GEMM over the agents, broadcast to the samples.
        first_in = torch.cat([q, dp, enc_state[0]], dim=1)        # [A, q | dp | h]
        # less the folded dp's bias: base carries it for steps 2.., and step 1 has its own dp
        first = torch.addmm(-self.step_shift, first_in, self.decoder.weight_t)   # [A, 4Hd]
        h = q.new_empty(rows, hd)                                 # sample-major rows
        # [R, 4Hd]: the noise's share, both biases and the folded dp's bias, once per rollout
        base = torch.addmm(self.step_bias, z.reshape(rows, -1), self.decoder.constant_t)
        decoder = self.decoder.run(h, enc_state[1].repeat(samples, 1), base=base,
                                   weight_t=self.step_t)
        torch.add(base.view(samples, agents, -1), first, out=decoder.gates.view(samples, agents, -1))
        row_origin = origin[agent_stream].repeat(samples, 1)      # [R, 2]
        u = q.new_empty(rows, 2)                                  # p - origin of its stream
        if hub_state is not None:
            hh = self.hub.hidden
            hub_xh = q.new_empty(samples, streams, e + hh)        # [S, H, pooled | h]
            hub_xh[:, :, e:] = hub_state[0]
            pooled_in = hub_xh[:, :, :e]                          # [S, H, E]
            hub = self.hub.run(hub_xh.view(samples * streams, e + hh),
                               hub_state[1].repeat(samples, 1))
            crowd_origin = origin @ self.crowd_embed_t            # [H, E] = W1 c (eq. 1 + 4)
            stream_term = _StreamTerm(agent_stream, streams, samples, 4 * hd)
        dp_t = q.new_empty(2, rows)                               # head output, transposed
        p = pos.repeat(samples, 1)                                # [R, 2]
        positions = [out[j].view(rows, 2) for j in range(out.shape[0])]
        for j, out_j in enumerate(positions):
            if j > 0:
                gates = decoder.multiply()                        # base + h W_step
                if hub_state is None:
                    gates.addmm_(u, self.constant_gates)
                else:
                    stream_term.add_to(gates, u, stream_gates)
            decoder.activate()
            # W8 h as [2, Hd] @ h^T: measured twice as fast here as h @ W8^T's 2-column output
            step = torch.addmm(self.head_b_col, self.head_w, h.t(), out=dp_t).t()  # [R, 2]
            p = torch.add(p, step, out=out_j)
            if j + 1 == len(positions):
                break
            torch.sub(p, row_origin, out=u)
            if hub_state is None:
                continue
            crowd_max = self._crowd_max(p.view(samples, agents, 2), crowd)        # [S, G, E]
            per_stream = crowd_max.expand(-1, streams, -1) if crowd.groups == 1 else \
                torch.index_select(crowd_max, 1, stream_group)                    # [S, H, E]
            torch.sub(per_stream, crowd_origin, out=pooled_in)
            stream_gates = torch.addmm(self.stream_gates_b, hub.step(),
                                       self.stream_gates_t)                       # [S*H, 8Hd]


# A sample reading at most this many hub streams adds its rows' stream terms with one batched
# GEMM over one-hot rows (K = 2 x streams); more streams (evaluation batches of many windows)
# gather each row's two gate vectors instead. Measured at 1000 rows: one stream 38 us, eight
# 121 us, the gather 127 us whatever the count.
ONE_HOT_STREAMS = 8


class _StreamTerm:
    """Adds u_x G_x[stream] + u_y G_y[stream] to every row's gates (FusedRollout's q term)."""

    def __init__(self, agent_stream: torch.Tensor, streams: int, samples: int, width: int):
        agents = agent_stream.shape[0]
        self.samples, self.agents, self.streams, self.width = samples, agents, streams, width
        self.by_one_hot = streams <= ONE_HOT_STREAMS
        if self.by_one_hot:
            self.one_hot = torch.zeros(agents, streams, 1)
            self.one_hot[torch.arange(agents), agent_stream] = 1.0            # [A, H, 1]
            self.scaled = torch.empty(samples, agents, streams, 2)            # [S, A, H, 2]
        else:
            self.row_stream = _sample_offsets(agent_stream, streams, samples)  # [R] into S*H
            self.row_gates = torch.empty(samples * agents, 2 * width)          # [R, G_x | G_y]

    def add_to(self, gates: torch.Tensor, u: torch.Tensor, stream_gates: torch.Tensor) -> None:
        """gates [R, W] += per row; u [R, 2]; stream_gates [S*H, 2W] = (G_x | G_y) per stream."""
        s, a, h, w = self.samples, self.agents, self.streams, self.width
        if self.by_one_hot:
            # [S, A, 2H] (one-hot x u, index 2 stream + coordinate) @ [S, 2H, W]
            torch.mul(self.one_hot, u.view(s, a, 1, 2), out=self.scaled)
            gates.view(s, a, w).baddbmm_(self.scaled.view(s, a, 2 * h),
                                         stream_gates.view(s, 2 * h, w))
        else:
            torch.index_select(stream_gates, 0, self.row_stream, out=self.row_gates)
            gates.addcmul_(self.row_gates[:, :w], u[:, :1]).addcmul_(self.row_gates[:, w:], u[:, 1:])
