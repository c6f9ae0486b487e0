"""Latent noise keyed by (seed, track, tick): both kinds."""

import math

import numpy as np
import pytest
import torch

from starnetd.engine.noise import NOISES, quasi_normal, sample_noise, standard_normal


@pytest.mark.parametrize("native", [False, True], ids=["numpy", "native"])
@pytest.mark.parametrize("kind", NOISES)
def test_a_tracks_noise_depends_on_its_key_alone(kind, native, request):
    kernels = request.getfixturevalue("native_kernels") if native else None

    def draw(seed, keys, ticks):
        return sample_noise(seed, keys, ticks, 20, 8, kind, kernels)

    keys = np.array([11, 22, 33, 44], dtype=np.uint64)
    ticks = np.array([5, 5, 6, 7])
    everyone = draw(0, keys, ticks)  # [K, A, Z]
    for a in range(len(keys)):  # alone, or listed in another order: the same draws
        alone = draw(0, keys[a : a + 1], ticks[a : a + 1])
        torch.testing.assert_close(alone[:, 0], everyone[:, a], rtol=0, atol=0)
    reordered = draw(0, keys[::-1].copy(), ticks[::-1].copy())
    torch.testing.assert_close(reordered, everyone.flip(1), rtol=0, atol=0)
    assert not torch.equal(draw(1, keys, ticks), everyone)  # the seed
    later = draw(0, keys, ticks + 1)
    assert not torch.equal(later, everyone)  # the tick
    assert everyone.dtype == torch.float32 and everyone.shape == (20, 4, 8)


def test_unknown_kind_is_an_error():
    with pytest.raises(ValueError, match="noise kind must be one of"):
        sample_noise(0, np.array([1], dtype=np.uint64), np.array([0]), 4, 2, "uniform")


def _ks(z: np.ndarray) -> np.ndarray:
    """Kolmogorov-Smirnov distance of each column of z [K, ...] to N(0, 1)."""
    k = z.shape[0]
    u = np.sort(0.5 * (1 + np.vectorize(math.erf)(z / math.sqrt(2))), axis=0)
    grid = (np.arange(1, k + 1) / k).reshape(-1, *([1] * (z.ndim - 1)))
    return np.maximum(np.abs(u - grid), np.abs(u - grid + 1 / k)).max(axis=0)


def test_sobol_noise_covers_each_dimension_more_evenly_than_iid_draws():
    keys, ticks = np.arange(200, dtype=np.uint64), np.zeros(200, dtype=int)
    iid, quasi = standard_normal(0, keys, ticks, 64, 8), quasi_normal(0, keys, ticks, 64, 8)
    assert abs(float(quasi.mean())) < 0.02 and abs(float(quasi.std()) - 1) < 0.03
    # per track and dimension, how far the K = 64 samples' distribution is from N(0, 1)
    ks_iid, ks_quasi = _ks(iid).mean(), _ks(quasi).mean()
    assert ks_quasi < 0.5 * ks_iid, (ks_quasi, ks_iid)
    assert np.isfinite(quasi).all()


def test_samples_default_to_the_models_hypotheses_and_a_request_is_kept():
    from starnetd.config import ModelConfig
    from starnetd.engine.noise import model_samples
    from starnetd.model.starnet import StarNet

    hypotheses, noise = StarNet(ModelConfig(hypotheses=6)), StarNet(ModelConfig())
    assert (model_samples(hypotheses), model_samples(noise)) == (6, 20)
    assert (model_samples(hypotheses, 20), model_samples(noise, 50)) == (20, 50)


def test_the_native_draws_are_numpys_to_a_float32_rounding(native_kernels):
    rng = np.random.default_rng(3)
    # keys across the whole uint64 range (the high bit set too), ticks negative and large,
    # seeds negative and beyond 64 bits (masked as numpy's path masks them)
    keys = rng.integers(0, 2**64, size=300, dtype=np.uint64)
    ticks = rng.integers(-(10**9), 10**12, size=300)
    for seed in (0, 7, -1, 2**70 + 5):
        for samples, dim in ((20, 8), (3, 5), (1, 1)):
            ours = sample_noise(seed, keys, ticks, samples, dim, kernels=native_kernels)
            theirs = standard_normal(seed, keys, ticks, samples, dim)
            assert ours.dtype == torch.float32 and ours.shape == (samples, 300, dim)
            np.testing.assert_array_max_ulp(ours.numpy(), theirs, maxulp=1)
    none = sample_noise(0, keys[:0], ticks[:0], 20, 8, kernels=native_kernels)
    assert none.shape == (20, 0, 8)
