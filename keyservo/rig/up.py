"""``keyservo up``: every service as its own process, a goal, live progress, a run directory.

The run ends when the servo has reported ``converged`` for ``converged_hold_s`` (1 s) or when
``duration`` runs out. It then stops the services (the recorder last), scores the recording
into ``summary.json`` and draws ``report/``.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import zenoh

from common import keys
from common.messages import ServoStatus
from common.profiles import get_profile
from common.scene import BACKGROUNDS, OCCLUDERS, Scene, SceneSettings
from common.zenoh_session import LocalNetwork, ZenohSettings, open_session
from keyservo.rig.goal import Goal, image_goal, random_goal
from keyservo.rig.pipeline import Pipeline
from services.detect.backends import BACKENDS, make_backend
from services.servo.ibvs import ServoSettings
from services.track.filters import FILTERS

INPAINT_MODES = ("off", "on", "auto")
PROGRESS_STREAMS = (keys.CAMERA_IMAGE, keys.INPAINT_IMAGE, keys.DETECT_KEYPOINTS, keys.TRACK_KEYPOINTS,
                    keys.SERVO_COMMAND)


@dataclass
class UpSettings:
    profile: str = "panda-3j5kp"
    detector: str = "aruco"
    model: str = ""               # learned detector weights; default models/<profile>/detector.pt
    inpaint: str = "auto"         # off | on | auto (repaint only while the detector is unsure); learned detector
    inpainter: str = ""           # occlusion inpainter weights; default models/occlusion_inpainter.pt
    track: str = "ukf"            # ukf | kf | ekf | hold
    background: str = "black"
    occluder: str = "none"
    seed: int = 1
    goal: str = "random"          # "random" or a path to a goal image
    duration: float = 60.0
    out: str = ""                 # the run directory itself; default runs/<UTC stamp>-<profile>
    listen: str = "tcp/127.0.0.1:7447"
    rig: str = keys.DEFAULT_RIG
    camera_hz: float = 10.0
    converged_hold_s: float = 1.0
    report: bool = True
    quiet: bool = False

    def __post_init__(self) -> None:
        get_profile(self.profile)
        if self.detector not in BACKENDS:
            raise ValueError(f"--detector {self.detector!r}: choose one of {', '.join(BACKENDS)}")
        if self.inpaint not in INPAINT_MODES:
            raise ValueError(f"--inpaint {self.inpaint!r}: choose one of {', '.join(INPAINT_MODES)}")
        if self.occluder not in OCCLUDERS:
            raise ValueError(f"--occluder {self.occluder!r}: choose one of {', '.join(OCCLUDERS)}")
        if self.background not in BACKGROUNDS:
            raise ValueError(f"--background {self.background!r}: choose one of {', '.join(BACKGROUNDS)}")
        if self.inpaint == "on" and self.detector != "learned":
            raise ValueError("--inpaint on repaints the markerless arm: use it with --detector learned")
        if self.track not in FILTERS:
            raise ValueError(f"--track {self.track!r}: choose one of {', '.join(FILTERS)}")
        if self.duration <= 0:
            raise ValueError("--duration must be positive seconds")
        if self.goal != "random" and not Path(self.goal).is_file():
            raise ValueError(f"--goal {self.goal!r}: use 'random' or the path of a goal image")
        keys.check_rig(self.rig)
        ZenohSettings(listen=(self.listen,))  # validates the endpoint
        if not self.listen.rsplit(":", 1)[-1].isdigit():
            raise ValueError(f"--listen {self.listen!r} needs a port, e.g. tcp/127.0.0.1:7447")

    @property
    def markers(self) -> bool:
        """Markers exist only for the marker baseline; run time is markerless otherwise."""
        return self.detector == "aruco"

    @property
    def inpaint_mode(self) -> str:
        """off, on or auto: what runs; the ArUco baseline never inpaints (its markers must stay)."""
        return "off" if self.detector != "learned" else self.inpaint

    def scene(self) -> SceneSettings:
        return SceneSettings(profile=self.profile, markers=self.markers, background=self.background,
                             occluder=self.occluder)

    def run_dir(self) -> Path:
        if self.out:
            return Path(self.out)
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        return Path("runs") / f"{stamp}-{self.profile}"


def make_goal(s: UpSettings) -> Goal:
    """The goal keypoints, seen the way the run sees the arm.

    With the inpainter on, the goal image is rendered with the run's occluders and inpainted before
    detection (the paper's occluded goal frame and its inpainted counterpart), so an inpainting bias
    on a hidden keypoint is the same at the goal and in the run; ``auto`` inpaints it only when the
    detector is unsure of it, as the service does. Without an inpainter the goal view has no
    occluders (a detector alone cannot see behind them).
    """
    profile = get_profile(s.profile)
    backend = make_backend(s.detector, len(profile.markers), profile=s.profile, model=s.model)
    preprocess = None
    if s.inpaint_mode != "off":
        from services.inpaint.inpainter import OcclusionInpainter
        from services.inpaint.stage import AutoGate, InpaintSettings

        inpainter = OcclusionInpainter(s.inpainter or None)
        policy = InpaintSettings(backend="copy", policy="always" if s.inpaint_mode == "on" else "auto")

        def preprocess(image: np.ndarray) -> np.ndarray:   # the service's policy, on this one goal image
            gate = AutoGate(policy)
            if policy.policy == "auto":
                gate.on_detection(backend.detect(image).confidence, now=0.0)
            return inpainter(image) if gate.active(now=0.0) else image
    if s.goal != "random":
        return image_goal(s.goal, backend, profile, preprocess)
    scene = s.scene() if preprocess is not None else replace(s.scene(), occluder="none")
    with Scene(scene) as sc:
        return random_goal(sc, backend, s.seed, preprocess=preprocess)


def run_metadata(s: UpSettings, goal: Goal) -> dict[str, str]:
    profile = get_profile(s.profile)
    meta = {"profile": s.profile, "detector": s.detector, "inpaint": s.inpaint_mode, "track": s.track,
            "background": s.background, "occluder": s.occluder, "seed": str(s.seed), "rig": s.rig,
            "control": json.dumps(list(profile.control)), "active": json.dumps(list(profile.active)),
            "dt": str(1.0 / s.camera_hz), "converge_px": str(ServoSettings().converge_px)}
    if goal.q is not None:
        idx = [profile.joints.index(j) for j in profile.active]
        meta["goal_q"] = json.dumps([float(goal.q[i]) for i in idx])
    if goal.truth is not None:
        meta["goal_truth"] = json.dumps(goal.truth.tolist())
    return meta


def start_services(pipe: Pipeline, session: zenoh.Session, s: UpSettings, mcap_path: Path | None,
                   meta: dict[str, str]) -> None:
    """Start the recorder (stopped last), the chain, and once all of them are up, the camera.

    The camera goes last so that the recorder and the chain see its first frame: a replay of
    ``camera/image`` then feeds the filters exactly the sequence the run fed them.
    """
    prof = ["--profile", s.profile]
    if mcap_path is not None:
        pipe.start("recorder", ["--out", str(mcap_path), "--metadata", json.dumps(meta)])
    pipe.start("robot_sim", prof)
    inpainting = s.inpaint_mode != "off"
    if inpainting:
        pipe.start("inpaint", ["--policy", "always" if s.inpaint_mode == "on" else "auto",
                               *(["--model", s.inpainter] if s.inpainter else [])])
    pipe.start("detect", [*prof, "--backend", s.detector, "--input", "inpaint" if inpainting else "camera",
                          *(["--model", s.model] if s.model else [])])
    pipe.start("track", [*prof, "--dt", str(1.0 / s.camera_hz), "--filter", s.track])
    pipe.start("servo", [*prof, "--dt", str(1.0 / s.camera_hz)])
    pipe.wait_ready(session)
    scene_args = ["--background", s.background, "--occluder", s.occluder,
                  "--markers" if s.markers else "--no-markers"]
    pipe.start("camera", [*prof, "--rate-hz", str(s.camera_hz), *scene_args])
    pipe.wait_ready(session)


class Progress:
    """Counts messages per stream and follows servo/status; prints one live line."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.counts: Counter[str] = Counter()
        self.lock = threading.Lock()
        self.phase, self.error_px = "idle", float("nan")
        self.converged_since: float | None = None
        self._last_counts: Counter[str] = Counter()
        self._last_t = time.monotonic()
        self.tty = sys.stderr.isatty()

    def on_sample(self, stream: str, payload: bytes) -> None:
        with self.lock:
            self.counts[stream] += 1
        if stream == keys.SERVO_STATUS:
            try:
                st = ServoStatus.decode(payload)
            except ValueError:
                return
            with self.lock:
                self.phase, self.error_px = st.phase, st.error_px
                if st.phase == "converged":
                    self.converged_since = self.converged_since or time.monotonic()
                else:
                    self.converged_since = None

    def converged_for(self) -> float:
        with self.lock:
            return 0.0 if self.converged_since is None else time.monotonic() - self.converged_since

    def line(self, elapsed: float) -> str:
        now = time.monotonic()
        with self.lock:
            rates = {k: (self.counts[k] - self._last_counts[k]) / max(1e-3, now - self._last_t)
                     for k in PROGRESS_STREAMS}
            self._last_counts, self._last_t = Counter(self.counts), now
            phase, err = self.phase, self.error_px
        fps = " ".join(f"{k.split('/')[0]} {v:4.1f}" for k, v in rates.items())
        return f"t={elapsed:5.1f}s  phase={phase:<9} error={err:7.2f} px  fps: {fps}"

    def show(self, elapsed: float) -> None:
        if self.quiet:
            return
        text = self.line(elapsed)
        sys.stderr.write(("\r" + text + "   ") if self.tty else text + "\n")
        sys.stderr.flush()


def run_up(s: UpSettings) -> Path:
    from keyservo.evaluate.report import make_report
    from keyservo.evaluate.score import summarize

    run_dir = s.run_dir()
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "logs").mkdir(exist_ok=True)
    goal = make_goal(s)
    mcap_path = run_dir / "session.mcap"
    network = LocalNetwork(hub_port=int(s.listen.rsplit(":", 1)[1]))
    progress = Progress(s.quiet)
    try:
        session = open_session(ZenohSettings(mode="peer", listen=(s.listen,)))
    except Exception as exc:  # zenoh raises ZError for a port in use
        raise ValueError(f"cannot listen on {s.listen} ({exc}); is another `keyservo up` running? "
                         "Pick a free endpoint with --listen tcp/127.0.0.1:PORT") from None
    with session, Pipeline(network, rig=s.rig, log_dir=run_dir / "logs") as pipe:
        for stream in (*PROGRESS_STREAMS, keys.SERVO_STATUS):
            session.declare_subscriber(keys.key(s.rig, stream),
                                       lambda smp, st=stream: progress.on_sample(st, smp.payload.to_bytes()))
        goal_pub = session.declare_publisher(keys.key(s.rig, keys.SERVO_GOAL))
        start_services(pipe, session, s, mcap_path, run_metadata(s, goal))
        time.sleep(0.5)  # let subscriptions propagate through the mesh
        t0 = time.monotonic()
        next_goal = next_show = t0
        try:
            while (elapsed := time.monotonic() - t0) < s.duration:
                pipe.check_alive()
                now = time.monotonic()
                if now >= next_goal:  # republished for late joiners; the servo ignores repeats
                    goal.keypoints.stamp("goal")
                    goal_pub.put(goal.keypoints.encode())
                    next_goal = now + 1.0
                if now >= next_show:
                    progress.show(elapsed)
                    next_show = now + (0.5 if progress.tty else 2.0)
                if progress.converged_for() >= s.converged_hold_s:
                    break
                time.sleep(0.05)
        except KeyboardInterrupt:  # Ctrl-C ends the run early; it is still scored
            sys.stderr.write("\ninterrupted: stopping the services\n")
        progress.show(time.monotonic() - t0)
        if not s.quiet:
            sys.stderr.write("\n")
        time.sleep(0.3)  # the recorder takes the last messages in flight
    summary = summarize(mcap_path)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if s.report:
        make_report(run_dir)
    return run_dir
