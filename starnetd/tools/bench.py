"""``starnetd bench``: what a tick costs here, against this machine's floor and a pairwise model.

Figures are medians over repeated ticks of a synthetic scene (walkers on straight lines with
jitter; the cost of a tick does not depend on what the people do, only on how many there are).

* floor: FLOPs of the gate matmuls of one tick (hub, encoder rows, decoder rollout) of the model
  as written, divided by the GEMM throughput measured here, now, at exactly those shapes;
* fused: the FLOPs FusedRollout actually performs (model/fused.py: dp and q folded out of the
  decoder's GEMM, step 1 once per agent), under half the floor's, so a tick below the floor
  is possible in principle;
* GEMM+σ: the part of a rollout no arrangement avoids with torch's kernels (its h GEMMs and
  gate sigmoids), timed at the tick's shapes;
* tick: the streaming engine's push of one frame, steady state, each size alone (its own
  warm-up and measured ticks, one size after the other): what one scene of N costs;
* tick, sizes interleaved: the same with the sizes taking one tick each in turn, so that the
  machine's drift falls on every size alike; each size then finds its caches evicted by the
  others, so it reads higher than one scene alone (kept beside it to show that effect);
* flat: the same at tick 10 and at tick ``long_tick`` of one long scene (encoder-only ticks in
  between, which leave the state exactly as decoded ticks would), measured in turn;
* Social GAN as published: the generator of its released pretrained models (social_gan.py:
  pool once after encoding; embedding 16, hidden 32, bottleneck 8, mlp 64, the pool's 512-wide
  hidden layer), random weights: only its cost matters; K = 20 samples from one encoding and
  pool (its noise enters after them), and beside it the authors' evaluation loop (a generator
  call per sample: the encoder and the pool 20 times, the same predictions);
* pairwise pooling at every decoder step: a heavier variant, not Social GAN as published, of
  StarNet's LSTM sizes (64) whose decoder pools over all pairs at every step (2 -> 16
  embedding, MLP to 512, bottleneck 8, max over neighbours), random weights; the issue 6
  target "20 x faster than pairwise" is against this one;
* memory per track: preallocated state per slot plus the track's Python record;
* e2e / capacity: through the daemon over Zenoh on loopback (bench_zenoh.py).
"""

from __future__ import annotations

import dataclasses
import functools
import gc
import json
import logging
import re
import statistics
import sys
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from starnetd.config import EngineConfig, ModelConfig
from starnetd.engine.cpu import cpu_info, heap_state, resolve_gemm_dtype
from starnetd.engine.streaming import SceneEngine
from starnetd.model import native
from starnetd.model.fused import chunk_samples
from starnetd.model.starnet import StarNet
from starnetd.tools.sim import WalkerScene
from starnetd.tools.social_gan import SocialGanConfig, SocialGanGenerator

# What run_bench times: a tick's cost does not depend on the weights. The tiers, which report
# prediction errors, use a trained checkpoint and name it themselves.
BENCH_MODEL = "random-init StarNet, default ModelConfig (timing only)"
SHIPPED_MODEL = "models/best.pt"  # timed beside it: what `starnetd run` serves by default
SOCIAL_GAN_LABEL = (
    "Social GAN (as published: pool once after encoding; embedding 16, hidden 32, "
    "bottleneck 8, mlp 64, pool MLP 48 → 512 → 8), its K samples from one encoding and pool"
)
# What the rows labelled "Social GAN (as published ...)" measured until 2026-12-24 (the JSON's
# social_gan_ms, as before): the same predictions, the encoder and the pool run per sample
SOCIAL_GAN_LOOP_LABEL = (
    "Social GAN, K copies of the scene in one call (the authors' sampling, a generator call "
    "per sample, batched: the encoder and pool K times)"
)
PAIRWISE_LABEL = "pairwise pooling at every decoder step (heavier than Social GAN)"

log = logging.getLogger(__name__)


def tick_flops(cfg: ModelConfig, n: int, samples: int, pred_len: int, obs_len: int) -> float:
    """Multiply-adds x 2 of the gate matmuls of one tick (every other op is far smaller)."""
    e, hh, hd, zd = cfg.crowd_embed, cfg.hub_hidden, cfg.host_hidden, cfg.noise_dim
    hub = obs_len * 4 * hh * (e + hh) + samples * (pred_len - 1) * obs_len * 4 * hh * (e + hh)
    enc = n * obs_len * 4 * hd * (e + 2 + hd)
    dec = samples * n * pred_len * 4 * hd * (e + 2 + zd + hd)
    return 2.0 * (hub + enc + dec)


def fused_tick_flops(
    cfg: ModelConfig, n: int, samples: int, pred_len: int, obs_len: int, streams: int = 1
) -> float:
    """Multiply-adds x 2 that FusedRollout actually performs for one tick (model/fused.py: step
    1 once per agent, then dp and q folded out of the per-row GEMM), with ``streams`` hub
    streams read per sample (1 in the benchmark's steady state: every track has a full history)."""
    e, hh, hd, zd = cfg.crowd_embed, cfg.hub_hidden, cfg.host_hidden, cfg.noise_dim
    rows = samples * n
    enc = n * obs_len * 4 * hd * (e + 2 + hd)
    hub = obs_len * 4 * hh * (e + hh) + samples * (pred_len - 1) * streams * (
        4 * hh * (e + hh) + 8 * hd * hh
    )  # hub LSTM + its gate vectors
    # noise share per row once; step 1 per agent (its inputs are the same for every sample)
    dec = (
        rows * 4 * hd * zd
        + n * 4 * hd * (e + 2 + hd)
        + (pred_len - 1) * rows * 4 * hd * (hd + 2 * streams)
    )
    return 2.0 * (enc + hub + dec)


def _median_us(fn, repeats: int = 30) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e6 * statistics.median(times)


def gemm_gflops(rows: int, inner: int, cols: int, repeats: int = 30) -> float:
    a, b = torch.randn(rows, inner), torch.randn(inner, cols)
    out = torch.empty(rows, cols)
    return 2.0 * rows * inner * cols / _median_us(lambda: torch.mm(a, b, out=out), repeats) / 1e3


def floor_ms(cfg: ModelConfig, n: int, samples: int, pred_len: int, obs_len: int) -> float:
    """Gate FLOPs of a tick at the GEMM throughput measured at the tick's own shapes."""
    e, hd, zd = cfg.crowd_embed, cfg.host_hidden, cfg.noise_dim
    enc_s = (n * obs_len * 4 * hd * (e + 2 + hd) * 2) / (
        gemm_gflops(n * obs_len, e + 2 + hd, 4 * hd) * 1e9
    )
    dec_rows = samples * n
    dec_s = (
        pred_len
        * (dec_rows * 4 * hd * (e + 2 + zd + hd) * 2)
        / (gemm_gflops(dec_rows, e + 2 + zd + hd, 4 * hd) * 1e9)
    )
    return 1e3 * (enc_s + dec_s)


