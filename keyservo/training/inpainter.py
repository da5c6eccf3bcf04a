"""``keyservo train inpainter``: the mask-free occlusion inpainter, trained as a WGAN-GP with an L1 term.

Data: one or more ``keyservo datagen --markers off --occlusion on`` folders (pooled: their pairs are one
training set, and their held-out frames one validation set): ``occluded/`` (input),
``images/`` (the clean target) and ``occluder_masks/``, all resized to S x S (``cv2.INTER_AREA``)
and scaled to [−1, 1]. Every 20th frame is held out. A training sample is the stored pair, or
(``p_fresh``) a fresh 2D overlay on the clean image (:func:`keyservo.data.occlusion.occlude`), or
(``p_identity``) the clean image itself, so that the network learns to leave an unoccluded frame
alone. The draws of step ``t`` come from ``default_rng([seed, t])``.

Losses (G the generator, D the critic, x the occluded input, y the clean target, M the occluder
mask, x̂ = ε y + (1 − ε) G(x) with ε ~ U(0, 1) per sample)::

    L_D = E[D(G(x))] − E[D(y)] + λ E[(‖∇D(x̂)‖₂ − 1)²]                    (λ = 10)
    L_G = −w_adv E[D(G(x))] + w_l1 E|G(x) − y| + w_hole Σ M |G(x) − y| / Σ M

RMSprop (lr 1e-4) for both, batch 4, ``n_critic`` = 5 critic steps per generator step. The paper
prints only the adversarial terms; paired data needs the L1 terms. The CPU recipe starts with
``l1_steps`` generator steps on the L1 terms alone (no critic; Adam, lr cosine from ``lr_l1`` = 1e-3
to 1e-4), which
gets the U-Net to the identity plus a fill much sooner than RMSprop at the paper's 1e-4, then
trains adversarially as the paper does. A checkpoint (both networks, both
optimisers, the step, the history) is written every ``checkpoint_every`` steps; ``--resume``
continues from it and gives the same weights as an uninterrupted run.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from common.model_paths import OCCLUSION_INPAINTER
from keyservo.data.occlusion import OverlaySettings, occlude
from keyservo.evaluate.image_metrics import psnr_from_mse
from keyservo.torch_io import save_generator
from keyservo.torch_threads import torch_threads
from keyservo.training import card
from keyservo.training.critic import Critic, CriticConfig
from keyservo.training.detector_data import shift_image
from keyservo.training.skeleton import (
    Checkpoint,
    Progress,
    TrainError,
    TrainResult,
    add_resume_args,
    cosine_lr,
    count_parameters,
    run_cli,
    set_lr,
    smooth,
    trainer_parser,
)
from services.inpaint.attention_unet import AttentionUNet, GeneratorConfig

DEFAULT_WEIGHTS = Path("models") / OCCLUSION_INPAINTER   # the training output, under the current folder
VAL_EVERY = 20
PROG = "keyservo train inpainter"
LOOSE = ("steps", "threads", "checkpoint_every")   # config entries that may change between a run and its resumption


class TrainInpainterError(TrainError):
    """Bad training settings, data folder or checkpoint."""


@dataclass(frozen=True)
class InpainterTrainConfig:
    name: str = "cpu"
    input_size: int = 256
    widths: tuple[int, ...] = GeneratorConfig().widths
    bottleneck: int = GeneratorConfig().bottleneck
    stem: int = 1                   # 2: a stride-2 conv first, the stages at S/2 (GeneratorConfig.stem)
    critic_widths: tuple[int, ...] = CriticConfig().widths
    steps: int = 5000               # generator steps
    l1_steps: int = 4500            # of which the first ones use the L1 terms only
    batch: int = 4
    n_critic: int = 5
    lr: float = 1e-4
    lr_l1: float = 1e-3             # Adam lr of the L1-only warm-up
    gp_lambda: float = 10.0
    w_adv: float = 1.0
    w_l1: float = 100.0
    w_hole: float = 100.0
    p_fresh: float = 0.3
    p_identity: float = 0.1
    shift_px: int = 0               # a sample moved by |dx|, |dy| ≤ shift_px input px (black fill), chance p_shift
    p_shift: float = 0.0
    max_frames: int = 0             # 0: every frame
    checkpoint_every: int = 100
    val_frames: int = 100
    threads: int = 2

    def __post_init__(self) -> None:
        if self.steps < 0 or not 0 <= self.l1_steps or self.batch < 1 or self.n_critic < 1:
            raise TrainInpainterError("need steps >= 0, l1_steps >= 0, batch >= 1, n_critic >= 1")
        if not (self.lr > 0 and self.gp_lambda >= 0 and 0 <= self.p_fresh + self.p_identity <= 1):
            raise TrainInpainterError("need lr > 0, gp_lambda >= 0 and p_fresh + p_identity in [0, 1]")
        if not 1 <= self.threads <= 64:
            raise TrainInpainterError(f"threads must be positive, got {self.threads}")
        if not (0 <= self.shift_px < self.input_size and 0.0 <= self.p_shift <= 1.0):
            raise TrainInpainterError("need 0 <= shift_px < input_size and p_shift in [0, 1]")
        self.generator_config()
        CriticConfig(tuple(self.critic_widths))

    def generator_config(self) -> GeneratorConfig:
        return GeneratorConfig(input_size=self.input_size, widths=tuple(self.widths), bottleneck=self.bottleneck,
                               stem=self.stem)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["widths"], d["critic_widths"] = list(self.widths), list(self.critic_widths)
        return d


CPU_FAST = InpainterTrainConfig(name="cpu-fast", widths=(8, 16, 32, 48, 48, 48, 48), bottleneck=48, stem=2)
CONFIGS: dict[str, InpainterTrainConfig] = {
    # the paper's setting: widths as in Oktay et al.'s Attention U-Net, adversarial from the first step
    "paper": InpainterTrainConfig(name="paper", widths=(32, 64, 128, 256, 512, 512, 512, 512), bottleneck=512,
                                  critic_widths=(64, 128, 256, 512, 512), steps=100_000, l1_steps=0,
                                  checkpoint_every=1000, threads=2),
    # models/occlusion_inpainter.pt, the full width: about 40 minutes on this 2-core CPU
    "cpu": InpainterTrainConfig(),
    # models/occlusion_inpainter_half.pt: the cpu recipe at half width from the second stage on, about 1.9x faster
    # to run (36 min to train here)
    "cpu-half": InpainterTrainConfig(name="cpu-half", widths=(4, 8, 16, 32, 48, 48, 48, 48), bottleneck=48),
    # the default weights: cpu-half without its full-resolution stage (a stride-2 stem, seven stages from S/2,
    # the output conv at S), its network 1.6x faster than cpu-half's (21 min to train here)
    "cpu-fast": CPU_FAST,
    # cpu-fast on samples moved by up to 96 px (half of them): G then keeps an arm away from the fixed camera's
    # place (a wide frame's tiles, a moved camera)
    "cpu-fast-shift": replace(CPU_FAST, name="cpu-fast-shift", shift_px=96, p_shift=0.5),
    # seconds: the test suite's recipe
    "smoke": InpainterTrainConfig(name="smoke", widths=(2, 2, 4, 4, 4, 4, 4, 4), bottleneck=4,
                                  critic_widths=(2, 4, 4, 4, 4), steps=6, l1_steps=3, n_critic=2,
                                  checkpoint_every=3, val_frames=4, threads=1),
}


# --------------------------------------------------------------------------------------------- data


@dataclass
class PairSet:
    """Frames at S x S: occluded inputs, clean targets (uint8 BGR) and occluder masks (bool)."""

    occluded: np.ndarray
    clean: np.ndarray
    masks: np.ndarray

    def __len__(self) -> int:
        return len(self.clean)


def _read(path: Path, size: int, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise TrainInpainterError(f"cannot read {path}")
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


def load_pairs(data: Path, size: int, max_frames: int = 0) -> tuple[PairSet, PairSet]:
    """(train, validation) pairs of a datagen ``--occlusion on`` folder; every 20th frame is validation."""
    occ_dir = data / "occluded"
    if not occ_dir.is_dir() or not (data / "images").is_dir():
        raise TrainInpainterError(f"{data} has no occluded/ and images/; make it with `keyservo datagen --markers off "
                                  "--occlusion on --out DIR`")
    ids = sorted(p.stem for p in occ_dir.glob("*.png"))
    if max_frames:
        ids = ids[:max_frames]
    if len(ids) < 2:
        raise TrainInpainterError(f"{occ_dir} holds {len(ids)} frames; need at least 2")
    split: dict[bool, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {True: [], False: []}
    for n, fid in enumerate(ids):
        occ = _read(occ_dir / f"{fid}.png", size)
        clean = _read(data / "images" / f"{fid}.png", size)
        mpath = data / "occluder_masks" / f"{fid}.png"
        mask = _read(mpath, size, cv2.IMREAD_GRAYSCALE) > 0 if mpath.is_file() else \
            np.abs(occ.astype(np.int16) - clean).max(axis=2) > 8
        split[n % VAL_EVERY == VAL_EVERY - 1].append((occ, clean, mask))
    if not split[True]:                  # fewer than 20 frames: validate on the last one
        split[True].append(split[False][-1])

    def stack(rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> PairSet:
        return PairSet(*(np.stack(col) for col in zip(*rows)))
    return stack(split[False]), stack(split[True])


def to_tensor(images: np.ndarray) -> torch.Tensor:
    """(B, S, S, 3) uint8 → (B, 3, S, S) float in [−1, 1]."""
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 127.5 - 1.0


def sample_batch(pairs: PairSet, rng: np.random.Generator, cfg: InpainterTrainConfig
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(x, y, m): occluded inputs, clean targets in [−1, 1], masks (B, 1, S, S) float."""
    xs, ys, ms = [], [], []
    for i in rng.integers(len(pairs), size=cfg.batch):
        clean, r = pairs.clean[i], rng.random()
        if r < cfg.p_identity:
            occ, mask = clean, np.zeros(clean.shape[:2], bool)
        elif r < cfg.p_identity + cfg.p_fresh:
            fg = np.argwhere(clean.max(axis=2) > 10)[:, ::-1]
            anchors = fg[rng.integers(len(fg), size=6)] if len(fg) else np.array([[cfg.input_size / 2] * 2])
            occ, mask, _ = occlude(clean, rng, anchors.astype(float), OverlaySettings())
        else:
            occ, mask = pairs.occluded[i], pairs.masks[i]
        if cfg.shift_px and rng.random() < cfg.p_shift:
            dx, dy = (int(v) for v in rng.integers(-cfg.shift_px, cfg.shift_px + 1, size=2))
            occ, clean, mask = (shift_image(a, dx, dy) for a in (occ, clean, mask))
        xs.append(occ)
        ys.append(clean)
        ms.append(mask)
    return to_tensor(np.stack(xs)), to_tensor(np.stack(ys)), torch.from_numpy(np.stack(ms)[:, None]).float()


