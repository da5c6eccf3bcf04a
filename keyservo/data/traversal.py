"""The paper's data-collection traversal: the velocity law, the boustrophedon sweeps, and each frame's state.

Each swept joint ``j`` with range ``M_j = high_j − low_j`` (the profile's goal box) moves at
``v_j = min(M_j / (res·dt), v_max)``, i.e. by ``δ_j = v_j·dt`` per step, so it needs
``n_j = ⌈M_j / δ_j⌉`` steps (``= res`` unless ``v_max`` binds). The steps of all swept joints form
a grid that a boustrophedon (lawnmower) path walks one joint step at a time: the last joint in the
chain sweeps fastest, and each digit reverses direction whenever the prefix of slower digits has an
odd index, so consecutive nodes always differ by one step of one joint. Phase I sweeps the planar
active joints (the others held at home); Phase II (rigs with an active joint in ``joints.out_of_plane``,
such as the Panda's joint 1) sweeps those too. The N frames are spread evenly along each phase's path and
interpolated between nodes, then jittered by ``U(−jitter, jitter)·δ_j`` from
``default_rng([seed, i, attempt])``. A state that collides (self or floor) or puts any plate corner
within ``margin_px`` of the image border is rejected and re-drawn at a path position moved by up
to ``attempt`` strides. Frame ``i``'s state is therefore a function of (profile, settings, seed, i,
N) only, which is what makes a datagen run resumable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from common.profiles import Profile
from keyservo.data.errors import DatagenError
from keyservo.data.labels import plate_quads

if TYPE_CHECKING:
    from keyservo.data.datagen import DatagenSettings

MAX_ATTEMPTS = 200                        # candidate states tried per frame before giving up
STEP_TOLERANCE = 1e-9                     # a range that is a whole number of steps up to rounding needs no extra step
MIN_RETRY_STRIDE = 1.0                    # a retry moves along the path by at least one node per attempt
STEP_DECIMALS = 6                         # rad decimals of the joint steps that meta.json records


def joint_speeds(ranges: np.ndarray, res: int, dt: float, v_max: float) -> np.ndarray:
    """The paper's velocity law ``v_j = min(M_j / (res·dt), v_max)`` (rad/s)."""
    return np.minimum(np.asarray(ranges, float) / (res * dt), v_max)


