"""Where does a detector read each keypoint from? A probe on a ``keyservo datagen`` folder.

For every ``--every``-th frame (from ``--first``) it runs the detector on the clean twin, on each
``--variant`` image, and on the clean twin with the network's marker removal painted over only the
masks of one ``--group`` of keypoints. It prints the mean error per condition (all keypoints, the
group, the rest) and, on the clean twins, corr(dx, q_j) per keypoint and joint: a detector that has
to guess an out-of-plane offset shows it as a horizontal error that follows a joint angle.

    .venv/bin/python bench/removal_probe.py --data data/panda-4j6kp --model runs/ablation/clean4/detector.pt \\
        --first 1500 --group 0,1 --group 2-7
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np


def parse_group(text: str) -> list[int]:
    """``"0,1"`` or ``"2-7"`` (or a mix) → keypoint indices."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--model", required=True)
    ap.add_argument("--variant", action="append", default=[], help="other image folders to score (repeatable)")
    ap.add_argument("--group", action="append", default=[], help="keypoints whose masks get removed, e.g. 0,1 or 2-7")
    ap.add_argument("--every", type=int, default=30)
    ap.add_argument("--first", type=int, default=0)
    args = ap.parse_args()

    import torch

    from common.dataset import load_dataset
    from keyservo.data.marker_removal import MarkerRemover
    from services.detect.learned import LearnedBackend, LearnedSettings

    torch.set_num_threads(1)
    samples = [s for i, s in enumerate(load_dataset(args.data, variant="clean"))
               if i >= args.first and (i - args.first) % args.every == 0]
    k = len(samples[0].keypoints)
    backend = LearnedBackend(k, Path(args.model), LearnedSettings())
    remover = MarkerRemover()
    groups = [parse_group(g) for g in args.group]
    names = ["clean"] + args.variant + [f"clean, removed over {g}" for g in args.group]
    err = {n: [] for n in names}
    dx, q = [], []
    for s in samples:
        clean = cv2.imread(str(s.image_path))
        masks = cv2.imread(str(args.data / "masks" / s.image_path.name), cv2.IMREAD_GRAYSCALE)
        images = [clean] + [cv2.imread(str(args.data / v / s.image_path.name)) for v in args.variant]
        images += [remover(clean, np.isin(masks, [i + 1 for i in g]).astype(np.uint8) * 255) for g in groups]
        for n, img in zip(names, images):
            xy = backend.detect(img).xy
            err[n].append(np.linalg.norm(xy - s.truth, axis=-1))
            if n == "clean":
                dx.append(xy[:, 0] - s.truth[:, 0])
        q.append(json.loads(s.label_path.read_text())["q"])
    print(f"{len(samples)} frames of {args.data}, model {args.model}")
    print(f"{'condition':40s} {'mean px':>8s} {'group px':>9s} {'rest px':>8s} {'within5 %':>10s}")
    for n, g in zip(names, [None] * (1 + len(args.variant)) + groups):
        e = np.array(err[n])
        rest = [i for i in range(k) if g is None or i not in g]
        gp = f"{np.nanmean(e[:, g]):9.2f}" if g else f"{'':9s}"
        rp = f"{np.nanmean(e[:, rest]):8.2f}" if rest else f"{'':8s}"
        print(f"{n:40s} {np.nanmean(e):8.2f} {gp} {rp} {100 * np.mean(e < 5):10.1f}")
    dx_a, q_a = np.array(dx), np.array(q)
    moving = [j for j in range(q_a.shape[1]) if q_a[:, j].std() > 1e-6]
    print("corr(dx, q_j) on the clean twins, per keypoint; joints " + ", ".join(str(j + 1) for j in moving))
    for i in range(k):
        ok = np.isfinite(dx_a[:, i])
        cs = [np.corrcoef(dx_a[ok, i], q_a[ok, j])[0, 1] for j in moving]
        print(f"  kp{i}: " + "  ".join(f"{c:+.2f}" for c in cs) + f"   dx std {dx_a[ok, i].std():.2f} px")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
