"""Render cost of one 480x480 frame per profile, original vs decimated visual meshes (same run).

    .venv/bin/python bench/render.py [--frames 50]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from sim.scene import Scene, SceneSettings  # noqa: E402


def median_ms(profile: str, reduction: float, frames: int) -> float:
    with Scene(SceneSettings(profile=profile, mesh_reduction=reduction)) as scene:
        scene.render()
        times = []
        for _ in range(frames):
            t = time.perf_counter()
            scene.render()
            times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50)
    args = ap.parse_args()
    print(f"{'profile':<14}{'original ms':>12}{'decimated ms':>14}{'ratio':>8}")
    for profile in ("planar3", "panda-2j3kp", "panda-3j5kp", "panda-4j6kp"):
        full = median_ms(profile, 0.0, args.frames)
        fast = median_ms(profile, SceneSettings().mesh_reduction, args.frames)
        print(f"{profile:<14}{full:>12.2f}{fast:>14.2f}{full / fast:>8.2f}")


if __name__ == "__main__":
    main()
