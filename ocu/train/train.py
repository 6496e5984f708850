"""``nanonav train``: trains the obstacle detector (SSD MobileNetV2, grey input).

The defaults are the paper's recipe (Sec. III-C): sigmoid focal loss
(alpha 0.75, gamma 2) + smooth L1, SGD momentum 0.9, cosine decay from lr 0.08
with warm-up, batch 16, random horizontal flip + SSD random crop, 20,000 steps,
width 1.0. Every value is a flag. Data: a COCO folder (``--data``) or
``--synthetic N`` frames generated once into ``--cache-dir``.

    python -m ocu.train.train --synthetic 3000 --width-mult 0.5 --steps 4000 \
        --output-dir runs/w05
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ocu.train.data import (
    CocoFolder,
    ConcatFolders,
    StepBatchSampler,
    collate,
    ensure_synthetic,
)
from ocu.train.engine import (
    NonFiniteLossError,
    TrainState,
    cosine_with_warmup,
    load_checkpoint,
    save_checkpoint,
    set_rng_states,
    train_steps,
)
from ocu.train.model import DetectionLoss, ModelConfig, build_model, count_parameters
from ocu.train.presets import DetectionPresetTrain

__all__ = ["cli", "get_args_parser", "main"]


def get_args_parser(add_help: bool = True) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Train the nanonav obstacle detector",
        add_help=add_help,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    d = p.add_argument_group("data")
    d.add_argument(
        "--data",
        type=str,
        action="append",
        default=None,
        help="COCO folder (or its annotations.json); repeat to train on several",
    )
    d.add_argument(
        "--synthetic",
        type=int,
        default=0,
        metavar="N",
        help="train on N synthetic frames generated into --cache-dir",
    )
    d.add_argument("--cache-dir", type=str, default="data/synthetic")
    d.add_argument(
        "--data-seed",
        type=int,
        default=0,
        help="base seed of the synthetic set (its train split uses 3s+1)",
    )
    d.add_argument("--workers", type=int, default=0, help="data-loader processes")
    m = p.add_argument_group("model")
    m.add_argument("--width-mult", type=float, default=1.0)
    m.add_argument("--input-size", type=int, nargs=2, default=[244, 324], metavar=("H", "W"))
    o = p.add_argument_group("optimisation")
    o.add_argument("--steps", type=int, default=20_000)
    o.add_argument("--batch-size", "-b", type=int, default=16)
    o.add_argument("--lr", type=float, default=0.08)
    o.add_argument("--momentum", type=float, default=0.9)
    o.add_argument(
        "--weight-decay",
        type=float,
        default=4e-5,
        help="L2 on all weights (the TF zoo config's 4e-5)",
    )
    o.add_argument("--warmup-steps", type=int, default=1000)
    o.add_argument(
        "--warmup-factor",
        type=float,
        default=1 / 3,
        help="warm-up starts at lr * this (TF zoo: 0.0267 / 0.08)",
    )
    o.add_argument("--clip-grad", type=float, default=0.0, help="max grad norm, 0 = off")
    o.add_argument("--focal-alpha", type=float, default=0.75)
    o.add_argument("--focal-gamma", type=float, default=2.0)
    o.add_argument("--hflip-prob", type=float, default=0.5)
    o.add_argument("--no-iou-crop", action="store_true", help="disable the SSD random crop")
    r = p.add_argument_group("run")
    r.add_argument("--output-dir", type=str, default="runs/detector")
    r.add_argument("--checkpoint-every", type=int, default=500)
    r.add_argument("--resume", type=str, default="", help="checkpoint to resume from")
    r.add_argument(
        "--init-from",
        type=str,
        default="",
        help="fine-tune: start from this checkpoint's weights (same model), with a new "
        "schedule, optimiser and step count (unlike --resume, which continues a run)",
    )
    r.add_argument("--device", type=str, default="cuda" if torch.cuda.is_available() else "cpu")
    r.add_argument("--threads", type=int, default=0, help="torch CPU threads, 0 = default")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--log-every", type=int, default=10)
    r.add_argument("--no-progress", action="store_true", help="log lines instead of a bar")
    return p


def training_set(paths: list[Path], transforms: DetectionPresetTrain) -> CocoFolder | ConcatFolders:
    """One COCO folder, or several concatenated; they must name the same classes."""
    parts = [CocoFolder(p, transforms) for p in paths]
    return parts[0] if len(parts) == 1 else ConcatFolders(parts)


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def main(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    resume = load_checkpoint(args.resume) if args.resume else None
    if resume is not None:
        # The checkpoint's recipe wins, so a resumed run is the same run; only
        # where to write, the device, the bar and the total steps may change.
        keep = {"resume", "output_dir", "device", "no_progress", "workers", "threads", "steps"}
        for k, v in resume["args"].items():
            if k not in keep:
                setattr(args, k, v)
    _seed_everything(args.seed)
    device = torch.device(args.device)
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)

    if isinstance(args.data, str):  # a checkpoint written before --data could repeat
        args.data = [args.data]
    if args.data:
        data_paths = [Path(d) for d in args.data]
    elif args.synthetic:
        data_paths = [ensure_synthetic(args.cache_dir, args.synthetic, args.data_seed, "train")]
    else:
        print("error: give --data COCO_FOLDER or --synthetic N", file=sys.stderr)
        return 2
    input_size = (int(args.input_size[0]), int(args.input_size[1]))
    preset = DetectionPresetTrain(input_size, args.hflip_prob, not args.no_iou_crop)
    try:
        dataset = training_set(data_paths, preset)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    config = ModelConfig(
        width_mult=args.width_mult,
        input_height=input_size[0],
        input_width=input_size[1],
        class_names=dataset.class_names,
    )
    model = build_model(config).to(device)
    loss_fn = DetectionLoss(alpha=args.focal_alpha, gamma=args.focal_gamma)
    # No weight decay on BatchNorm and biases (torchvision's --norm-weight-decay 0 habit).
    decay, no_decay = [], []
    for _, prm in model.named_parameters():
        (decay if prm.ndim > 1 else no_decay).append(prm)
    optimizer = torch.optim.SGD(
        [
            {"params": decay, "weight_decay": args.weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ],
        lr=args.lr,
        momentum=args.momentum,
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, cosine_with_warmup(args.steps, args.warmup_steps, args.warmup_factor)
    )
    state = TrainState()
    if args.init_from and resume is None:
        init = load_checkpoint(args.init_from)
        if init.get("model_config") != config.to_dict():
            print(
                f"error: --init-from {args.init_from} holds another model "
                f"({init.get('model_config')}), not {config.to_dict()}",
                file=sys.stderr,
            )
            return 2
        model.load_state_dict(init["model"])
        print(f"fine-tuning from {args.init_from} (its step {init.get('step')})", flush=True)
    if resume is not None:
        model.load_state_dict(resume["model"])
        optimizer.load_state_dict(resume["optimizer"])
        scheduler.load_state_dict(resume["scheduler"])
        state = TrainState(step=int(resume["step"]), history=list(resume.get("history", [])))
        set_rng_states(resume["rng"])
        print(f"resumed from {args.resume} at step {state.step}", flush=True)

    print(
        f"data {', '.join(map(str, data_paths))} ({len(dataset)} images), "
        f"model width {args.width_mult} "
        f"input {input_size[0]}x{input_size[1]}, {count_parameters(model) / 1e6:.2f} M params, "
        f"{model.anchors.shape[0]} anchors, device {device}, steps {state.step}->{args.steps}",
        flush=True,
    )
    sampler = StepBatchSampler(len(dataset), args.batch_size, args.seed, state.step, args.steps)
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_sampler=sampler,
        num_workers=args.workers,
        collate_fn=collate,
        persistent_workers=False,
    )
    args_dict = vars(args).copy()

    def checkpoint(s: TrainState) -> None:
        save_checkpoint(
            out / f"checkpoint_{s.step:06d}.pth", args_dict, model, optimizer, scheduler, s
        )
        save_checkpoint(out / "checkpoint.pth", args_dict, model, optimizer, scheduler, s)

    t0 = time.perf_counter()
    try:
        train_steps(
            model,
            loss_fn,
            optimizer,
            scheduler,
            loader,
            state,
            args.steps,
            device,
            clip_grad=args.clip_grad,
            log_every=args.log_every,
            on_checkpoint=checkpoint,
            checkpoint_every=args.checkpoint_every,
            progress=not args.no_progress,
        )
    except NonFiniteLossError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 1
    elapsed = time.perf_counter() - t0
    checkpoint(state)
    (out / "history.json").write_text(json.dumps(state.history, indent=1) + "\n")
    print(
        f"done: {state.step} steps in {elapsed / 60:.1f} min -> {out / 'checkpoint.pth'}",
        flush=True,
    )
    return 0


def cli(argv: list[str] | None = None) -> int:
    return main(get_args_parser().parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(cli())
