"""Where a user's rigs live, and how ``keyservo arm`` commands find the rig that NAME names.

The user's rigs folder is ``$KEYSERVO_RIGS`` when set, else ``$XDG_DATA_HOME/keyservo/rigs``
(``~/.local/share/keyservo/rigs`` when ``XDG_DATA_HOME`` is unset); a rig called NAME lives there as
``NAME/NAME.toml``, the layout ``keyservo arm add`` writes.
"""

from __future__ import annotations

import os
from pathlib import Path

from common.profiles import PROFILES, Profile, ProfileError, get_profile

ENV = "KEYSERVO_RIGS"


def rigs_dir() -> Path:
    """The user's rigs folder (see the module docstring)."""
    if os.environ.get(ENV):
        return Path(os.environ[ENV]).expanduser()
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return Path(base) / "keyservo" / "rigs"


def user_rig_file(name: str) -> Path:
    """Where the user's rig called ``name`` would be: ``rigs_dir()/NAME/NAME.toml``."""
    return rigs_dir() / name / f"{name}.toml"


def find_rig(ref: str) -> Profile:
    """The rig ``ref`` names: a built-in name, a rig file's path, or the name of a rig in :func:`rigs_dir`.

    A miss is one :class:`~common.profiles.ProfileError` line naming the three places looked.
    """
    if ref in PROFILES:
        return PROFILES[ref]
    path = Path(ref).expanduser()
    if path.is_dir():
        raise ProfileError(f"{ref!r} is a folder; give a rig file (.toml), a built-in rig "
                           f"({', '.join(PROFILES)}) or the name of a rig in {rigs_dir()}")
    if path.is_file():
        return get_profile(str(path))
    if ref.endswith(".toml") or os.sep in ref:
        raise ProfileError(f"rig file {path.absolute()}: no such file; give a rig file's path, a built-in rig "
                           f"({', '.join(PROFILES)}) or the name of a rig in {rigs_dir()}")
    user = user_rig_file(ref)
    if user.is_file():
        return get_profile(str(user))
    raise ProfileError(f"no rig called {ref!r}: it is not a built-in rig ({', '.join(PROFILES)}), not a file, and "
                       f"{user} does not exist; make it with keyservo arm add {ref} --mjcf FILE, "
                       f"or give a rig file's path")
