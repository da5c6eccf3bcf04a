"""The commands of docs/across-machines.md, run as written on loopback, converge.

The commands come from the one ``sh`` block of that page marked ``<!-- runnable: services -->`` (long-running
services, so not the plain ``<!-- runnable -->`` blocks, which run to completion). Only two things change: the
router's endpoints (``tcp/A:7447`` and ``tcp/0.0.0.0:7447``) become one free loopback endpoint, and the commands
run in a temporary folder, where ``goal.png`` is a rendered goal and ``run.mcap`` lands. Every command is its own
process, started in the page's order; an edit of the page that breaks one breaks this test.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from common import keys  # noqa: E402
from common.messages import JointState, MessageError, ServoStatus  # noqa: E402
from common.zenoh_session import ZenohSettings, free_port, loopback, open_session  # noqa: E402
from keyservo.evaluate.score import summarize  # noqa: E402
from keyservo.rig.pipeline import child_env  # noqa: E402
from sim.scene import Scene, SceneSettings, sample_goal  # noqa: E402

PAGE = Path(__file__).resolve().parents[1] / "docs" / "across-machines.md"
MARKER = "<!-- runnable: services -->"
ENDPOINTS = ("tcp/A:7447", "tcp/0.0.0.0:7447")
GOAL_SEED = 1
START_S = 90.0          # every service alive
GOAL_S = 60.0           # `keyservo goal` answered and exited
CONVERGE_S = 90.0       # servo/status says converged
# final_truth_error_px at the end: the servo stops at ‖e‖ ≤ converge_px (2 px) against the goal as the detector saw
# it, and the detector's own error on the goal picture and on the last frame (0.48 px mean a keypoint, about 1 px
# as a norm over the 5 control keypoints, each) adds to what the truth shows: 2 + 2 × 1 px.
TRUTH_TOL_PX = 4.0


def page_commands(text: str) -> list[str]:
    """The lines of the ```sh block right below the :data:`MARKER` line (comments and blank lines dropped)."""
    blocks = re.findall(rf"^{re.escape(MARKER)}\n```sh\n(.*?)^```", text, re.S | re.M)
    assert len(blocks) == 1, f"{PAGE.name} needs exactly one ```sh block right below {MARKER!r}, has {len(blocks)}"
    lines = [" ".join(shlex.split(ln, comments=True)) for ln in blocks[0].splitlines()]
    return [ln for ln in lines if ln]


def _keyservo() -> list[str]:
    """The installed ``keyservo`` command beside this Python, else the same entry point by module."""
    script = Path(sys.executable).with_name("keyservo")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "keyservo.cli"]


@dataclass
class Command:
    line: str                # as the page has it
    argv: list[str]          # as run
    proc: subprocess.Popen
    log: Path

    @property
    def service(self) -> str | None:
        """The service whose alive/<name> token says it started (None: router and goal)."""
        words = self.line.split()
        if words[1] == "run":
            return words[2]
        return "recorder" if words[1] == "record" else None

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-3000:]


def _start(line: str, endpoint: str, cwd: Path, n: int) -> Command:
    assert line.split()[0] == "keyservo", f"{PAGE.name} command does not start with keyservo: {line!r}"
    run = line
    for ep in ENDPOINTS:
        run = run.replace(ep, endpoint)
    argv = _keyservo() + shlex.split(run)[1:]
    log = cwd / f"{n:02d}-{line.split()[1]}.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(argv, cwd=cwd, stdout=out, stderr=subprocess.STDOUT, env=child_env())
    return Command(line, argv, proc, log)


def _truth_error(q: np.ndarray, q_goal: np.ndarray) -> float:
    """‖p_true(q) − p_true(q_goal)‖ over the control keypoints (px): summary.json's final_truth_error_px, which
    only a simulator can tell (the recording of the page's commands carries no goal truth)."""
    with Scene(SceneSettings(profile="panda-3j5kp", markers=False)) as scene:
        ctrl = list(scene.profile.control)
        scene.set_q(np.asarray(q_goal, float))
        goal = scene.truth()[ctrl].copy()
        scene.set_q(np.asarray(q, float))
        return float(np.linalg.norm(scene.truth()[ctrl] - goal))


def _render_goal(path: Path) -> np.ndarray:
    """Write the picture of the arm at a random reachable goal; returns the goal's configuration."""
    with Scene(SceneSettings(profile="panda-3j5kp", markers=False)) as scene:
        q = sample_goal(scene, np.random.default_rng(GOAL_SEED))
        scene.set_q(q)
        assert cv2.imwrite(str(path), scene.render())
    return q


def _failed(cmd: Command, what: str) -> str:
    return f"{PAGE.name} command failed {what}: {cmd.line}\n(ran {shlex.join(cmd.argv)}; log {cmd.log})\n{cmd.tail()}"


