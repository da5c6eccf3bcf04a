"""Where weight files are found: one search order for every model that a default uses.

A weights file has a *name* relative to a models folder (``panda-3j5kp/detector.pt``,
``occlusion_inpainter_shift.pt``). It is looked for, in this order:

1. an explicit path (``--model``/``--inpainter``); when one is given it is the only place looked at;
2. ``$KEYSERVO_MODELS/<name>``, when the environment variable names a folder;
3. the weights installed with the package: ``<name>`` inside the ``keyservo_models`` data package,
   found with :mod:`importlib.resources` (the wheel ships the repository's ``models/`` folder as
   ``keyservo_models``; an editable install maps it to the checkout's ``models/``).

Nothing here derives a repository root from ``__file__``: an installed package has no repository
around it. A miss raises :class:`ModelNotFoundError`, one line naming every place looked and the fix.
"""

from __future__ import annotations

import importlib.resources
import os
from dataclasses import dataclass
from pathlib import Path

ENV = "KEYSERVO_MODELS"
PACKAGE = "keyservo_models"
SOURCES = ("explicit", ENV, "package")

OCCLUSION_INPAINTER = "occlusion_inpainter_shift.pt"   # the default: cpu-fast trained on moved samples too (its card)
OCCLUSION_INPAINTER_FAST = "occlusion_inpainter_fast.pt"   # the same network, unmoved samples only (the default before)
OCCLUSION_INPAINTER_HALF = "occlusion_inpainter_half.pt"   # the half width, the default before that
OCCLUSION_INPAINTER_FULL = "occlusion_inpainter.pt"   # the full-width one (--inpainter models/occlusion_inpainter.pt)
MARKER_INPAINTER = "marker_inpainter.pt"


def detector_name(profile: str) -> str:
    """A rig's detector: ``<profile>/detector.pt``, ``profile`` being the rig's name (``Profile.name``)."""
    return f"{profile}/detector.pt"


def occluded_detector_name(profile: str) -> str:
    """A rig's occlusion-trained detector (the ablation's): ``<profile>/detector_occluded.pt``, by rig name."""
    return f"{profile}/detector_occluded.pt"


class ModelNotFoundError(ValueError):
    """A weights file is in none of the places searched; the message names them and how to fix it."""


@dataclass(frozen=True)
class ModelLocation:
    """The outcome of a search: ``path`` and its ``source`` (one of :data:`SOURCES`), or both None."""

    name: str
    path: Path | None
    source: str | None
    looked: tuple[str, ...]     # each place searched, in order, with what was there

    @property
    def found(self) -> bool:
        return self.path is not None


def package_dir() -> Path | None:
    """The installed ``keyservo_models`` folder, or None when the package is not installed."""
    try:
        root = importlib.resources.files(PACKAGE)
    except ModuleNotFoundError:
        return None
    return Path(str(root)) if isinstance(root, Path) else None   # a zipped install has no file paths


def locate(name: str, explicit: str | os.PathLike[str] | None = None, *, flag: str = "--model") -> ModelLocation:
    """Search for ``name`` in the order of the module docstring; never raises for a miss."""
    if explicit:
        path = Path(explicit)
        if path.is_file():
            return ModelLocation(name, path, "explicit", (f"{flag} {path}",))
        return ModelLocation(name, None, None, (f"{flag} {path} (no such file)",))
    looked = [f"{flag} (not given)"]
    env = os.environ.get(ENV, "")
    if env:
        path = Path(env) / name
        if path.is_file():
            return ModelLocation(name, path, ENV, (*looked, f"${ENV}: {path}"))
        looked.append(f"${ENV}: {path} (no such file)")
    else:
        looked.append(f"${ENV} (not set)")
    root = package_dir()
    if root is None:
        looked.append(f"package {PACKAGE} (not installed)")
    elif (root / name).is_file():
        return ModelLocation(name, root / name, "package", (*looked, f"package {PACKAGE}: {root / name}"))
    else:
        looked.append(f"package {PACKAGE}: {root / name} (no such file)")
    return ModelLocation(name, None, None, tuple(looked))


def resolve(name: str, explicit: str | os.PathLike[str] | None = None, *, what: str = "model",
            flag: str = "--model", train: str = "") -> Path:
    """The path of ``name`` per the search order; :class:`ModelNotFoundError` in one line otherwise.

    ``what`` names the weights in the message, ``flag`` the option that passes an explicit path and
    ``train`` the command that makes the file (optional).
    """
    loc = locate(name, explicit, flag=flag)
    if loc.path is not None:
        return loc.path
    if explicit:
        head = f"no {what} at {explicit} (given with {flag})"
        fix = f"fix the path, or leave {flag} out to use ${ENV}/{name} or the installed weights"
    else:
        head = f"no {what} {name}: looked at {'; '.join(loc.looked)}"
        fix = (f"pass {flag} PATH, set {ENV} to a folder holding {name}, or install keyservo with its models "
               "(pip install the wheel, or pip install -e . in a checkout)")
    if train:
        fix += f"; or train it with `{train}`"
    raise ModelNotFoundError(f"{head}. To fix: {fix}")
