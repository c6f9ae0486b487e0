"""The inference decoder: ``StarNet.rollout`` with its algebra rearranged for speed.

Evaluation and the streaming engine decode through ``FusedRollout``; training through the
reference step functions of ``starnet.py``. Which one runs is the caller's explicit choice
(``select_rollout(model, fused=...)``); ``STARNETD_REFERENCE_ROLLOUT=1`` in the environment
forces the reference everywhere, to tell a bug of this file from one of the model.

Assumptions, checked where the layout is built or run (``FusedRollout`` raises
``FusedUnsupported`` rather than compute something else): float32 CPU tensors, no autograd (the
buffers are written in place), W1 and W5 without bias (the q and crowd folds below need them
linear). Tests hold it to the reference within 5e-5 on the shipped checkpoints (float
rounding) and 1e-5 on random weights of non-default ModelConfig sizes.
"""

from __future__ import annotations

import functools
import os
import weakref
from types import ModuleType

import torch
from torch import nn

from starnetd.model.starnet import (
    BUMP_CLAMP,
    CrowdLayout,
    Rollout,
    StarNet,
    State,
    gaussian_fade,
    heading_frame,
    local_feature,
    max_by_group,
    sample_offsets,
    to_frame,
)

# Set to 1 to decode through StarNet.rollout everywhere (slow; for debugging).
REFERENCE_ENV = "STARNETD_REFERENCE_ROLLOUT"


def reference_forced() -> bool:
    """Whether the environment forces the reference decoder (REFERENCE_ENV)."""
    return os.environ.get(REFERENCE_ENV, "") in ("1", "true", "yes")


class FusedUnsupported(ValueError):
    """The model or the inputs break an assumption of the fused layout."""


def select_rollout(
    model: StarNet,
    fused: bool,
    step_dtype: torch.dtype = torch.float32,
    kernels: ModuleType | None = None,
) -> Rollout:
    """The decoder to run: ``FusedRollout`` of the model's current weights when ``fused`` (and
    the environment does not force the reference), else ``StarNet.rollout``. step_dtype: of
    the fused decoder's step GEMM (bfloat16 where the CPU is fast at it: engine/cpu.py);
    kernels: model/native's module, to run the decoder's steps (None: ATen ops from Python)."""
    if reference_forced():  # the fused rollout's options go with it
        return model.rollout
    if fused:
        return fused_rollout(model, step_dtype, kernels).rollout
    if step_dtype != torch.float32 or kernels is not None:
        raise FusedUnsupported(
            "a low-precision step GEMM and native kernels are a fused rollout's options"
        )
    return model.rollout


def fused_rollout(
    model: StarNet, step_dtype: torch.dtype = torch.float32, kernels: ModuleType | None = None
) -> FusedRollout:
    """The inference layout of the model's current weights (``_layout``)."""
    return _layout(model, (step_dtype, kernels), lambda: FusedRollout(model, step_dtype, kernels))


def native_encoder(model: StarNet, kernels: ModuleType) -> NativeEncoder:
    """The streaming engine's hub and encoder tick of the model's current weights, run by
    model/native's ``encode_tick`` (``_layout``)."""
    return _layout(model, ("encoder", kernels), lambda: NativeEncoder(model, kernels))


def _layout(model: StarNet, key: tuple, build):
    """An inference layout of the model's current weights, rebuilt whenever a weight changes
    (an optimiser step or load_state_dict bumps the parameters' versions; ``.data =`` moves
    their storage). The parameters are listed once per model: walking the modules for them
    took 0.2 ms a tick, a tenth of the small-crowd target; a submodule replaced after the
    first call is not seen (nothing in starnetd does that: weights change in place)."""
    params = _PARAMETERS.get(model)
    if params is None:
        params = _PARAMETERS[model] = list(model.parameters())
    version = [(p.data_ptr(), p._version) for p in params]  # a list: a third faster to build
    cached = _LAYOUTS.get(model)
    if cached is None or cached[0] != version:
        cached = _LAYOUTS[model] = (version, {})
    layouts = cached[1]
    if key not in layouts:
        layouts[key] = build()
    return layouts[key]