def kernel_bound_ms(cfg: ModelConfig, n: int, samples: int, pred_len: int) -> float:
    """A lower bound of the fused rollout with torch's kernels: per decoder step and sample
    chunk, its h GEMM ([rows, Hd] x [Hd, 4Hd] plus the per-row base) and five sigmoids per
    hidden unit (as many nonlinearities as the gates and tanh(c) need; the rollout runs three
    sigmoids and two tanh), timed here at the chunks' shapes; the encoder, the hub, a per-row
    u term and every smaller op are left out, so a tick can only be slower."""
    hd, per_chunk = cfg.host_hidden, chunk_samples(samples, n)
    chunk_sizes = [min(per_chunk, samples - k0) for k0 in range(0, samples, per_chunk)]

    def step_us(rows: int) -> float:
        h, w, base = torch.randn(rows, hd), torch.randn(hd, 4 * hd), torch.randn(rows, 4 * hd)
        gates, c = torch.empty(rows, 4 * hd), torch.randn(rows, hd)
        return (
            _median_us(lambda: torch.addmm(base, h, w, out=gates))
            + _median_us(lambda: gates.sigmoid_())
            + _median_us(lambda: c.sigmoid_())
        )

    timed = {k: step_us(k * n) for k in set(chunk_sizes)}
    return 1e-3 * pred_len * sum(timed[k] for k in chunk_sizes)


def int8_step_gemm_us(cfg: ModelConfig, rows: int = 2000) -> dict:
    """The decoder's per-step GEMM ([rows, Hd] x [Hd, 4Hd]) in float32; in bfloat16 as the
    fused decoder's ATen path runs it with decoder_gemm = "bfloat16" (h cast, GEMM, product
    added to the float32 base) and, where the native kernels have it, as the native rollout
    does (MKL's GEMM with a float32 product); and as fbgemm's int8 dynamically quantised
    linear: whether lower precision pays on this CPU at all, and which one "auto" picked."""
    hd = cfg.host_hidden
    w, b = torch.randn(4 * hd, hd), torch.randn(4 * hd)
    h, out = torch.rand(rows, hd) * 2 - 1, torch.empty(rows, 4 * hd)
    with warnings.catch_warnings():  # torch deprecates quantized tensors; timed, not used
        warnings.simplefilter("ignore", UserWarning)
        qw = torch.quantize_per_tensor(w, 0.05, 0, torch.qint8)
    packed = torch.ops.quantized.linear_prepack(qw, b)
    w_t = w.t().contiguous()
    w_low, h_low = w_t.to(torch.bfloat16), torch.empty(rows, hd, dtype=torch.bfloat16)
    gates_low, base = torch.empty(rows, 4 * hd, dtype=torch.bfloat16), out.clone()

    def bfloat16_step():
        h_low.copy_(h)
        torch.mm(h_low, w_low, out=gates_low)
        torch.add(base, gates_low, out=out)

    figures = {}
    kernels = native.resolve("auto")
    if kernels is not None and kernels.bfloat16_gemm() == "mkl":
        # the native rollout's: a float32 product, which its activation adds to base
        h_low.copy_(h)
        figures["bfloat16_mkl_us"] = _median_us(lambda: kernels.bfloat16_mm(out, h_low, w_low))
    return {
        "rows": rows,
        "float32_us": _median_us(lambda: torch.addmm(b, h, w_t, out=out)),
        "bfloat16_us": _median_us(bfloat16_step),
        **figures,
        "int8_dynamic_us": _median_us(lambda: torch.ops.quantized.linear_dynamic(h, packed, True)),
        "auto": str(resolve_gemm_dtype("auto")).removeprefix("torch."),
    }


def _timed_push(scene: WalkerScene, engine: SceneEngine, k: int):
    """-> (seconds engine.push took for frame k of the scene, its FrameResult)."""
    stamp, dets = scene.frame(k)
    t = time.perf_counter()
    result = engine.push(stamp, dets)
    return time.perf_counter() - t, result


def engine_ticks_ms(
    model: StarNet,
    sizes,
    samples: int = 20,
    warm: int = 10,
    measured: int = 20,
    seed: int = 0,
    interleaved: bool = False,
    kernels: str = "auto",
) -> dict:
    """Median steady-state tick of one scene of each size, {N: ms}; kernels: the engines'
    EngineConfig.decoder_kernels.

    By default each size runs alone, its warm-up and measured ticks before the next size
    starts: what one scene of N costs. ``interleaved`` has the sizes take one tick each in
    turn instead, so that the machine's drift falls on every size alike, at the price of each
    tick finding its caches evicted by the other sizes' (a higher figure than alone)."""
    runs = {
        n: (
            WalkerScene(n, seed),
            SceneEngine(
                model,
                EngineConfig(samples=samples, max_tracks=max(n, 1), decoder_kernels=kernels),
            ),
        )
        for n in sizes
    }
    times: dict = {n: [] for n in sizes}

    def tick(n: int, k: int) -> None:
        scene, engine = runs[n]
        seconds, r = _timed_push(scene, engine, k)
        times[n].append(seconds)
        assert r.accepted and (k < 2 or r.predictions), r.detail

    if interleaved:
        for k in range(warm + measured):
            for n in sizes:
                tick(n, k)
    else:
        for n in sizes:
            for k in range(warm + measured):
                tick(n, k)
    return {n: 1e3 * statistics.median(t[warm:]) for n, t in times.items()}


def engine_ticks_rounds(
    model: StarNet,
    sizes,
    rounds: int,
    samples: int = 20,
    warm: int = 10,
    measured: int = 20,
    kernels: str = "auto",
) -> tuple[dict, dict]:
    """``engine_ticks_ms`` (each size alone) in ``rounds`` passes over the sizes, each pass
    with engines of its own -> ({N: median of the passes' medians}, {N: [lowest, highest]}).
    On a shared VM one pass has differed from the next by a third; the spread shows it."""
    passes = [
        engine_ticks_ms(model, sizes, samples, warm=warm, measured=measured, kernels=kernels)
        for _ in range(rounds)
    ]
    return _median_and_spread(passes, sizes)


def _median_and_spread(passes: list[dict], sizes) -> tuple[dict, dict]:
    """Per-pass {N: ms} -> ({N: median of the passes}, {N: [lowest, highest]})."""
    return (
        {n: statistics.median(p[n] for p in passes) for n in sizes},
        {n: [min(p[n] for p in passes), max(p[n] for p in passes)] for n in sizes},
    )


def ticks_beside_bounds(
    model: StarNet,
    sizes,
    rounds: int,
    samples: int = 20,
    pred_len: int = 12,
    obs_len: int = 8,
    warm: int = 10,
    measured: int = 20,
) -> dict:
    """Each size's floor, kernel bound (GEMM+σ) and ticks measured together, in ``rounds``
    passes over the sizes -> {"tick_ms", "floor_ms", "kernel_bound_ms": {N: median of the
    passes'}, "tick_spread_ms": {N: [lowest, highest] tick}, "tick_per_floor",
    "tick_per_bound": {N: median of the passes' own ratios}}. On a shared VM the floor itself
    has doubled from one minute to the next (N = 100: 10.8 ms in one run, 20.8 in the next, on
    one machine): a ratio of figures taken minutes apart measures the drift."""
    cfg = model.cfg
    passes: list[dict] = []
    for _ in range(rounds):
        figures: dict = {"floor_ms": {}, "kernel_bound_ms": {}, "tick_ms": {}}
        for n in sizes:
            figures["floor_ms"][n] = floor_ms(cfg, n, samples, pred_len, obs_len)
            figures["kernel_bound_ms"][n] = kernel_bound_ms(cfg, n, samples, pred_len)
            figures["tick_ms"][n] = engine_ticks_ms(
                model, [n], samples, warm=warm, measured=measured
            )[n]
        passes.append(figures)

    def ratio(over: str, n: int) -> float:
        return statistics.median(p["tick_ms"][n] / p[over][n] for p in passes)

    out = {key: _median_and_spread([p[key] for p in passes], sizes)[0] for key in passes[0]}
    out["tick_spread_ms"] = _median_and_spread([p["tick_ms"] for p in passes], sizes)[1]
    out["tick_per_floor"] = {n: ratio("floor_ms", n) for n in sizes}
    out["tick_per_bound"] = {n: ratio("kernel_bound_ms", n) for n in sizes}
    return out


