"""``keyservo check driver``: the conformance check an arm driver (robot_sim or a real one) must pass.

The check joins the rig, commands small velocities on the profile's active joints over ``servo/command``
and reads ``robot/state``. Each rule below is one row of the table, with the figure it measured:

* ``robot/status`` says ``ready`` (the check waits up to ``ready_s`` for a driver that first moves its arm to
  its start pose, and commands nothing before);
* ``robot/state`` arrives at ``rate_hz`` (within ``rate_tol``), every message decodes, and it names
  every joint of the profile;
* **responds**: from rest, some active joint has moved more than ``still_rad`` within ``respond_s`` of the
  first command of every motion (the row quotes the slowest);
* **follow**, one row per active joint: all active joints at once, at distinct speeds with alternating
  signs, named in reverse chain order (so a driver that maps by position, not by name, fails), then
  the reverse; the velocity fitted to ``q`` from ``settle_s`` after the arm began to move has the commanded
  sign and is within ``tolerance`` (relative) of it;
* **clip**: twice the velocity limit (``qdot_max``, the profile's unless given) moves each joint at the
  limit (within ``tolerance``), not faster;
* **watchdog**: after the last command every active joint's reported ``qdot`` is at most ``still_rad_s``
  within ``watchdog_s`` (0.3 s; the watchdog rule of docs/protocol.md, "Safety rules", is 0.25 s), and
  stays so; and again when refused (NaN) commands keep arriving after the last valid one, which must not
  count as commands;
* **refuse**: from rest, a command with a NaN, an inf, an unknown joint name or one velocity too few
  (the other joints asking for motion) moves no joint more than ``still_rad``, and ``robot/state``
  keeps coming.

Times are the driver's ``robot`` stamp, put on the checker's clock by the smallest delay seen (so a
descheduled checker does not delay them), else the time the state arrived. Each motion runs for its length
after the arm began to move, so a late start (a loaded machine, a slow route) does not read as a slow arm;
a motion during which the check's own commands paused for more than ``STALL_S`` (long enough for the
driver's watchdog to stop the arm) measured the check's machine, not the driver, and is undone and run
again, up to ``TRIES`` times. The check moves the arm (at
most about 0.2 rad per joint at the default limit of 0.5 rad/s) and ends near where it started: every
motion is followed by its reverse. It refuses to run while a servo is alive on the rig.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from common import keys
from common.messages import JointCommand, JointState, MessageError, RobotStatus
from common.profiles import Profile, get_profile
from common.service import add_service_args, options_from_args
from common.settings import ArgumentParser, add_settings_args, settings_from_namespace
from common.zenoh_session import LinkError, ZenohSettings, open_session


def _robot_sim_state_hz() -> float:
    """robot_sim's ``state_hz`` default: the rate a driver built from its template advertises."""
    from services.robot_sim.stage import RobotSimSettings

    return next(f.default for f in dataclasses.fields(RobotSimSettings) if f.name == "state_hz")


class DriverCheckError(RuntimeError):
    """The check cannot run: no driver answers, or another process commands the arm."""


STALL_S = 0.1      # a longer pause between the check's own commands voids the motion it fell in
TRIES = 3          # runs of a motion whose check paused, before its figures stand as measured
REST_STATES = 3    # states in a row with every active joint still: the arm is at rest
REST_WAIT_S = 2.0  # the longest wait for rest after a zero command, s


def _opt(default, text: str):
    return field(default=default, metadata={"help": text})