@dataclass(frozen=True)
class Sweep:
    """A boustrophedon over the box ``low..high`` of the joints at ``index`` (outer → inner)."""

    index: tuple[int, ...]       # positions in profile.joints, chain order (the last sweeps fastest)
    low: tuple[float, ...]
    high: tuple[float, ...]
    steps: tuple[int, ...]       # n_j intervals per joint

    @classmethod
    def build(cls, profile: Profile, joints: tuple[str, ...], res: int, dt: float, v_max: float) -> Sweep:
        pos = [profile.active.index(j) for j in joints]
        low = np.array([profile.goal_low[p] for p in pos])
        high = np.array([profile.goal_high[p] for p in pos])
        delta = joint_speeds(high - low, res, dt, v_max) * dt
        steps = np.ceil((high - low) / delta - STEP_TOLERANCE).astype(int)
        return cls(tuple(profile.joints.index(j) for j in joints), tuple(map(float, low)), tuple(map(float, high)),
                   tuple(int(n) for n in steps))

    @property
    def step(self) -> np.ndarray:
        """Joint increment of one grid step (rad), ``M_j / n_j <= v_j·dt``."""
        return (np.asarray(self.high) - np.asarray(self.low)) / np.asarray(self.steps)

    @property
    def nodes(self) -> int:
        return int(np.prod(np.asarray(self.steps) + 1))

    def node(self, k: int) -> np.ndarray:
        """Grid digits of path node ``k``: digit j counts up when the prefix index before it is even."""
        radix = np.asarray(self.steps) + 1
        digits = np.zeros(len(radix), int)
        for j in range(len(radix)):
            block = int(np.prod(radix[j + 1:]))
            prefix = k // (block * radix[j])         # index along the path of the slower digits
            a = (k // block) % radix[j]
            digits[j] = radix[j] - 1 - a if prefix % 2 else a
        return digits

    def point(self, s: float) -> np.ndarray:
        """Joint values at path parameter ``s`` in ``[0, nodes − 1]`` (linear between nodes)."""
        s = min(max(float(s), 0.0), self.nodes - 1.0)
        k = int(math.floor(s))
        a = self.node(k).astype(float)
        if k + 1 < self.nodes and s > k:
            a += (s - k) * (self.node(k + 1) - a)
        return np.asarray(self.low) + a * self.step


@dataclass(frozen=True)
class Traversal:
    """Phase I (and Phase II) sweeps, and where frame ``i`` of ``n_frames`` sits on them."""

    profile: Profile
    phases: tuple[Sweep, ...]
    n_frames: int
    seed: int
    jitter: float
    phase1_share: float

    @classmethod
    def build(cls, profile: Profile, s: DatagenSettings) -> Traversal:
        planar = tuple(j for j in profile.active if j not in profile.out_of_plane)
        if not planar:
            raise DatagenError(f"profile {profile.name} has no planar active joint to sweep in Phase I")
        phases = [Sweep.build(profile, planar, s.res, s.dt, s.v_max)]
        if len(planar) < len(profile.active):
            phases.append(Sweep.build(profile, profile.active, s.res, s.dt, s.v_max))
        return cls(profile, tuple(phases), s.frames, s.seed, s.jitter, s.phase1_share)

    @property
    def phase_frames(self) -> tuple[int, ...]:
        n = self.n_frames
        if len(self.phases) == 1 or n < 2:
            return (n,) + (0,) * (len(self.phases) - 1)
        n1 = min(max(round(n * self.phase1_share), 1), n - 1)
        return (n1, n - n1)

    def locate(self, i: int) -> tuple[int, float, float]:
        """(phase 0|1, path parameter s, stride between consecutive frames) of frame ``i``."""
        if not 0 <= i < self.n_frames:
            raise DatagenError(f"frame {i} is outside 0..{self.n_frames - 1}")
        start = 0
        for p, (sweep, n) in enumerate(zip(self.phases, self.phase_frames)):
            if i < start + n:
                stride = (sweep.nodes - 1) / max(n - 1, 1)
                return p, (i - start) * stride, stride
            start += n
        raise AssertionError("unreachable")  # pragma: no cover

    def candidate(self, i: int, attempt: int = 0) -> tuple[np.ndarray, int]:
        """(q over profile.joints, phase) of try ``attempt`` for frame ``i``; deterministic."""
        phase, s, stride = self.locate(i)
        sweep = self.phases[phase]
        rng = np.random.default_rng([self.seed, i, attempt])
        if attempt > 0:
            s += rng.uniform(-1.0, 1.0) * attempt * max(stride, MIN_RETRY_STRIDE)
        qs = sweep.point(s) + rng.uniform(-1.0, 1.0, len(sweep.index)) * self.jitter * sweep.step
        q = np.asarray(self.profile.home, float).copy()
        q[list(sweep.index)] = np.clip(qs, sweep.low, sweep.high)
        return q, phase + 1

    def describe(self) -> list[dict[str, Any]]:
        out = []
        for p, (sweep, n) in enumerate(zip(self.phases, self.phase_frames)):
            names = [self.profile.joints[k] for k in sweep.index]
            out.append({"phase": p + 1, "frames": n, "joints": names, "steps": list(sweep.steps),
                        "step_rad": np.round(sweep.step, STEP_DECIMALS).tolist(), "nodes": sweep.nodes})
        return out


def state_ok(scene: Any, margin_px: float) -> bool:
    """No contact, and every plate corner at least ``margin_px`` inside the image."""
    if scene.in_collision():
        return False
    uv = plate_quads(scene).reshape(-1, 2)
    w, h = scene.settings.width, scene.settings.height
    return bool(((uv[:, 0] >= margin_px) & (uv[:, 0] <= w - 1 - margin_px) &
                 (uv[:, 1] >= margin_px) & (uv[:, 1] <= h - 1 - margin_px)).all())


def find_state(scene: Any, traversal: Traversal, i: int, margin_px: float) -> tuple[np.ndarray, int, int]:
    """(q, phase, attempt) of the first valid candidate of frame ``i``; the scene is left in that state."""
    for attempt in range(MAX_ATTEMPTS):
        q, phase = traversal.candidate(i, attempt)
        scene.set_q(q)
        if state_ok(scene, margin_px):
            return q, phase, attempt
    raise DatagenError(f"frame {i}: no state without contact and with every plate inside the image in "
                       f"{MAX_ATTEMPTS} tries; lower --margin-px or check the profile's goal box")
