"""How long ``keyservo export ros2`` and ``keyservo import rosbag`` take on a run, against the run's length.

    python bench/ros2_io.py [--run RUN_DIR_OR_MCAP] [--repeats 3] [--results bench/results/ros2_io.json]

Without ``--run`` it first records one: ``keyservo up --profile panda-3j5kp --detector learned --inpaint on
--occluder moving --duration 60`` (held to its full length), so the file holds every stream of a real run,
camera and inpainted frames included. Each command runs as a user runs it (its own process, imports included),
``--repeats`` times; the table gives the median wall time, that time as a fraction of the run's length (its
recorded span), the median CPU time (user and system), and the output's size. The export is timed in both
storages, and the import of each export (which maps itself, so the import rebuilds every stream).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common.mcap_io import read_messages
from common.zenoh_session import free_port

ROOT = Path(__file__).resolve().parents[1]
NAME = "ros2_io"
TITLE = "ROS 2 bag export and import of a recorded run"
COLUMNS = (("command", "command"), ("storage", "storage"), ("run_s", "run length (s)"), ("wall_s", "wall time (s)"),
           ("ratio", "× run length"), ("cpu_s", "CPU time (s)"), ("size_mb", "output (MB)"))


def keyservo(*args: str) -> list[str]:
    return [sys.executable, "-m", "keyservo.cli", *args]


def record_run(folder: Path) -> Path:
    out = folder / "run60"
    cmd = keyservo("up", "--profile", "panda-3j5kp", "--detector", "learned", "--inpaint", "on", "--occluder",
                   "moving", "--duration", "60", "--converged-hold-s", "120", "--out", str(out), "--no-report",
                   "--quiet", "--listen", f"tcp/127.0.0.1:{free_port()}")
    print("recording a 60 s run:", " ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT, env={**os.environ, "MUJOCO_GL": "egl"})
    return out / "session.mcap"


def span_s(mcap: Path) -> float:
    times = [m.log_time_ns for m in read_messages(mcap)]
    return (max(times) - min(times)) / 1e9


def size_mb(path: Path) -> float:
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    return sum(p.stat().st_size for p in files) / 1e6


def timed(cmd: list[str], clean: Path) -> tuple[float, float]:
    """(wall s, CPU s: user + system) of one run of ``cmd`` in its own process."""
    if clean.is_dir():
        shutil.rmtree(clean)
    clean.unlink(missing_ok=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def row(command: str, storage: str, length: float, runs: list[tuple[float, float]], out: Path) -> dict:
    wall = statistics.median(w for w, _ in runs)
    return {"command": command, "storage": storage, "run_s": round(length, 1), "wall_s": wall,
            "ratio": wall / length, "cpu_s": statistics.median(c for _, c in runs), "size_mb": size_mb(out)}


def machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        model = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                     if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{os.cpu_count()}-core {model}"


def write_results(path: Path, rows: list[tuple[str, dict]], note: str) -> None:
    """Through keyservo.evaluate.results.record where the checkout has it; else the same figure as plain JSON."""
    try:
        from keyservo.evaluate.results import record
    except ImportError:
        record = None
    if record is not None:
        record(path, name=NAME, title=TITLE, columns=COLUMNS, rows=rows, note=note)
        return
    command = " ".join(["python", "bench/ros2_io.py", *sys.argv[1:]])
    stamp = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d")
    doc = {"schema": "keyservo.Figure/1", "name": NAME, "title": TITLE, "columns": [list(c) for c in COLUMNS],
           "rows": [{"key": k, "cells": cells, "command": command, "date": stamp, "machine": machine()}
                    for k, cells in rows], "note": note}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=None, help="a run directory or session.mcap (default: record one)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--results", type=Path, default=ROOT / "bench" / "results" / f"{NAME}.json")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="ros2_io_") as tmp:
        work = Path(tmp)
        run = args.run if args.run is not None else record_run(work)
        mcap = run / "session.mcap" if run.is_dir() else run
        length = span_s(mcap)
        rows = []
        load0 = os.getloadavg()[0]
        for storage in ("mcap", "sqlite3"):
            bag, back = work / f"bag_{storage}", work / f"back_{storage}.mcap"
            export = keyservo("export", "ros2", str(mcap), str(bag), "--storage", storage)
            runs = [timed(export, bag) for _ in range(args.repeats)]
            rows.append((f"export-{storage}", row("keyservo export ros2", storage, length, runs, bag)))
            imp = keyservo("import", "rosbag", str(bag), str(back))
            runs = [timed(imp, back) for _ in range(args.repeats)]
            rows.append((f"import-{storage}", row("keyservo import rosbag", storage, length, runs, back)))
        note = (f"The run: {size_mb(mcap):.0f} MB, {sum(1 for _ in read_messages(mcap))} messages; median of "
                f"{args.repeats} runs of each command in its own process; the host's 1-minute load average was "
                f"{load0:.1f} before and {os.getloadavg()[0]:.1f} after (wall time grows with other load, CPU "
                "time much less).")
    head = [label for _, label in COLUMNS]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for _, cells in rows:
        print("| " + " | ".join(f"{cells[k]:.2f}" if isinstance(cells[k], float) else str(cells[k])
                                for k, _ in COLUMNS) + " |")
    print(note)
    write_results(args.results, rows, note)
    print(f"wrote {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
