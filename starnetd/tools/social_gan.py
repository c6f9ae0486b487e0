"""Social GAN's generator as its pretrained models are configured, for ``starnetd bench`` only.

Gupta et al., "Social GAN" (CVPR 2018); code agrimgupta92/sgan, ``sgan/models.py``
(``Encoder``, ``Decoder``, ``PoolHiddenNet``, ``TrajectoryGenerator``). Written here from that
description, not copied. The released SGAN-20VP-20 checkpoints store these arguments
(``scripts/print_args.py`` on them): embedding_dim 16, encoder_h_dim_g 32, decoder_h_dim_g 32,
bottleneck_dim 8, mlp_dim 64, noise_dim (8,), noise_mix_type global, pooling_type pool_net,
pool_every_timestep False, batch_norm False, num_layers 1, dropout 0. ``PoolHiddenNet`` hard-codes
its hidden layer at 512 whatever mlp_dim says. So one forward pass is:

1. encoder: Linear(2 -> 16) on each observed displacement, LSTM(16 -> 32) over obs_len steps;
2. pool, once: for every pair (i, j) of one scene, [Linear(2 -> 16)(p_j - p_i), h_j] (48) through
   Linear(48 -> 512), ReLU, Linear(512 -> 8), ReLU, then the max over j (j = i included);
3. context: [h_i, pool_i] (40) through Linear(40 -> 64), ReLU, Linear(64 -> 24), ReLU, and one
   8-wide Gaussian noise vector per scene ("global") appended: the decoder's h0 (32), c0 = 0;
4. decoder: pred_len steps of Linear(2 -> 16) on the last displacement, LSTM(16 -> 32),
   Linear(32 -> 2) to the next displacement.

Only the noise differs between samples, and it enters after the pool: the encoder, the pool
and the context are the same for all K. ``encode_once`` (the default) runs them once and decodes
K copies of the context; ``encode_once=False`` takes K copies of the scene from the start, as
the authors' evaluation draws samples (one generator call per sample), the encoder and the pool
K times. Both give the same predictions for the same noise (tests/tools/test_bench.py).

The weights are random: the benchmark times it, and a forward pass costs the same whatever the
weights. Step 2 is O(N^2) per scene; everything else is O(N).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class SocialGanConfig:
    """The released pretrained generators' sizes (see the module docstring); pred_len 12 as in
    their ``*_12_model.pt`` files and as our tick predicts."""

    obs_len: int = 8
    pred_len: int = 12
    embedding_dim: int = 16
    encoder_h_dim: int = 32
    decoder_h_dim: int = 32
    mlp_dim: int = 64
    bottleneck_dim: int = 8
    pool_hidden_dim: int = 512  # fixed in PoolHiddenNet, not taken from mlp_dim
    noise_dim: int = 8


def social_gan_flops(cfg: SocialGanConfig, n: int, samples: int, encode_once: bool = True) -> dict:
    """Multiply-adds x 2 of one generator call predicting ``samples`` futures of a scene of n,
    by part: {"pool": ..., "rest": ...}; the pool's is exactly quadratic in n."""
    e, he, hd, b = cfg.embedding_dim, cfg.encoder_h_dim, cfg.decoder_h_dim, cfg.bottleneck_dim
    copies = 1 if encode_once else samples  # scenes encoded and pooled
    pairs = copies * n * n
    pool = pairs * (2 * e + (e + he) * cfg.pool_hidden_dim + cfg.pool_hidden_dim * b)
    encoder = copies * n * cfg.obs_len * (2 * e + 4 * he * (e + he))
    context = copies * n * ((he + b) * cfg.mlp_dim + cfg.mlp_dim * (hd - cfg.noise_dim))
    decoder = samples * n * cfg.pred_len * (2 * e + 4 * hd * (e + hd) + hd * 2)
    return {"pool": 2.0 * pool, "rest": 2.0 * (encoder + context + decoder)}