def _check_running(cmds: list[Command]) -> None:
    for c in cmds:
        code = c.proc.poll()
        assert code is None, _failed(c, f"to start (exited with code {code})")


def _stop(cmds: list[Command]) -> None:
    """SIGINT in reverse order, the recorder last (it takes the others' last messages)."""
    alive = [c for c in reversed(cmds) if c.proc.poll() is None]
    for group in ([c for c in alive if c.service != "recorder"], [c for c in alive if c.service == "recorder"]):
        for c in group:
            c.proc.send_signal(signal.SIGINT)
        for c in group:
            try:
                c.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                c.proc.kill()
                c.proc.wait()


def test_the_across_machines_commands_converge_as_written(tmp_path: Path) -> None:
    lines = page_commands(PAGE.read_text())
    assert [ln.split()[1] for ln in lines[:1] + lines[-1:]] == ["router", "goal"], lines
    assert all(any(ep in ln for ep in ENDPOINTS) for ln in lines), "a command does not name the router endpoint"
    q_goal = _render_goal(tmp_path / "goal.png")
    endpoint = loopback(free_port())
    cmds: list[Command] = []
    statuses: list[ServoStatus] = []
    state: list[JointState] = []
    lock = threading.Lock()

    def on_status(sample) -> None:
        try:
            st = ServoStatus.decode(sample.payload.to_bytes())
        except MessageError:
            return
        with lock:
            statuses.append(st)

    def on_state(sample) -> None:
        try:
            st = JointState.decode(sample.payload.to_bytes())
        except MessageError:
            return
        with lock:
            state[:] = [st]

    try:
        router = _start(lines[0], endpoint, tmp_path, 0)
        cmds.append(router)
        deadline = time.monotonic() + 20
        while "listening on" not in router.log.read_text(errors="replace"):
            _check_running(cmds)
            assert time.monotonic() < deadline, _failed(router, "to listen within 20 s")
            time.sleep(0.1)
        with open_session(ZenohSettings(mode="client", connect=(endpoint,))) as session:
            subs = [session.declare_subscriber(keys.key(keys.DEFAULT_RIG, keys.SERVO_STATUS), on_status),
                    session.declare_subscriber(keys.key(keys.DEFAULT_RIG, keys.ROBOT_STATE), on_state)]
            for n, line in enumerate(lines[1:-1], start=1):
                cmds.append(_start(line, endpoint, tmp_path, n))
            deadline = time.monotonic() + START_S
            while True:
                _check_running(cmds)
                seen = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in
                        session.liveliness().get(keys.alive(keys.DEFAULT_RIG, "*"), timeout=1.0) if r.ok}
                late = [c for c in cmds if c.service and c.service not in seen]
                if not late:
                    break
                assert time.monotonic() < deadline, "\n".join(
                    _failed(c, f"to start (not alive within {START_S:g} s)") for c in late)
                time.sleep(0.5)

            goal = _start(lines[-1], endpoint, tmp_path, len(lines) - 1)
            cmds.append(goal)
            try:
                code = goal.proc.wait(timeout=GOAL_S)
            except subprocess.TimeoutExpired:
                raise AssertionError(_failed(goal, f"to finish within {GOAL_S:g} s")) from None
            assert code == 0, _failed(goal, f"with exit code {code}")

            deadline = time.monotonic() + CONVERGE_S
            while True:
                _check_running([c for c in cmds if c is not goal])
                with lock:
                    done = any(st.phase == "converged" for st in statuses)
                if done or time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            time.sleep(1.5)                  # converged for a while, for the recording's score
            for sub in subs:
                sub.undeclare()
    finally:
        _stop(cmds)
    with lock:
        phases = [st.phase for st in statuses]
        last = statuses[-1] if statuses else None
        final = state[-1] if state else None
    assert last is not None, "no servo/status at all"
    assert "converged" in phases, (
        f"not converged {CONVERGE_S:g} s after the goal: last phase {last.phase}, ‖e‖ {last.error_px:.1f} px"
        f"{', reason ' + last.reason if last.reason else ''}; phases seen {sorted(set(phases))}")
    assert final is not None, "no robot/state at all"
    truth_err = _truth_error(final.q, q_goal)
    print(f"{PAGE.name} commands: final truth error {truth_err:.2f} px")
    assert truth_err <= TRUTH_TOL_PX, f"converged in the image but {truth_err:.2f} px from the goal's true keypoints"
    summary = summarize(tmp_path / "run.mcap")
    assert summary["converged"], f"run.mcap scores as not converged: final_error_px {summary['final_error_px']}"
    assert summary["frames"] > 0 and os.path.getsize(tmp_path / "run.mcap") > 0