# --------------------------------------------------------------------------------------------- losses


def reconstruction_loss(pred: torch.Tensor, y: torch.Tensor, m: torch.Tensor,
                        cfg: InpainterTrainConfig) -> tuple[torch.Tensor, dict[str, float]]:
    err = (pred - y).abs()
    l1 = err.mean()
    hole = (err * m).sum() / (3 * m.sum()).clamp_min(1.0)
    return cfg.w_l1 * l1 + cfg.w_hole * hole, {"l1": l1.item(), "hole": hole.item()}


def gradient_penalty(critic: Critic, real: torch.Tensor, fake: torch.Tensor, rng: torch.Generator) -> torch.Tensor:
    """E[(‖∇D(x̂)‖₂ − 1)²] at x̂ = ε real + (1 − ε) fake, ε ~ U(0, 1) per sample."""
    eps = torch.rand(real.shape[0], 1, 1, 1, generator=rng).to(real.device)
    mix = (eps * real + (1 - eps) * fake).requires_grad_(True)
    (grad,) = torch.autograd.grad(critic(mix).sum(), mix, create_graph=True)
    return ((grad.flatten(1).norm(dim=1) - 1) ** 2).mean()


# --------------------------------------------------------------------------------------------- validation


def _device(gen: torch.nn.Module) -> torch.device:
    return next(gen.parameters()).device


