"""Which ``servo/command`` messages a driver obeys, and how: the rules every driver shares (no Zenoh here).

A command names active joints and gives one velocity for each (rad/s). It is refused, whole, when a velocity is
NaN or infinite (``nonfinite``) or when it names a joint the profile does not drive, or one joint twice
(``joint``); a refused command does not count as a command for the watchdog. An accepted command drives the
joints it names; active joints it does not name are commanded zero. A velocity beyond the limit is clipped to it
(``clipped`` counts those commands).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.messages import JointCommand


@dataclass(frozen=True)
class Verdict:
    """What to do with one command: ``qdot`` for every active joint (profile order), or ``refused`` and why."""

    qdot: np.ndarray | None
    refused: str = ""            # "" (accepted), "nonfinite" or "joint"
    reason: str = ""
    clipped: bool = False


class CommandFilter:
    """Checks commands against the active joints and clips them to ``qdot_max`` (rad/s, one for all joints)."""

    def __init__(self, active: Sequence[str], qdot_max: float) -> None:
        self.active = tuple(active)
        self.qdot_max = float(qdot_max)
        self._index = {name: k for k, name in enumerate(self.active)}

    def check(self, cmd: JointCommand) -> Verdict:
        v = np.asarray(cmd.qdot, float)
        names = list(cmd.names)
        if not np.isfinite(v).all():
            bad = [n for n, x in zip(names, v) if not np.isfinite(x)]
            return Verdict(None, "nonfinite", f"a velocity that is not finite (for {', '.join(bad)})")
        unknown = [n for n in names if n not in self._index]
        if unknown:
            return Verdict(None, "joint", f"cannot drive {', '.join(map(repr, unknown))}: the profile drives only "
                                          f"{', '.join(self.active)}")
        if len(set(names)) != len(names):
            twice = sorted({n for n in names if names.count(n) > 1})
            return Verdict(None, "joint", f"{', '.join(twice)} named twice in one command")
        full = np.zeros(len(self.active))
        full[[self._index[n] for n in names]] = v
        clipped = bool((np.abs(full) > self.qdot_max).any())
        return Verdict(np.clip(full, -self.qdot_max, self.qdot_max), clipped=clipped)
