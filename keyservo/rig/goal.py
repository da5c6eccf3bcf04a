"""Goals the way a user sets them: a picture of the arm at the goal, put on ``goal/image``.

The running chain sees that picture the way it sees the arm: the inpainter, when it runs, treats it
per its policy, and ``detect`` answers on ``servo/goal`` with a ``Keypoints`` of kind ``goal`` whose
``seq`` is the goal frame's (``services.detect.stage`` states the rule). So ``keyservo up``,
``keyservo goal --image FILE`` and a user's script set goals the same way, and the goal is seen
with the chain's own weights and settings. A goal frame is republished until it is answered (and
by ``up`` until the servo has it); the servo ignores repeats. Keypoints put directly on
``servo/goal`` stay the contract for keypoint goals.

``random`` (sim only): sample a reachable configuration (``sim.scene.sample_goal``), render it
with the run's scene, and take the first sample in which the chain finds every control keypoint.
The configuration and the true keypoints are kept for scoring only, never published. A *moving*
occluder is left out of the goal picture (:func:`goal_shows_occluders`): a goal picture shows the arm.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import zenoh

from common import keys
from common.messages import Frame, Keypoints, MessageError
from common.profiles import Profile, get_profile
from common.settings import ArgumentParser
from common.zenoh_session import LinkError, add_zenoh_args, open_session, settings_from_args
from sim.scene import OCCLUDER_SETS, Scene, SceneSettings, sample_goal


class GoalError(ValueError):
    """No usable goal: an unreadable picture, no answer from detect, or a control keypoint not found."""


@dataclass
class Goal:
    image: np.ndarray
    q: np.ndarray | None = None       # sim only: the configuration (all joints)
    truth: np.ndarray | None = None   # sim only: (K, 2) true marker-centre projections
    seq: int = 0                      # the goal frame's seq, which detect's answer carries
    keypoints: Keypoints | None = None  # detect's answer (kind "goal"), once the chain has seen the goal

    def frame(self) -> Frame:
        return Frame(seq=self.seq, image=self.image, source="goal")


_seq_lock = threading.Lock()
_last_seq = 0


def new_goal_seq() -> int:
    """A fresh goal-frame seq: milliseconds since the epoch, strictly increasing within a process."""
    global _last_seq
    with _seq_lock:
        _last_seq = max(_last_seq + 1, time.time_ns() // 1_000_000)
        return _last_seq


def read_image(path: str | Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise GoalError(f"--image {path}: cannot read it as an image")
    return image


def image_goal(path: str | Path) -> Goal:
    return Goal(image=read_image(path), seq=new_goal_seq())


def goal_shows_occluders(settings: SceneSettings) -> bool:
    """Whether a rendered goal picture shows the scene's occluder set: a static set yes, a moving one no.

    A static occluder stands where it stood at goal time for the whole run, so the inpainter repaints it
    the same way in the goal and at the goal pose: what its repaint shifts, it shifts in both, and it
    cancels in e = p − p*. A moving occluder is somewhere else by the time the arm arrives; its repaint at
    goal time would be a bias of the goal alone, which no pose of the arm removes. The goal picture then
    still goes through the inpainter's policy, as the run's
    frames do. (Each moving set holds only moving occluders, so the whole set is left out.)
    """
    return not any(o.period_s > 0 for o in OCCLUDER_SETS[settings.occluder])


def random_goals(scene: Scene, seed: int, tries: int = 20) -> Iterator[Goal]:
    """Up to ``tries`` reachable goals, rendered in ``scene`` (without a moving occluder,
    :func:`goal_shows_occluders`); the same sequence for the same ``seed``."""
    rng = np.random.default_rng(seed)
    occluders = goal_shows_occluders(scene.settings)
    for _ in range(tries):
        q = sample_goal(scene, rng)
        scene.set_q(q)
        yield Goal(image=scene.render(occluders=occluders).copy(), q=q, truth=scene.truth().copy(),
                   seq=new_goal_seq())


def missing_control(profile: Profile, kp: Keypoints) -> list[int]:
    if len(kp.visible) != len(profile.markers):
        return list(profile.control)
    return [i for i in profile.control if not kp.visible[i]]


class GoalClient:
    """Puts goal frames on ``goal/image`` and collects detect's answers on ``servo/goal``, by seq."""

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self.rig = rig
        self._cond = threading.Condition()
        self._answers: dict[int, Keypoints] = {}
        self._pub = session.declare_publisher(keys.key(rig, keys.GOAL_IMAGE))
        self._sub = session.declare_subscriber(keys.key(rig, keys.SERVO_GOAL), self._on_answer)

    def _on_answer(self, sample: zenoh.Sample) -> None:
        try:
            kp = Keypoints.decode(sample.payload.to_bytes())
        except MessageError:
            return
        if kp.kind == "goal":
            with self._cond:
                self._answers[kp.seq] = kp
                self._cond.notify_all()

    def put(self, goal: Goal) -> None:
        frame = goal.frame()
        frame.stamp("goal")
        self._pub.put(frame.encode())

    def answer(self, seq: int) -> Keypoints | None:
        with self._cond:
            return self._answers.get(seq)

    def ask(self, goal: Goal, timeout_s: float = 15.0, period_s: float = 1.0) -> Keypoints:
        """Put ``goal`` every ``period_s`` until detect answers it; GoalError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.put(goal)
            until = min(deadline, time.monotonic() + period_s)
            with self._cond:
                while goal.seq not in self._answers and (left := until - time.monotonic()) > 0:
                    self._cond.wait(left)
                if goal.seq in self._answers:
                    return self._answers[goal.seq]
            if time.monotonic() >= deadline:
                raise GoalError(f"no answer on servo/goal {timeout_s:g} s after putting the goal on goal/image: "
                                f"is detect running on rig {self.rig!r}?")

    def close(self) -> None:
        for res in (self._sub, self._pub):
            res.undeclare()


def resolve_goal(client: GoalClient, profile: Profile, candidates: Iterable[Goal], timeout_s: float = 15.0) -> Goal:
    """The first candidate in whose answer detect found every control keypoint, with that answer."""
    last = "no candidate goal"
    for goal in candidates:
        kp = client.ask(goal, timeout_s=timeout_s)
        missing = missing_control(profile, kp)
        if not missing:
            goal.keypoints = kp
            return goal
        last = f"control keypoint(s) {missing} not detected in the goal image"
    raise GoalError(last)


def main(argv: list[str] | None = None) -> int:
    """``keyservo goal --image FILE``: put the picture on goal/image; the running detect answers on servo/goal."""
    parser = ArgumentParser(prog="keyservo goal", description=main.__doc__)
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", help="picture of the arm at the goal, from the run's camera")
    src.add_argument("--random", type=int, metavar="SEED", help="render a random reachable goal (sim)")
    parser.add_argument("--profile", default="panda-3j5kp")
    parser.add_argument("--detector", default="aruco", help="with --random: aruco renders the markers")
    parser.add_argument("--background", default="black", help="with --random: the camera's background")
    parser.add_argument("--camera-offset", default="", help="with --random: the camera's DX,DY,DZ,ROLL,PITCH,YAW")
    parser.add_argument("--scene-seed", type=int, default=0, help="with --random: the camera's --scene-seed")
    parser.add_argument("--rig", default=keys.DEFAULT_RIG)
    parser.add_argument("--repeat", type=int, default=3, help="put it at least this many times, 0.5 s apart")
    parser.add_argument("--timeout-s", type=float, default=15.0, help="give up when detect has not answered")
    add_zenoh_args(parser, secure=True)  # --secure DIR: the goal tool is the operator identity
    args = parser.parse_args(argv)
    try:
        profile = get_profile(args.profile)
        keys.check_rig(args.rig)
        if not args.timeout_s > 0:
            raise ValueError("--timeout-s must be a positive number of seconds")
        image = image_goal(args.image) if args.image else None
        scene_settings = SceneSettings(profile=profile.ref, markers=args.detector == "aruco",
                                       background=args.background, camera_offset=args.camera_offset,
                                       seed=args.scene_seed)
        zsettings = settings_from_args(args, identity="operator")
    except ValueError as exc:
        parser.exit(2, f"keyservo goal: error: {exc}\n")
    try:
        session = open_session(zsettings)
    except LinkError as exc:
        print(f"keyservo goal: error: {exc}", file=sys.stderr)
        return 1
    with session:
        client = GoalClient(session, args.rig)
        time.sleep(0.5)  # let the subscription routes settle
        try:
            if image is not None:
                goal = resolve_goal(client, profile, [image], args.timeout_s)
            else:
                with Scene(scene_settings) as scene:
                    goal = resolve_goal(client, profile, random_goals(scene, args.random), args.timeout_s)
        except GoalError as exc:
            print(f"keyservo goal: error: {exc}", file=sys.stderr)
            return 1
        for _ in range(max(0, args.repeat - 1)):  # for a servo that joins late
            time.sleep(0.5)
            client.put(goal)
        client.close()
    answer: Keypoints = goal.keypoints  # type: ignore[assignment]  # resolve_goal sets it
    print(f"goal for {profile.name} (seq {goal.seq}): " + " ".join(
        f"({x:.1f},{y:.1f})" for x, y in answer.xy[list(profile.control)]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