def tick_ratio(r: dict, over: str, n: int) -> float:
    """tick / floor (over="floor") or / GEMM+σ (over="bound") at N: the median of the rounds'
    own ratios where the run kept them (ticks_beside_bounds), else of the medians."""
    kept, base = {
        "floor": ("tick_per_floor", "floor_ms"),
        "bound": ("tick_per_bound", "kernel_bound_ms"),
    }[over]
    if n in r.get(kept, {}):
        return r[kept][n]
    return r["tick_ms"][n] / r[base][n]


def checkpoint_figures(
    paths, sizes=(10, 50, 100, 200), warm: int = 10, measured: int = 40, threads: int = 2
) -> dict:
    """Issue 12's cost bar: the median steady-state tick of each checkpoint at each size, the
    checkpoints taking one tick each in turn (the machine's drift falls on all alike, and each
    tick finds its caches evicted by the others': higher figures than one scene alone), each
    with its own samples (20, or its K learned hypotheses). The first path is the reference:
    ``ratio`` is each one's tick over the first's. Checkpoints of the streaming engine only
    (with a hub), at the engine's obs_len and pred_len."""
    from starnetd.model.checkpoint import load_model

    torch.set_num_threads(threads)
    from starnetd.engine.noise import model_samples

    runs = {}
    for i, path in enumerate(paths):  # by position: the same path twice is a noise check
        model, _ = load_model(path)
        for n in sizes:
            engine = SceneEngine(model, EngineConfig(samples=model_samples(model), max_tracks=n))
            runs[i, n] = (WalkerScene(n, seed=0), engine, [])
    for k in range(warm + measured):
        for scene, engine, times in runs.values():
            seconds, result = _timed_push(scene, engine, k)
            assert result.accepted and (k < 2 or result.predictions), result.detail
            times.append(seconds)
    tick = [
        {n: 1e3 * statistics.median(runs[i, n][2][warm:]) for n in sizes} for i in range(len(paths))
    ]
    return {
        "cpu": cpu_info(),
        "threads": threads,
        "checkpoints": [str(p) for p in paths],
        "tick_ms": tick,
        "ratio": [{n: t[n] / tick[0][n] for n in sizes} for t in tick],
    }


def format_checkpoints(r: dict) -> str:
    paths = r["checkpoints"]
    sizes = list(r["tick_ms"][0])
    lines = [
        f"Median tick, one scene of N walkers, {r['threads']} threads, checkpoints in turn; "
        f"{cpu_line(r['cpu'])}",
        "",
        "| checkpoint | " + " | ".join(f"N = {n}" for n in sizes) + " |",
        "|---|" + "---|" * len(sizes),
    ]
    for i, p in enumerate(paths):
        cells = [
            f"{r['tick_ms'][i][n]:.2f} ms" + ("" if i == 0 else f" ({r['ratio'][i][n]:.2f} ×)")
            for n in sizes
        ]
        lines.append(f"| `{p}` | " + " | ".join(cells) + " |")
    if 100 in sizes:
        for i, p in enumerate(paths[1:], start=1):
            ratio = r["ratio"][i][100]
            lines.append(
                f"\nN = 100: `{p}` costs {ratio:.2f} × `{paths[0]}`: "
                f"{'within' if ratio <= 1.25 else '**beyond**'} issue 12's 1.25 ×."
            )
    return "\n".join(lines)


def engine_tick_ms(
    model: StarNet, n: int, samples: int = 20, warm: int = 10, measured: int = 20, seed: int = 0
) -> float:
    return engine_ticks_ms(model, [n], samples, warm, measured, seed)[n]


def flat_over_time(
    model: StarNet, n: int, long_tick: int, samples: int = 20, measured: int = 10
) -> tuple[float, float]:
    """Median tick cost around tick 10 of a scene and around tick ``long_tick`` of the same
    scene run that long (encoder-only ticks in between, which leave the state exactly as
    decoded ticks would). The two are measured tick by tick in turn, so that the machine's own
    drift (we have seen +-15 % within minutes) falls on both alike."""

    def engine() -> tuple[WalkerScene, SceneEngine]:
        return WalkerScene(n, seed=1), SceneEngine(
            model, EngineConfig(samples=samples, max_tracks=max(n, 1))
        )

    long_scene, long_lived = engine()
    for k in range(long_tick):
        long_lived.push(*long_scene.frame(k), decode="none" if k < long_tick - 10 else "all")
    young_scene, young = engine()
    for k in range(10):
        young.push(*young_scene.frame(k))
    early, late = [], []
    for i in range(measured):
        early.append(_timed_push(young_scene, young, 10 + i)[0])
        late.append(_timed_push(long_scene, long_lived, long_tick + i)[0])
    return 1e3 * statistics.median(early), 1e3 * statistics.median(late)


def memory_per_track_bytes(model: StarNet, n: int = 500) -> dict:
    cfg = EngineConfig(samples=1, pred_len=1, max_tracks=n)
    gc.collect()
    tracemalloc.start()
    engine = SceneEngine(model, cfg)
    before = tracemalloc.get_traced_memory()[0]
    scene = WalkerScene(n)
    for k in range(3):
        engine.push(*scene.frame(k))
    gc.collect()
    python_bytes = (tracemalloc.get_traced_memory()[0] - before) / n
    tracemalloc.stop()
    state = (engine._enc_h.nelement() + engine._enc_c.nelement()) * 4 / cfg.max_tracks
    return {"state_bytes": state, "python_bytes": python_bytes, "total_bytes": state + python_bytes}


# float32 elements of the pairwise baseline's widest activation per part (512 MB)
PAIRWISE_PART_ELEMENTS = 1 << 27


