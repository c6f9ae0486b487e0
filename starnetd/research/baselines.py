"""Constant-velocity baselines, scored through the same evaluator as StarNet.

CVM:   every future step repeats the last observed displacement (Schöller et al., RA-L 2020).
CVM-S: K samples, each rotating that displacement by one heading angle drawn from N(0, 25 deg).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from starnetd.engine.noise import standard_normal

BASELINES = ("cvm", "cvm-s")
CVM_S_SIGMA_DEG = 25.0


def last_velocity(batch) -> torch.Tensor:
    """[A, 2]: displacement into the last observed tick."""
    obs = batch.obs
    return obs[-1, batch.agent_ped] - obs[-2, batch.agent_ped]


def constant_velocity(
    batch, samples: int, pred_len: int, seed: int, sigma_deg: float = 0.0
) -> torch.Tensor:
    """[K, pred_len, A, 2] world positions; sigma_deg = 0 gives the deterministic CVM."""
    velocity = last_velocity(batch)  # [A, 2]
    last = batch.obs[-1, batch.agent_ped]  # [A, 2]
    if sigma_deg > 0:
        noise = standard_normal(seed, batch.agent_key, batch.agent_tick, samples, 1)[..., 0]
        angle = torch.from_numpy(noise.astype(np.float64) * math.radians(sigma_deg)).float()
    else:
        angle = torch.zeros(samples, velocity.shape[0])
    c, s = torch.cos(angle), torch.sin(angle)  # [K, A]
    vx, vy = velocity[:, 0], velocity[:, 1]
    rotated = torch.stack([c * vx - s * vy, s * vx + c * vy], dim=-1)  # [K, A, 2]
    steps = torch.arange(1, pred_len + 1, dtype=last.dtype).view(1, pred_len, 1, 1)
    return last.view(1, 1, -1, 2) + steps * rotated.unsqueeze(1)  # [K, T, A, 2]


def predict_baseline(name: str, batch, samples: int, pred_len: int, seed: int) -> torch.Tensor:
    if name == "cvm":
        return constant_velocity(batch, samples, pred_len, seed)
    if name == "cvm-s":
        return constant_velocity(batch, samples, pred_len, seed, sigma_deg=CVM_S_SIGMA_DEG)
    raise ValueError(f"unknown baseline {name!r}; expected one of {', '.join(BASELINES)}")