def validate(gen: AttentionUNet, val: PairSet, n: int, batch: int = 8) -> dict[str, float]:
    """PSNR inside the occluder masks (net, and the occluded input as it is) and on whole clean frames."""
    idx = np.linspace(0, len(val) - 1, min(n, len(val))).round().astype(int)
    was = gen.training
    gen.eval()
    se_net = se_in = se_id = 0.0
    n_mask = n_all = 0
    with torch.inference_mode():
        for k in range(0, len(idx), batch):
            j = idx[k:k + batch]
            dev = _device(gen)
            x, y = to_tensor(val.occluded[j]).to(dev), to_tensor(val.clean[j]).to(dev)
            m = torch.from_numpy(val.masks[j][:, None]).float().to(dev)
            out = gen(x)
            scale = 127.5 ** 2
            se_net += float((((out - y) ** 2) * m).sum()) * scale
            se_in += float((((x - y) ** 2) * m).sum()) * scale
            n_mask += int(m.sum()) * 3
            se_id += float(((gen(y) - y) ** 2).sum()) * scale
            n_all += y.numel()
    gen.train(was)
    return {"val_psnr_mask": round(float(psnr_from_mse(se_net / max(n_mask, 1))), 3),
            "val_psnr_mask_input": round(float(psnr_from_mse(se_in / max(n_mask, 1))), 3),
            "val_psnr_identity": round(float(psnr_from_mse(se_id / max(n_all, 1))), 3)}


