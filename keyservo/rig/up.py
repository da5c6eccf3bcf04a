"""``keyservo up``: every service as its own process, a goal, live progress, a run directory.

The goal is set the way any goal tool sets it (``keyservo.rig.goal``): ``up`` puts a picture of the
arm at the goal on ``goal/image`` and the running chain answers on ``servo/goal``, so the goal is
seen with the chain's own detector, inpainter and settings. ``up`` loads none of them. The order:
robot_sim, the inpainter and detect and track come up first; the goal is found (``--goal random``
takes the first sample of the seed whose control keypoints the chain finds); then the recorder
(with the goal's configuration and truth in its metadata, for scoring), the servo and, last, the
camera. ``up`` then republishes the goal frame every second until the servo reports a status,
which it does only once it has a goal.

The run ends when the servo has reported ``converged`` for ``converged_hold_s`` (1 s) or when
``duration`` runs out. It then stops the services (the recorder last), scores the recording
into ``summary.json`` and draws ``report/``. Paths on the command line are the caller's: they
are made absolute before a child gets them, and the children run in the caller's folder.

``--secure`` (or ``--secure-dir DIR``): the whole rig over mutual TLS. A router child on the ``--listen``
port (as ``tls/``) enforces the secure folder's access policy (``<run dir>/secure`` made by
``keyservo secure init`` unless DIR is given), every service is its TLS client under its own identity,
and ``up`` itself joins as ``operator``.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import signal
import sys
import threading
import time
from collections import Counter
from contextlib import nullcontext
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from functools import cached_property
from pathlib import Path

import zenoh

from common import keys
from common.inference import CHAIN_THREADS_HELP, check_runtime, check_threads
from common.messages import RobotStatus, ServoStatus
from common.profiles import get_profile
from common.settings import SettingsError
from common.zenoh_session import LocalNetwork, ZenohSettings, open_session
from keyservo.deploy.secure import rig_folder
from keyservo.rig.goal import Goal, GoalClient, image_goal, random_goals, resolve_goal
from keyservo.rig.keep_awake import KeepAwake
from keyservo.rig.pipeline import Pipeline, PipelineError
from keyservo.rig.router import HubRouter
from services.detect.backends import BACKENDS
from services.driver import KINDS as DRIVER_KINDS
from services.servo.ibvs import ServoSettings
from services.track.filters import FILTERS
from sim.scene import OCCLUDERS, Scene, SceneSettings, background_kind, check_background, parse_camera_offset

INPAINT_MODES = ("off", "on", "auto")
HOLD_MARGIN_S = 0.05    # the recorder receives the same statuses a few ms apart from the launcher
DRIVER_READY_S = 180.0  # a real arm's driver moves it to the start pose before it says ready
# the tracker's confidence floor when an occlusion-trained detector reads raw frames: a keypoint it guesses under
# an occluder comes with a lower peak (docs/occlusion.md, "Confidence under occluders")
OCCLUDED_MIN_CONFIDENCE = 0.6
PROGRESS_STREAMS = (keys.CAMERA_IMAGE, keys.INPAINT_IMAGE, keys.DETECT_KEYPOINTS, keys.TRACK_KEYPOINTS,
                    keys.SERVO_COMMAND)


@dataclass
class UpSettings:
    profile: str = "panda-3j5kp"
    detector: str = "aruco"
    model: str = ""               # learned detector weights; default models/<profile>/detector.pt
    inpaint: str = "auto"         # off | on | auto (see `perception`); learned detector only
    inpainter: str = ""           # occlusion inpainter weights; default models/occlusion_inpainter_shift.pt
    runtime: str = ""             # detect's and inpaint's inference runtime (common.inference); "": their defaults
    threads: int = field(default=0, metadata={   # common.inference.network_threads
        "help": CHAIN_THREADS_HELP})
    track: str = "ukf"            # ukf | kf | ekf | hold
    track_min_confidence: float | None = field(default=None, metadata={
        "help": "the tracker's --min-confidence; default 0.6 when an occlusion-trained detector reads the raw "
                "frames (--inpaint auto), else 0"})
    background: str = "black"     # black | clutter | room (drawn from --seed) | skimage:NAME | PATH
    camera_offset: str = ""       # DX,DY,DZ,ROLL,PITCH,YAW (m, deg): the camera moved from the profile's pose
    occluder: str = "none"
    seed: int = 1
    goal: str = "random"          # "random" or a path to a goal image
    duration: float = 60.0
    out: str = ""                 # the run directory itself; default runs/<UTC stamp>-<rig name>
    listen: str = "tcp/127.0.0.1:7447"
    rig: str = keys.DEFAULT_RIG
    camera_hz: float = 10.0
    converge_px: float = ServoSettings.converge_px  # the servo's threshold on ‖e‖ (px), passed to it
    converged_hold_s: float = 1.0
    report: bool = True
    quiet: bool = False
    secure: bool = False          # mutual TLS: every service a client of a router that enforces the access policy
    secure_dir: str = ""          # the certificates (`keyservo secure init`); default <run dir>/secure; implies secure
    view: bool = False            # also serve the rig live to Foxglove (`keyservo view`) while it runs
    view_port: int = 8765         # the bridge's WebSocket port on 127.0.0.1 (0: any free port)
    driver: str = ""              # robot_sim's place: a driver kind (franky) or a module run with robot_sim's options
    driver_args: str = ""         # more options for the driver, one string: "--host 172.16.0.2" (docs/hardware.md)
    keep_awake: bool = False      # SCHED_IDLE spinners keep every CPU from halting while it runs (keep_awake.py)

    def __post_init__(self) -> None:
        self.profile = get_profile(self.profile).ref      # a rig file's path means the same to every child
        if self.detector not in BACKENDS:
            raise SettingsError(f"--detector {self.detector!r}: choose one of {', '.join(BACKENDS)}")
        if self.inpaint not in INPAINT_MODES:
            raise SettingsError(f"--inpaint {self.inpaint!r}: choose one of {', '.join(INPAINT_MODES)}")
        if self.occluder not in OCCLUDERS:
            raise SettingsError(f"--occluder {self.occluder!r}: choose one of {', '.join(OCCLUDERS)}")
        check_background(self.background)
        parse_camera_offset(self.camera_offset)
        if self.runtime:
            check_runtime(self.runtime)
        check_threads(self.threads)
        if self.inpaint == "on" and self.detector != "learned":
            raise SettingsError("--inpaint on repaints the markerless arm: use it with --detector learned")
        if self.track not in FILTERS:
            raise SettingsError(f"--track {self.track!r}: choose one of {', '.join(FILTERS)}")
        if self.track_min_confidence is not None and not 0 <= self.track_min_confidence <= 1:
            raise SettingsError(f"--track-min-confidence {self.track_min_confidence}: choose 0..1")
        if self.duration <= 0:
            raise SettingsError("--duration must be positive seconds")
        if not (math.isfinite(self.converge_px) and self.converge_px > 0):
            raise SettingsError("--converge-px must be a positive number of px")
        if not (math.isfinite(self.converged_hold_s) and self.converged_hold_s >= 0):
            raise SettingsError("--converged-hold-s must be a number of seconds >= 0")
        if self.goal != "random" and not Path(self.goal).is_file():
            raise SettingsError(f"--goal {self.goal!r}: use 'random' or the path of a goal image")
        keys.check_rig(self.rig)
        ZenohSettings(listen=(self.listen,))  # validates the endpoint
        if not self.listen.rsplit(":", 1)[-1].isdigit():
            raise SettingsError(f"--listen {self.listen!r} needs a port, e.g. tcp/127.0.0.1:7447")
        if self.driver and self.driver not in DRIVER_KINDS and not _module_exists(self.driver):
            raise SettingsError(f"--driver {self.driver!r}: neither a driver kind ({', '.join(DRIVER_KINDS)}) nor a "
                                "Python module (give a dotted name, e.g. tests.drivers.laggy, importable from this "
                                "folder)")
        try:
            shlex.split(self.driver_args)
        except ValueError as exc:
            raise SettingsError(f"--driver-args {self.driver_args!r}: {exc}") from None
        if not 0 <= self.view_port <= 65535:
            raise SettingsError(f"--view-port {self.view_port}: choose 0..65535 (0 = any free port)")

    @property
    def driver_module(self) -> str | None:
        """The module run in robot_sim's place: a kind's, the ``--driver`` module, or None for robot_sim."""
        return DRIVER_KINDS.get(self.driver, self.driver) or None

    @property
    def markers(self) -> bool:
        """Markers exist only for the marker baseline; run time is markerless otherwise."""
        return self.detector == "aruco"

    @cached_property
    def occlusion_model(self) -> Path | None:
        """The occlusion-trained detector that ``--inpaint auto`` runs, or None.

        ``auto`` recovers hidden keypoints in keypoint space where it can: with the learned detector,
        no ``--model`` and an occlusion-trained detector for the profile (``<profile>/detector_occluded.pt``,
        found as every model is, in the rig file's folder too), that detector reads the raw frames and no
        inpainter runs. It beats pixel inpainting in the ablation on black and far more
        on clutter, where the inpainter repaints the backdrop badly (docs/occlusion.md). Otherwise
        ``auto`` is the clean detector behind the confidence-gated inpainter.
        """
        if self.detector != "learned" or self.inpaint != "auto" or self.model:
            return None
        from common.model_paths import locate, occluded_detector_name

        return locate(occluded_detector_name(get_profile(self.profile).name), rig=self.profile).path

    @property
    def inpaint_mode(self) -> str:
        """off, on or auto: whether and how the inpainter runs; the ArUco baseline never inpaints (its
        markers must stay), and ``auto`` with an occlusion-trained detector needs no inpainter."""
        if self.detector != "learned" or self.occlusion_model is not None:
            return "off"
        return self.inpaint

    @property
    def min_confidence(self) -> float:
        """The tracker's confidence floor: ``--track-min-confidence``, else OCCLUDED_MIN_CONFIDENCE when the
        occlusion-trained detector reads the raw frames (its guesses under an occluder have lower peaks: the
        tracker predicts those keypoints from their neighbours instead), else 0 (every reported keypoint)."""
        if self.track_min_confidence is not None:
            return self.track_min_confidence
        return OCCLUDED_MIN_CONFIDENCE if self.occlusion_model is not None else 0.0

    @property
    def detector_model(self) -> str:
        """The learned detector's weights for detect: ``--model``, the occlusion-trained one, or "" (the
        profile's default)."""
        occ = self.occlusion_model
        return self.model or (str(occ) if occ is not None else "")

    def scene(self) -> SceneSettings:
        """The run's scene, as the camera renders it: the clutter layout and the room come from ``--seed``."""
        return SceneSettings(profile=self.profile, markers=self.markers, background=self.background,
                             occluder=self.occluder, seed=self.seed,
                             camera_offset=parse_camera_offset(self.camera_offset))

    def goal_scene(self) -> SceneSettings:
        """The scene a random goal is rendered in: the run's, with its occluders only when the chain sees
        through them (the inpainter, or the occlusion-trained detector): it then reads what they hide at
        the goal as in the run, so its bias there cancels; a clean detector alone cannot see behind an
        occluder, so its goal picture shows the whole arm."""
        sees_through = self.inpaint_mode != "off" or self.occlusion_model is not None
        return self.scene() if sees_through else replace(self.scene(), occluder="none")

    def run_dir(self) -> Path:
        """The run directory, absolute (a relative ``--out`` is the caller's)."""
        if self.out:
            return Path(os.path.abspath(self.out))
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        return Path(os.path.abspath(Path("runs") / f"{stamp}-{get_profile(self.profile).name}"))


@dataclass
class DemoSettings(UpSettings):
    """``keyservo demo``: the paper's method, as ``up`` runs it with these defaults: the learned detector
    (no markers in the scene) behind the inpainter, with an occluder passing in front of the arm."""

    detector: str = "learned"
    inpaint: str = "on"
    occluder: str = "moving"


def _module_exists(name: str) -> bool:
    """Whether ``python -m name`` would find the module in a child (run in this folder, which ``-m`` puts first
    on its path)."""
    import importlib.util

    sys.path.insert(0, os.getcwd())
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False
    finally:
        sys.path.pop(0)


def _path_arg(path: str) -> str:
    """A path for a child process: absolute, so that it means what it meant to the caller."""
    return os.path.abspath(path)


def find_goal(client: GoalClient, s: UpSettings, picture: Goal | None = None) -> Goal:
    """The run's goal as the running chain sees it (the chain must be up); GoalError when it finds none.

    ``picture``: the ``--goal`` image, read before anything started; else a random goal of ``--seed``.
    """
    profile = get_profile(s.profile)
    if picture is not None:
        return resolve_goal(client, profile, [picture])
    with Scene(s.goal_scene()) as scene:
        return resolve_goal(client, profile, random_goals(scene, s.seed))


def run_metadata(s: UpSettings, goal: Goal) -> dict[str, str]:
    profile = get_profile(s.profile)
    meta = {"profile": profile.name, "detector": s.detector, "inpaint": s.inpaint_mode,
            "detector_model": "occlusion-trained" if s.occlusion_model is not None else
            ("given" if s.model else "default"), "track": s.track, "track_min_confidence": f"{s.min_confidence:g}",
            "background": s.background, "camera_offset": json.dumps(list(parse_camera_offset(s.camera_offset))),
            "occluder": s.occluder, "seed": str(s.seed), "rig": s.rig,
            "control": json.dumps(list(profile.control)), "active": json.dumps(list(profile.active)),
            "dt": str(1.0 / s.camera_hz), "converge_px": str(float(s.converge_px)),
            "converged_hold_s": str(float(s.converged_hold_s))}
    if goal.q is not None:
        idx = [profile.joints.index(j) for j in profile.active]
        meta["goal_q"] = json.dumps([float(goal.q[i]) for i in idx])
    if goal.truth is not None:
        meta["goal_truth"] = json.dumps(goal.truth.tolist())
    return meta


def start_chain(pipe: Pipeline, session: zenoh.Session, s: UpSettings) -> None:
    """Start robot_sim and the perception chain (inpaint, detect, track): what answers a goal frame."""
    prof = ["--profile", s.profile]
    runtime = (["--runtime", s.runtime] if s.runtime else []) + (["--threads", str(s.threads)] if s.threads else [])
    pipe.start("robot_sim", [*prof, *shlex.split(s.driver_args)], module=s.driver_module)
    inpainting = s.inpaint_mode != "off"
    if inpainting:
        pipe.start("inpaint", ["--policy", "always" if s.inpaint_mode == "on" else "auto", *runtime,
                               *(["--model", _path_arg(s.inpainter)] if s.inpainter else [])])
    pipe.start("detect", [*prof, "--backend", s.detector, "--input", "inpaint" if inpainting else "camera",
                          *(runtime if s.detector == "learned" else []),
                          *(["--model", _path_arg(s.detector_model)] if s.detector_model else [])])
    pipe.start("track", [*prof, "--dt", str(1.0 / s.camera_hz), "--filter", s.track,
                         "--min-confidence", f"{s.min_confidence:g}"])
    pipe.wait_ready(session, notice=None if s.quiet else _waiting)


def wait_driver_ready(pipe: Pipeline, session: zenoh.Session, rig: str, timeout_s: float = DRIVER_READY_S,
                      quiet: bool = False) -> RobotStatus:
    """Block until the arm's driver says ready on robot/status: a real arm first moves to its start pose, and the
    servo's first commands (its excitation) must move it. PipelineError if it does not within ``timeout_s``."""
    ready = threading.Event()
    newest: list[RobotStatus] = []

    def on_status(sample: zenoh.Sample) -> None:
        try:
            st = RobotStatus.decode(sample.payload.to_bytes())
        except ValueError:
            return
        newest[:] = [st]
        if st.state in ("ready", "moving"):
            ready.set()

    sub = session.declare_subscriber(keys.key(rig, keys.ROBOT_STATUS), on_status)
    try:
        deadline, told = time.monotonic() + timeout_s, quiet
        while not ready.wait(0.5):
            pipe.check_alive()
            if not told and newest:
                print(f"waiting for the arm's driver: {newest[0].state}, {newest[0].reason}", flush=True)
                told = True
            if time.monotonic() > deadline:
                last = f"{newest[0].state}: {newest[0].reason}" if newest else "no robot/status"
                raise PipelineError(f"the arm's driver is not ready after {timeout_s:.0f} s ({last})")
        return newest[0]
    finally:
        sub.undeclare()


def _waiting(missing: list[str]) -> None:
    print(f"waiting for {', '.join(missing)} to start (a first start on this machine exports the networks; "
          "later starts load them from the cache)", flush=True)


def start_loop(pipe: Pipeline, session: zenoh.Session, s: UpSettings, mcap_path: Path | None,
               meta: dict[str, str]) -> None:
    """Start the recorder (stopped last of these), the servo, and once they are up, the camera.

    The camera goes last so that the recorder and the chain see its first frame: a replay of
    ``camera/image`` then feeds the filters exactly the sequence the run fed them.
    """
    prof = ["--profile", s.profile]
    if mcap_path is not None:
        pipe.start("recorder", ["--out", _path_arg(str(mcap_path)), "--metadata", json.dumps(meta)])
    pipe.start("servo", [*prof, "--dt", str(1.0 / s.camera_hz), "--converge-px", str(s.converge_px)])
    pipe.wait_ready(session)
    pipe.start("camera", camera_args(s, s.camera_hz))
    pipe.wait_ready(session)


def camera_args(s: UpSettings, rate_hz: float) -> list[str]:
    """The camera process's arguments: the run's scene (:meth:`UpSettings.scene`) at ``rate_hz``."""
    background = _path_arg(s.background) if background_kind(s.background) == "image" and \
        not s.background.startswith("skimage:") else s.background
    return ["--profile", s.profile, "--rate-hz", str(rate_hz), "--background", background,
            f"--camera-offset={s.camera_offset}", "--scene-seed", str(s.seed), "--occluder", s.occluder,
            "--markers" if s.markers else "--no-markers"]


class Progress:
    """Counts messages per stream and follows servo/status; prints one live line."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.counts: Counter[str] = Counter()
        self.lock = threading.Lock()
        self.phase, self.error_px = "idle", float("nan")
        self.converged_since: float | None = None   # receive time of the first status of the converged stretch
        self.converged_last = 0.0                    # and of its newest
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
                    self.converged_last = time.monotonic()
                    self.converged_since = self.converged_since or self.converged_last
                else:
                    self.converged_since = None

    def servo_has_goal(self) -> bool:
        """The servo publishes servo/status only once it has a goal."""
        with self.lock:
            return self.counts[keys.SERVO_STATUS] > 0

    def converged_for(self) -> float:
        """The span of the current converged stretch between its first and newest status (s).

        The score judges a recording by the same span between recorded statuses
        (:func:`keyservo.evaluate.score.summarize`), so a run stopped on it is scored converged.
        """
        with self.lock:
            return 0.0 if self.converged_since is None else self.converged_last - self.converged_since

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


def _interrupt(*_: object) -> None:
    raise KeyboardInterrupt


def run_up(s: UpSettings) -> Path:
    """The run of the module docstring; SIGTERM ends it as Ctrl-C does (stopped, scored, reported)."""
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupt) if main else None
    try:
        with KeepAwake() if s.keep_awake else nullcontext():
            return _run_up(s)
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)


def _run_up(s: UpSettings) -> Path:
    from keyservo.evaluate.report import make_report
    from keyservo.evaluate.score import summarize
    from keyservo.rig.view import view_beside

    run_dir = s.run_dir()
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "logs").mkdir(exist_ok=True)
    mcap_path = run_dir / "session.mcap"
    picture = image_goal(s.goal) if s.goal != "random" else None  # an unreadable picture fails before any start
    network = LocalNetwork(hub_port=int(s.listen.rsplit(":", 1)[1]),
                           secure=rig_folder(s.secure, s.secure_dir, run_dir))
    progress = Progress(s.quiet)
    router = HubRouter(network, run_dir / "logs", listen=s.listen)  # secure: the policy's router on the hub, first
    try:
        session = open_session(network.launcher(s.listen))  # secure: the operator's client of that router
    except Exception as exc:  # zenoh raises ZError for a port in use
        router.close()
        raise SettingsError(f"cannot listen on {s.listen} ({exc}); is another `keyservo up` running? "
                         "Pick a free endpoint with --listen tcp/127.0.0.1:PORT") from None
    with router, session, Pipeline(network, rig=s.rig, log_dir=run_dir / "logs") as pipe, \
            view_beside(network, enabled=s.view, rig=s.rig, port=s.view_port,
                        log_path=run_dir / "logs" / "view.log") as view:   # a child process; closed first
        if view is not None:
            sys.stderr.write(f"Foxglove: open {view.url} (Open connection, Foxglove WebSocket)\n")
        for stream in (*PROGRESS_STREAMS, keys.SERVO_STATUS):
            session.declare_subscriber(keys.key(s.rig, stream),
                                       lambda smp, st=stream: progress.on_sample(st, smp.payload.to_bytes()))
        start_chain(pipe, session, s)
        wait_driver_ready(pipe, session, s.rig, quiet=s.quiet)
        client = GoalClient(session, s.rig)
        goal = find_goal(client, s, picture)
        start_loop(pipe, session, s, mcap_path, run_metadata(s, goal))
        time.sleep(0.5)  # let subscriptions propagate through the mesh
        t0 = time.monotonic()
        next_goal = next_show = t0
        try:
            while (elapsed := time.monotonic() - t0) < s.duration:
                pipe.check_alive()
                now = time.monotonic()
                if now >= next_goal and not progress.servo_has_goal():  # the servo ignores repeats
                    client.put(goal)
                    next_goal = now + 1.0
                if now >= next_show:
                    progress.show(elapsed)
                    next_show = now + (0.5 if progress.tty else 2.0)
                if progress.converged_for() >= s.converged_hold_s + HOLD_MARGIN_S:
                    break
                time.sleep(0.05)
        except KeyboardInterrupt:  # Ctrl-C (or SIGTERM) ends the run early; it is still scored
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
