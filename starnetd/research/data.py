"""ETH/UCY reading and windowing (Social-GAN leave-one-out splits).

A *recording* is one annotation file: a dense ``[F, P]`` table over its unique frames and
pedestrians. A *window* is what the model sees at one decision tick: ``obs_len`` observed
ticks of the whole crowd, and who gets decoded. The rule for who is decoded is the one the
streaming engine applies at every tick, so that offline evaluation and streaming agree:

* context (hub pooling) at an observed tick = every pedestrian observed at that tick;
* decoded agents = pedestrians observed at the last observed tick whose contiguous run up to it
  is at least ``min_obs`` ticks long; each is encoded from ``start = obs_len - min(run, obs_len)``;
* targets (scored) = decoded agents present in every frame of the window (the standard rule).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

# Social-GAN files step frame ids by 10 between annotations, and an annotation step is 0.4 s
# (2.5 fps). For ETH (biwi_eth) the original step was 6 frames, so one "0.4 s" step spans about
# 0.67 s of real motion there (shared/data/eth_ucy README, caveat 1); we keep the community
# convention so our numbers compare with published ones.
DT_S = 0.4
FRAME_STEP = 10
SECONDS_PER_FRAME = DT_S / FRAME_STEP

DATASETS = ("eth", "hotel", "univ", "zara1", "zara2")
SPLITS = ("train", "val", "test")
# The four places filmed, by file-name prefix: zara1, zara2 and the training-only zara03 are
# one street (Zara), univ and uni_examples one campus. A model that never saw a scene is
# tested on it only by holding out all of that place's files (research/nested.py).
SCENES = {
    "eth": ("biwi_eth",),
    "hotel": ("biwi_hotel",),
    "univ": ("students001", "students003", "uni_examples"),
    "zara": ("crowds_zara01", "crowds_zara02", "crowds_zara03"),
}


def scene_of(file_name: str) -> str:
    """The place an ETH/UCY file was filmed (a key of SCENES)."""
    for scene, prefixes in SCENES.items():
        if file_name.startswith(prefixes):
            return scene
    raise DataError(f"{file_name!r}: no scene of {', '.join(SCENES)} has this file")


class DataError(ValueError):
    """The data root or a file in it is not what the ETH/UCY layout promises."""


def default_data_root() -> Path:
    """``$STARNET_DATA``, else ``../shared/data/eth_ucy`` beside the project root."""
    env = os.environ.get("STARNET_DATA")
    if env:
        return Path(env)
    project_root = Path(__file__).resolve().parents[2]
    return project_root.parent / "shared" / "data" / "eth_ucy"


def resolve_data_root(data_root: str | os.PathLike | None) -> Path:
    root = Path(data_root) if data_root else default_data_root()
    if not (root / "zara1" / "test").is_dir():
        raise DataError(
            f"data root {str(root)!r} does not hold the ETH/UCY layout (<set>/<split>/*.txt); "
            "pass --data-root or set STARNET_DATA"
        )
    return root


@dataclass(frozen=True)
class Recording:
    """One annotation file as a dense table.

    frames:    [F] int, unique frame ids, ascending
    ped_ids:   [P] int
    positions: [F, P, 2] float32 metres, NaN where absent
    present:   [F, P] bool
    """

    name: str
    frames: np.ndarray
    ped_ids: np.ndarray
    positions: np.ndarray
    present: np.ndarray

    @property
    def ticks(self) -> np.ndarray:
        """[F] int tick index of each frame (frame id / 10)."""
        return self.frames // FRAME_STEP

    def timestamps_s(self) -> np.ndarray:
        return self.frames * SECONDS_PER_FRAME


def read_recording(path: str | os.PathLike) -> Recording:
    path = Path(path)
    raw = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if raw.shape[1] != 4:
        raise DataError(f"{path}: expected 4 tab-separated columns, got {raw.shape[1]}")
    if len(bad := np.flatnonzero(~np.isfinite(raw).all(axis=1))):
        raise DataError(f"{path}: row {bad[0] + 1} is not four finite numbers: {raw[bad[0]]}")
    frame_col = np.rint(raw[:, 0]).astype(np.int64)
    ped_col = np.rint(raw[:, 1]).astype(np.int64)
    frames, frame_idx = np.unique(frame_col, return_inverse=True)
    ped_ids, ped_idx = np.unique(ped_col, return_inverse=True)
    if np.any(frames % FRAME_STEP):
        raise DataError(f"{path}: frame ids are not multiples of {FRAME_STEP}")
    positions = np.full((len(frames), len(ped_ids), 2), np.nan, dtype=np.float32)
    positions[frame_idx, ped_idx] = raw[:, 2:4]
    present = ~np.isnan(positions[..., 0])
    if present.sum() != len(raw):
        raise DataError(f"{path}: duplicate (frame, ped_id) rows")
    return Recording(path.stem, frames, ped_ids, positions, present)


def dilate(rec: Recording, s: float) -> Recording:
    """The transfer test (issue 12): spread the people of a recording apart by a factor ``s``.

    Every pedestrian's whole track is translated by ``(s - 1) * (first - mean)``, where ``first``
    is its first annotated position in the file and ``mean`` the mean of all annotated positions
    of the file. Each person's own motion (every displacement) is unchanged, so a model that
    reads only its own track (CVM, the no-interaction LSTM) scores the same at every s; only
    where the others are changes. s = 1 returns the recording itself.
    """
    if s == 1:
        return rec
    pos = rec.positions.astype(np.float64)  # [F, P, 2], NaN where absent
    mean = np.nanmean(pos.reshape(-1, 2), axis=0)  # [2]
    first_frame = rec.present.argmax(axis=0)  # [P]
    first = pos[first_frame, np.arange(len(rec.ped_ids))]  # [P, 2]
    moved = pos + ((s - 1.0) * (first - mean))[None]  # [F, P, 2]; NaN stays NaN
    return replace(rec, positions=moved.astype(np.float32))


def dilate_window(w: Window, s: float) -> Window:
    """``dilate`` for one training window (augmentation): every pedestrian is translated by
    (s - 1) * (its first observed position in the window - the mean of those first positions).
    Observed and future positions move together, so each person's own motion is kept."""
    if s == 1:
        return w
    first_tick = w.observed.argmax(axis=0)  # [P]
    first = w.obs[first_tick, np.arange(w.obs.shape[1])].astype(np.float64)  # [P, 2]
    shift = ((s - 1.0) * (first - first.mean(axis=0))).astype(np.float32)  # [P, 2]
    return replace(w, obs=w.obs + shift[None], future=w.future + shift[w.agents][None])