class PairwisePooling(nn.Module):
    """PoolHiddenNet-style pooling over all pairs (Gupta et al. 2018), per sample; here used at
    every decoder step, heavier than Social GAN as published (social_gan.py)."""

    def __init__(self, hidden: int = 64, embed: int = 16, mlp: int = 512, bottleneck: int = 8):
        super().__init__()
        self.embed = nn.Linear(2, embed)
        self.mlp = nn.Sequential(
            nn.Linear(embed + hidden, mlp), nn.ReLU(), nn.Linear(mlp, bottleneck), nn.ReLU()
        )

    def forward(self, pos: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """pos [S, N, 2], h [S, N, H] -> [S, N, bottleneck], a few samples at a time: the
        MLP's [S, N, N, 512] activations of all 20 samples at N = 500 are 10 GB each (the bench
        was killed for memory beside two training processes); the same FLOPs in 512 MB parts."""
        s, n = pos.shape[:2]
        per_part = max(1, PAIRWISE_PART_ELEMENTS // max(1, n * n * self.mlp[0].out_features))
        return torch.cat(
            [self._pool(pos[k : k + per_part], h[k : k + per_part]) for k in range(0, s, per_part)]
        )

    def _pool(self, pos: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        rel = pos.unsqueeze(1) - pos.unsqueeze(2)  # [S, N, N, 2]
        hidden = h.unsqueeze(1).expand(-1, h.shape[1], -1, -1)  # [S, N, N, H]
        feats = self.mlp(torch.cat([self.embed(rel), hidden], dim=-1))  # [S, N, N, b]
        return feats.amax(dim=2)


class PairwiseModel(nn.Module):
    """Same encoder/decoder sizes as StarNet; the hub replaced by pairwise pooling at every
    decoder step (the "pairwise" of issue 6's target; heavier than Social GAN as published)."""

    def __init__(self, hidden: int = 64, noise: int = 8, bottleneck: int = 8):
        super().__init__()
        self.encoder = nn.LSTMCell(2, hidden)
        self.pool = PairwisePooling(hidden, bottleneck=bottleneck)
        self.decoder = nn.LSTMCell(2 + noise + bottleneck, hidden)
        self.head = nn.Linear(hidden, 2)

    def encode(self, dp: torch.Tensor, state):
        return self.encoder(dp, state)

    def decode_step(self, p, d, z, hs, cs, samples: int, n: int):
        pooled = self.pool(p.view(samples, n, 2), hs.view(samples, n, -1)).reshape(samples * n, -1)
        hs, cs = self.decoder(torch.cat([d, z, pooled], 1), (hs, cs))
        d = self.head(hs)
        return p + d, d, hs, cs


def pairwise_tick_ms(n: int, samples: int = 20, pred_len: int = 12, steps: int = 3) -> float:
    """One encoder step plus pred_len pooled decoder steps. Every decoder step costs the same
    (all pairs, every sample), so the median of ``steps`` measured steps stands for each of the
    pred_len; at N = 200 a full rollout takes minutes on 2 cores."""
    model = PairwiseModel().eval()
    _, dets = WalkerScene(n).frame(0)
    pos = torch.tensor([d[1:] for d in dets], dtype=torch.float32)
    with torch.inference_mode():
        model.encode(torch.zeros_like(pos), None)
        t = time.perf_counter()
        h, c = model.encode(torch.zeros_like(pos), None)
        enc = time.perf_counter() - t
        hs, cs = h.repeat(samples, 1), c.repeat(samples, 1)
        p, d = pos.repeat(samples, 1), torch.zeros(samples * n, 2)
        z = torch.randn(samples * n, 8)
        times = []
        for _ in range(steps):
            t = time.perf_counter()
            p, d, hs, cs = model.decode_step(p, d, z, hs, cs, samples, n)
            times.append(time.perf_counter() - t)
    return 1e3 * (enc + pred_len * statistics.median(times))


def social_gan_ms(
    n: int,
    samples: int = 20,
    calls: int = 3,
    warm: int = 1,
    cfg: SocialGanConfig | None = None,
    encode_once: bool = True,
) -> float:
    """Median ms of one Social GAN generator call (social_gan.py) predicting ``samples``
    futures of a scene of n walkers, float32, no_grad, at torch's current thread count;
    encode_once=False: as ``samples`` scenes in one call (the authors' loop, batched)."""
    torch.manual_seed(0)
    model = SocialGanGenerator(cfg).eval()
    scene = WalkerScene(n)
    obs_traj = torch.tensor(
        [[d[1:] for d in scene.frame(k)[1]] for k in range(model.cfg.obs_len)],
        dtype=torch.float32,
    )  # [obs_len, N, 2]
    noise = torch.randn(samples, model.cfg.noise_dim)
    times = []
    with torch.no_grad():
        for i in range(warm + calls):
            t = time.perf_counter()
            model(obs_traj, samples, noise, encode_once=encode_once)
            if i >= warm:
                times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def social_gan_figures(quick: bool = False, sizes=(10, 100, 200, 500)) -> dict:
    """Social GAN's ms per call at each size: {"social_gan_once_ms": its K samples from one
    encoding and pool, "social_gan_ms": the authors' loop}, at torch's thread count."""
    out: dict = {"social_gan_once_ms": {}, "social_gan_ms": {}}
    for n in sizes:
        for key, encode_once in (("social_gan_once_ms", True), ("social_gan_ms", False)):
            # at N = 500 the smaller sizes' calls have warmed the same kernels and chunk
            # shapes, and a call takes seconds: one measured call (--quick) or two, no warm-up
            calls = (1 if quick else 2) if n >= 500 else 3
            out[key][n] = social_gan_ms(
                n, calls=calls, warm=0 if n >= 500 else 1, encode_once=encode_once
            )
    return out


def baseline_figures(threads: int = 2, quick: bool = False) -> dict:
    """`bench --baselines`: our tick (random-init StarNet, default config, each size alone)
    and Social GAN in both forms at N = 10, 100, 200, 500, one run on one machine (the
    pairwise model, minutes at N = 500, runs in the whole bench only). In rounds, each size's
    three timed one after the other, so that a shared machine's drift falls on all three
    alike: the medians of the rounds, the tick's lowest and highest beside them."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    sizes = (10, 100, 200, 500)
    cfg, model = EngineConfig(), StarNet().eval()
    rounds = 1 if quick else 3
    passes: list[dict] = []
    for _ in range(rounds):
        figures: dict = {"tick_ms": {}, "social_gan_once_ms": {}, "social_gan_ms": {}}
        for n in sizes:
            figures["tick_ms"][n] = engine_tick_ms(
                model, n, cfg.samples, warm=5 if quick else 10, measured=5 if quick else 20
            )
            for key, value in social_gan_figures(quick=True, sizes=(n,)).items():
                figures[key].update(value)
        passes.append(figures)
    out: dict = {
        "cpu": cpu_info(),
        "threads": threads,
        "model": BENCH_MODEL,
        "samples": cfg.samples,
        "rounds": rounds,
        "social_gan_config": dataclasses.asdict(SocialGanConfig()),
    }
    for key in ("tick_ms", "social_gan_once_ms", "social_gan_ms"):
        out[key], spread = _median_and_spread([p[key] for p in passes], sizes)
        if key == "tick_ms":
            out["tick_spread_ms"] = spread
    return out


def format_baseline_figures(r: dict) -> str:
    head = f"{cpu_line(r['cpu'])}; {r['threads']} torch threads; {r['model']}"
    tick = f"StarNet tick (each size alone; the median of {r['rounds']} rounds)"
    return "\n".join([head, "", *format_baselines(r, tick), "", *social_gan_lines(r)])


def codec_us(repeats: int = 200) -> dict:
    """Median microseconds to encode / decode wire messages (messages.py)."""
    from starnetd.wire.messages import (
        decode_detections,
        decode_predictions,
        encode_detections,
        encode_predictions,
    )

    def median_us(fn) -> float:
        return _median_us(fn, repeats)

    out = {}
    rng = np.random.default_rng(0)
    for n in (100, 500):
        ids, xy = list(range(n)), rng.uniform(0, 30, (n, 2))
        payload = encode_detections(12.4, ids, xy)
        out[f"detections_{n}"] = {
            "bytes": len(payload),
            "encode_us": median_us(functools.partial(encode_detections, 12.4, ids, xy)),
            "decode_us": median_us(functools.partial(decode_detections, payload)),
        }
    n, k, t = 100, 20, 12
    kw = dict(
        scene="s",
        tick=31,
        stamp_s=12.4,
        dt_s=0.4,
        model_id="m",
        ids=list(range(n)),
        history_len=np.full(n, 8),
        positions=rng.uniform(0, 30, (n, 2)),
        samples=rng.uniform(0, 30, (k, t, n, 2)).astype(np.float32),
    )
    payload = encode_predictions(**kw)
    out["predictions_100_k20"] = {
        "bytes": len(payload),
        "encode_us": median_us(lambda: encode_predictions(**kw)),
        "decode_us": median_us(lambda: decode_predictions(payload)),
    }
    return out


def cpu_line(info: dict) -> str:
    extras = [name for name in ("amx", "avx512_bf16") if info.get(name)]
    return f"CPU: {info['model']}, {info['cores']} cores, torch capability {info['capability']}" + (
        f" + {', '.join(extras)}" if extras else ", no AMX, no AVX-512 BF16"
    )


def tier_figures(model_path: str = "models/best.pt", n: int = 100, repeats: int = 50) -> dict:
    """Bytes per tick of each prediction tier for one scene of n walkers, predicted by the
    shipped model (K = 20, T = 12): median encode and decode µs, and the compact tier's
    largest error against the float32 samples, in metres."""
    from starnetd.engine.noise import model_samples
    from starnetd.model.checkpoint import load_model
    from starnetd.wire.messages import TIERS, decode_predictions, encode_predictions

    model, meta = load_model(model_path)
    engine = SceneEngine(model, EngineConfig(samples=model_samples(model), max_tracks=n))
    scene = WalkerScene(n, seed=3)
    for k in range(meta["obs_len"] + 1):
        result = engine.push(*scene.frame(k))
    pred = result.predictions[-1]
    fields = dict(
        scene="bench",
        tick=pred.scene_tick,
        stamp_s=pred.stamp_s,
        dt_s=meta["dt_s"],
        model_id="bench",
        ids=pred.track_ids,
        history_len=pred.history_len,
        positions=pred.positions,
        samples=pred.samples,
        weights=pred.weights,  # [N, K] for a model with learned hypotheses: on the wire too
        summary=pred.summary,  # the engine's, as the daemon encodes it
    )
    out: dict = {
        "model": model_path,
        "tracks": len(pred.track_ids),
        "samples": int(pred.samples.shape[0]),
        "cpu": cpu_info(),
        "summary_with_tick": pred.summary is not None,
    }
    exact = pred.samples.astype(np.float64).transpose(2, 0, 1, 3)  # [N, K, T, 2]
    for tier in TIERS:
        payload = encode_predictions(**fields, tier=tier)
        out[tier] = {
            "bytes": len(payload),
            "encode_us": _median_us(lambda t=tier: encode_predictions(**fields, tier=t), repeats),
            "decode_us": _median_us(lambda b=payload: decode_predictions(b), repeats),
        }
        decoded = decode_predictions(payload)
        if decoded.samples is not None:
            error = np.abs(decoded.samples - exact)
            out[tier]["max_error_m"] = float(error.max())
            out[tier]["max_offset_m"] = float(
                np.abs(exact - pred.positions[:, None, None, :]).max()
            )
    return out


def format_tiers(r: dict) -> str:
    lines = [
        f"{r['tracks']} tracks, K = {r['samples']}, T = 12, the shipped model's "
        f"({r.get('model', 'models/best.pt')}) predictions of walkers; {cpu_line(r['cpu'])}",
        "",
        "encode µs: as the daemon encodes, "
        + (
            "the mean and covariance given (the engine's, computed with its tick)"
            if r.get("summary_with_tick")
            else "the mean and covariance computed too (no native kernels: the engine gives none)"
        ),
        "",
        "| tier | bytes per tick | KB/s per scene at 2.5 Hz | encode µs | decode µs "
        "| largest error |",
        "|---|---|---|---|---|---|",
    ]
    for tier in ("full", "compact", "summary"):
        v = r[tier]
        if "max_error_m" in v:
            error = f"{100 * v['max_error_m']:.2f} cm (offsets up to {v['max_offset_m']:.1f} m)"
        else:
            error = "no samples" if tier == "summary" else "0 (float32)"
        if tier == "full":
            error = "float32, as computed"
        lines.append(
            f"| {tier} | {v['bytes']:,} | {v['bytes'] * 2.5 / 1000:.0f} | {v['encode_us']:.0f} | "
            f"{v['decode_us']:.0f} | {error} |"
        )
    return "\n".join(lines)


def run_bench(
    quick: bool = False, threads: int = 2, with_zenoh: bool = True, progress=lambda msg: None
) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = StarNet().eval()
    cfg = EngineConfig()
    sizes = [1, 10, 50, 100, 200, 500] if quick else [1, 10, 50, 100, 200, 500, 1000]
    out: dict = {
        "cpu": cpu_info(),
        "model": BENCH_MODEL,
        # what the engines' step GEMM ran in (EngineConfig.decoder_gemm, "auto" by default)
        "decoder_gemm": str(resolve_gemm_dtype(cfg.decoder_gemm)).removeprefix("torch."),
        # and what ran its elementwise stages (EngineConfig.decoder_kernels, "auto")
        "decoder_kernels": native.describe(cfg.decoder_kernels),
        "threads": threads,
        # glibc's heap as this process has it (engine.cpu.keep_freed_heap; the daemon's default)
        "heap": heap_state(),
        "samples": cfg.samples,
        "pred_len": cfg.pred_len,
        "dt_s": cfg.dt_s,
        "obs_len": cfg.obs_len,
        "torch": torch.__version__,
        "python": sys.version.split()[0],
        "floor_ms": {},
        "tick_ms": {},
        "tick_interleaved_ms": {},
        "social_gan_once_ms": {},
        "social_gan_ms": {},
        "pairwise_ms": {},
        "gflop_per_tick": {},
        "fused_gflop_per_tick": {},
        "kernel_bound_ms": {},
    }
    for n in sizes:
        out["gflop_per_tick"][n] = (
            tick_flops(model.cfg, n, cfg.samples, cfg.pred_len, cfg.obs_len) / 1e9
        )
        out["fused_gflop_per_tick"][n] = (
            fused_tick_flops(model.cfg, n, cfg.samples, cfg.pred_len, cfg.obs_len) / 1e9
        )
    ticks = dict(warm=5 if quick else 10, measured=5 if quick else 20)
    rounds = 1 if quick else 3
    progress(f"floor, GEMM+σ and ticks of N = {sizes}, each size alone, {rounds} round(s)")
    out.update(
        ticks_beside_bounds(model, sizes, rounds, cfg.samples, cfg.pred_len, cfg.obs_len, **ticks)
    )
    if out["decoder_kernels"]["running"] == "native":  # the same ticks on the ATen path
        progress(f"ticks of N = {sizes}, decoder_kernels = 'aten', each size alone")
        out["tick_aten_ms"], _ = engine_ticks_rounds(model, sizes, rounds, kernels="aten", **ticks)
    if Path(SHIPPED_MODEL).exists():  # what a daemon runs, with its own K
        from starnetd.engine.noise import model_samples
        from starnetd.model.checkpoint import load_model

        shipped, _ = load_model(SHIPPED_MODEL)
        progress(f"ticks of N = {sizes} with {SHIPPED_MODEL}, each size alone")
        out["shipped_model"] = SHIPPED_MODEL
        out["tick_shipped_ms"], _ = engine_ticks_rounds(
            shipped, sizes, rounds, samples=model_samples(shipped), **ticks
        )
    progress(f"ticks of N = {sizes}, interleaved")
    out["tick_interleaved_ms"] = engine_ticks_ms(model, sizes, **ticks, interleaved=True)
    long_tick = 500 if quick else 10_000
    out["flat"] = {"long_tick": long_tick}
    for n in [10, 100] if quick else [1, 10, 100, 500]:
        progress(f"N={n}: tick 10 vs tick {long_tick}")
        out["flat"][n] = dict(
            zip(
                ("tick_10_ms", f"tick_{long_tick}_ms"),
                flat_over_time(model, n, long_tick, measured=20),
                strict=True,
            )
        )
    out["memory_per_track"] = memory_per_track_bytes(model)
    out["step_gemm_precision_us"] = int8_step_gemm_us(model.cfg)
    out["codec_us"] = codec_us()
    out["tiers"] = tier_figures()
    if with_zenoh:
        from starnetd.tools.bench_zenoh import DaemonProcess, capacity_tracks, e2e_latency

        # Both splits of the cores into workers x torch threads (DaemonConfig.workers); the
        # better one is the capacity. --quick measures the default split only. The first
        # daemon also gives the end-to-end latencies.
        out["capacity_by_split"] = {}
        splits = ((1, threads), (threads, 1)) if threads > 1 and not quick else ((1, threads),)
        progress("end-to-end latency over Zenoh, with the daemon's stage breakdown")
        out["e2e_ms"] = e2e_latency(threads, 1, quick=quick)
        for workers, per_worker in splits:
            daemon = DaemonProcess(per_worker, workers)
            try:
                progress(f"capacity at 2.5 Hz: {workers} worker(s) x {per_worker} torch thread(s)")
                out["capacity_by_split"][f"{workers}x{per_worker}"] = capacity_tracks(daemon, quick)
            finally:
                daemon.close()
        out["capacity_tracks"] = max(out["capacity_by_split"].values())
    # Social GAN at N = 500 is seconds of compute a call (its pool goes through in 8 MB chunks,
    # so little memory): after the daemon's figures, before the pairwise model's 10 GB steps.
    out["social_gan_config"] = dataclasses.asdict(SocialGanConfig())
    progress("Social GAN as published, its samples from one encoding and from the authors' loop")
    out.update(social_gan_figures(quick))
    # Last: at N = 500 the pairwise model allocates ~10 GB per step, and the machine is slower
    # for a while after that (measured: small-N ticks twice as slow), which must not touch
    # the figures above.
    for n in [10, 50, 100, 200] if quick else [10, 50, 100, 200, 500]:
        progress(f"N={n}: pairwise baseline")
        out["pairwise_ms"][n] = pairwise_tick_ms(n, steps=1 if (quick and n >= 200) else 3)
    return out


def target_lines(r: dict) -> list[str]:
    """Issue 6's targets, each with the figure of this run that decides it."""
    tick, floor = r["tick_ms"], r["floor_ms"]
    bound = r.get("kernel_bound_ms", {})
    checks = []  # one Markdown list line per target

    def add(target: str, measured: str, met: bool, context: str = "") -> None:
        checks.append(
            f"- {target}: {measured}: {'met' if met else 'not met'}"
            + (f" ({context})" if context and not met else "")
        )

    for n, most in ((100, 2.0), (500, 1.6)):
        if n in tick:
            ratio = tick_ratio(r, "floor", n)
            add(f"N = {n}, tick ≤ {most:g} × floor", f"{ratio:.2f} ×", ratio <= most)
    if 10 in tick:
        why = (
            f"GEMM+σ alone is {bound[10]:.2f} ms, the floor {floor[10]:.2f} ms"
            if 10 in bound
            else ""
        )
        add("N = 10, tick ≤ 2 ms", f"{tick[10]:.2f} ms", tick[10] <= 2.0, why)
    if 100 in tick and 1000 in tick:
        add(
            "cost(1000) / cost(100) ≤ 11",
            f"{tick[1000] / tick[100]:.2f}",
            tick[1000] <= 11 * tick[100],
        )
    if 200 in r.get("pairwise_ms", {}) and 200 in tick:
        ratio = r["pairwise_ms"][200] / tick[200]
        add(
            "≥ 20 × faster than pairwise at N = 200 (pooling at every decoder step)",
            f"{ratio:.0f} ×",
            ratio >= 20,
        )
    if "capacity_tracks" in r:
        budget = 1e3 * r.get("dt_s", 0.4) / 30  # ms per scene of 100 for 3,000 tracks
        # the daemon's own 100-track tick, at 2.5 Hz (the e2e case): what the capacity run pays
        daemon_tick = (
            r.get("e2e_ms", {}).get("1 scene x 100 tracks", {}).get("stages_ms", {}).get("tick")
        )
        why = ""
        if 100 in bound and bound[100] > budget:
            why = (
                f"3,000 tracks in scenes of 100 need the N = 100 GEMM+σ alone under "
                f"{budget:.1f} ms; it is {bound[100]:.1f} ms"
            )
        elif daemon_tick and daemon_tick.get("p50") is not None:
            why = (
                f"3,000 tracks in scenes of 100 leave a scene's tick {budget:.1f} ms; the "
                f"daemon's 100-track tick at 2.5 Hz is {daemon_tick['p50']:.1f} ms (p50), "
                "where the same tick back to back is this table's `tick ms`"
            )
        add(
            "capacity ≥ 3,000 tracks at 2.5 Hz",
            f"{r['capacity_tracks']} tracks",
            r["capacity_tracks"] >= 3000,
            why,
        )
    return checks


def social_gan_lines(r: dict) -> list[str]:
    """Social GAN as published against our tick, a line per form, one ratio per size:
    information, not a target (issue 6's target is against the heavier per-step pairwise
    model)."""
    tick, lines = r["tick_ms"], []
    for label, key in (
        (SOCIAL_GAN_LABEL, "social_gan_once_ms"),
        (SOCIAL_GAN_LOOP_LABEL, "social_gan_ms"),
    ):
        sgan = r.get(key, {})
        ratios = [f"N = {n}: {sgan[n] / tick[n]:.1f} ×" for n in sgan if n in tick]
        if ratios:
            lines.append(f"- {label} / tick, for information (not a target): " + ", ".join(ratios))
    return lines


def format_baselines(
    r: dict, tick_label: str = "StarNet tick (this table's `tick ms`)"
) -> list[str]:
    """The baselines' ms per call (K samples of one scene) and their ratio to our tick, one row
    per model, one column per size timed."""
    tick = r["tick_ms"]
    rows = [
        (label, ms)
        for label, ms in (
            (SOCIAL_GAN_LABEL, r.get("social_gan_once_ms", {})),
            (SOCIAL_GAN_LOOP_LABEL, r.get("social_gan_ms", {})),
            (PAIRWISE_LABEL, r.get("pairwise_ms", {})),
        )
        if any(n in tick for n in ms)
    ]
    sizes = sorted({n for _, ms in rows for n in ms if n in tick})
    if not sizes:
        return []
    lines = [
        f"Baselines, K = {r['samples']} samples of one scene, the same threads, random weights "
        "(only their cost matters): ms per call (× our tick)",
        "",
        "| model | " + " | ".join(f"N = {n}" for n in sizes) + " |",
        "|---|" + "---|" * len(sizes),
        f"| {tick_label} | " + " | ".join(f"{tick[n]:.2f}" for n in sizes) + " |",
    ]
    for label, ms in rows:
        cells = [f"{ms[n]:.1f} ({ms[n] / tick[n]:.1f}×)" if n in ms else "" for n in sizes]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def kernels_line(described: dict | None) -> str:
    """native.describe's dict in words: which path ran the decoder's steps."""
    if not described:
        return "not recorded"
    if described["running"] == "native":
        # "activation": recorded since the AVX2 loops (runs before name only the build)
        loops = f", cell activation {described['activation']}" if "activation" in described else ""
        return f"native ({described['build']}, built for this CPU{loops})"
    return f"aten ({described.get('unavailable', '')})"


def format_table(r: dict) -> str:
    lines = [
        cpu_line(r["cpu"]) if "cpu" in r else "CPU: not recorded",
        f"model: {r.get('model', 'not recorded')}",
        "",
        f"threads {r['threads']}, K={r['samples']}, pred_len {r['pred_len']}, torch {r['torch']}, "
        f"decoder step GEMM {r.get('decoder_gemm', 'float32')}, decoder kernels "
        f"{kernels_line(r.get('decoder_kernels'))}, heap {r.get('heap', 'not recorded')}",
        "",
        "| N | GFLOP/tick | fused GFLOP/tick | floor ms | GEMM+σ ms | tick ms | "
        "tick / floor | tick ms, sizes interleaved | tick ms, rounds' lowest – highest | "
        f"tick ms, {r.get('shipped_model', 'shipped model')} | tick ms, ATen path |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def cell(key: str, n: int, fmt: str) -> str:
        value = r.get(key, {}).get(n)
        return "" if value is None else format(value, fmt)

    def spread(n: int) -> str:
        lo_hi = r.get("tick_spread_ms", {}).get(n)
        return "" if lo_hi is None else f"{lo_hi[0]:.2f} – {lo_hi[1]:.2f}"

    for n in r["tick_ms"]:
        tick, floor = r["tick_ms"][n], r["floor_ms"][n]
        lines.append(
            f"| {n} | {r['gflop_per_tick'][n]:.3f} | {cell('fused_gflop_per_tick', n, '.3f')} | "
            f"{floor:.2f} | {cell('kernel_bound_ms', n, '.2f')} | {tick:.2f} | "
            f"{tick_ratio(r, 'floor', n):.2f} | {cell('tick_interleaved_ms', n, '.2f')} | "
            f"{spread(n)} | {cell('tick_shipped_ms', n, '.2f')} | "
            f"{cell('tick_aten_ms', n, '.2f')} |"
        )
    lines += [
        "",
        "`tick ms`: each size alone, its own warm-up and measured ticks (the median of the "
        "rounds' medians; `lowest – highest`: of the rounds); each round times a size's floor "
        "and GEMM+σ just before its ticks (their columns: the rounds' medians), and "
        "`tick / floor` (and the targets' tick / GEMM+σ) is the median of the rounds' own "
        "ratios (JSON `tick_per_floor`, `tick_per_bound`), so that the machine's drift between "
        "rounds falls on both sides of a ratio; `sizes interleaved`: the sizes one "
        "tick each in turn, each finding its caches evicted by the others'. The shipped "
        "model's column: ticks of the same scenes, in rounds of their own after those, with the "
        "checkpoint `starnetd run` serves by default "
        "(its own K; the targets below read the default-config column). `ATen path`: the "
        'default config with `decoder_kernels = "aten"` (the decoder\'s steps and the hub '
        "and encoder tick as torch ops from Python, where the native kernels run each in one "
        "call), in rounds of its own too.",
    ]
    baselines = format_baselines(r)
    if baselines:
        lines += ["", *baselines]
    flat = r["flat"]
    lt = flat["long_tick"]
    lines += ["", f"| N | tick 10 ms | tick {lt} ms |", "|---|---|---|"]
    for n, v in flat.items():
        if n != "long_tick":
            lines.append(f"| {n} | {v['tick_10_ms']:.2f} | {v[f'tick_{lt}_ms']:.2f} |")
    m = r["memory_per_track"]
    lines += [
        "",
        f"memory per track: {m['total_bytes'] / 1024:.1f} KiB "
        f"({m['state_bytes'] / 1024:.1f} KiB LSTM state, "
        f"{m['python_bytes'] / 1024:.1f} KiB record)",
    ]
    if "step_gemm_precision_us" in r:
        p = r["step_gemm_precision_us"]
        lines += [
            "",
            f"decoder step GEMM at {p['rows']} rows: float32 {p['float32_us']:.0f} µs, "
            f"bfloat16 {p['bfloat16_us']:.0f} µs (ATen's: cast, GEMM and widening), "
            + (
                f"bfloat16 {p['bfloat16_mkl_us']:.0f} µs (MKL's with a float32 product, as the "
                "native rollout runs it), "
                if "bfloat16_mkl_us" in p
                else ""
            )
            + f"int8 (fbgemm dynamic quantisation) {p['int8_dynamic_us']:.0f} µs; "
            f'decoder_gemm "auto" runs {p["auto"]} on this CPU',
        ]
    if "tiers" in r:
        lines += ["", format_tiers(r["tiers"])]
    lines += ["", "| message | bytes | encode µs | decode µs |", "|---|---|---|---|"]
    for name, v in r["codec_us"].items():
        lines.append(f"| {name} | {v['bytes']} | {v['encode_us']:.0f} | {v['decode_us']:.0f} |")
    if "e2e_ms" in r:
        stage_names = ("inbox", "decode", "tick", "encode", "publish", "total")
        lines += [
            "",
            "End to end (detection put -> prediction received) and the daemon's stages "
            "(status `stages_ms`), p50 / p99 ms:",
            "",
            "| case | ticks predicted | end to end | "
            + " | ".join(stage_names)
            + " | e2e - daemon total |",
            "|---|---|---|" + "---|" * len(stage_names) + "---|",
        ]
        for case, v in r["e2e_ms"].items():
            stages = v.get("stages_ms", {})
            cells = [
                f"{stages[s]['p50']:.1f} / {stages[s]['p99']:.1f}"
                if stages.get(s, {}).get("p50") is not None
                else ""
                for s in stage_names
            ]
            total = stages.get("total", {}).get("p50")
            rest = "" if total is None else f"{v['p50'] - total:.1f}"
            lines.append(
                f"| {case} | {v['received']} / {v['expected']} | {v['p50']:.1f} / {v['p99']:.1f} | "
                + " | ".join(cells)
                + f" | {rest} |"
            )
        splits = ", ".join(
            f"{split.replace('x', ' worker(s) x ')} thread(s): {tracks}"
            for split, tracks in r.get("capacity_by_split", {}).items()
        )
        lines += [
            "",
            f"capacity at 2.5 Hz: {r['capacity_tracks']} tracks"
            + (f" (scenes of 100; {splits})" if splits else ""),
        ]
    lines += [
        "",
        f"Targets (issue 16, for this CPU kind: {cpu_kind(r.get('cpu', {}))}), from the figures "
        "above:",
        "",
        *latency_target_lines(r),
        "",
        "Targets kept from issue 6:",
        "",
        *target_lines(r),
        *social_gan_lines(r),
    ]
    return "\n".join(lines)


# Issue 16's per-kind tick / floor targets: a CPU with bfloat16 GEMMs (AMX, AVX-512 BF16) has
# its own; on any other the ratios measured on the AVX2 machine the fused path was tuned on.
FLOOR_TARGETS = {
    "bf16": {100: 1.5, 500: 1.3},
    "float32": {100: 1.36, 500: 1.22},
}


CPU_KINDS = {
    "bf16": "bf16 (AMX or AVX-512 BF16)",
    "float32": "float32 only (AVX2 or AVX-512 without BF16)",
}


def cpu_kind_key(info: dict) -> str:
    """ "bf16" where the CPU has bfloat16 GEMMs (AMX or AVX-512 BF16), else "float32"."""
    return "bf16" if info.get("amx") or info.get("avx512_bf16") else "float32"


def cpu_kind(info: dict) -> str:
    return CPU_KINDS[cpu_kind_key(info)]


# BENCHMARKS.md holds a section per CPU kind: the kinds' targets differ, and the machines here
# change kind between sessions, so a run rewrites its own kind's section and keeps the other's
# (each names the run that made it). Sections of other commands (## Soak) are kept as well.
KIND_HEADING = "## CPU kind: "


def _sections(text: str) -> tuple[str, list[str]]:
    """Markdown -> (what precedes its first "## " heading, each "## " section in order)."""
    parts = re.split(r"^(?=## )", text, flags=re.MULTILINE)
    return parts[0], parts[1:]


def benchmarks_markdown(old: str, result: dict, command: str, cpus: int | None) -> str:
    """BENCHMARKS.md with this run's CPU kind's section (re)written from ``result`` and every
    other section of ``old`` kept: the other kind's first, then the rest (## Soak)."""
    key = cpu_kind_key(result.get("cpu", {}))
    ours = (
        f"{KIND_HEADING}{CPU_KINDS[key]}\n\nGenerated by `{command}` on this machine "
        f"({cpus} CPUs).\n\n{format_table(result)}\n\n"
        f"Raw figures:\n\n```json\n{json.dumps(result, indent=1)}\n```\n\n"
    )
    _, old_sections = _sections(old)
    kinds = {k: ours if k == key else "" for k in CPU_KINDS}
    others = []
    for section in old_sections:
        heading = section.split("\n", 1)[0]
        kind = next((k for k, label in CPU_KINDS.items() if heading == KIND_HEADING + label), None)
        if kind is None:
            others.append(section)
        elif kind != key:
            kinds[kind] = section
    intro = (
        "# Benchmarks\n\nOne section per CPU kind, each written by the `starnetd bench "
        "--write` of a machine of that kind (its targets are its own); figures of different "
        "sections, or of different runs, do not compare, and each section's notes say how its "
        "ratios were taken (a section written before 2026-12-23 divides the medians of figures "
        "timed minutes apart; one whose settings line names no heap ran under glibc's own malloc "
        "thresholds, where a tick's buffers could be faulted in afresh each tick; one with no "
        "row of Social GAN's K samples from one encoding timed it only as K copies of the "
        "scene in one call, its encoder and pool K times: README.md's baselines table has "
        "both forms).\n\n"
    )
    return intro + "".join(kinds.values()) + "".join(others)


def latency_target_lines(r: dict) -> list[str]:
    """Issue 16's targets, each with the figure of this run that decides it; the tick / floor
    and capacity targets are those of this run's CPU kind (FLOOR_TARGETS)."""
    tick = r["tick_ms"]
    bound = r.get("kernel_bound_ms", {})
    info = r.get("cpu", {})
    kind = cpu_kind_key(info)
    out = []

    def add(target: str, measured: str, met: bool) -> None:
        out.append(f"- {target}: {measured}: {'met' if met else 'not met'}")

    for case in ("1 scene x 10 tracks", "1 scene x 100 tracks"):
        e2e = r.get("e2e_ms", {}).get(case)
        daemon_tick = (e2e or {}).get("stages_ms", {}).get("tick", {})
        if e2e and daemon_tick.get("p50") is not None:
            over50, over99 = e2e["p50"] - daemon_tick["p50"], e2e["p99"] - daemon_tick["p99"]
            frames = e2e.get("received", 0)
            add(
                f"{case}: end to end p50 ≤ tick + 2 ms, p99 ≤ tick + 5 ms (the daemon's own "
                "tick), over ≥ 100 ticks",
                f"tick + {over50:.1f} ms, tick + {over99:.1f} ms over {frames} ticks",
                over50 <= 2.0 and over99 <= 5.0 and frames >= 100,
            )
    if 10 in tick and 10 in bound:
        ratio = tick_ratio(r, "bound", 10)
        add("N = 10, tick ≤ 1.5 × kernel bound (GEMM+σ)", f"{ratio:.2f} ×", ratio <= 1.5)
    if 1 in tick:
        add("N = 1, tick ≤ 2 ms", f"{tick[1]:.2f} ms", tick[1] <= 2.0)
    for n, most in FLOOR_TARGETS[kind].items():
        if n in tick:
            ratio = tick_ratio(r, "floor", n)
            add(
                f"N = {n}, tick ≤ {most} × floor ({kind} CPU kind)", f"{ratio:.2f} ×", ratio <= most
            )
    if kind == "bf16" and "capacity_tracks" in r:
        add(
            "capacity ≥ 3,000 tracks at 2.5 Hz on 2 cores (bf16 CPU kind)",
            f"{r['capacity_tracks']} tracks",
            r["capacity_tracks"] >= 3000,
        )
    flat = r.get("flat", {})
    long_tick = flat.get("long_tick")
    rows = [(n, v) for n, v in flat.items() if n != "long_tick"]
    if long_tick and rows:
        worst = max(v[f"tick_{long_tick}_ms"] / v["tick_10_ms"] for _, v in rows)
        add(
            f"flat tick over {long_tick} ticks (within 10 %)",
            f"{worst:.2f} × at worst",
            worst <= 1.1,
        )
    return out
