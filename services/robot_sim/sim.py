"""The simulated arm's physics: MuJoCo dynamics under a joint-velocity servo (no Zenoh here).

Model: the profile's scene (:func:`sim.scene.build_spec`, plates off), gravity on, the MJCF's
joint damping and friction replaced by a small armature, contacts (self and floor) and joint
limits live, semi-implicit Euler at ``physics_hz``.

Servo (an ideal joint controller, computed torque; torques are not limited). Each step ``n``,
with ``v`` the commanded velocity (zero for inactive joints), ``r`` a position reference that
integrates it, ``q``/``q̇`` the joint state, ``M(q)`` the joint-space inertia and ``c(q, q̇)`` the
Coriolis, centrifugal and gravity forces::

    u   = α/Δt² · (r − q) + β/Δt · (v − q̇)
    τ   = M(q) u + c(q, q̇)                     (applied as qfrc_applied)
    r  ← clip(r + Δt v, range ∓ limit_margin), kept within ±max_lead of q

``τ`` cancels the arm's own dynamics, so every joint's tracking error ``e = r − q`` obeys the same
decoupled discrete law. With ``α = (1 − p)²`` and ``β = 1 − p²`` both poles of that law sit at
``p = exp(−ω Δt)`` (``ω`` = ``servo_omega``): a constant command moves the joint at exactly ``v``,
inactive joints hold their start position, and when ``v`` drops to zero the velocity dies like
``(ω t) e^{−ω t}`` (below 1e-5 rad/s 50 ms after a 0.5 rad/s motion for ω = 300 rad/s). The
reference never passes a joint limit and is leashed to the joint, so a blocked joint (contact)
meets a bounded push, not a growing one.

Watchdog: ``watchdog_s`` after the last command, ``v`` drops to zero.

Time: :meth:`ArmSim.advance` takes a wall-clock time (for example ``time.monotonic()``); the first
call (or command) fixes the origin, later calls step the physics until simulated time has caught
up with it (at most ``max_catchup_s`` per call; a longer stall skips time).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import mujoco
import numpy as np

from common.profiles import Profile, get_profile
from common.settings import SettingsError
from sim.model import joint_addresses
from sim.scene import SceneSettings, build_spec, joint_range


class SimError(SettingsError):
    """Bad physics settings or start configuration."""


class CommandError(ValueError):
    """A joint command that names a joint the servo may not drive, or has bad values."""


@dataclass
class SimSettings:
    physics_hz: float = 500.0
    watchdog_s: float = 0.25            # zero velocity when no command came for this long
    qdot_max: float | None = None       # rad/s per joint; None = the profile's
    servo_omega: float = 300.0          # rad/s: the servo's (double) pole, p = exp(-omega / physics_hz)
    armature: float = 0.1               # kg m², added to every arm joint
    limit_margin: float = 0.01          # rad: the position reference stops this far inside each limit
    max_lead: float = 0.05              # rad: how far the reference may run ahead of a blocked joint
    max_catchup_s: float = 0.5          # one advance() simulates at most this; a longer stall skips time

    def __post_init__(self) -> None:
        if not (math.isfinite(self.physics_hz) and self.physics_hz >= 500.0):
            raise SimError(f"physics_hz must be at least 500 (Hz), got {self.physics_hz}")
        if not (math.isfinite(self.watchdog_s) and self.watchdog_s > 0):
            raise SimError(f"watchdog_s must be a positive number of seconds, got {self.watchdog_s}")
        if self.qdot_max is not None and not (math.isfinite(self.qdot_max) and self.qdot_max > 0):
            raise SimError(f"qdot_max must be positive (rad/s) or None for the profile's, got {self.qdot_max}")
        if not (0 < self.servo_omega <= 2.0 * self.physics_hz):
            raise SimError(f"servo_omega must be in (0, 2 * physics_hz] rad/s, got {self.servo_omega}")
        if self.armature < 0 or self.limit_margin < 0 or self.max_lead <= 0 or self.max_catchup_s <= 0:
            raise SimError("armature and limit_margin must be >= 0, max_lead and max_catchup_s > 0")


class ArmSim:
    """The arm: joint-velocity commands in, joint positions and velocities out.

    Thread-safe: :meth:`command` may come from a subscriber thread while another thread calls
    :meth:`advance`.
    """

    def __init__(self, profile: Profile | str, settings: SimSettings | None = None, *,
                 q0: np.ndarray | tuple[float, ...] | list[float] | None = None) -> None:
        self.profile = profile = get_profile(profile) if isinstance(profile, str) else profile
        self.settings = s = settings or SimSettings()
        self.qdot_max = float(s.qdot_max if s.qdot_max is not None else profile.qdot_max)
        spec = build_spec(SceneSettings(profile=profile.ref, markers=False))
        spec.option.timestep = 1.0 / s.physics_hz
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
        lo, hi = [], []
        for name in profile.joints:
            joint = spec.joint(name)
            if joint is None:
                raise SimError(f"profile {profile.name}: joint {name!r} is not in the model")
            joint.damping = joint.damping * 0.0   # a float before MuJoCo 4, a 3-vector since
            joint.frictionloss = 0.0
            joint.armature = s.armature
            limits = joint_range(spec, joint)             # None: the model leaves the joint unlimited
            lo.append(limits[0] + s.limit_margin if limits else -math.inf)
            hi.append(limits[1] - s.limit_margin if limits else math.inf)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr, self._dadr = joint_addresses(m, profile.joints)
        self._lo, self._hi = np.array(lo), np.array(hi)
        self._active = np.array(profile.active_index, np.intp)
        self._active_pos = {name: k for k, name in enumerate(profile.active)}

        dt = 1.0 / s.physics_hz
        p = math.exp(-s.servo_omega * dt)
        self._kp = (1.0 - p) ** 2 / dt ** 2
        self._kd = (1.0 - p * p) / dt
        self._dt = dt

        start = np.asarray(profile.home if q0 is None else q0, float)
        if start.shape != (len(profile.joints),) or not np.isfinite(start).all():
            raise SimError(f"q0 needs {len(profile.joints)} finite values ({', '.join(profile.joints)})")
        if ((start < self._lo) | (start > self._hi)).any():
            bad = [j for j, q, a, b in zip(profile.joints, start, self._lo, self._hi) if not a <= q <= b]
            raise SimError(f"q0 puts {', '.join(bad)} outside the joint range (less the {s.limit_margin} rad margin)")
        self.data.qpos[self._qadr] = start
        mujoco.mj_forward(m, self.data)

        self._lock = threading.Lock()
        self._ref = start.copy()                 # r, per joint of profile.joints
        self._vref = np.zeros(len(profile.joints))
        self._acc = np.zeros(m.nv)
        self._tau = np.zeros(m.nv)
        self._t0: float | None = None            # wall time of simulated time 0
        self._steps = 0
        self._t_cmd = -math.inf
        self._moving = False                     # a non-zero velocity reference is in force

    # ---- read-out
    @property
    def names(self) -> list[str]:
        return list(self.profile.joints)

    @property
    def q(self) -> np.ndarray:
        """Joint positions of ``profile.joints`` (rad, a copy)."""
        return self.data.qpos[self._qadr].copy()

    @property
    def qdot(self) -> np.ndarray:
        """Joint velocities of ``profile.joints`` (rad/s, a copy)."""
        return self.data.qvel[self._dadr].copy()

    @property
    def q_ref(self) -> np.ndarray:
        """The servo's position reference for ``profile.joints`` (rad, a copy)."""
        return self._ref.copy()

    @property
    def joint_range(self) -> tuple[np.ndarray, np.ndarray]:
        """The range the position reference keeps to, per joint of ``profile.joints`` (the joint's range less
        ``limit_margin``; copies)."""
        return self._lo.copy(), self._hi.copy()

    @property
    def sim_time(self) -> float:
        """Simulated seconds since the first advance() or command()."""
        return self._steps * self._dt

    # ---- input
    def command(self, names: list[str], qdot: np.ndarray | list[float], t: float) -> None:
        """Command velocities for the named active joints from wall time ``t`` on.

        Active joints not named are commanded zero. Each velocity is clipped to ``±qdot_max``.
        Raises :class:`CommandError` for an unknown, inactive or repeated joint, or bad values.
        """
        v = np.asarray(qdot, float)
        if v.shape != (len(names),) or not np.isfinite(v).all():
            raise CommandError(f"command needs one finite velocity per name ({len(names)}), got shape {v.shape}")
        bad = [n for n in names if n not in self._active_pos]
        if bad:
            raise CommandError(f"cannot drive {', '.join(map(repr, bad))}; profile {self.profile.name} drives "
                               f"only {', '.join(self.profile.active)}")
        if len(set(names)) != len(names):
            raise CommandError("a joint is named twice in one command")
        full = np.zeros(len(self.profile.joints))
        full[self._active[[self._active_pos[n] for n in names]]] = np.clip(v, -self.qdot_max, self.qdot_max)
        with self._lock:
            self._advance(t)
            self._vref = full
            self._t_cmd = t
            self._moving = bool(full.any())

    def advance(self, t: float) -> None:
        """Run the physics up to wall time ``t`` (the first call only sets the clock)."""
        with self._lock:
            self._advance(t)

    # ---- internals (lock held)
    def _run(self, n: int, vref: np.ndarray) -> None:
        m, d = self.model, self.data
        qadr, dadr, dt = self._qadr, self._dadr, self._dt
        lead = self.settings.max_lead
        for _ in range(n):
            mujoco.mj_step1(m, d)
            q, qd = d.qpos[qadr], d.qvel[dadr]
            r = self._ref
            v = np.where(((r >= self._hi) & (vref > 0)) | ((r <= self._lo) & (vref < 0)), 0.0, vref)
            self._acc[dadr] = self._kp * (r - q) + self._kd * (v - qd)
            mujoco.mj_mulM(m, d, self._tau, self._acc)
            d.qfrc_applied[:] = self._tau + d.qfrc_bias
            mujoco.mj_step2(m, d)
            np.clip(r + dt * v, self._lo, self._hi, out=r)
            np.clip(r, q - lead, q + lead, out=r)
        self._steps += n

    def _advance(self, t: float) -> None:
        hz = self.settings.physics_hz
        if self._t0 is None:
            self._t0 = t
            return
        n = math.floor((t - self._t0) * hz + 1e-9) - self._steps
        if n <= 0:
            return
        cap = max(1, round(self.settings.max_catchup_s * hz))
        if n > cap:                      # the caller stalled: skip the time we cannot catch up
            self._t0 += (n - cap) / hz
            n = cap
        if self._moving:
            deadline = math.ceil((self._t_cmd + self.settings.watchdog_s - self._t0) * hz - 1e-9)
            before = min(n, max(0, deadline - self._steps))
            self._run(before, self._vref)
            n -= before
            if n > 0:
                self._moving = False
                self._vref = np.zeros_like(self._vref)
        self._run(n, self._vref)
