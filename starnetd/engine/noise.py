"""Counter-based Gaussian noise keyed by (seed, track, tick).

Offline evaluation, the streaming engine and the daemon must draw the same latent samples for
the same pedestrian at the same tick, whatever order tracks are listed in and whatever else is in
the batch. A stateful generator cannot give that; a hash of (seed, track key, tick, index) can.
splitmix64 is the mixing function (Steele et al., 2014): cheap, vectorised in numpy, and good
enough for latent noise. The engine draws the "gaussian" kind through model/native's
keyed_normal where the kernels run: the same uniforms, each normal within a float32 rounding of
numpy's (``sample_noise``), so a tick computed here and offline agree to that rounding.

Two kinds (``NOISES``): "gaussian", i.i.d. draws; "sobol", quasi-random: the first K points of
one scrambled Sobol sequence in [0, 1)^dim, shifted modulo 1 by a uniform vector keyed by
(seed, track, tick) (a Cranley-Patterson rotation) and mapped through the inverse normal CDF.
Each track's K samples then cover the latent space more evenly than K independent draws (the
idea of NPSN, Bae et al. 2022, without its learned sampler), and stay keyed the same way.
"""

from __future__ import annotations

import functools
import hashlib
from types import ModuleType

import numpy as np
import torch

from starnetd.config import NOISE_KINDS

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    # In place on one copy: the same arithmetic as z = x + G; z = (z ^ z >> 30) * M1; ...,
    # without a fresh array per operation (half the time at the engine's sizes).
    z = np.add(x, _GOLDEN, dtype=np.uint64)
    shifted = np.empty_like(z)
    for shift, mult in ((30, _M1), (27, _M2), (31, None)):
        np.right_shift(z, np.uint64(shift), out=shifted)
        np.bitwise_xor(z, shifted, out=z)
        if mult is not None:
            np.multiply(z, mult, out=z)
    return z


def track_key(track_id: int | float | str) -> int:
    """Stable 64-bit key of a track id; ``7`` and ``"7"`` give the same key."""
    if isinstance(track_id, float) and track_id.is_integer():
        track_id = int(track_id)
    digest = hashlib.blake2b(str(track_id).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little")


NOISES = NOISE_KINDS


def _keyed_uniform(seed: int, keys: np.ndarray, ticks: np.ndarray, n: int) -> np.ndarray:
    """[n, A] float64 uniforms in (0, 1); column a depends only on (seed, keys[a], ticks[a])."""
    keys = np.asarray(keys, dtype=np.uint64)
    ticks = np.asarray(ticks, dtype=np.int64).astype(np.uint64)
    base = _splitmix64(_splitmix64(keys ^ np.uint64(seed & 0xFFFFFFFFFFFFFFFF)) ^ ticks)  # [A]
    counters = np.arange(n, dtype=np.uint64)
    with np.errstate(over="ignore"):
        bits = _splitmix64(base[None, :] + counters[:, None] * _GOLDEN)  # [n, A]
    return ((bits >> np.uint64(11)).astype(np.float64) + 0.5) * (1.0 / (1 << 53))


@functools.lru_cache(maxsize=16)
def _sobol_points(samples: int, dim: int) -> np.ndarray:
    """[samples, dim] float64: the first points of one fixed scrambled Sobol sequence."""
    engine = torch.quasirandom.SobolEngine(dim, scramble=True, seed=0)
    return engine.draw(samples, dtype=torch.float64).numpy()


def quasi_normal(
    seed: int, keys: np.ndarray, ticks: np.ndarray, samples: int, dim: int
) -> np.ndarray:
    """[samples, A, dim] float32: the "sobol" kind of the module docstring, keyed as
    ``standard_normal``."""
    shift = _keyed_uniform(seed, keys, ticks, dim).T  # [A, dim]
    u = np.mod(_sobol_points(samples, dim)[:, None, :] + shift[None], 1.0)  # [samples, A, dim]
    u = np.clip(u, 1e-12, 1.0 - 1e-12)  # a point at exactly 0 would map to -inf
    return torch.special.ndtri(torch.from_numpy(u)).numpy().astype(np.float32)


def standard_normal(
    seed: int, keys: np.ndarray, ticks: np.ndarray, samples: int, dim: int
) -> np.ndarray:
    """[samples, A, dim] float32 N(0, 1) draws; row a depends only on (seed, keys[a], ticks[a]).

    keys: [A] uint64 track keys; ticks: [A] int tick indices.
    """
    n = samples * dim
    uniform = _keyed_uniform(seed, keys, ticks, 2 * n)  # two uniforms per normal (Box-Muller)
    u1, u2 = uniform[:n], uniform[n:]
    normal = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)  # [n, A]
    # [samples * dim, A] -> [samples, dim, A] -> [samples, A, dim]
    return normal.reshape(samples, dim, -1).transpose(0, 2, 1).astype(np.float32)


def sample_noise(
    seed: int,
    keys: np.ndarray,
    ticks: np.ndarray,
    samples: int,
    dim: int,
    kind: str = "gaussian",
    kernels: ModuleType | None = None,
) -> torch.Tensor:
    """[K, A, dim] latent noise of StarNet, keyed by (seed, track, tick); kind: NOISES.

    kernels: model/native's module, whose keyed_normal draws the "gaussian" kind's numbers
    (``standard_normal``'s: the same uniforms, each normal within a float32 rounding, its log
    and cos being the C library's where numpy has its own) in one call, not ~40 numpy passes.
    """
    if kind == "gaussian" and kernels is not None:
        return kernels.keyed_normal(
            seed & 0xFFFFFFFFFFFFFFFF,
            torch.from_numpy(np.ascontiguousarray(keys, dtype=np.uint64).view(np.int64)),
            torch.from_numpy(np.ascontiguousarray(ticks, dtype=np.int64)),
            samples,
            dim,
        )
    if kind == "gaussian":
        return torch.from_numpy(standard_normal(seed, keys, ticks, samples, dim))
    if kind == "sobol":
        return torch.from_numpy(quasi_normal(seed, keys, ticks, samples, dim))
    raise ValueError(f"noise kind must be one of {NOISES}, got {kind!r}")


def model_samples(model, requested: int | None = None) -> int:
    """Samples per track: ``requested``, or when None the model's K learned hypotheses (20
    for a model that samples noise). A request a hypotheses model cannot meet fails later, in
    ``decoder_latent``, with the reason."""
    if requested is not None:
        return requested
    return model.cfg.hypotheses or 20


def decoder_latent(
    model,
    seed: int,
    keys: np.ndarray,
    ticks: np.ndarray,
    samples: int,
    kind: str = "gaussian",
    kernels: ModuleType | None = None,
) -> torch.Tensor:
    """The decoder's z [K, A, Z] for one decode: a model with learned hypotheses
    (ModelConfig.hypotheses) reads its K codes, whatever the keys; any other, keyed noise
    (kernels: as ``sample_noise``'s)."""
    if model.cfg.hypotheses:
        if kind != "gaussian":
            raise ValueError(
                f"noise = {kind!r}: this model decodes its learned hypotheses, not noise"
            )
        if samples != model.cfg.hypotheses:
            raise ValueError(
                f"samples = {samples}: this model predicts its {model.cfg.hypotheses} learned "
                f"hypotheses; set samples = {model.cfg.hypotheses}"
            )
        return model.hypothesis_latent(len(keys)).detach()
    return sample_noise(seed, keys, ticks, samples, model.cfg.noise_dim, kind, kernels)
