"""``keyservo models``: every weight file that a default uses, whether it is found, and from where.

Each file is searched for as the services search for it (:mod:`common.model_paths`): the explicit path
(``--model`` for the profile's detector, ``--inpainter`` for the occlusion inpainter), then
``$KEYSERVO_MODELS``, then the weights installed with the package. Exits 1 when one is missing.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from common import model_paths as mp
from common.profiles import PROFILES, get_profile
from common.settings import parse_settings

PROG = "keyservo models"
OCCLUSION_PROFILE = "panda-3j5kp"   # the occlusion-trained detector is committed for this rig (the paper's)


@dataclass(frozen=True)
class DefaultModel:
    """One weights file a default uses: what it is, its name in a models folder, and who reads it."""

    what: str
    name: str
    profile: str = ""
    flag: str = ""            # the option that passes it explicitly
    used_by: str = ""


def default_models(profiles: Iterable[str] = tuple(PROFILES)) -> tuple[DefaultModel, ...]:
    """The table: each profile's detector (``profiles``: rig names; the built-ins unless given), the
    occlusion-trained detector and both inpainters."""
    detectors = tuple(DefaultModel("detector", mp.detector_name(p), p, "--model", f"detect --backend learned "
                                   f"--profile {p}") for p in profiles)
    return (*detectors,
            DefaultModel("occlusion-trained detector", mp.occluded_detector_name(OCCLUSION_PROFILE), OCCLUSION_PROFILE,
                         "--occlusion-model", "keyservo ablation"),
            DefaultModel("occlusion inpainter", mp.OCCLUSION_INPAINTER, "", "--inpainter",
                         "inpaint (--model), keyservo up --inpaint on|auto, keyservo ablation"),
            DefaultModel("marker inpainter", mp.MARKER_INPAINTER, "", "weights=",
                         "datagen and train detector (keyservo.data.marker_removal:MarkerRemover)"))


@dataclass(frozen=True)
class ModelsSettings:
    profile: str = field(default="", metadata={"help": "list only this profile's detector"})
    model: str = field(default="", metadata={"help": "an explicit detector for --profile (as detect --model)"})
    inpainter: str = field(default="", metadata={"help": "an explicit occlusion inpainter (as inpaint --model)"})
    json: bool = field(default=False, metadata={"help": "print one JSON object"})

    def __post_init__(self) -> None:
        if self.profile:
            get_profile(self.profile)
        if self.model and not self.profile:
            raise ValueError("--model names the detector of one profile: pass --profile P with it")


def survey(s: ModelsSettings) -> list[dict[str, Any]]:
    """One row per default weights file: where it was found (path, source, size) or where it was looked for."""
    rows = []
    for m in default_models((get_profile(s.profile).name,) if s.profile else tuple(PROFILES)):
        explicit = (s.model if m.what == "detector" else s.inpainter if m.what == "occlusion inpainter" else "")
        loc = mp.locate(m.name, explicit or None, flag=m.flag)
        rows.append({"what": m.what, "profile": m.profile, "name": m.name, "found": loc.found, "source": loc.source,
                     "path": str(loc.path) if loc.path else None,
                     "size_bytes": loc.path.stat().st_size if loc.path else None,
                     "looked": list(loc.looked), "used_by": m.used_by})
    return rows


def _size(n: int | None) -> str:
    return "-" if n is None else f"{n / 2**20:.2f} MiB" if n >= 2**20 else f"{n / 2**10:.1f} KiB"


def format_table(rows: list[dict[str, Any]], env: str, package: str) -> str:
    head = ("what", "profile", "source", "size", "path")
    body = [(r["what"], r["profile"] or "-", r["source"] or "MISSING", _size(r["size_bytes"]),
             r["path"] or "looked at " + "; ".join(r["looked"])) for r in rows]
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body)]
    line = lambda cells: "  ".join(str(c).ljust(w) for c, w in zip(cells, widths)).rstrip()
    return "\n".join([f"search order: --model/--inpainter, ${mp.ENV} ({env}), package {mp.PACKAGE} ({package})",
                      line(head), *map(line, body)])


def main(argv: list[str] | None = None) -> int:
    s = parse_settings(PROG, "which weight files are found, and from where", ModelsSettings,
                       list(sys.argv[1:] if argv is None else argv))
    rows = survey(s)
    env = os.environ.get(mp.ENV, "")
    package = mp.package_dir()
    if s.json:
        print(json.dumps({"env": {mp.ENV: env or None}, "package": str(package) if package else None,
                          "models": rows}, indent=2))
    else:
        print(format_table(rows, env or "not set", str(package) if package else "not installed"))
    missing = [r["name"] for r in rows if not r["found"]]
    if missing:
        print(f"{PROG}: missing {', '.join(missing)} (the rows say where each was looked for); pass the right path, "
              f"set {mp.ENV} to a folder holding them, or reinstall keyservo with its models", file=sys.stderr)
    return 1 if missing else 0