class PoolHiddenNet(nn.Module):
    """Max over every neighbour j (itself included) of an MLP of [embedded p_j - p_i, h_j]."""

    def __init__(self, cfg: SocialGanConfig, max_pairs: int = 1 << 12):
        super().__init__()
        self.spatial_embedding = nn.Linear(2, cfg.embedding_dim)
        self.mlp_pre_pool = nn.Sequential(
            nn.Linear(cfg.embedding_dim + cfg.encoder_h_dim, cfg.pool_hidden_dim),
            nn.ReLU(inplace=True),  # the same function; spares a [pairs, 512] buffer
            nn.Linear(cfg.pool_hidden_dim, cfg.bottleneck_dim),
            nn.ReLU(),
        )
        # sgan loops over the scenes of a batch; here the pairs go through in chunks of at
        # most max_pairs (whole scenes while they fit, else rows i of one scene): [4096, 512]
        # activations (8 MB) ran about twice as fast here as [65536, 512] ones (128 MB, a fresh
        # mmap and its page faults per call), so the baseline is timed at its better.
        self.max_pairs = max_pairs

    def forward(self, h: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """h [S, N, He], pos [S, N, 2] (S scenes of N people) -> [S, N, bottleneck]."""
        s, n, _ = h.shape
        scenes = max(1, self.max_pairs // max(n * n, 1))
        agents = min(n, max(1, self.max_pairs // max(n, 1)))
        out = []
        for s0 in range(0, s, scenes):
            h_j = h[s0 : s0 + scenes].unsqueeze(1)  # [s, 1, j, He]
            p_j = pos[s0 : s0 + scenes].unsqueeze(1)  # [s, 1, j, 2]
            rows = []
            for i0 in range(0, n, agents):
                p_i = pos[s0 : s0 + scenes, i0 : i0 + agents].unsqueeze(2)  # [s, i, 1, 2]
                rel = self.spatial_embedding(p_j - p_i)  # [s, i, j, E]
                feats = torch.cat([rel, h_j.expand(-1, p_i.shape[1], -1, -1)], dim=-1)
                rows.append(self.mlp_pre_pool(feats).amax(dim=2))  # [s, i, bottleneck]
            out.append(torch.cat(rows, dim=1))
        return torch.cat(out, dim=0)


class SocialGanGenerator(nn.Module):
    """TrajectoryGenerator with pool_net pooling once after encoding (pool_every_timestep False),
    no batch norm, global noise."""

    def __init__(self, cfg: SocialGanConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or SocialGanConfig()
        self.encoder_embedding = nn.Linear(2, cfg.embedding_dim)
        self.encoder = nn.LSTM(cfg.embedding_dim, cfg.encoder_h_dim)
        self.pool_net = PoolHiddenNet(cfg)
        self.mlp_decoder_context = nn.Sequential(
            nn.Linear(cfg.encoder_h_dim + cfg.bottleneck_dim, cfg.mlp_dim),
            nn.ReLU(),
            nn.Linear(cfg.mlp_dim, cfg.decoder_h_dim - cfg.noise_dim),
            nn.ReLU(),
        )
        self.decoder_embedding = nn.Linear(2, cfg.embedding_dim)
        self.decoder = nn.LSTMCell(cfg.embedding_dim, cfg.decoder_h_dim)
        self.hidden2pos = nn.Linear(cfg.decoder_h_dim, 2)

    def forward(
        self,
        obs_traj: torch.Tensor,
        samples: int,
        noise: torch.Tensor | None = None,
        encode_once: bool = True,
    ) -> torch.Tensor:
        """obs_traj [obs_len, N, 2] (absolute positions of one scene), noise [samples, Z] or
        None (drawn) -> predicted positions [samples, pred_len, N, 2]. encode_once: the
        encoder, pool and context once for the K samples (else K times: module docstring)."""
        cfg = self.cfg
        n = obs_traj.shape[1]
        obs_traj_rel = torch.zeros_like(obs_traj)
        obs_traj_rel[1:] = obs_traj[1:] - obs_traj[:-1]
        copies = 1 if encode_once else samples  # scenes encoded and pooled
        rel = obs_traj_rel.repeat(1, copies, 1)  # [obs_len, copies * N, 2]
        _, (h, _) = self.encoder(self.encoder_embedding(rel))  # h [1, copies * N, He]
        h = h[0]
        end = obs_traj[-1].repeat(copies, 1)  # [copies * N, 2]
        pooled = self.pool_net(h.view(copies, n, -1), end.view(copies, n, 2))
        context = self.mlp_decoder_context(torch.cat([h, pooled.reshape(copies * n, -1)], 1))
        # the K samples' rows: [K * N, ...], sample-major
        context = context.repeat(samples // copies, 1)
        rel, end_pos = rel.repeat(1, samples // copies, 1), end.repeat(samples // copies, 1)
        if noise is None:
            noise = torch.randn(samples, cfg.noise_dim)
        z = noise.repeat_interleave(n, dim=0)  # one vector per scene: [K * N, Z]
        hd = torch.cat([context, z], dim=1)  # [K * N, Hd]
        cd = torch.zeros_like(hd)
        last_rel, last_pos = rel[-1], end_pos
        out = []
        for _ in range(cfg.pred_len):
            hd, cd = self.decoder(self.decoder_embedding(last_rel), (hd, cd))
            last_rel = self.hidden2pos(hd)  # [K * N, 2]
            last_pos = last_pos + last_rel
            out.append(last_pos)
        return torch.stack(out, dim=0).view(cfg.pred_len, samples, n, 2).transpose(0, 1)
