"""The ``keyservo`` command: one subcommand per job; each keeps its parsing apart from its work."""

from __future__ import annotations

import importlib
import json
import os
import sys

from common.service import add_service_args
from common.settings import ArgumentParser, SettingsError, parse_settings, refuse, settings_errors

SERVICES = ("camera", "inpaint", "detect", "track", "servo", "robot_sim", "recorder")
COMMANDS = {
    "up": "start every service locally, drive the arm to a goal, write a run directory",
    "demo": "the paper's method: `up` with the learned detector, the inpainter and a moving occluder",
    "run": "run one service (for spreading services over machines), or an arm's driver: run driver KIND",
    "router": "a Zenoh router process",
    "record": "record a rig's streams to MCAP",
    "replay": "republish an MCAP recording (or a ROS 2 bag, with --map) with its timing",
    "score": "compute summary.json from a recording",
    "report": "plots, the annotated video (run.mp4) and an offline page (index.html) for a run",
    "goal": "publish goal keypoints detected in an image",
    "bench": "latency per stage and the sustained frame rate",
    "datagen": "render a labelled keypoint dataset (markers on, removed, clean twins)",
    "train": "train detector | marker-inpainter | inpainter",
    "eval": "eval detector: accuracy on fresh marker-free renders",
    "ablation": "the occlusion ablation: occluded sequences and their twins through every pipeline, scored",
    "models": "which weight files are found, and from where",
    "secure": "secure init DIR: a certificate authority, one certificate per service, a router policy",
    "check": "check driver: the conformance check a real arm driver must pass",
    "export": "export foxglove RUN.mcap OUT.mcap | ros2 RUN.mcap OUT: the recording for Foxglove, or as a ROS 2 bag",
    "import": "import rosbag BAG OUT.mcap --map TOPIC=KEY: a ROS 2 bag (MCAP or sqlite3) as a keyservo recording",
    "inspect": "what a file holds: a keyservo recording (profile, streams, duration) or a ROS 2 bag (topics, --map)",
    "view": "a live Foxglove WebSocket bridge of a running rig (ws://127.0.0.1:8765)",
    "keep-awake": "keep this host's idle CPUs from halting (lowest-priority spinners) for lower latency",
    "figures": "figures readme | show NAME: the docs' figures from bench/results (the README's results table)",
    "arm": "arm add NAME --mjcf FILE: a rig file for any MJCF arm; arm check RIG.toml; arm train NAME: its detector",
}

TRAINERS = {"detector": "keyservo.training.detector", "marker-inpainter": "keyservo.training.marker_inpainter",
            "inpainter": "keyservo.training.inpainter"}
EVALUATORS = {"detector": "keyservo.evaluate.detector"}
EXPORTERS = {"foxglove": "keyservo.evaluate.foxglove", "ros2": "keyservo.ros2.exporter"}
IMPORTERS = {"rosbag": "keyservo.ros2.importer"}
ARM = {"add": "keyservo.arm.add", "check": "keyservo.arm.check", "train": "keyservo.arm.train"}


def _sub(verb: str, table: dict[str, str]):
    """``keyservo VERB WHAT …``: dispatch to the module that does WHAT."""

    def handler(argv: list[str]) -> int:
        what = argv[0] if argv else ""
        if what not in table:
            print(f"keyservo {verb}: error: name what to {verb}: {', '.join(table)}", file=sys.stderr)
            return 2
        return importlib.import_module(table[what]).main(argv[1:])

    return handler


def _up(argv: list[str], *, demo: bool = False) -> int:
    from keyservo.rig.pipeline import PipelineError
    from keyservo.rig.up import DemoSettings, UpSettings, run_up

    prog = "keyservo demo" if demo else "keyservo up"
    settings = parse_settings(prog, COMMANDS["demo" if demo else "up"], DemoSettings if demo else UpSettings, argv)
    try:
        with settings_errors(prog):   # a refused option (a --listen endpoint in use, say): one line, status 2
            run_dir = run_up(settings)
    except PipelineError as exc:      # a service failed to start or died
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:         # no usable goal (an unreadable --goal picture, no answer from detect)
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:                   # Ctrl-C or SIGTERM before the loop ran: nothing to score
        print(f"\n{prog}: interrupted while starting; the services are stopped", file=sys.stderr)
        return 130
    summary = json.loads((run_dir / "summary.json").read_text())
    print(f"converged={summary['converged']} final_error_px={summary['final_error_px']} "
          f"final_truth_error_px={summary.get('final_truth_error_px')} frames={summary['frames']}")
    print(f"run directory: {run_dir.resolve()}")
    for name in ("run.mp4", "index.html"):
        if (run_dir / "report" / name).is_file():
            print(f"{name}: {(run_dir / 'report' / name).resolve()}")
    return 0