def scale_window(w: Window, f: float) -> Window:
    """Speed-scaling augmentation (issue 12, eth): the whole window, observed and future,
    scaled by ``f`` about the mean of its observed positions. Every speed and every distance is
    multiplied by f, so a model sees walkers f times as fast on the same time step (eth's
    annotations are about 0.67 s apart, not 0.4 s: its people look 1.6 times faster)."""
    if f == 1:
        return w
    centre = np.nanmean(w.obs.reshape(-1, 2).astype(np.float64), axis=0)  # [2]

    def scaled(x: np.ndarray) -> np.ndarray:
        return (centre + f * (x - centre)).astype(np.float32)

    return replace(w, obs=scaled(w.obs), future=scaled(w.future))


def split_files(root: Path, dataset: str, split: str) -> list[Path]:
    if dataset not in DATASETS:
        raise DataError(f"unknown dataset {dataset!r}; expected one of {', '.join(DATASETS)}")
    files = sorted((root / dataset / split).glob("*.txt"))
    if not files:
        raise DataError(f"no files in {root / dataset / split}")
    return files


def load_split(
    root: Path,
    datasets: str | list[str],
    split: str,
    exclude_scenes: tuple[str, ...] = (),
    only_scene: str | None = None,
) -> list[Recording]:
    """Recordings of a split; with several datasets, each distinct file once; without the files
    of ``exclude_scenes`` or, with ``only_scene``, only that scene's (SCENES).

    ``best.pt`` trains on the train splits of all five sets; the leave-one-out folds repeat files
    (zara1/train and zara2/train both hold crowds_zara03_train), so files are de-duplicated by name.
    """
    for scene in (*exclude_scenes, *([only_scene] if only_scene else [])):
        if scene not in SCENES:
            raise DataError(f"unknown scene {scene!r}; expected one of {', '.join(SCENES)}")
    names = [datasets] if isinstance(datasets, str) else list(datasets)
    seen: dict[str, Path] = {}
    for name in names:
        for f in split_files(root, name, split):
            # only a filter needs the place: files of another layout load as they are
            scene = scene_of(f.name) if exclude_scenes or only_scene else None
            if scene not in exclude_scenes and only_scene in (None, scene):
                seen.setdefault(f.name, f)
    if not seen:
        raise DataError(
            f"no {split} files of {names} are left (scenes {exclude_scenes or only_scene})"
        )
    return [read_recording(seen[k]) for k in sorted(seen)]


@dataclass(frozen=True)
class Window:
    """The scene at one decision tick, in world coordinates.

    obs:          [L, P, 2] float32, NaN where absent (P = everyone observed in the L ticks)
    observed:     [L, P] bool: hub context at each tick
    ped_ids:      [P] int
    agents:       [A] int index into P of the decoded agents
    agent_start:  [A] int in [0, L - min_obs]: first observed tick each agent is encoded from
    target:       [A] bool: present in every frame of the window (scored)
    future:       [pred_len, A, 2] float32, NaN where absent
    last_tick:    tick index of the last observed frame (seeds the noise)
    """

    recording: str
    first_frame: int
    obs: np.ndarray
    observed: np.ndarray
    ped_ids: np.ndarray
    agents: np.ndarray
    agent_start: np.ndarray
    target: np.ndarray
    future: np.ndarray
    last_tick: int

    @property
    def obs_len(self) -> int:
        return self.obs.shape[0]