@dataclass
class DriverCheckSettings:
    profile: str = _opt("panda-3j5kp", "rig profile: its joints are checked")
    rate_hz: float = _opt(0.0, "the driver's advertised robot/state rate; 0 = robot_sim's state_hz")
    rate_tol: float = _opt(0.1, "relative tolerance on the rate")
    qdot_max: float | None = _opt(None, "the driver's velocity limit, rad/s (default: the profile's)")
    speed: float = _opt(0.1, "rad/s, the slowest follow velocity (at most half the limit)")
    tolerance: float = _opt(0.15, "relative tolerance on followed and clipped velocities")
    settle_s: float = _opt(0.15, "skipped after the arm began to move, before the velocity fit")
    move_s: float = _opt(0.4, "duration of each follow motion after the arm began to move, s")
    respond_s: float = _opt(0.5, "the arm begins to move within this long of a motion's first command, s")
    watchdog_s: float = _opt(0.3, "zero velocity at most this long after the last command, s")
    still_rad_s: float = _opt(0.01, "|qdot| at or below this counts as zero, rad/s")
    still_rad: float = _opt(2e-3, "a refused command moves no joint more than this, rad")
    command_hz: float = _opt(50.0, "rate of the check's commands")
    wait_s: float = _opt(10.0, "how long to wait for the first robot/state, s")
    ready_s: float = _opt(120.0, "how long to wait for robot/status to say ready (a driver moving its arm to its "
                                 "start pose), s")

    def __post_init__(self) -> None:
        prof = get_profile(self.profile)
        if self.rate_hz == 0.0:
            self.rate_hz = _robot_sim_state_hz()
        if self.qdot_max is None:
            self.qdot_max = prof.qdot_max
        positive = ("rate_hz", "rate_tol", "qdot_max", "speed", "tolerance", "settle_s", "move_s", "respond_s",
                    "watchdog_s", "still_rad_s", "still_rad", "command_hz", "wait_s", "ready_s")
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"--{name.replace('_', '-')} must be a positive number, got {v}")
        if self.settle_s >= self.move_s - 0.1:
            raise ValueError(f"--move-s ({self.move_s}) must exceed --settle-s ({self.settle_s}) by 0.1 s or more")


@dataclass
class Row:
    check: str
    passed: bool
    measured: str
    expected: str


@dataclass
class _State:
    t: float                    # checker-monotonic seconds (see StateLog.snapshot)
    recv: float
    stamp: float | None         # the driver's robot stamp, wall-clock seconds
    msg: JointState | None      # None: did not decode


class StateLog:
    """Every ``robot/state`` sample, as it arrives (Zenoh's thread)."""

    def __init__(self) -> None:
        self._lock = threading.Condition()
        self._states: list[_State] = []
        self._errors: list[str] = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        recv = time.monotonic()
        try:
            msg = JointState.decode(sample.payload.to_bytes())
        except MessageError as exc:
            msg = None
            with self._lock:
                self._errors.append(str(exc))
        stamp = msg.stamps.get("robot") if msg is not None else None
        with self._lock:
            self._states.append(_State(recv, recv, None if stamp is None else stamp / 1e9, msg))
            self._lock.notify_all()

    def wait_for(self, predicate, timeout_s: float) -> bool:
        """Block until ``predicate(states)`` holds for the states so far (as they arrived), or ``timeout_s``."""
        with self._lock:
            return self._lock.wait_for(lambda: predicate(self._states), timeout_s)

    def wait_first(self, timeout_s: float) -> bool:
        with self._lock:
            return self._lock.wait_for(lambda: any(s.msg for s in self._states), timeout_s)

    def snapshot(self) -> list[_State]:
        """The states so far, their times on the checker's clock (driver stamps shifted by the least delay)."""
        with self._lock:
            states = list(self._states)
        stamped = [s for s in states if s.stamp is not None]
        if not stamped:
            return states
        shift = min(s.recv - s.stamp for s in stamped)
        return [s if s.stamp is None else dataclasses.replace(s, t=s.stamp + shift) for s in states]

    @property
    def errors(self) -> list[str]:
        with self._lock:
            return list(self._errors)


class StatusLog:
    """The newest ``robot/status`` (Zenoh's thread); :meth:`wait_ready` blocks until it says ready."""

    def __init__(self) -> None:
        self._lock = threading.Condition()
        self.status: RobotStatus | None = None
        self.seen: list[str] = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            st = RobotStatus.decode(sample.payload.to_bytes())
        except MessageError:
            return
        with self._lock:
            self.status = st
            if not self.seen or self.seen[-1] != st.state:
                self.seen.append(st.state)
            self._lock.notify_all()

    def wait_ready(self, timeout_s: float) -> RobotStatus | None:
        """The first status that says ready (or moving) within ``timeout_s``; else the newest (None: none came)."""
        with self._lock:
            self._lock.wait_for(lambda: self.status is not None and self.status.state in ("ready", "moving"),
                                timeout_s)
            return self.status


@dataclass
class _Window:
    t0: float                   # the first command's put (checker-monotonic s)
    t1: float                   # the last command's put
    onset: float | None = None  # the first state with an active joint moved more than still_rad (None: none)
    stall: float = 0.0          # the longest pause between the check's own puts, s
    tries: int = 1


