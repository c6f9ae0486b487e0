"""A small social-force crowd (Helbing & Molnar 1995) to feed the daemon without a tracker.

Groups of 2-5 people enter a walled plaza from one side and cross to the opposite one; each
person is driven toward its goal and pushed away from the others and from the walls. Whoever
reaches its goal leaves, and new groups enter, so track ids come and go as with a real tracker.

Forces are per unit mass (m/s^2), for person i at x_i with velocity v_i:
* driving:   (v0_i e_i - v_i) / tau,  e_i the unit vector to the goal, tau the relaxation time;
* people:    -grad of the potential A exp((2 r - b_ij) / B), b_ij the semi-minor axis of an
  ellipse around j stretched along the relative velocity (see ``_people_force``), weighted by
  1 for people in i's field of view and c behind it (HM95's anisotropy);
* walls:     -grad of A_w exp(-d_iw / B_w), d_iw the distance to the wall;
* a small random force, which breaks the symmetry of exact head-on encounters.
Velocities are capped at 1.3 v0 (Helbing's v_max) and integrated with semi-implicit Euler.

numpy only: the demo, tests and trackers import this without torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Where a group enters; it walks to the opposite side.
_SIDES = ("west", "east", "south", "north")


@dataclass(frozen=True)
class SimConfig:
    width_m: float = 16.0
    height_m: float = 12.0
    walls: bool = True
    groups: int = 4  # groups on the plaza at once (refilled as they leave)
    group_size: tuple[int, int] = (2, 5)  # inclusive range
    speed_mps: float = 1.3  # preferred speed, mean ...
    speed_sd_mps: float = 0.2  # ... and spread between people
    relax_s: float = 0.5  # tau
    repulsion_m2ps2: float = 2.1  # A: strength of the potential (HM95's V0)
    repulsion_range_m: float = 0.3  # B: its range (HM95's sigma)
    body_radius_m: float = 0.2  # b is measured from the bodies' edges
    step_ahead_s: float = 2.0  # the ellipse stretches (v_j - v_i) * this ahead of j
    view_half_angle_deg: float = 100.0  # people outside the field of view ...
    anisotropy: float = 0.5  # ... push this much less (HM95's c)
    wall_repulsion_m2ps2: float = 10.0  # HM95's U0
    wall_range_m: float = 0.2  # HM95's R
    noise_mps2: float = 0.1
    spacing_m: float = 0.9  # between group members when they enter
    entry_margin_m: float = 0.6  # how far inside the edge people appear
    goal_radius_m: float = 0.6  # this close to the goal counts as arrived
    spawn_gap_s: float = 1.5  # at least this long between two entering groups
    max_life_s: float = 60.0  # someone still walking after this is removed (stuck)
    warmup_s: float = 4.0  # simulated before the first frame: a busy plaza at t=0
    step_s: float = 0.05  # internal integration step

    def __post_init__(self):
        lo, hi = self.group_size
        if not 1 <= lo <= hi:
            raise ValueError(
                f"group_size must be (lo, hi) with 1 <= lo <= hi, got {self.group_size}"
            )
        if self.width_m < 4 or self.height_m < 4 or self.step_s <= 0 or self.groups < 1:
            raise ValueError(f"invalid sim config {self}")


@dataclass
class Person:
    track_id: int
    group: int
    goal: np.ndarray  # [2] m
    speed_mps: float
    born_s: float


@dataclass
class SimStats:
    spawned: int = 0
    reached: int = 0  # left through their goal
    removed: int = 0  # stuck past max_life_s
    min_distance_m: float = float("inf")  # closest approach of two people, over all steps


class Crowd:
    """The plaza and everyone on it; ``frames`` advances it and yields what a tracker would see."""

    def __init__(self, cfg: SimConfig | None = None, seed: int = 0):
        self.cfg = cfg or SimConfig()
        self.rng = np.random.default_rng(seed)
        self.people: list[Person] = []
        self.pos = np.zeros((0, 2))  # [N, 2] m, rows in the order of self.people
        self.vel = np.zeros((0, 2))  # [N, 2] m/s
        self.steps = 0  # internal steps taken; time = steps * step_s
        self._warmup_steps = round(self.cfg.warmup_s / self.cfg.step_s)
        self.stats = SimStats()
        self._next_id = 1
        self._next_group = 0
        self._next_spawn_s = 0.0
        for _ in range(self._warmup_steps):
            self.step()

    @property
    def time_s(self) -> float:
        return self.steps * self.cfg.step_s

    # ---- what a tracker sees ------------------------------------------------------------

    def snapshot(self) -> tuple[float, list[int], np.ndarray]:
        """-> (stamp_s, ids [N], xy [N, 2]); stamps count from the end of the warm-up."""
        stamp = round((self.steps - self._warmup_steps) * self.cfg.step_s, 9)
        return stamp, [p.track_id for p in self.people], self.pos.copy()

    def frames(self, duration_s: float, rate_hz: float = 10.0):
        """Yield (stamp_s, ids, xy [N, 2]) every 1/rate_hz s of simulated time for duration_s.

        The first frame is the current state; a second call continues where the first stopped.
        rate_hz must be a whole number of internal steps per frame (10 Hz = 2 steps of 0.05 s).
        """
        per_frame = 1.0 / (rate_hz * self.cfg.step_s)
        steps = round(per_frame)
        if rate_hz <= 0 or steps < 1 or abs(per_frame - steps) > 1e-6:
            raise ValueError(
                f"rate_hz={rate_hz}: a frame must be a whole number of {self.cfg.step_s} s steps"
            )
        for _ in range(round(duration_s * rate_hz)):
            yield self.snapshot()
            for _ in range(steps):
                self.step()

    # ---- dynamics -----------------------------------------------------------------------

    def step(self) -> None:
        cfg = self.cfg
        self._spawn()
        n = len(self.people)
        if n:
            goals = np.array([p.goal for p in self.people])
            v0 = np.array([p.speed_mps for p in self.people])
            to_goal = goals - self.pos
            e = to_goal / np.maximum(np.linalg.norm(to_goal, axis=1, keepdims=True), 1e-9)
            force = (v0[:, None] * e - self.vel) / cfg.relax_s
            force += self._people_force(e)
            if cfg.walls:
                force += self._wall_force()
            force += self.rng.normal(0.0, cfg.noise_mps2, size=(n, 2))
            self.vel = self.vel + cfg.step_s * force
            speed = np.linalg.norm(self.vel, axis=1, keepdims=True)
            cap = 1.3 * v0[:, None]
            self.vel = np.where(speed > cap, self.vel * cap / np.maximum(speed, 1e-9), self.vel)
            self.pos = self.pos + cfg.step_s * self.vel
        self.steps += 1
        self._leave()
        if len(self.people) > 1:
            d = self._distances()
            self.stats.min_distance_m = min(self.stats.min_distance_m, float(d.min()))

    def _distances(self) -> np.ndarray:
        diff = self.pos[:, None] - self.pos[None]
        d = np.linalg.norm(diff, axis=-1)
        np.fill_diagonal(d, np.inf)
        return d

    def _people_force(self, e: np.ndarray) -> np.ndarray:
        """e [N, 2] desired directions -> [N, 2] summed repulsion from everyone else.

        Helbing & Molnar's elliptical potential A exp((2 r - b) / B): the ellipse around j has
        foci x_j and x_j + s_ij. HM95 take s = v_j * step_ahead_s; we take the velocity relative
        to i (Johansson et al. 2007), so two people walking toward each other start to step
        aside meters before they meet, while a group walking abreast barely pushes itself apart.
        With j's own velocity, head-on pairs came within 0.01 m here. Force = -grad V =
        (A / B) exp((2 r - b) / B) grad b.
        """
        cfg = self.cfg
        r = self.pos[:, None] - self.pos[None]  # [N, N, 2] from j to i
        s = (self.vel[None] - self.vel[:, None]) * cfg.step_ahead_s  # [N, N, 2] v_j - v_i
        s_len = np.linalg.norm(s, axis=-1)  # [N, N]
        rs = r - s
        d, d_s = np.linalg.norm(r, axis=-1), np.linalg.norm(rs, axis=-1)  # [N, N]
        others = ~np.eye(len(d), dtype=bool)
        b = 0.5 * np.sqrt(np.maximum((d + d_s) ** 2 - s_len**2, 0.0))  # semi-minor axis
        b = np.maximum(b, 1e-3)
        grad_b = ((d + d_s) / (4 * b))[..., None] * (
            r / np.maximum(d, 1e-9)[..., None] + rs / np.maximum(d_s, 1e-9)[..., None]
        )
        magnitude = (
            cfg.repulsion_m2ps2
            / cfg.repulsion_range_m
            * np.exp((2 * cfg.body_radius_m - b) / cfg.repulsion_range_m)
        )
        magnitude = np.where(others, magnitude, 0.0)
        cos_phi = np.einsum("ik,ijk->ij", e, -r / np.maximum(d, 1e-9)[..., None])  # j ahead: > 0
        weight = np.where(
            cos_phi >= np.cos(np.deg2rad(cfg.view_half_angle_deg)), 1.0, cfg.anisotropy
        )
        return ((magnitude * weight)[..., None] * grad_b).sum(axis=1)

    def _wall_force(self) -> np.ndarray:
        cfg = self.cfg
        x, y = self.pos[:, 0], self.pos[:, 1]
        f = np.zeros_like(self.pos)
        a, b = cfg.wall_repulsion_m2ps2 / cfg.wall_range_m, cfg.wall_range_m
        f[:, 0] += a * np.exp(-x / b) - a * np.exp(-(cfg.width_m - x) / b)
        f[:, 1] += a * np.exp(-y / b) - a * np.exp(-(cfg.height_m - y) / b)
        return f

    # ---- entering and leaving -----------------------------------------------------------

    def _groups_on_plaza(self) -> int:
        return len({p.group for p in self.people})

    def _spawn(self) -> None:
        cfg = self.cfg
        while self._groups_on_plaza() < cfg.groups and self.time_s >= self._next_spawn_s:
            if not self._try_spawn_group():
                return  # the entries are crowded: try again next step
            # The initial groups all enter at once; later ones one at a time.
            if self.time_s > 0:
                self._next_spawn_s = self.time_s + cfg.spawn_gap_s

    def _try_spawn_group(self, tries: int = 8) -> bool:
        cfg, rng = self.cfg, self.rng
        size = int(rng.integers(cfg.group_size[0], cfg.group_size[1] + 1))
        for _ in range(tries):
            side = _SIDES[int(rng.integers(len(_SIDES)))]
            start, goal, direction = self._entry(side, size)
            if (
                len(self.pos)
                and np.min(np.linalg.norm(start[:, None] - self.pos[None], axis=-1))
                < 2 * cfg.spacing_m
            ):
                continue
            speed = rng.normal(cfg.speed_mps, cfg.speed_sd_mps)
            speeds = np.clip(speed + rng.normal(0.0, 0.05, size), 0.7, 2.0)
            group = self._next_group
            self._next_group += 1
            for k in range(size):
                self.people.append(
                    Person(self._next_id, group, goal[k], float(speeds[k]), self.time_s)
                )
                self._next_id += 1
            self.pos = np.concatenate([self.pos, start])
            self.vel = np.concatenate([self.vel, 0.8 * speeds[:, None] * direction[None]])
            self.stats.spawned += size
            return True
        return False

    def _entry(self, side: str, size: int):
        """-> start [size, 2], goal [size, 2], walking direction [2] for a group entering at side.

        Members stand in rows of up to three across the walking direction; the goal keeps the
        formation, shifted sideways by a random amount so that groups also cross diagonally.
        """
        cfg, rng = self.cfg, self.rng
        along_len = cfg.height_m if side in ("west", "east") else cfg.width_m
        across_len = cfg.width_m if side in ("west", "east") else cfg.height_m
        row = np.arange(size) // 3  # 0 = front row
        col = np.arange(size) % 3 - (np.minimum(size - 3 * row, 3) - 1) / 2
        half = cfg.spacing_m * 1.5 + 1.0
        lateral_start = rng.uniform(half, along_len - half)
        lateral_goal = np.clip(
            lateral_start + rng.uniform(-0.35, 0.35) * along_len, half, along_len - half
        )
        lateral = col * cfg.spacing_m
        depth_start = cfg.entry_margin_m + (row.max() - row) * cfg.spacing_m
        depth_goal = across_len - cfg.entry_margin_m - 0.4 - row * cfg.spacing_m
        start = np.stack([depth_start, lateral_start + lateral], axis=1)  # (across, along)
        goal = np.stack([depth_goal, lateral_goal + lateral], axis=1)
        direction = np.array([1.0, 0.0])
        if side in ("east", "north"):  # mirrored across
            start[:, 0] = across_len - start[:, 0]
            goal[:, 0] = across_len - goal[:, 0]
            direction = -direction
        if side in ("south", "north"):  # swap to (x, y)
            start, goal, direction = start[:, ::-1], goal[:, ::-1], direction[::-1]
        return np.ascontiguousarray(start), np.ascontiguousarray(goal), direction.copy()

    def _leave(self) -> None:
        if not self.people:
            return
        cfg = self.cfg
        goals = np.array([p.goal for p in self.people])
        arrived = np.linalg.norm(goals - self.pos, axis=1) < cfg.goal_radius_m
        stuck = np.array([self.time_s - p.born_s > cfg.max_life_s for p in self.people])
        self.stats.reached += int(arrived.sum())
        self.stats.removed += int((stuck & ~arrived).sum())
        keep = ~(arrived | stuck)
        if keep.all():
            return
        self.people = [p for p, k in zip(self.people, keep, strict=True) if k]
        self.pos, self.vel = self.pos[keep], self.vel[keep]


class WalkerScene:
    """N people on straight lines with a little jitter, as detection frames at 2.5 Hz."""

    def __init__(self, n: int, seed: int = 0, dt_s: float = 0.4):
        rng = np.random.default_rng(seed)
        self.n, self.dt_s, self.rng = n, dt_s, rng
        self.x0 = rng.uniform(0, 30, (n, 2))
        self.v = rng.uniform(-1.2, 1.2, (n, 2))

    def frame(self, k: int) -> tuple[float, list]:
        xy = (self.x0 + self.v * self.dt_s * k) % 60.0 + self.rng.normal(0, 0.02, (self.n, 2))
        return k * self.dt_s, [(i, float(x), float(y)) for i, (x, y) in enumerate(xy)]
