"""What the three trainers share: the error, the training state, lr schedules, progress and the CLI.

A trainer keeps its own model, data and losses and builds its run from these parts (its model card
from :mod:`keyservo.training.card`):

* :class:`Checkpoint`: a training state file. It holds each *part* (an object with ``state_dict()`` /
  ``load_state_dict()``: a network, an optimiser, a scheduler, or an RNG through :class:`NumpyRng` /
  :class:`TorchRng`) under its key, plus plain entries (step, history, config, ...). It is written
  atomically, so an interrupted run resumes from the last whole state and, because the RNG states
  and the data order are part of it, continues bit-for-bit.
* :func:`warmup_cosine` and :func:`cosine_lr`: η(t) = η₀ (t + 1) / T_w for t < T_w, then
  η₀ (f + (1 − f) · ½ (1 + cos φ)) with φ = π min(1, (t − T_w) / max(1, T − T_w)), from η₀ down to f·η₀.
* :class:`Progress` (a tqdm bar, lines on stderr) and :func:`smooth`, the running mean
  r ← 0.95 r + 0.05 x that the bars and histories show.
* :func:`run_cli`: a bad option, dataset or training state (a ValueError) ends the command with one line
  ``PROG: error: …`` on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from common.settings import ArgumentParser
from keyservo.torch_io import atomic_torch_save
from keyservo.training import card


class TrainError(ValueError):
    """A dataset, option or training state a trainer cannot use (the message says what to change)."""


# --------------------------------------------------------------------------------------------- training state


class Stateful(Protocol):
    def state_dict(self) -> Any: ...

    def load_state_dict(self, state: Any) -> Any: ...


class NumpyRng:
    """A numpy Generator as a checkpoint part: its bit generator's state."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def state_dict(self) -> dict[str, Any]:
        return self.rng.bit_generator.state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state


class TorchRng:
    """torch's global CPU generator as a checkpoint part."""

    def state_dict(self) -> torch.Tensor:
        return torch.get_rng_state()

    def load_state_dict(self, state: torch.Tensor) -> None:
        torch.set_rng_state(state)


def same_run(state: dict[str, Any], expected: dict[str, Any], loose: Collection[str] = ()) -> bool:
    """Whether every ``expected`` entry equals the saved one; dict entries are compared without their ``loose`` keys."""
    def strict(v: Any) -> Any:
        return {k: x for k, x in v.items() if k not in loose} if isinstance(v, dict) else v
    return all(strict(state.get(k)) == strict(v) for k, v in expected.items())


def _another_run(path: Path, _state: dict[str, Any]) -> str:
    return f"{path} was made with another --config or --seed; drop --resume to start over or pass the same options"


@dataclass
class Checkpoint:
    """A training state file: each of ``parts`` under its key, plus plain entries; see the module docstring."""

    path: Path
    parts: dict[str, Stateful]
    error: type[ValueError] = TrainError

    @classmethod
    def for_weights(cls, out: Path, checkpoint: Path | str | None, parts: dict[str, Stateful],
                    error: type[ValueError] = TrainError) -> Checkpoint:
        """At ``checkpoint``, or by default ``runs/train/<out stem>.ckpt.pt``."""
        path = Path(checkpoint) if checkpoint is not None else Path("runs") / "train" / f"{out.stem}.ckpt.pt"
        return cls(path, parts, error)

    def save(self, **entries: Any) -> None:
        """Write ``{key: part.state_dict()} | entries`` atomically."""
        atomic_torch_save(self.path, {**{k: p.state_dict() for k, p in self.parts.items()}, **entries})

    def resume(self, expected: dict[str, Any], *, loose: Collection[str] = (), missing: str = "",
               mismatch: Callable[[Path, dict[str, Any]], str] = _another_run,
               map_location: str | torch.device = "cpu") -> dict[str, Any] | None:
        """Load the parts from the file and return its entries; None (start afresh) when there is no file.

        ``missing`` makes a missing file an error with that message. A file whose entries differ from
        ``expected`` (see :func:`same_run`) is refused with ``mismatch(path, state)``; nothing is loaded then.
        """
        if not self.path.is_file():
            if missing:
                raise self.error(missing)
            return None
        state = torch.load(self.path, map_location=map_location, weights_only=True)
        if not same_run(state, expected, loose):
            raise self.error(mismatch(self.path, state))
        for key, part in self.parts.items():
            part.load_state_dict(state[key])
        return state