@dataclass
class DriverCheck:
    """Runs the checks on an open session; :meth:`run` returns the table's rows."""

    session: zenoh.Session
    settings: DriverCheckSettings
    rig: str = keys.DEFAULT_RIG
    profile: Profile = field(init=False)
    log: StateLog = field(init=False, default_factory=StateLog)
    status: StatusLog = field(init=False, default_factory=StatusLog)

    def __post_init__(self) -> None:
        self.profile = get_profile(self.settings.profile)
        self._seq = 0
        self._sub = self.session.declare_subscriber(keys.key(self.rig, keys.ROBOT_STATE), self.log.on_sample)
        self._status_sub = self.session.declare_subscriber(keys.key(self.rig, keys.ROBOT_STATUS),
                                                           self.status.on_sample)
        self._pub = self.session.declare_publisher(keys.key(self.rig, keys.SERVO_COMMAND))
        self._index: list[int] = []

    def close(self) -> None:
        for res in (self._sub, self._status_sub, self._pub):
            res.undeclare()

    # ---- commands
    def _put(self, names: list[str], qdot: np.ndarray | list[float]) -> float:
        self._seq += 1
        cmd = JointCommand(seq=self._seq, names=list(names), qdot=np.asarray(qdot, float))
        cmd.stamp("check")
        self._pub.put(cmd.encode())           # encode() does not validate: bad commands go out as built
        return time.monotonic()

    def _stream(self, names: list[str], qdot, seconds: float, *, from_onset: bool = False) -> _Window:
        """Send one command at ``command_hz`` for ``seconds`` (``from_onset``: for ``seconds`` after the arm
        began to move, or for ``respond_s`` if it does not); the window from the first to the last put."""
        s = self.settings
        period = 1.0 / s.command_hz
        q0 = self._q_before(time.monotonic()) if from_onset else None
        t0 = t_last = self._put(names, qdot)
        onset, stall = None, 0.0
        while True:
            if onset is None and q0 is not None:
                onset = self._moved_at(t0, q0)
            end = (t0 + seconds if not from_onset else t0 + s.respond_s if onset is None else onset + seconds)
            if (t_next := t_last + period) >= end:
                return _Window(t0, t_last, onset, stall)
            time.sleep(max(0.0, t_next - time.monotonic()))
            t_prev, t_last = t_last, self._put(names, qdot)
            stall = max(stall, t_last - t_prev)

    def _motion(self, names: list[str], qdot, seconds: float) -> _Window:
        """From rest: command ``qdot`` until the arm has moved for ``seconds`` (or for ``respond_s`` with no
        motion); a try in which the check paused for more than STALL_S is undone and run again."""
        for attempt in range(1, TRIES + 1):
            win = self._stream(names, qdot, seconds, from_onset=True)
            win.tries = attempt
            if win.stall <= STALL_S or attempt == TRIES:
                break
            self._stop()
            self._stream(names, -np.asarray(qdot, float), win.t1 - win.t0)
            self._stop()
        return win

    def _stop(self) -> None:
        """Command zero (a driver without a watchdog needs it) and wait, up to ``REST_WAIT_S``, until the arm
        is at rest: ``REST_STATES`` states in a row with every active joint's |qdot| at most ``still_rad_s``."""
        t_zero = self._stream(list(self.profile.active), np.zeros(len(self.profile.active)), 0.05).t1
        self.log.wait_for(lambda states: _at_rest(states, t_zero, self._index, self.settings.still_rad_s),
                          REST_WAIT_S)

    # ---- readings
    def _states(self, t0: float, t1: float) -> list[_State]:
        return [s for s in self.log.snapshot() if t0 <= s.t <= t1 and s.msg is not None]

    def _velocity(self, win: _Window) -> np.ndarray | None:
        """Active-joint velocities fitted to q from ``settle_s`` after the onset to the last command."""
        if win.onset is None:
            return None
        got = self._states(win.onset + self.settings.settle_s, win.t1)
        if len(got) < 3:
            return None
        t = np.array([s.t for s in got])
        q = np.array([s.msg.q[self._index] for s in got])
        return np.polyfit(t - t[0], q, 1)[0]

    def _moved_at(self, t0: float, q0: np.ndarray) -> float | None:
        """The time of the first state after ``t0`` with an active joint more than ``still_rad`` from ``q0``."""
        for st in self._states(t0, math.inf):
            if np.abs(st.msg.q[self._index] - q0).max() > self.settings.still_rad:
                return st.t
        return None

    def _q_before(self, t: float) -> np.ndarray | None:
        got = [s for s in self.log.snapshot() if s.t <= t and s.msg is not None]
        return got[-1].msg.q[self._index] if got else None

    # ---- the checks
    def run(self) -> list[Row]:
        s = self.settings
        if not self.log.wait_first(s.wait_s):
            raise DriverCheckError(f"no robot/state on {keys.key(self.rig, keys.ROBOT_STATE)} within {s.wait_s:g} s: "
                                   f"is the driver running, on rig {self.rig!r}, and connected to this endpoint?")
        servos = [r for r in self.session.liveliness().get(keys.alive(self.rig, "servo"), timeout=0.5) if r.ok]
        if servos:
            raise DriverCheckError(f"a servo is running on rig {self.rig!r} (alive/servo): stop it first, "
                                   "the check commands the arm itself")
        status_row = self._status_row(self.status.wait_ready(s.ready_s))
        if not status_row.passed:
            return [status_row]
        first = next(st.msg for st in self.log.snapshot() if st.msg is not None)
        names_row = self._names_row(first)
        missing = [j for j in self.profile.active if j not in first.names]
        if missing:
            return [status_row, names_row]
        self._index = [first.names.index(j) for j in self.profile.active]
        time.sleep(0.3)                      # the command route settles, and the rate window fills
        t_start = time.monotonic()
        self._motions: list[_Window] = []
        rows = self._follow_rows()
        rows.append(self._clip_row())
        rows.insert(0, self._respond_row())
        rows.append(self._watchdog_row(refused_after=False))
        rows.append(self._watchdog_row(refused_after=True))
        rows += self._refuse_rows()
        return [self._rate_row(t_start), names_row, self._decode_row(), status_row] + rows

    def _status_row(self, status: RobotStatus | None) -> Row:
        expected = f"ready within {self.settings.ready_s:g} s"
        if status is None:
            return Row("robot/status", False, f"none on {keys.key(self.rig, keys.ROBOT_STATUS)}", expected)
        ok = status.state in ("ready", "moving")
        return Row("robot/status", ok, f"{status.state}" + (f": {status.reason}" if status.reason else ""),
                   expected)

    def _names_row(self, first: JointState) -> Row:
        names = list(first.names)
        missing = [j for j in self.profile.joints if j not in names]
        doubled = sorted({n for n in names if names.count(n) > 1})
        ok = not missing and not doubled
        measured = (f"{len(names)} joints, all of the profile's" if ok else
                    f"missing {', '.join(missing)}" if missing else f"named twice: {', '.join(doubled)}")
        return Row("robot/state joint names", ok, measured, f"the {len(self.profile.joints)} joints of "
                   f"{self.profile.name}")

    def _rate_row(self, t0: float) -> Row:
        got = [st for st in self.log.snapshot() if st.recv >= t0 - 0.3]
        expected = f"{self.settings.rate_hz:g} Hz ±{self.settings.rate_tol:.0%}"
        if len(got) < 3:
            return Row("robot/state rate", False, f"{len(got)} messages", expected)
        span = got[-1].recv - got[0].recv
        rate = (len(got) - 1) / span
        gap = max(b.recv - a.recv for a, b in zip(got, got[1:]))
        ok = abs(rate / self.settings.rate_hz - 1.0) <= self.settings.rate_tol
        return Row("robot/state rate", ok, f"{rate:.1f} Hz over {span:.1f} s (longest gap {gap * 1e3:.0f} ms)",
                   expected)

    def _decode_row(self) -> Row:
        total, errors = len(self.log.snapshot()), self.log.errors
        return Row("robot/state decodes", not errors,
                   f"{len(errors)} of {total} bad" + (f" ({errors[0]})" if errors else ""), "every message valid")

    def _follow_speeds(self) -> np.ndarray:
        n, s = len(self.profile.active), self.settings
        base = min(s.speed, 0.5 * s.qdot_max)
        signs = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
        return signs * base * (1.0 + 0.5 * np.arange(n) / max(1, n - 1))

    def _follow_rows(self) -> list[Row]:
        s, active = self.settings, list(self.profile.active)
        v = self._follow_speeds()
        names, order = active[::-1], v[::-1]         # by name, not by position
        windows = []
        for sign in (1.0, -1.0):
            windows.append(self._motion(names, sign * order, s.move_s))
            self._stop()
        self._motions += windows
        measured = [self._velocity(win) for win in windows]
        rows = []
        for k, joint in enumerate(active):
            want = (v[k], -v[k])
            got = [None if m is None else float(m[k]) for m in measured]
            ok = all(g is not None and np.sign(g) == np.sign(w) and abs(g - w) <= s.tolerance * abs(w)
                     for g, w in zip(got, want))
            text = ", ".join(f"{w:+.3f}→" + (_missing(win) if g is None else f"{g:+.3f}")
                             for g, w, win in zip(got, want, windows))
            rows.append(Row(f"follow {joint}", ok, text + " rad/s", f"same sign, within {s.tolerance:.0%}"))
        return rows

    def _clip_row(self) -> Row:
        s, active = self.settings, list(self.profile.active)
        n = len(active)
        over = 2.0 * s.qdot_max * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
        windows = []
        for sign in (1.0, -1.0):
            windows.append(self._motion(active, sign * over, 0.2 + s.settle_s))
            self._stop()
        self._motions += windows
        measured = [self._velocity(win) for win in windows]
        expected = f"|v| = {s.qdot_max:g} rad/s within {s.tolerance:.0%} (the limit)"
        if any(m is None for m in measured):
            missing = next(win for win, m in zip(windows, measured) if m is None)
            return Row("clip above the limit", False, f"{_missing(missing)} while commanded", expected)
        speeds = np.abs(np.concatenate(measured))
        ok = bool(np.all(np.abs(speeds - s.qdot_max) <= s.tolerance * s.qdot_max))
        return Row("clip above the limit", ok, f"±{2 * s.qdot_max:g} asked: {speeds.min():.3f}..{speeds.max():.3f} "
                   "rad/s", expected)

    def _respond_row(self) -> Row:
        s = self.settings
        expected = f"moves within {s.respond_s:g} s of a motion's first command"
        late = [w for w in self._motions if w.onset is None]
        if late:
            return Row("responds", False, f"{len(late)} of {len(self._motions)} motions: no motion within "
                       f"{s.respond_s:g} s", expected)
        delays = [w.onset - w.t0 for w in self._motions]
        text = f"moved {min(delays) * 1e3:.0f}..{max(delays) * 1e3:.0f} ms after the first command"
        rerun = [w for w in self._motions if w.tries > 1]
        if rerun:
            text += f" ({len(rerun)} motions run again: the check itself paused)"
        return Row("responds", True, text, expected)

    def _watchdog_row(self, *, refused_after: bool) -> Row:
        s, active = self.settings, list(self.profile.active)
        check = "watchdog, refused commands after" if refused_after else "watchdog"
        v = self._follow_speeds()
        observe = s.watchdog_s + 0.3
        last = self._motion(active, v, 0.1 + s.settle_s).t1
        if refused_after:
            nan = np.full(len(active), np.nan)
            end = self._stream(active, nan, observe).t1
        else:
            time.sleep(observe)
            end = time.monotonic()
        self._stop()
        # Undo the motion, so that the arm ends where it started.
        self._motion(active, -v, 0.1 + s.settle_s)
        self._stop()
        expected = f"|qdot| ≤ {s.still_rad_s:g} rad/s within {s.watchdog_s:g} s of the last command"
        after = self._states(last, end)
        before = self._states(last - 0.05, last)
        if not before or np.abs(before[-1].msg.qdot[self._index]).max() <= s.still_rad_s:
            return Row(check, False, "the arm was not moving at the last command", expected)
        if not after:
            return Row(check, False, "no robot/state after the last command", expected)
        speeds = [float(np.abs(st.msg.qdot[self._index]).max()) for st in after]
        moving = [k for k, sp in enumerate(speeds) if sp > s.still_rad_s]
        if moving and moving[-1] == len(after) - 1:
            return Row(check, False, f"still {speeds[-1]:.3f} rad/s {after[-1].t - last:.2f} s after the last "
                       "command", expected)
        t_stop = after[moving[-1] + 1].t - last if moving else after[0].t - last
        return Row(check, t_stop <= s.watchdog_s, f"zero {t_stop:.3f} s after the last command", expected)

    def _refuse_rows(self) -> list[Row]:
        s, active = self.settings, list(self.profile.active)
        v = self._follow_speeds()
        bad_inf, bad_nan = v.copy(), v.copy()
        bad_nan[-1], bad_inf[-1] = np.nan, np.inf
        short = v[:-1] if len(v) > 1 else np.concatenate([v, v])
        cases = (("refuse NaN", active, bad_nan), ("refuse inf", active, bad_inf),
                 ("refuse unknown joint", [*active, "no_such_joint"], np.concatenate([v, [v[0]]])),
                 ("refuse wrong length", active, short))
        expected = f"no joint moves more than {s.still_rad:g} rad; robot/state goes on"
        rows = []
        for check, names, qdot in cases:
            q0 = self._q_before(time.monotonic())
            win = self._stream(names, qdot, 0.25)
            time.sleep(0.1)
            end = time.monotonic()
            self._stop()
            got = self._states(win.t0, end)
            period = 1.0 / s.rate_hz
            if q0 is None or len(got) < 0.5 * (end - win.t0) / period:
                rows.append(Row(check, False, f"{len(got)} robot/state messages in {end - win.t0:.2f} s", expected))
                continue
            moved = float(max(np.abs(st.msg.q[self._index] - q0).max() for st in got))
            rows.append(Row(check, moved <= s.still_rad, f"moved {moved:.4f} rad", expected))
        return rows