# --------------------------------------------------------------------------------------------- training


@dataclass
class Nets:
    """The generator, the critic and their optimisers (``opt_l1``: Adam for the L1-only warm-up)."""

    gen: AttentionUNet
    critic: Critic
    opt_g: torch.optim.Optimizer
    opt_l1: torch.optim.Optimizer
    opt_d: torch.optim.Optimizer

    @classmethod
    def build(cls, cfg: InpainterTrainConfig, device: str) -> Nets:
        gen = AttentionUNet(cfg.generator_config()).to(device)
        critic = Critic(CriticConfig(tuple(cfg.critic_widths)), cfg.input_size).to(device)
        return cls(gen, critic, opt_g=torch.optim.RMSprop(gen.parameters(), lr=cfg.lr),
                   opt_l1=torch.optim.Adam(gen.parameters(), lr=cfg.lr_l1),
                   opt_d=torch.optim.RMSprop(critic.parameters(), lr=cfg.lr))

    def parts(self) -> dict[str, Any]:
        """The checkpoint parts, under the keys of the checkpoint file."""
        return {"generator": self.gen, "critic": self.critic, "opt_g": self.opt_g, "opt_l1": self.opt_l1,
                "opt_d": self.opt_d}


def load_pooled(folders: Sequence[Path], size: int, max_frames: int = 0) -> tuple[PairSet, PairSet]:
    """(train, validation) of :func:`load_pairs` over each folder, concatenated in the given order."""
    parts = [load_pairs(Path(f), size, max_frames) for f in folders]
    if len(parts) == 1:
        return parts[0]                 # one folder: no copy of its frames

    def cat(sets: list[PairSet]) -> PairSet:
        return PairSet(*(np.concatenate(col) for col in zip(*((p.occluded, p.clean, p.masks) for p in sets))))
    return cat([t for t, _ in parts]), cat([v for _, v in parts])