# --------------------------------------------------------------------------------------------- schedules, progress


def cosine_lr(peak: float, final_share: float, phase: float) -> float:
    """η = η₀ (f + (1 − f) · ½ (1 + cos φ)): η₀ at φ = 0, f·η₀ at φ = π."""
    return peak * (final_share + (1 - final_share) * 0.5 * (1 + math.cos(phase)))


def warmup_cosine(step: int, total: int, peak: float, final_share: float, warmup: int) -> float:
    """Linear warm-up η₀ (t + 1) / T_w over ``warmup`` steps, then :func:`cosine_lr` from η₀ to f·η₀ at ``total``."""
    if step < warmup:
        return peak * (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, total - warmup))
    return cosine_lr(peak, final_share, math.pi * t)


def set_lr(opt: torch.optim.Optimizer, lr: float) -> None:
    for group in opt.param_groups:
        group["lr"] = lr


@dataclass(frozen=True)
class Progress:
    """What a run shows while it trains: tqdm bars and lines on stderr; nothing unless ``enabled``."""

    enabled: bool = True

    def bar(self, total: int, desc: str, initial: int = 0) -> Any:
        """A bar over ``total`` steps, starting at ``initial``."""
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc=desc, unit="step", disable=not self.enabled,
                    dynamic_ncols=True)

    def note(self, message: str) -> None:
        """A line on stderr."""
        if self.enabled:
            print(message, file=sys.stderr)


def smooth(running: dict[str, float], values: dict[str, float]) -> None:
    """r ← 0.95 r + 0.05 x for each value (r ← x the first time)."""
    for k, v in values.items():
        running[k] = v if k not in running else 0.95 * running[k] + 0.05 * v


def count_parameters(model: torch.nn.Module) -> int:
    """How many numbers the model learns."""
    return sum(p.numel() for p in model.parameters())


@dataclass
class TrainResult:
    """What an inpainter trainer's ``train`` returns: the weights file, the history, wall time and size."""

    weights: Path
    history: list[dict[str, Any]]
    wall_s: float
    params: int
    evaluations: list[dict[str, Any]] = field(default_factory=list)

    def line(self) -> str:
        """What the CLI prints when it is done."""
        return (f"weights: {self.weights} ({self.params:,} parameters, {self.wall_s / 60:.1f} min); "
                f"model card: {card.path(self.weights)}")


# --------------------------------------------------------------------------------------------- CLI


def trainer_parser(prog: str, description: str, data_help: str, out: Path, several: bool = False) -> ArgumentParser:
    """The inpainter trainers' parser with ``--data DIR`` (``several``: ``--data DIR [DIR ...]``, a list)
    and ``--out PATH`` (default ``out``)."""
    p = ArgumentParser(prog=prog, description=description)
    p.add_argument("--data", type=Path, required=True, help=data_help, **({"nargs": "+"} if several else {}))
    p.add_argument("--out", type=Path, default=out, help="weights file to write")
    return p


def add_resume_args(parser: argparse.ArgumentParser) -> None:
    """``--resume``, ``--checkpoint PATH`` and ``--seed N`` (the inpainter trainers)."""
    parser.add_argument("--resume", action="store_true", help="continue from the checkpoint of an earlier run")
    parser.add_argument("--checkpoint", type=Path, default=None, help="default runs/train/<out stem>.ckpt.pt")
    parser.add_argument("--seed", type=int, default=0)


def run_cli(parser: argparse.ArgumentParser, run: Callable[[argparse.Namespace, list[str]], int],
            argv: Sequence[str] | None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``) and return ``run(args, argv)``.

    A ValueError (a bad option, dataset or training state) ends it with one line ``PROG: error: …``
    on stderr and exit code 2; argparse reports a malformed command line itself (also code 2).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    try:
        return run(args, argv)
    except ValueError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