def _at_rest(states: list[_State], after: float, index: list[int], still: float) -> bool:
    """The last REST_STATES states arrived after ``after`` and show every joint of ``index`` still."""
    tail = states[-REST_STATES:]
    return (len(tail) == REST_STATES and tail[0].recv > after and
            all(st.msg is not None and np.abs(st.msg.qdot[index]).max() <= still for st in tail))


def _missing(win: _Window) -> str:
    return "no motion" if win.onset is None else "no states"


def format_table(rows: list[Row], title: str) -> str:
    w = max(len(r.check) for r in rows)
    m = max(len(r.measured) for r in rows)
    lines = [title, f"  {'check':<{w}}  result  {'measured':<{m}}  expected"]
    lines += [f"  {r.check:<{w}}  {'PASS' if r.passed else 'FAIL':<6}  {r.measured:<{m}}  {r.expected}" for r in rows]
    failed = [r.check for r in rows if not r.passed]
    lines.append(f"FAIL: {len(failed)} of {len(rows)} checks failed ({', '.join(failed)})" if failed
                 else f"PASS: all {len(rows)} checks")
    return "\n".join(lines)


def check_driver(zsettings: ZenohSettings, settings: DriverCheckSettings, rig: str = keys.DEFAULT_RIG) -> list[Row]:
    """Join the rig on ``zsettings`` and run every check; DriverCheckError when it cannot run.

    With ``--secure`` the check presents the ``servo`` certificate: it stands in for the servo, the one
    identity that may put ``servo/command``.
    """
    if zsettings.secure and not zsettings.identity:
        zsettings = dataclasses.replace(zsettings, identity="servo")
    try:
        session = open_session(zsettings)
    except LinkError as exc:
        raise DriverCheckError(str(exc)) from None
    with session:
        check = DriverCheck(session, settings, rig)
        try:
            return check.run()
        finally:
            check.close()


def main(argv: list[str] | None = None) -> int:
    """``keyservo check driver --profile P --connect EP``: exit 0 when every check passes, 1 when one fails."""
    prog = "keyservo check driver"
    parser = ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    add_service_args(parser)
    add_settings_args(parser, DriverCheckSettings)
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = parser.parse_args(argv)
    try:
        options = options_from_args(args)
        settings = settings_from_namespace(args, DriverCheckSettings)
    except ValueError as exc:
        parser.exit(2, f"{prog}: error: {exc}\n")
    try:
        rows = check_driver(options.zenoh, settings, options.rig)
    except DriverCheckError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    passed = all(r.passed for r in rows)
    if args.json:
        print(json.dumps({"profile": get_profile(settings.profile).name, "rig": options.rig, "passed": passed,
                          "rows": [dataclasses.asdict(r) for r in rows], "settings": dataclasses.asdict(settings)},
                         indent=2))
    else:
        where = ", ".join(options.zenoh.connect) or "the local network"
        print(format_table(rows, f"{prog}: {get_profile(settings.profile).name} on rig {options.rig} via {where}"))
    return 0 if passed else 1