def train(data: Path | str | Sequence[Path | str], cfg: InpainterTrainConfig, *, out: Path | str = DEFAULT_WEIGHTS,
          seed: int = 0,
          resume: bool = False, checkpoint: Path | str | None = None, progress: bool = True, command: str = "",
          stop_after: int | None = None, device: str = "cpu") -> TrainResult:
    """Train (or resume), checkpointing every ``cfg.checkpoint_every`` steps; write the weights and model card.

    ``stop_after`` ends this call after that many generator steps (as an interruption would);
    ``device`` is ``cpu`` or ``cuda`` (the paper preset is meant for a GPU). Uses ``cfg.threads``
    torch threads while it runs (the caller's count is restored).
    """
    folders = [Path(data)] if isinstance(data, (str, Path)) else [Path(d) for d in data]
    if not folders:
        raise TrainInpainterError("--data: give at least one datagen folder")
    out, shown = Path(out), Progress(progress)
    with torch_threads(cfg.threads):
        torch.manual_seed(seed)
        t_load = time.perf_counter()
        pairs, val = load_pooled(folders, cfg.input_size, cfg.max_frames)
        load_s = time.perf_counter() - t_load
        nets = Nets.build(cfg, device)
        ckpt = Checkpoint.for_weights(out, checkpoint, nets.parts(), error=TrainInpainterError)
        state = ckpt.resume({"config": cfg.to_dict(), "seed": seed}, loose=LOOSE, map_location=device) \
            if resume else None
        if state is not None:
            shown.note(f"resuming from {ckpt.path} at step {state['step']}")
        history, wall = _steps(nets, pairs, val, cfg, seed, ckpt, state, stop_after=stop_after, progress=shown,
                               device=device)
        gen = nets.gen.cpu().eval()
        meta = {"train_config": cfg.to_dict(), "seed": seed, "data": [str(f) for f in folders],
                "train_frames": len(pairs),
                "val_frames": len(val), "load_s": round(load_s, 1), "wall_s": round(wall, 1), "history": history,
                "command": command, "torch": str(torch.__version__), "params": count_parameters(gen),
                "critic_params": count_parameters(nets.critic)}
        save_generator(out, gen, meta)
        write_model_card(out, meta, folders)
        return TrainResult(out, history, wall, count_parameters(gen))


def _steps(nets: Nets, pairs: PairSet, val: PairSet, cfg: InpainterTrainConfig, seed: int, ckpt: Checkpoint,
           state: dict[str, Any] | None, *, stop_after: int | None, progress: Progress,
           device: str) -> tuple[list[dict[str, Any]], float]:
    """Generator steps from the resumed ``state`` (if any), validated and checkpointed; (history, wall)."""
    step, wall, history = (state["step"], state["wall_s"], state["history"]) if state is not None else (0, 0.0, [])
    if not history:
        history.append({"step": 0, **validate(nets.gen, val, cfg.val_frames), "wall_s": 0.0})
    end = cfg.steps if stop_after is None else min(cfg.steps, step + stop_after)
    running: dict[str, float] = {}
    bar = progress.bar(cfg.steps, "train inpainter", initial=step)
    nets.gen.train()
    nets.critic.train()
    t0 = time.perf_counter()
    while step < end:
        smooth(running, train_step(nets, pairs, cfg, step, seed, device))
        step += 1
        bar.update(1)
        bar.set_postfix({k: f"{v:.3f}" for k, v in running.items() if k in ("loss", "hole", "w_dist")}, refresh=False)
        if step % cfg.checkpoint_every == 0 or step == end:
            wall += time.perf_counter() - t0
            t0 = time.perf_counter()
            history.append({"step": step, "phase": "adversarial" if step - 1 >= cfg.l1_steps else "l1",
                            **{k: round(v, 5) for k, v in running.items()},
                            **validate(nets.gen, val, cfg.val_frames), "wall_s": round(wall, 1)})
            if progress.enabled:
                h = history[-1]
                bar.write(f"step {step}: val PSNR in the masks {h['val_psnr_mask']:.2f} dB (input "
                          f"{h['val_psnr_mask_input']:.2f}), on clean frames {h['val_psnr_identity']:.2f} dB, "
                          f"wall {wall:.0f} s")
            ckpt.save(step=step, wall_s=wall, history=history, config=cfg.to_dict(), seed=seed)
    bar.close()
    return history, wall