def _run_length_at_end(present: np.ndarray) -> np.ndarray:
    """[L, P] bool -> [P] int: length of the run of True ending at the last row."""
    length = np.zeros(present.shape[1], dtype=np.int64)
    alive = np.ones(present.shape[1], dtype=bool)
    for row in present[::-1]:
        alive &= row
        length += alive
    return length


def make_window(
    rec: Recording,
    first: int,
    obs_len: int,
    pred_len: int,
    min_obs: int = 2,
    require_targets: int = 2,
) -> Window | None:
    """The window whose observed part starts at frame index ``first``, or None if it is not kept.

    Kept when at least ``require_targets`` pedestrians are present in all obs_len + pred_len
    frames and those frames are consecutive annotation steps (no frame-id jump).
    """
    seq_len = obs_len + pred_len
    frames = rec.frames[first : first + seq_len]
    if len(frames) < seq_len:
        return None
    present = rec.present[first : first + seq_len]
    full = present.all(axis=0)
    if full.sum() < require_targets:
        return None
    if np.any(np.diff(frames) != FRAME_STEP):
        # A target present in every frame across a jump would be a gap in its track; the files
        # have none (README), so this never triggers on them. Guard it anyway: ticks must be real.
        return None
    obs_present = present[:obs_len]
    in_view = obs_present.any(axis=0)
    ped_cols = np.flatnonzero(in_view)
    run = _run_length_at_end(obs_present[:, ped_cols])
    decoded = np.flatnonzero(run >= min_obs)
    start = obs_len - np.minimum(run[decoded], obs_len)
    return Window(
        recording=rec.name,
        first_frame=int(frames[0]),
        obs=rec.positions[first : first + obs_len, ped_cols],
        observed=obs_present[:, ped_cols],
        ped_ids=rec.ped_ids[ped_cols],
        agents=decoded,
        agent_start=start,
        target=full[ped_cols][decoded],
        future=rec.positions[first + obs_len : first + seq_len, ped_cols[decoded]],
        last_tick=int(frames[obs_len - 1] // FRAME_STEP),
    )


def windows(
    recordings: list[Recording],
    obs_len: int = 8,
    pred_len: int = 12,
    min_obs: int = 2,
    eval_obs_len: int | None = None,
) -> list[Window]:
    """Standard sliding windows (stride 1 over each file's unique frames).

    ``eval_obs_len`` < obs_len keeps the standard windows and targets (chosen with obs_len
    observed frames) but shows the model only the last ``eval_obs_len`` of them: ADE/FDE by
    observed length on the same agents.
    """
    out = []
    for rec in recordings:
        for first in range(len(rec.frames) - obs_len - pred_len + 1):
            w = make_window(rec, first, obs_len, pred_len, min_obs)
            if w is None:
                continue
            if eval_obs_len is not None and eval_obs_len < obs_len:
                w = truncate_history(w, eval_obs_len, min_obs)
            out.append(w)
    return out


def truncate_history(w: Window, keep: int, min_obs: int = 2) -> Window:
    """The same decision tick with only the last ``keep`` observed ticks."""
    cut = w.obs_len - keep
    observed = w.observed[cut:]
    ped_cols = np.flatnonzero(observed.any(axis=0))
    run = _run_length_at_end(observed[:, ped_cols])
    decoded = np.flatnonzero(run >= min_obs)
    # Agents decoded before stay decoded (they were observed at the last tick for >= min_obs
    # ticks, and keep >= min_obs), so the targets and their futures carry over in order.
    old_pos = {int(p): i for i, p in enumerate(w.agents)}
    new_to_old_ped = ped_cols
    order = [old_pos[int(new_to_old_ped[d])] for d in decoded]
    return Window(
        recording=w.recording,
        first_frame=w.first_frame + cut * FRAME_STEP,
        obs=w.obs[cut:, ped_cols],
        observed=observed[:, ped_cols],
        ped_ids=w.ped_ids[ped_cols],
        agents=decoded,
        agent_start=keep - np.minimum(run[decoded], keep),
        target=w.target[order],
        future=w.future[:, order],
        last_tick=w.last_tick,
    )


def training_windows(
    recordings: list[Recording], obs_len: int, pred_len: int, min_obs: int = 2
) -> list[Window]:
    """Windows for one observed length: targets are present in all obs_len + pred_len frames."""
    return windows(recordings, obs_len=obs_len, pred_len=pred_len, min_obs=min_obs)