# model -> (parameter versions, {key: layout}); weak, so a dropped model
# takes its layouts with it
_LAYOUTS: weakref.WeakKeyDictionary[StarNet, tuple[list, dict]] = weakref.WeakKeyDictionary()
_PARAMETERS: weakref.WeakKeyDictionary[StarNet, list[nn.Parameter]] = weakref.WeakKeyDictionary()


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

    Gates are reordered from torch's (i, f, g, o) to (i, f, o, g): one sigmoid over the
    leading three quarters, one tanh over the last. (An earlier layout doubled the g rows to get
    tanh as 2 sigmoid(2 x) - 1, tanh costing twice a sigmoid per element; its three extra
    elementwise passes cost more than that saved: measured on an AVX-512 Xeon, one activation
    of 20 / 200 / 2000 rows, 1 thread, 113 / 261 / 2232 us against 103 / 250 / 2075 us.)

    Inputs listed in ``constant`` (trailing columns of the cell's input that do not change during
    a rollout, like the noise z) get weights of their own (``constant_t``), so that their share
    of the gates can be computed once per rollout.
    """

    def __init__(self, cell: nn.LSTMCell, constant: int = 0, before: nn.Linear | None = None):
        """before: a linear layer whose output is the cell's whole input (the hub's W2),
        folded into the input weights: W_ih (W x + b) = (W_ih W) x + W_ih b."""
        hd = cell.hidden_size
        order = torch.cat(
            [torch.arange(0, 2 * hd), torch.arange(3 * hd, 4 * hd), torch.arange(2 * hd, 3 * hd)]
        )
        w_ih, w_hh = cell.weight_ih.detach()[order], cell.weight_hh.detach()[order]
        bias = (cell.bias_ih + cell.bias_hh).detach()[order]
        if before is not None:
            bias = bias + w_ih @ before.bias.detach()
            w_ih = w_ih @ before.weight.detach()
        varying = w_ih.shape[1] - constant
        self.hidden = hd
        self.weight_t = torch.cat([w_ih[:, :varying], w_hh], 1).t().contiguous()  # [In+Hd, 4Hd]
        self.constant_t = w_ih[:, varying:].t().contiguous()  # [C, 4Hd]
        self.bias = bias.contiguous()  # [4Hd]

    def run(
        self,
        xh: torch.Tensor,
        c: torch.Tensor,
        base: torch.Tensor | None = None,
        weight_t: torch.Tensor | None = None,
        weight_low: torch.Tensor | None = None,
    ) -> _CellRun:
        """Buffers for stepping R rows: xh [R, In+Hd] holds (input, h), c [R, Hd]; weight_t
        replaces the cell's own [In+Hd, 4Hd] layout (the decoder's folded one); weight_low:
        the same in a lower precision, for the step GEMM to run in."""
        return _CellRun(
            self.hidden,
            self.weight_t if weight_t is None else weight_t,
            xh,
            c,
            self.bias if base is None else base,
            weight_low,
        )


class _CellRun:
    """One cell stepping the same R rows repeatedly, every view made once."""

    def __init__(
        self,
        hd: int,
        weight_t: torch.Tensor,
        xh: torch.Tensor,
        c: torch.Tensor,
        base: torch.Tensor,
        weight_low: torch.Tensor | None = None,
    ):
        rows = xh.shape[0]
        self.weight_t, self.xh, self.c, self.base = weight_t, xh, c, base
        self.weight_low = weight_low
        if weight_low is not None:  # the GEMM's operands and product in weight_low's dtype
            self.xh_low = xh.new_empty(xh.shape, dtype=weight_low.dtype)
            self.gates_low = xh.new_empty(rows, 4 * hd, dtype=weight_low.dtype)
        self.hidden = hd
        self.h = xh[:, xh.shape[1] - hd :]  # [R, Hd]
        self.gates = xh.new_empty(rows, 4 * hd)  # i f o | g

    @functools.cached_property
    def _parts(self) -> tuple[torch.Tensor, ...]:
        """(i, f, o, g, the sigmoid's share i f o, a scratch [R, Hd]): views of the gates made
        on the first ``activate``."""
        hd = self.hidden
        i, f, o, g = (self.gates[:, k * hd : (k + 1) * hd] for k in range(4))
        return i, f, o, g, self.gates[:, : 3 * hd], self.xh.new_empty(self.h.shape)

    def step(self) -> torch.Tensor:
        """Reads xh, updates c and the h part of xh in place; returns h [R, Hd]."""
        self.multiply()
        return self.activate()

    def multiply(self) -> torch.Tensor:
        """gates = base + xh W: the step's GEMM, before anything else is added to the gates."""
        if self.weight_low is None:
            return torch.addmm(self.base, self.xh, self.weight_t, out=self.gates)
        # bfloat16 GEMM (AMX / AVX-512 BF16), its product widened to float32 as base is added:
        # the nonlinearities and the cell state stay float32
        self.xh_low.copy_(self.xh)
        torch.mm(self.xh_low, self.weight_low, out=self.gates_low)
        return torch.add(self.base, self.gates_low, out=self.gates)

    def activate(self) -> torch.Tensor:
        """The step after its gate pre-activations are in ``gates``."""
        i, f, o, g, ifo, scratch = self._parts
        ifo.sigmoid_()
        g.tanh_()
        self.c.mul_(f).addcmul_(i, g)  # c = f c + i g
        torch.tanh(self.c, out=scratch)
        return torch.mul(o, scratch, out=self.h)  # h = o tanh(c)


def _transposed(linear: nn.Linear) -> torch.Tensor:
    """W^T [In, Out] of a linear layer, contiguous: the right operand of x W^T."""
    return linear.weight.detach().t().contiguous()


def _folded(product: torch.Tensor) -> torch.Tensor:
    """A weight product computed in float64 and stored in float32: folding must not add error."""
    return product.to(torch.float32).contiguous()


def _check_model(model: StarNet) -> None:
    linear = [model.host_embed] + ([model.crowd_embed] if model.cfg.interaction else [])
    if model.per_agent:  # the local feature's phi is not folded: its bias stays
        linear += [model.agent_out]
        if model.cfg.agent_feature != "local":
            linear += [model.agent_embed]
    if any(layer.bias is not None for layer in linear):
        raise FusedUnsupported(
            "the fused rollout folds W5 (and W1, bump's W1', Wm) as linear maps: they must have "
            "no bias"
        )
    for name, p in model.named_parameters():
        if p.dtype != torch.float32 or p.device.type != "cpu":
            raise FusedUnsupported(
                f"the fused rollout runs float32 on the CPU; parameter "
                f"{name} is {p.dtype} on {p.device}"
            )


def _check_inputs(q: torch.Tensor, z: torch.Tensor, feature_keep: torch.Tensor | None) -> None:
    if feature_keep is not None:
        raise FusedUnsupported(
            "interaction dropout (feature_keep) is a training option: train through StarNet.rollout"
        )
    if torch.is_grad_enabled() and (q.requires_grad or z.requires_grad):
        raise FusedUnsupported(
            "the fused rollout writes its buffers in place and has no "
            "backward: train through StarNet.rollout"
        )
    for name, x in (("q", q), ("z", z)):
        if x.dtype != torch.float32 or not x.is_cpu:
            raise FusedUnsupported(
                f"the fused rollout runs float32 on the CPU; {name} is {x.dtype} on {x.device}"
            )


class NativeEncoder:
    """One tick of the streaming engine's hub and encoder (``SceneEngine._tick``'s steps:
    crowd pool, hub step, per-agent feature, host input, encoder step) as model/native's
    ``encode_tick``, one C++ call on the engine's buffers where the step functions take ~100
    ATen ops. The same function to float rounding (the engine's tests hold both paths to the
    reference step functions)."""

    def __init__(self, model: StarNet, kernels: ModuleType):
        _check_model(model)
        if not model.cfg.interaction:
            raise FusedUnsupported("the engine's encoder tick steps a hub: interaction=True")

        self.kernels = kernels
        self.crowd_embed_t = _transposed(model.crowd_embed)  # [2, E]
        self.hub = _InferenceCell(model.hub_lstm, before=model.hub_embed)  # [E + Hh, 4Hh]
        self.hub_out_t, self.hub_out_b = _transposed(model.hub_out), model.hub_out.bias.detach()
        self.host_embed_t = _transposed(model.host_embed)  # [2, E]
        self.encoder = _InferenceCell(model.encoder)  # [E + 2 + Hd, 4Hd]
        # per agent: W1' and Wm (None / empty: the default interaction, q = r * W5 u)
        # [2, F] (bump's W1'), [4, F] (local's phi)
        self.agent_embed_t = _transposed(model.agent_embed) if model.per_agent else None
        none = torch.empty(0)
        self.agent_out_t = _transposed(model.agent_out) if model.per_agent else none  # [F, E]
        self.bump = model.cfg.hub_input == "bump"
        self.gated = model.cfg.agent_feature == "bump-gated"
        self.agent_frame = model.cfg.host_frame == "agent"
        # agent_feature "local": agent_embed_t is its phi's W^T [4, F], with this bias and R
        self.local = model.cfg.agent_feature == "local"
        self.local_b = model.agent_embed.bias.detach() if self.local else none
        self.radius = model.cfg.neighbour_radius_m
        # the learned hypotheses' weight head (W1^T, b1, W2^T, b2), or None
        self.weight_head: tuple[torch.Tensor, ...] | None = None
        if model.cfg.hypotheses:
            first, last = model.weight_head[0], model.weight_head[2]
            assert isinstance(first, nn.Linear) and isinstance(last, nn.Linear)
            self.weight_head = (
                _transposed(first),
                first.bias.detach(),
                _transposed(last),
                last.bias.detach(),
            )

    def hypothesis_weights(self, enc_h: torch.Tensor) -> torch.Tensor | None:
        """StarNet.hypothesis_weights in one native call: enc_h [D, Hd] -> [D, K], or None
        for a model without learned hypotheses."""
        if self.weight_head is None:
            return None
        return self.kernels.hypothesis_weights(enc_h, *self.weight_head)

    def tick(
        self,
        pos: torch.Tensor,
        slots: torch.Tensor,
        last_pos: torch.Tensor,
        j_new: int,
        started: torch.Tensor,
        hub: State,
        origin: torch.Tensor,
        r_out: torch.Tensor,
        agent_crowd: torch.Tensor,
        enc: State,
        enc_o: torch.Tensor,
        rows: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        """pos [N, 2] observed now, slots [N] their rows of the encoder state enc ([cap, L,
        Hd] twice, updated in place; enc_o [cap, L, 2] the host origins with host_frame
        "agent"), last_pos [N, 2], stream j_new starting now, started [L] bool (streams begun
        before now), hub ([L, Hh] twice) and origin [L, 2] updated in place, r_out [L, W] and
        agent_crowd [F] written (bump's; [0] with the local feature); rows [D] the (track,
        stream) rows a * L + l wanted back. -> q [D, E], dp [D, 2], h, c [D, Hd], o [D, 2] of
        those rows."""
        return tuple(
            self.kernels.encode_tick(
                pos,
                slots,
                last_pos,
                j_new,
                started,
                hub[0],
                hub[1],
                origin,
                r_out,
                agent_crowd,
                enc[0],
                enc[1],
                enc_o,
                self.crowd_embed_t,
                self.hub.weight_t,
                self.hub.bias,
                self.hub_out_t,
                self.hub_out_b,
                self.agent_embed_t,
                self.agent_out_t,
                self.host_embed_t,
                self.encoder.weight_t,
                self.encoder.bias,
                self.bump,
                self.gated,
                self.agent_frame,
                BUMP_CLAMP,
                self.local,
                self.local_b,
                self.radius,
                rows,
            )
        )


class FusedRollout:
    """``StarNet.rollout`` without autograd, for evaluation and the streaming engine.

    The same function as the step functions (equal to float rounding; a test holds them to 1e-5),
    with its algebra rearranged so that a decoder step after the first multiplies only h (and,
    where there is one, the small per-row u term below):

    * dp = W8 h + b8 is the previous step's head output, so its gate term W_dp dp folds into
      the recurrent weights: (W_hh + W_dp W8) h + W_dp b8;
    * q = r (*) W5 u, u = p - origin being 2-D, so W_q q = u_x G_x + u_y G_y with
      G_c = W_q (r (*) W5[:, c]) = r B_c: per hub stream and sample, not per row. r = W4 h_hub
      + b4, so G = h_hub (W4^T B) + b4 B is one small GEMM over the hub rows (K = hub_hidden);
      each row then adds its stream's two gate vectors scaled by its own u (two fused
      multiply-adds per gate). Without interaction r = 1 and G is a constant.
    * the noise's share of the gates is computed once; the hub's W2 is folded into its LSTM.
    * with an agent_feature, q = W5 u + Wm (f * r') is per row, not per stream: each row's
      [u | f * r'] multiplies [W_q W5 ; W_q Wm]^T, and f is one [S, G, F] max-pool and one
      subtraction per step (linear in the agents). That per-row term (u alone without
      interaction) shares the step's GEMM in float32: its operand is [u term | h],
      K = 2 + F + Hd (a bfloat16 step GEMM multiplies h alone and adds the u term apart).
      With agent_feature "local", f is each row's local feature among its sample's predicted
      crowd (a cell search per sample and step: starnet.local_feature, or kernels.cpp's
      local_crowd), the same operand columns.

    So the per-row GEMM of a step has K = host_hidden (64, plus the per-row term's 2 or
    2 + F) instead of E + 2 + Hd (130). The first step, whose q, dp and h are
    observed and so the same for every sample, multiplies the unfolded weights once per agent.
    Sample chunks are sized to stay in cache.
    """

    def __init__(
        self,
        model: StarNet,
        step_dtype: torch.dtype = torch.float32,
        kernels: ModuleType | None = None,
    ):
        """kernels: model/native's module, whose ``rollout`` runs a whole chunk (``_chunk``'s
        set-up and steps, the same stages; the elementwise ones as raw loops) in one call;
        None: ``_chunk``'s ATen ops from Python."""
        _check_model(model)
        self.kernels = kernels

        e, hd = model.cfg.crowd_embed, model.cfg.host_hidden
        self.decoder = _InferenceCell(model.decoder, constant=model.cfg.noise_dim)
        self.head_t, self.head_b = _transposed(model.head), model.head.bias.detach()  # [Hd, 2]
        self.head_w = model.head.weight.detach().contiguous()  # [2, Hd]: the native kernel's
        # decoder_frame "heading": the head's columns and the same swapped, [Hd, 4]: one GEMM
        # gives s and (s_y, s_x), from which the world step v R(a) s is two multiplies
        # (``_chunk``), where from_frame takes ten small ops
        swap = torch.tensor([1, 0])
        self.head_t_swapped = torch.cat([self.head_t, self.head_t[:, swap]], 1).contiguous()
        self.head_b_swapped = torch.cat([self.head_b, self.head_b[swap]]).contiguous()
        full = self.decoder.weight_t.double()  # [E+2+Hd, 4Hd]
        w_q, w_dp, w_h = full[:e], full[e : e + 2], full[e + 2 :]
        self.step_t = _folded(w_h + self.head_t.double() @ w_dp)  # [Hd, 4Hd]
        self.step_shift = _folded(self.head_b.double() @ w_dp)  # [4Hd]
        self.step_bias = self.decoder.bias + self.step_shift  # [4Hd]
        self.first_shift = -self.step_shift  # step 1's: its dp is observed, not folded
        # the step GEMM's weights in step_dtype (None: float32, the default path)
        self.step_dtype = step_dtype
        self.step_low = None if step_dtype == torch.float32 else self.step_t.to(step_dtype)
        w5 = model.host_embed.weight.detach().double()  # [E, 2]
        # B_c[e, g] = W5[e, c] W_q[g, e], both coordinates side by side: [E, 2 * 4Hd]
        per_coord = torch.cat([w5[:, c : c + 1] * w_q for c in range(2)], dim=1)
        self.interaction = model.cfg.interaction
        self.bump = model.cfg.hub_input == "bump"
        self.per_agent = model.per_agent
        self.gated = model.cfg.agent_feature == "bump-gated"
        # agent_feature "local": phi's weights [F, 4] and bias [F], and R (starnet.local_feature)
        self.local: tuple[torch.Tensor, torch.Tensor, float] | None = None
        if model.cfg.agent_feature == "local":
            self.local = (
                model.agent_embed.weight.detach(),
                model.agent_embed.bias.detach(),
                model.cfg.neighbour_radius_m,
            )
        self.heading_frame = model.cfg.decoder_frame == "heading"
        self.frame_min_speed = model.cfg.frame_min_speed
        # the gates' per-row u term's weights (u, or [u | f * r']); None: per stream instead
        self.row_gates_t: torch.Tensor | None = None
        if self.per_agent:
            self.crowd_embed_t = _transposed(model.crowd_embed)  # [2, E]
            self.hub = _InferenceCell(model.hub_lstm, before=model.hub_embed)  # W2 folded in
            self.hub_out_t, self.hub_out_b = _transposed(model.hub_out), model.hub_out.bias.detach()
            self.agent_embed_t = _transposed(model.agent_embed)  # [2, F] ([4, F]: local's phi)
            # W1 p and W1' p of every row in one product, pooled in one max: [2, E + F]
            # (the local feature pools W1 p alone)
            self.both_embed_t = (
                self.crowd_embed_t
                if self.local
                else torch.cat([self.crowd_embed_t, self.agent_embed_t], 1)
            )
            wm = model.agent_out.weight.detach().double()  # [E, F]
            self.row_gates_t = _folded(
                torch.cat([per_coord.sum(0).view(2, 4 * hd), wm.t() @ w_q])
            )  # [2 + F, 4Hd]: [u | f * r'] @ [[W_q W5]^T ; (W_q Wm)^T]
        elif self.interaction:
            self.crowd_embed_t = _transposed(model.crowd_embed)  # [2, E]
            self.hub = _InferenceCell(model.hub_lstm, before=model.hub_embed)  # W2 folded in
            w4 = model.hub_out.weight.detach().double()  # [E, Hh]
            self.stream_gates_t = _folded(w4.t() @ per_coord)  # [Hh, 8Hd]
            self.stream_gates_b = _folded(model.hub_out.bias.detach().double() @ per_coord)
        else:
            self.row_gates_t = _folded(per_coord.sum(0).view(2, 4 * hd))  # [2, 4Hd]
        # The per-row u term's weights stacked on the step GEMM's, so that one GEMM over
        # [u term | h] multiplies both. Not in a lower-precision step GEMM: u carries
        # positions, which bfloat16 rounds by centimetres (the bf16 test).
        self.row_width = 0 if self.row_gates_t is None else self.row_gates_t.shape[0]
        self.step_rows_t = (
            None
            if self.row_gates_t is None
            else torch.cat([self.row_gates_t, self.step_t]).contiguous()
        )
        # the per-row u term shares the step GEMM (``_chunk`` says how)
        self.rows_folded = self.step_rows_t is not None and self.step_low is None
        self.native = None if kernels is None else self._native_weights(kernels)

    def _native_weights(self, kernels: ModuleType):
        """This layout as model/native's RolloutWeights, handed to every native rollout."""
        none = torch.empty(0)
        hub = self.interaction
        if self.per_agent:  # the hub's message: r' [S*H, F]
            msg_w, msg_b = self.hub_out_t, self.hub_out_b
        elif hub:  # the stream gates (G_x | G_y) [S*H, 8Hd]
            msg_w, msg_b = self.stream_gates_t, self.stream_gates_b
        else:
            msg_w = msg_b = none
        return kernels.RolloutWeights(
            first_w=self.decoder.weight_t,
            first_shift=self.first_shift,
            constant_w=self.decoder.constant_t,
            step_bias=self.step_bias,
            step_w=self.step_rows_t if self.rows_folded else self.step_t,
            step_low=self.step_low,
            row_gates=self.row_gates_t,
            row_width=self.row_width,
            head_w=self.head_w,
            head_b=self.head_b,
            heading=self.heading_frame,
            min_speed=self.frame_min_speed,
            hub_w=self.hub.weight_t if hub else None,
            hub_b=self.hub.bias if hub else none,
            crowd_embed_t=self.crowd_embed_t if hub else none,
            pool_t=(self.both_embed_t if self.per_agent else self.crowd_embed_t) if hub else none,
            msg_w=msg_w,
            msg_b=msg_b,
            agent_embed_t=self.agent_embed_t if self.per_agent else none,
            bump=self.bump,
            per_agent=self.per_agent,
            gated=self.gated,
            bump_limit=BUMP_CLAMP,
            local=self.local is not None,
            local_b=none if self.local is None else self.local[1],
            radius=0.0 if self.local is None else self.local[2],
        )

    def rollout(
        self,
        enc_state: State,
        q,
        dp,
        pos,
        hub_state,
        origin,
        agent_stream,
        stream_group,
        crowd,
        z,
        pred_len: int,
        *,
        host_origin: torch.Tensor | None = None,
        feature_keep: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Arguments as ``StarNet.rollout``; -> [K, pred_len, A, 2] world positions."""
        _check_inputs(q, z, feature_keep)
        if (hub_state is None) != (not self.interaction):
            raise FusedUnsupported(
                "a hub state comes with an interaction model, and only with one "
                f"(interaction = {self.interaction}, hub_state given: {hub_state is not None})"
            )
        if host_origin is None:
            host_origin = origin[agent_stream]
        samples, agents = z.shape[:2]
        out = pos.new_empty(pred_len, samples, agents, 2)
        if agents == 0:
            return out.transpose(0, 1)
        chunk = chunk_samples(samples, agents)
        for k0 in range(0, samples, chunk):
            k1 = min(samples, k0 + chunk)
            self._chunk(
                enc_state,
                q,
                dp,
                pos,
                hub_state,
                origin,
                agent_stream,
                stream_group,
                crowd,
                z[k0:k1],
                out[:, k0:k1],
                host_origin,
            )
        return out.transpose(0, 1)

    def _crowd_max(self, pos: torch.Tensor, crowd: CrowdLayout) -> torch.Tensor:
        """As StarNet.crowd_max without a validity mask (every crowd of a rollout has a decoded
        member, so none is empty): pos [S, A, 2] -> [S, G, E]."""
        return max_by_group(torch.matmul(pos, self.crowd_embed_t), crowd)

    def _chunk(
        self,
        enc_state,
        q,
        dp,
        pos,
        hub_state,
        origin,
        agent_stream,
        stream_group,
        crowd,
        z,
        out,
        host_origin,
    ) -> None:
        """z [S, A, Z]; writes out [pred_len, S, A, 2]."""
        if self.native is not None:  # the whole chunk in one native call
            assert self.kernels is not None  # self.native is its RolloutWeights
            hub_h = hub_c = None
            if hub_state is not None:
                hub_h, hub_c = hub_state
                agent_stream, stream_group = agent_stream.contiguous(), stream_group.contiguous()
                agent_group, groups = crowd.group.contiguous(), crowd.groups
            else:
                agent_stream = stream_group = agent_group = torch.empty(0, dtype=torch.long)
                groups = 0
            self.kernels.rollout(
                self.native,
                out,
                q,
                dp,
                enc_state[0],
                enc_state[1],
                pos,
                host_origin,
                z.contiguous(),
                hub_h,
                hub_c,
                origin,
                agent_stream,
                stream_group,
                agent_group,
                groups,
            )
            return
        samples, agents = z.shape[:2]
        rows, e, hd = samples * agents, q.shape[1], self.decoder.hidden
        streams = origin.shape[0]
        # decoder_frame "heading": the decoder's dp inputs and outputs are in each agent's
        # frame (model/starnet.py heading_frame); the head's output stays the next dp input,
        # so the fold above holds, and each step maps it to the world once
        frame = None
        if self.heading_frame:
            frame = heading_frame(dp, self.frame_min_speed)  # [A, 2]
            dp = to_frame(dp, frame)
            frame = frame.repeat(samples, 1)  # [R, 2] = (f_x, f_y)
            frame_x = frame[:, :1]  # [R, 1]
            frame_perp = torch.cat([-frame[:, 1:], frame[:, 1:]], 1)  # [R, 2] = (-f_y, f_y)
            world_step = q.new_empty(rows, 2)
        # Step 1 reads the observed q, dp and the encoder's h: the same for every sample, so
        # its share of the gates is one GEMM over the agents, broadcast to the samples.
        first_in = torch.cat([q, dp, enc_state[0]], dim=1)  # [A, q | dp | h]
        # less the folded dp's bias: base carries it for steps 2.., and step 1 has its own dp
        first = torch.addmm(self.first_shift, first_in, self.decoder.weight_t)  # [A, 4Hd]
        # [R, 4Hd]: the noise's share, both biases and the folded dp's bias, once per rollout
        base = torch.addmm(self.step_bias, z.reshape(rows, -1), self.decoder.constant_t)
        # The u term (u = p - its host origin, with an agent feature [u | f * r']) either
        # shares the step GEMM, as the leading columns of its operand [u term | h], or (a
        # stream term, a lower-precision step GEMM) has a buffer of its own.
        if self.rows_folded:
            xh = q.new_empty(rows, self.row_width + hd)  # sample-major rows
            u_msg, h = xh[:, : self.row_width], xh[:, self.row_width :]
        else:
            xh = h = q.new_empty(rows, hd)
            u_msg = q.new_empty(rows, max(2, self.row_width))
        u = u_msg[:, :2]  # [R, 2]
        decoder = self.decoder.run(
            xh,
            enc_state[1].repeat(samples, 1),
            base=base,
            weight_t=self.step_rows_t if self.rows_folded else self.step_t,
            weight_low=self.step_low,
        )
        torch.add(
            base.view(samples, agents, -1), first, out=decoder.gates.view(samples, agents, -1)
        )
        row_origin = host_origin.repeat(samples, 1)  # [R, 2]
        if hub_state is not None:
            hh = self.hub.hidden
            hub_xh = q.new_empty(samples, streams, e + hh)  # [S, H, pooled | h]
            hub_xh[:, :, e:] = hub_state[0]
            pooled_in = hub_xh[:, :, :e]  # [S, H, E]
            hub = self.hub.run(
                hub_xh.view(samples * streams, e + hh), hub_state[1].repeat(samples, 1)
            )
            crowd_origin = origin @ self.crowd_embed_t  # [H, E] = W1 c (eq. 1 + 4)
        if hub_state is not None:
            bump_scratch = q.new_empty(samples, streams, e) if self.bump else q.new_empty(0)
            if self.local:
                local_term = _LocalTerm(self, crowd, agent_stream, samples, streams, u_msg[:, 2:])
            elif self.per_agent:
                agent_term = _AgentTerm(
                    self, crowd, stream_group, agent_stream, samples, streams, u_msg[:, 2:]
                )
            if self.per_agent:
                r_msg = q.new_empty(samples * streams, self.hub_out_t.shape[1])  # [S*H, F]
            else:
                stream_term = _StreamTerm(agent_stream, streams, samples, 4 * hd)
        stream_gates = q.new_empty(0)  # [S*H, 8Hd] once the hub has stepped (steps 2..)
        # head output s [R, 2], with a heading frame also (s_y, s_x): [R, 4]
        head_t, head_b = (
            (self.head_t, self.head_b)
            if frame is None
            else (self.head_t_swapped, self.head_b_swapped)
        )
        head_out = q.new_empty(rows, head_t.shape[1])
        step, step_swapped = head_out[:, :2], head_out[:, 2:]  # [R, 2] each
        p = pos.repeat(samples, 1)  # [R, 2]
        positions = [out[j].view(rows, 2) for j in range(out.shape[0])]
        for j, out_j in enumerate(positions):
            if j > 0:
                gates = decoder.multiply()  # base + [u term |] h W_step
                if self.row_gates_t is None:
                    stream_term.add_to(gates, u, stream_gates)
                elif not self.rows_folded:  # folded, the u term was in the GEMM
                    gates.addmm_(u_msg, self.row_gates_t)
            decoder.activate()
            # h W8^T: measured on an AVX-512 Xeon twice as fast as W8 h^T's [2 or 4, R] (122
            # vs 248 us at 2000 rows; the reverse of what an AVX2 machine measured once)
            torch.addmm(head_b, h, head_t, out=head_out)
            if frame is None:
                p = torch.add(p, step, out=out_j)
            else:  # v R(a) s = f_x (s_x, s_y) + (-f_y s_y, f_y s_x), as from_frame
                torch.mul(step, frame_x, out=world_step).addcmul_(step_swapped, frame_perp)
                p = torch.add(p, world_step, out=out_j)
            if j + 1 == len(positions):
                break
            torch.sub(p, row_origin, out=u)
            if hub_state is None:
                continue
            if self.per_agent and not self.local:
                per_stream, crowd_f = agent_term.pool(p)
            else:
                crowd_max = self._crowd_max(p.view(samples, agents, 2), crowd)  # [S, G, E]
                per_stream = (
                    crowd_max.expand(-1, streams, -1)
                    if crowd.groups == 1
                    else torch.index_select(crowd_max, 1, stream_group)
                )  # [S, H, E]
            torch.sub(per_stream, crowd_origin, out=pooled_in)
            if self.bump:
                bump_(pooled_in, bump_scratch)
            if self.per_agent:
                torch.addmm(self.hub_out_b, hub.step(), self.hub_out_t, out=r_msg)
                if self.local:
                    local_term.feature(p, step if frame is None else world_step, r_msg)
                else:
                    agent_term.feature(crowd_f, r_msg)
                continue
            stream_gates = torch.addmm(
                self.stream_gates_b, hub.step(), self.stream_gates_t
            )  # [S*H, 8Hd]


class _AgentTerm:
    """FusedRollout's per-step crowd work with an agent_feature: from the rows' positions p,
    one product gives W1 p (the hub's crowd) and W1' p (the feature's) and one max pools both;
    then f = bump(max_i W1' p_i - W1' p_a) (* fade) times each row's r' goes into the step
    GEMM's operand. Buffers and views are made once per rollout: at a few agents a step's
    cost is its op count, views included."""

    def __init__(
        self,
        fused: FusedRollout,
        crowd: CrowdLayout,
        stream_group: torch.Tensor,
        agent_stream: torch.Tensor,
        samples: int,
        streams: int,
        feature_out: torch.Tensor,
    ):
        """feature_out [R, F]: where f * r' goes (the step GEMM operand's columns)."""
        e, width = fused.crowd_embed_t.shape[1], fused.agent_embed_t.shape[1]
        agents = agent_stream.shape[0]
        rows = samples * agents
        self.embed_t, self.gated, self.e = fused.both_embed_t, fused.gated, e
        self.crowd, self.stream_group, self.feature_out = crowd, stream_group, feature_out
        self.both = feature_out.new_empty(samples, agents, e + width)  # [S, A, W1 p | W1' p]
        self.both_rows = self.both.view(rows, e + width)
        self.own = self.both[..., e:]  # [S, A, F]
        if crowd.groups == 1:  # the streaming engine's one scene: the max into a buffer
            self.both_max = feature_out.new_empty(samples, 1, e + width)
            self.per_stream = self.both_max[..., :e].expand(-1, streams, -1)  # [S, H, E]
            self.crowd_f = self.both_max[..., e:]  # [S, 1, F]
        self.d = feature_out.new_empty(samples, agents, width)  # the crowd beyond each row
        self.d_rows = self.d.view(rows, width)
        self.scratch = torch.empty_like(self.d)
        self.row_stream = sample_offsets(agent_stream, streams, samples)  # [R] into S*H
        self.r_rows = feature_out.new_empty(rows, width)  # each row's r'

    def pool(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """p [R, 2] -> (max_i W1 p_i per stream [S, H, E], max_i W1' p_i per row's crowd)."""
        torch.mm(p, self.embed_t, out=self.both_rows)
        if self.crowd.groups == 1:
            torch.amax(self.both, dim=1, keepdim=True, out=self.both_max)
            return self.per_stream, self.crowd_f
        both_max = max_by_group(self.both, self.crowd)  # [S, G, E + F]
        return (
            torch.index_select(both_max[..., : self.e], 1, self.stream_group),
            both_max[..., self.e :][:, self.crowd.group],
        )

    def feature(self, crowd_f: torch.Tensor, r_msg: torch.Tensor) -> None:
        """feature_out = f * r', r_msg [S*H, F] the hub's message of each stream."""
        torch.sub(crowd_f, self.own, out=self.d)
        fade = gaussian_fade(self.d) if self.gated else None  # [S, A, 1], of d unclamped
        bump_(self.d, self.scratch)
        if fade is not None:
            self.d.mul_(fade)
        # index_select: a quarter of the time of r_msg[row_stream] at 2000 rows
        torch.index_select(r_msg, 0, self.row_stream, out=self.r_rows)
        torch.mul(self.d_rows, self.r_rows, out=self.feature_out)


class _LocalTerm:
    """FusedRollout's per-step feature with agent_feature "local": each row's f (the local
    feature among its sample's predicted crowd: positions p and world steps, as
    StarNet.rollout reads them) times its r' into the step GEMM's operand."""

    def __init__(
        self,
        fused: FusedRollout,
        crowd: CrowdLayout,
        agent_stream: torch.Tensor,
        samples: int,
        streams: int,
        feature_out: torch.Tensor,
    ):
        """feature_out [R, F]: where f * r' goes (the step GEMM operand's columns)."""
        assert fused.local is not None
        self.weight, self.bias, self.radius = fused.local
        self.samples, self.crowd, self.feature_out = samples, crowd, feature_out
        self.agents = agent_stream.shape[0]
        self.own = torch.arange(self.agents)  # each agent is its own crowd's member
        self.moving = feature_out.new_empty(samples, self.agents, 4)  # [S, A, p | step]
        self.row_stream = sample_offsets(agent_stream, streams, samples)  # [R] into S*H
        self.r_rows = feature_out.new_empty(samples * self.agents, self.weight.shape[0])

    def feature(self, p: torch.Tensor, world_step: torch.Tensor, r_msg: torch.Tensor) -> None:
        """p, world_step [R, 2]; r_msg [S*H, F] the hub's message of each stream."""
        rows = self.samples * self.agents
        self.moving.view(rows, 4)[:, :2] = p
        self.moving.view(rows, 4)[:, 2:] = world_step
        f = local_feature(
            self.moving,
            self.crowd.group,
            None,
            self.moving,
            self.crowd.group,
            self.own,
            self.crowd.groups,
            self.weight,
            self.bias,
            self.radius,
        ).view(rows, -1)  # [R, F]
        torch.index_select(r_msg, 0, self.row_stream, out=self.r_rows)
        torch.mul(f, self.r_rows, out=self.feature_out)


# 0.5 as a tensor: a Python scalar operand costs a tensor conversion per call
_HALF = torch.tensor(0.5)


def bump_(x: torch.Tensor, scratch: torch.Tensor) -> torch.Tensor:
    """x = starnet.bump(x) in place, two ops fewer; scratch: a buffer of x's shape."""
    x.clamp_(-BUMP_CLAMP, BUMP_CLAMP)
    torch.addcmul(_HALF, x, x, value=-0.5, out=scratch).exp_()  # exp((1 - x^2) / 2)
    return x.mul_(scratch)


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
            self.one_hot[torch.arange(agents), agent_stream] = 1.0  # [A, H, 1]
            self.scaled = torch.empty(samples, agents, streams, 2)  # [S, A, H, 2]
        else:
            self.row_stream = sample_offsets(agent_stream, streams, samples)  # [R] into S*H
            self.row_gates = torch.empty(samples * agents, 2 * width)  # [R, G_x | G_y]

    def add_to(self, gates: torch.Tensor, u: torch.Tensor, stream_gates: torch.Tensor) -> None:
        """gates [R, W] += per row; u [R, 2]; stream_gates [S*H, 2W] = (G_x | G_y) per stream."""
        s, a, h, w = self.samples, self.agents, self.streams, self.width
        if self.by_one_hot:
            # [S, A, 2H] (one-hot x u, index 2 stream + coordinate) @ [S, 2H, W]
            torch.mul(self.one_hot, u.view(s, a, 1, 2), out=self.scaled)
            gates.view(s, a, w).baddbmm_(
                self.scaled.view(s, a, 2 * h), stream_gates.view(s, 2 * h, w)
            )
        else:
            torch.index_select(stream_gates, 0, self.row_stream, out=self.row_gates)
            gates.addcmul_(self.row_gates[:, :w], u[:, :1]).addcmul_(
                self.row_gates[:, w:], u[:, 1:]
            )
