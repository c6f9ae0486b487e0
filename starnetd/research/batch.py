"""Windows -> one flat tensor batch (the SGAN ``seq_start_end`` idea, with explicit indices)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from starnetd.engine.noise import track_key
from starnetd.research.data import Window


@dataclass
class SceneBatch:
    """Several windows of equal obs_len, pedestrians and agents flattened.

    obs:          [L, P, 2] float32 world metres (0 where absent)
    observed:     [L, P] bool, hub context
    ped_window:   [P] long, window of each pedestrian
    agent_ped:    [A] long, index into P
    agent_start:  [A] long, first encoded tick
    target:       [A] bool, scored
    future:       [pred_len, A, 2] float32 (0 where absent)
    future_valid: [pred_len, A] bool
    agent_key:    [A] uint64 numpy, noise keys; agent_tick: [A] int64 numpy
    feature_keep: [A] float32 or None: interaction dropout (training), 0 silences an agent's
                  per-agent feature (ModelConfig.agent_feature)
    """

    obs: torch.Tensor
    observed: torch.Tensor
    ped_window: torch.Tensor
    agent_ped: torch.Tensor
    agent_start: torch.Tensor
    target: torch.Tensor
    future: torch.Tensor
    future_valid: torch.Tensor
    agent_window: torch.Tensor
    agent_key: np.ndarray
    agent_tick: np.ndarray
    num_windows: int
    feature_keep: torch.Tensor | None = None

    @property
    def obs_len(self) -> int:
        return self.obs.shape[0]


def rotation_matrices(angles: np.ndarray) -> np.ndarray:
    """[B] radians -> [B, 2, 2]."""
    c, s = np.cos(angles), np.sin(angles)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def collate(windows: list[Window], rotations: np.ndarray | None = None) -> SceneBatch:
    """Flatten windows; ``rotations`` [B, 2, 2] rotates each window about the world origin."""
    obs, observed, ped_window, agent_ped, agent_start = [], [], [], [], []
    target, future, agent_window, keys, ticks = [], [], [], [], []
    offset = 0
    for b, w in enumerate(windows):
        o, f = w.obs, w.future
        if rotations is not None:
            o = o @ rotations[b].T.astype(np.float32)
            f = f @ rotations[b].T.astype(np.float32)
        obs.append(o)
        observed.append(w.observed)
        n = w.obs.shape[1]
        ped_window.append(np.full(n, b))
        agent_ped.append(w.agents + offset)
        agent_start.append(w.agent_start)
        target.append(w.target)
        future.append(f)
        agent_window.append(np.full(len(w.agents), b))
        keys.append(np.array([track_key(int(p)) for p in w.ped_ids[w.agents]], dtype=np.uint64))
        ticks.append(np.full(len(w.agents), w.last_tick, dtype=np.int64))
        offset += n
    obs_np = np.concatenate(obs, axis=1)
    fut_np = np.concatenate(future, axis=1)
    return SceneBatch(
        obs=torch.from_numpy(np.nan_to_num(obs_np, nan=0.0)),
        observed=torch.from_numpy(np.concatenate(observed, axis=1)),
        ped_window=torch.from_numpy(np.concatenate(ped_window)).long(),
        agent_ped=torch.from_numpy(np.concatenate(agent_ped)).long(),
        agent_start=torch.from_numpy(np.concatenate(agent_start)).long(),
        target=torch.from_numpy(np.concatenate(target)),
        future=torch.from_numpy(np.nan_to_num(fut_np, nan=0.0)),
        future_valid=torch.from_numpy(~np.isnan(fut_np[..., 0])),
        agent_window=torch.from_numpy(np.concatenate(agent_window)).long(),
        agent_key=np.concatenate(keys),
        agent_tick=np.concatenate(ticks),
        num_windows=len(windows),
    )