def train_step(nets: Nets, pairs: PairSet, cfg: InpainterTrainConfig, step: int, seed: int,
               device: str) -> dict[str, float]:
    """Generator step ``step`` (after ``n_critic`` critic steps once adversarial); its losses.

    Every draw comes from ``default_rng([seed, step])``. Before ``l1_steps`` the generator learns
    from the L1 terms alone with Adam, lr cosine from ``lr_l1`` to ``lr_l1 / 10`` (:func:`cosine_lr`).
    """
    rng = np.random.default_rng([seed, step])
    trng = torch.Generator().manual_seed(int(rng.integers(2**62)))
    adversarial = step >= cfg.l1_steps
    parts = _critic_steps(nets, pairs, cfg, rng, trng, device) if adversarial else {}
    if not adversarial:
        set_lr(nets.opt_l1, cosine_lr(cfg.lr_l1, 0.1, math.pi * step / max(cfg.l1_steps, 1)))
    x, y, m = (t.to(device) for t in sample_batch(pairs, rng, cfg))
    pred = nets.gen(x)
    loss_g, rec = reconstruction_loss(pred, y, m, cfg)
    if adversarial:
        adv = -nets.critic(pred).mean()
        loss_g = loss_g + cfg.w_adv * adv
        parts["adv"] = adv.item()
    opt = nets.opt_g if adversarial else nets.opt_l1
    opt.zero_grad(set_to_none=True)
    loss_g.backward()
    opt.step()
    return {"loss": loss_g.item(), **rec, **parts}


def _critic_steps(nets: Nets, pairs: PairSet, cfg: InpainterTrainConfig, rng: np.random.Generator,
                  trng: torch.Generator, device: str) -> dict[str, float]:
    """``n_critic`` steps on L_D (module docstring) against the current generator; the last w_dist and gp."""
    for _ in range(cfg.n_critic):
        x, y, _ = (t.to(device) for t in sample_batch(pairs, rng, cfg))
        with torch.no_grad():
            fake = nets.gen(x)
        gp = gradient_penalty(nets.critic, y, fake, trng)
        w_dist = nets.critic(y).mean() - nets.critic(fake).mean()
        loss_d = -w_dist + cfg.gp_lambda * gp
        nets.opt_d.zero_grad(set_to_none=True)
        loss_d.backward()
        nets.opt_d.step()
    return {"w_dist": w_dist.item(), "gp": gp.item()}


# --------------------------------------------------------------------------------------------- model card


def write_model_card(weights: Path, meta: dict[str, Any], folders: Sequence[Path]) -> Path:
    """``<weights>.md``: the configuration, command, data recipe, wall time and validation scores."""
    cfg = meta["train_config"]
    recipes = []
    for folder in folders:
        data_meta = card.read_meta(folder)
        recipes.append(f"- `{folder}` made with: `{card.datagen_command(data_meta, folder)}` (3D occluder renders: "
                       f"{data_meta.get('render3d_share')} of the frames, 2D overlays the rest)")
    return card.write(weights, [
        f"# Model card: {weights.name}",
        "",
        "Mask-free occlusion inpainter (the paper's Attention U-Net generator, trained as a WGAN-GP with an L1 "
        "term). Code: `services/inpaint/attention_unet.py` (generator), `services/inpaint/inpainter.py` (run time), "
        "`keyservo/training/critic.py` and `keyservo/training/inpainter.py` (training).",
        "",
        f"**Configuration: `{cfg['name']}`** ({'the paper preset' if cfg['name'] == 'paper' else 'the CPU recipe'}).",
        "",
        *card.command(meta["command"] or "(called from Python)"),
        "## Data",
        "",
        f"- {'folder' if len(folders) == 1 else 'folders (pooled)'} {', '.join(f'`{f}`' for f in folders)}: "
        f"{meta['train_frames']} training pairs, {meta['val_frames']} held out "
        f"(every {VAL_EVERY}th); loaded at {cfg['input_size']} x {cfg['input_size']} in {meta['load_s']} s",
        *recipes,
        f"- per step: the stored pair, or (p {cfg['p_fresh']}) a fresh 2D overlay, or (p {cfg['p_identity']}) the "
        "clean frame as its own target"
        + (f"; then (p {cfg['p_shift']}) all three moved by up to {cfg['shift_px']} px in x and y (black fill)"
           if cfg.get("shift_px") else ""),
        "",
        "## Networks",
        "",
        f"- generator: Attention U-Net, {len(cfg['widths'])} stages of widths {cfg['widths']}"
        + (" after a stride-2 stem" if cfg.get("stem", 1) == 2 else "") + f", bottleneck {cfg['bottleneck']}, "
        f"{meta['params']:,} parameters (stored float16)",
        f"- critic: 5 spectral-norm downsampling blocks {cfg['critic_widths']}, padded conv, instance norm, linear; "
        f"{meta['critic_params']:,} parameters (not stored)",
        "",
        *_card_training(meta),
    ])