def _run(argv: list[str]) -> int:
    if argv and argv[0] == "driver":
        from services.driver import KINDS

        if len(argv) < 2 or argv[1] not in KINDS:
            print(f"keyservo run driver: error: name a driver: {', '.join(KINDS)}", file=sys.stderr)
            return 2
        return importlib.import_module(KINDS[argv[1]]).main(argv[2:])
    if not argv or argv[0] not in SERVICES:
        print(f"keyservo run: error: name a service: {', '.join(SERVICES)}, or driver KIND", file=sys.stderr)
        return 2
    return importlib.import_module(f"services.{argv[0]}.__main__").main(argv[1:])


def _record(argv: list[str]) -> int:
    """``keyservo record OUT.mcap``: a relative OUT is the caller's folder's, wherever the checkout is."""
    import os

    from common.service import Service, options_from_args
    from common.zenoh_session import LinkError
    from services.recorder.stage import RecorderSettings, RecorderStage

    parser = ArgumentParser(prog="keyservo record", description=COMMANDS["record"])
    parser.add_argument("out", metavar="OUT.mcap")
    add_service_args(parser)
    args = parser.parse_args(argv)
    with settings_errors(parser.prog):
        options = options_from_args(args)
        stage = RecorderStage(RecorderSettings(out=os.path.abspath(args.out)))
    try:
        with Service("recorder", options) as service:  # with --secure DIR: the recorder's certificate
            stage.run(service)
    except LinkError as exc:
        print(f"keyservo record: error: {exc}", file=sys.stderr)
        return 1
    return 0


def _module_main(module: str):
    return lambda argv: importlib.import_module(module).main(argv)


HANDLERS = {
    "up": _up,
    "demo": lambda argv: _up(argv, demo=True),
    "run": _run,
    "router": _module_main("keyservo.rig.router"),
    "record": _record,
    "replay": _module_main("keyservo.rig.replay"),
    "score": _module_main("keyservo.evaluate.score"),
    "report": _module_main("keyservo.evaluate.report"),
    "goal": _module_main("keyservo.rig.goal"),
    "bench": _module_main("keyservo.rig.bench"),
    "datagen": _module_main("keyservo.data.datagen"),
    "train": _sub("train", TRAINERS),
    "eval": _sub("eval", EVALUATORS),
    "ablation": _module_main("keyservo.evaluate.ablation"),
    "models": _module_main("keyservo.deploy.models"),
    "secure": _module_main("keyservo.deploy.secure"),
    "check": _module_main("keyservo.deploy.check"),
    "export": _sub("export", EXPORTERS),
    "import": _sub("import", IMPORTERS),
    "inspect": _module_main("keyservo.ros2.inspect"),
    "view": _module_main("keyservo.rig.view"),
    "keep-awake": _module_main("keyservo.rig.keep_awake"),
    "figures": _module_main("keyservo.evaluate.results"),
    "arm": _sub("arm", ARM),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        width = max(map(len, COMMANDS))
        print("usage: keyservo COMMAND [options]   (keyservo COMMAND --help for its options)\n")
        print("\n".join(f"  {name:<{width}}  {text}" for name, text in COMMANDS.items()))
        return 0 if argv else 2
    handler = HANDLERS.get(argv[0])
    os.environ.setdefault("MUJOCO_GL", "egl")   # every render here is offscreen: headless EGL unless the user chose
    if handler is None:
        print(f"keyservo: error: unknown command {argv[0]!r}; choose one of {', '.join(COMMANDS)}",
              file=sys.stderr)
        return 2
    try:
        return handler(argv[1:]) or 0
    except SettingsError as exc:   # a command that let one through: still one line, status 2
        refuse(f"keyservo {argv[0]}", exc)
    except BrokenPipeError:        # the reader left (`keyservo inspect … | head`): stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # so the exit's flush cannot fail again
        return 141                 # 128 + SIGPIPE


if __name__ == "__main__":
    sys.exit(main())
