"""The training loop, checkpoints and the learning-rate schedule.

As torchvision's references/detection engine, but step-based (the paper
counts steps, not epochs) and resumable exactly: a checkpoint carries the
args, model, optimiser, scheduler, step and RNG states, and the data order is
a function of the step (`ocu.train.data.StepBatchSampler`).
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ocu.train.model import DetectionLoss, NanoSSD

__all__ = [
    "NonFiniteLossError",
    "TrainState",
    "cosine_with_warmup",
    "load_checkpoint",
    "save_checkpoint",
    "train_steps",
]


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or inf: the run stops instead of training on garbage."""


def cosine_with_warmup(
    total_steps: int, warmup_steps: int, warmup_factor: float
) -> Callable[[int], float]:
    """TF's ``cosine_decay_with_warmup`` as a LambdaLR factor: linear from
    ``warmup_factor`` to 1 over the warm-up, then half a cosine down to 0 at
    ``total_steps``."""

    def factor(step: int) -> float:
        if warmup_steps > 0 and step < warmup_steps:
            return warmup_factor + (1.0 - warmup_factor) * step / warmup_steps
        progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    return factor


@dataclass
class TrainState:
    step: int = 0  # optimiser steps done
    history: list[dict[str, float]] = field(default_factory=list)  # logged losses


def rng_states() -> dict[str, Any]:
    states: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_rng_states(states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    np.random.set_state(states["numpy"])
    random.setstate(states["python"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def save_checkpoint(
    path: Path,
    args: dict[str, Any],
    model: NanoSSD,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    state: TrainState,
) -> None:
    ckpt = {
        "args": args,
        "model_config": model.config.to_dict(),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "step": state.step,
        "history": state.history,
        "rng": rng_states(),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    # Write then rename: a run killed mid-save never leaves a torn checkpoint.
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(ckpt, tmp)
    tmp.replace(path)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    # weights_only=False: the checkpoint holds RNG states and plain dicts we wrote ourselves.
    return torch.load(path, map_location=map_location, weights_only=False)


def _to(targets: list[dict[str, Any]], device: torch.device) -> list[dict[str, Tensor]]:
    return [{"boxes": t["boxes"].to(device), "labels": t["labels"].to(device)} for t in targets]


def train_steps(
    model: NanoSSD,
    loss_fn: DetectionLoss,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    batches: Iterable[tuple[Tensor, list[dict[str, Any]]]],
    state: TrainState,
    total_steps: int,
    device: torch.device,
    clip_grad: float = 0.0,
    log_every: int = 10,
    on_checkpoint: Callable[[TrainState], None] | None = None,
    checkpoint_every: int = 0,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> TrainState:
    """Runs optimiser steps ``state.step .. total_steps - 1`` over ``batches``
    (which must yield exactly those steps' batches). Raises NonFiniteLossError
    on a NaN/inf loss, before the optimiser applies it."""
    from tqdm import tqdm

    model.train()
    anchors = model.anchors.to(device)
    bar = tqdm(
        total=total_steps,
        initial=state.step,
        disable=not progress,
        dynamic_ncols=True,
        mininterval=2.0,
        desc="train",
    )
    t_last, n_last = time.perf_counter(), 0
    sums: dict[str, float] = {}
    try:
        for images, targets in batches:
            if state.step >= total_steps:
                break
            images = images.to(device, non_blocking=True)
            cls_logits, bbox_regression = model(images)
            losses = loss_fn(cls_logits, bbox_regression, anchors, _to(targets, device))
            loss = sum(losses.values())
            if not torch.isfinite(loss):
                parts = ", ".join(f"{k} {float(v.detach()):.4g}" for k, v in losses.items())
                raise NonFiniteLossError(
                    f"non-finite loss at step {state.step} ({parts}); stopping. "
                    "Try a lower --lr, a longer --warmup-steps or --clip-grad."
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if clip_grad > 0:
                nn.utils.clip_grad_norm_(model.parameters(), clip_grad)
            optimizer.step()
            scheduler.step()
            state.step += 1
            n_last += images.shape[0]
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            sums["loss"] = sums.get("loss", 0.0) + float(loss.detach())
            sums["_n"] = sums.get("_n", 0.0) + 1
            bar.update(1)
            if state.step % log_every == 0 or state.step == total_steps:
                now = time.perf_counter()
                ips = n_last / max(now - t_last, 1e-9)
                n = sums.pop("_n")
                means = {k: v / n for k, v in sums.items()}
                lr = optimizer.param_groups[0]["lr"]
                state.history.append({"step": state.step, "lr": lr, "img_s": ips, **means})
                bar.set_postfix(loss=f"{means['loss']:.3f}", img_s=f"{ips:.1f}", lr=f"{lr:.4f}")
                if not progress:
                    log(
                        f"step {state.step}/{total_steps} loss {means['loss']:.4f} "
                        f"cls {means['classification']:.4f} box {means['bbox_regression']:.4f} "
                        f"lr {lr:.5f} {ips:.1f} img/s"
                    )
                t_last, n_last, sums = now, 0, {}
            if on_checkpoint and checkpoint_every and state.step % checkpoint_every == 0:
                on_checkpoint(state)
    finally:
        bar.close()
    return state