def _card_training(meta: dict[str, Any]) -> list[str]:
    cfg, last = meta["train_config"], meta["history"][-1]
    rows = [[str(h["step"]), str(h.get("phase", "-")), f"{h['val_psnr_mask']:.2f}", f"{h['val_psnr_mask_input']:.2f}",
             f"{h['val_psnr_identity']:.2f}", f"{h['wall_s']:.0f}"] for h in meta["history"]]
    return [
        "## Training",
        "",
        f"- {cfg['steps']} generator steps, the first {cfg['l1_steps']} on the L1 terms only "
        f"(Adam, lr cosine {cfg['lr_l1']} → {cfg['lr_l1'] / 10:g}); "
        "then WGAN-GP with "
        f"λ = {cfg['gp_lambda']}, n_critic {cfg['n_critic']}; RMSprop lr {cfg['lr']}, batch {cfg['batch']}",
        f"- loss weights: adversarial {cfg['w_adv']}, L1 {cfg['w_l1']}, L1 inside the occluder mask {cfg['w_hole']}",
        f"- seed {meta['seed']}, torch {meta['torch']}, {cfg['threads']} CPU thread(s) "
        f"({card.host()}); wall time {meta['wall_s'] / 60:.1f} min",
        f"- final validation: PSNR inside the occluder masks {last['val_psnr_mask']:.2f} dB (the occluded input: "
        f"{last['val_psnr_mask_input']:.2f} dB); whole clean frames passed through: {last['val_psnr_identity']:.2f} dB",
        "",
        *card.table(["step", "phase", "val PSNR in masks (dB)", "input (dB)", "clean frames (dB)", "wall (s)"], rows),
    ]


# --------------------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = trainer_parser(PROG, "train the mask-free occlusion inpainter (WGAN-GP + L1)",
                       "one or more `keyservo datagen --markers off --occlusion on` folders (pooled)", DEFAULT_WEIGHTS,
                       several=True)
    p.add_argument("--config", choices=sorted(CONFIGS), default="cpu-fast-shift",
                   help="cpu-fast-shift (default: the default weights' recipe, cpu-fast on moved samples too; their "
                        "card adds --l1-steps 9500 --steps 10000), cpu-fast (the same on unmoved samples, the former "
                        "default), cpu-half (half width), cpu (full width), paper, or smoke")
    p.add_argument("--steps", type=int, default=None, help="override the config's generator steps")
    p.add_argument("--l1-steps", type=int, default=None,
                   help="override the config's L1-only steps (the first ones of --steps)")
    add_resume_args(p)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: the config's)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="cuda: train on the GPU")
    return p


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), _run, argv)


def _run(args: argparse.Namespace, argv: list[str]) -> int:
    cfg = CONFIGS[args.config]
    if args.steps is not None:
        cfg = replace(cfg, steps=args.steps)
    if args.l1_steps is not None:
        cfg = replace(cfg, l1_steps=args.l1_steps)
    if args.threads is not None:
        cfg = replace(cfg, threads=args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise TrainInpainterError("--device cuda: this torch has no CUDA device; use --device cpu")
    result = train(args.data, cfg, out=args.out, seed=args.seed, resume=args.resume, checkpoint=args.checkpoint,
                   command=card.command_line(PROG, card.reproducing_argv(argv)), device=args.device)
    print(result.line())
    return 0


if __name__ == "__main__":
    sys.exit(main())
