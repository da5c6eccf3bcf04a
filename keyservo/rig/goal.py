"""Goals the way a user gets them: an image of the arm at the goal, run through the detector.

``random``: sample a reachable configuration (``common.scene.sample_goal``), render it with the
same scene as the run, detect its keypoints. ``--image FILE``: detect them in a picture. Either
way the goal published on ``servo/goal`` is what the detector saw, never the simulator's truth;
the truth and the joint angles are kept only for scoring.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common import keys
from common.messages import Keypoints
from common.profiles import Profile, get_profile
from common.scene import Scene, SceneSettings, sample_goal
from common.settings import ArgumentParser
from common.zenoh_session import add_zenoh_args, open_session, settings_from_args
from services.detect.backends import KeypointBackend, make_backend


class GoalError(ValueError):
    """No usable goal: the detector did not find every control keypoint."""


@dataclass
class Goal:
    keypoints: Keypoints          # kind "goal", every keypoint of the profile
    image: np.ndarray
    q: np.ndarray | None = None   # sim only: the configuration (all joints)
    truth: np.ndarray | None = None  # sim only: (K, 2) true marker-centre projections


def detect_goal(backend: KeypointBackend, profile: Profile, image: np.ndarray) -> Keypoints:
    det = backend.detect(image)
    missing = [i for i in profile.control if not det.visible[i]]
    if missing:
        raise GoalError(f"goal image: control keypoint(s) {missing} not detected")
    return Keypoints(kind="goal", xy=det.xy, visible=det.visible, confidence=det.confidence)


def random_goal(scene: Scene, backend: KeypointBackend, seed: int, tries: int = 20,
                preprocess: Callable[[np.ndarray], np.ndarray] | None = None) -> Goal:
    """A reachable goal whose control keypoints the detector finds; deterministic in ``seed``.

    ``preprocess`` runs on the rendered goal image before detection: the run's inpainter, so that an
    occluded goal image is seen the way the run will see the arm at the goal.
    """
    rng = np.random.default_rng(seed)
    last: GoalError | None = None
    for _ in range(tries):
        q = sample_goal(scene, rng)
        scene.set_q(q)
        image = scene.render().copy()
        if preprocess is not None:
            image = preprocess(image)
        try:
            kp = detect_goal(backend, scene.profile, image)
        except GoalError as exc:
            last = exc
            continue
        return Goal(keypoints=kp, image=image, q=q, truth=scene.truth().copy())
    raise GoalError(f"no detectable goal in {tries} samples (seed {seed}): {last}")


def image_goal(path: str | Path, backend: KeypointBackend, profile: Profile,
               preprocess: Callable[[np.ndarray], np.ndarray] | None = None) -> Goal:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise GoalError(f"--image {path}: cannot read it as an image")
    if preprocess is not None:
        image = preprocess(image)
    return Goal(keypoints=detect_goal(backend, profile, image), image=image)


def main(argv: list[str] | None = None) -> int:
    """``keyservo goal --image FILE``: detect the goal keypoints and publish them on servo/goal."""
    parser = ArgumentParser(prog="keyservo goal", description=main.__doc__)
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", help="picture of the arm at the goal, from the run's camera")
    src.add_argument("--random", type=int, metavar="SEED", help="render a random reachable goal (sim)")
    parser.add_argument("--profile", default="panda-3j5kp")
    parser.add_argument("--detector", default="aruco")
    parser.add_argument("--rig", default=keys.DEFAULT_RIG)
    parser.add_argument("--repeat", type=int, default=3, help="publish this many times, 0.5 s apart")
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    try:
        profile = get_profile(args.profile)
        backend = make_backend(args.detector, len(profile.markers), profile=profile.name)
        if args.image:
            goal = image_goal(args.image, backend, profile)
        else:
            with Scene(SceneSettings(profile=profile.name, markers=args.detector == "aruco")) as scene:
                goal = random_goal(scene, backend, args.random)
        zsettings = settings_from_args(args)
    except ValueError as exc:
        parser.exit(2, f"keyservo goal: error: {exc}\n")
    with open_session(zsettings) as session:
        pub = session.declare_publisher(keys.key(args.rig, keys.SERVO_GOAL))
        time.sleep(0.5)  # let the subscription routes settle
        for _ in range(max(1, args.repeat)):
            goal.keypoints.stamp("goal")
            pub.put(goal.keypoints.encode())
            time.sleep(0.5)
    print(f"published goal for {profile.name}: " + " ".join(
        f"({x:.1f},{y:.1f})" for x, y in goal.keypoints.xy[list(profile.control)]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
