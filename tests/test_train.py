"""The training pieces: model shapes, loss, augmentation, a tiny run, exact resume."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from ocu.sim.dataset import generate, split_seed
from ocu.train import train as train_mod
from ocu.train.data import CocoFolder, StepBatchSampler
from ocu.train.engine import cosine_with_warmup, load_checkpoint
from ocu.train.model import DetectionLoss, ModelConfig, build_model
from ocu.train.presets import DetectionPresetTrain

pytestmark = pytest.mark.unit

TINY = (122, 162)  # half the deck's frame: the tests' input size


@pytest.fixture(scope="module")
def tiny_coco(tmp_path_factory) -> Path:
    # Seed 99's train split: far from any seed the shipped model used.
    out = tmp_path_factory.mktemp("coco")
    return generate(out, 4, split_seed(99, "train"), "train", progress=False)


def _args(data: Path, out: Path, steps: int, **kw: object) -> list[str]:
    argv = [
        "--data",
        str(data),
        "--output-dir",
        str(out),
        "--steps",
        str(steps),
        "--width-mult",
        "0.25",
        "--input-size",
        *map(str, TINY),
        "--batch-size",
        "4",
        "--lr",
        "0.02",
        "--warmup-steps",
        "0",
        "--no-iou-crop",
        "--hflip-prob",
        "0",
        "--log-every",
        "1",
        "--no-progress",
        "--checkpoint-every",
        "3",
        "--seed",
        "1",
    ]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return argv


def test_model_outputs_match_the_anchor_count_at_native_size() -> None:
    model = build_model(ModelConfig(width_mult=0.35)).eval()
    cls_logits, deltas = model(torch.zeros(2, 1, 244, 324))
    a = model.anchors.shape[0]
    assert cls_logits.shape == (2, a, 5)
    assert deltas.shape == (2, a, 4)
    # First conv takes the grey channel directly.
    assert model.backbone.stage1[0][0].in_channels == 1
    # Six maps: 21x16 and 11x8 taps plus four extra blocks, 6 anchors each (SSDLite's).
    assert a == 6 * (21 * 16 + 11 * 8 + 6 * 4 + 3 * 2 + 2 * 1 + 1 * 1)


def test_width_multiplier_scales_the_taps_and_extras() -> None:
    full = build_model(ModelConfig(width_mult=1.0)).backbone.out_channels
    half = build_model(ModelConfig(width_mult=0.5)).backbone.out_channels
    assert full == [576, 1280, 512, 256, 256, 128]
    assert half[0] == 288 and half[2:] == [256, 128, 128, 64]


def test_loss_is_finite_and_zero_box_loss_on_negatives() -> None:
    model = build_model(ModelConfig(width_mult=0.25, input_height=TINY[0], input_width=TINY[1]))
    loss_fn = DetectionLoss()
    cls_logits, deltas = model(torch.zeros(2, 1, *TINY))
    targets = [
        {"boxes": torch.tensor([[10.0, 10.0, 60.0, 90.0]]), "labels": torch.tensor([3])},
        {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64)},
    ]
    losses = loss_fn(cls_logits, deltas, model.anchors, targets)
    assert all(math.isfinite(v.detach().item()) for v in losses.values())
    neg = loss_fn(cls_logits[1:], deltas[1:], model.anchors, targets[1:])
    assert neg["bbox_regression"].detach().item() == 0.0
    assert neg["classification"].detach().item() > 0.0  # every anchor is a negative


def test_train_preset_keeps_boxes_on_the_pixels(tiny_coco: Path) -> None:
    ds = CocoFolder(tiny_coco, DetectionPresetTrain(TINY, hflip_prob=1.0, iou_crop=True))
    torch.manual_seed(0)
    for i in range(len(ds)):
        image, target = ds[i]
        assert image.shape == (1, *TINY) and image.dtype == torch.float32
        assert float(image.min()) >= -1.0 and float(image.max()) <= 1.0
        b = target["boxes"]
        assert len(b) == len(target["labels"])
        if len(b):
            assert float(b[:, 0::2].min()) >= 0 and float(b[:, 2].max()) <= TINY[1]
            assert bool((b[:, 2] > b[:, 0]).all() and (b[:, 3] > b[:, 1]).all())


def test_step_sampler_is_a_function_of_the_step() -> None:
    full = list(StepBatchSampler(10, 3, seed=5, start_step=0, total_steps=7))
    tail = list(StepBatchSampler(10, 3, seed=5, start_step=4, total_steps=7))
    assert tail == full[4:]
    assert len({i for b in full[:3] for i, _ in b}) == 9  # one epoch: no repeats


def test_cosine_schedule_warms_up_then_decays_to_zero() -> None:
    f = cosine_with_warmup(100, 10, 0.25)
    assert f(0) == pytest.approx(0.25)
    assert f(10) == pytest.approx(1.0)
    assert f(55) == pytest.approx(0.5)
    assert f(100) == pytest.approx(0.0, abs=1e-9)


def test_tiny_run_lowers_the_loss(tiny_coco: Path, tmp_path: Path) -> None:
    args = train_mod.get_args_parser().parse_args(_args(tiny_coco, tmp_path, 12, lr=0.05))
    assert train_mod.main(args) == 0
    hist = load_checkpoint(tmp_path / "checkpoint.pth")["history"]
    losses = [h["loss"] for h in hist]
    assert len(losses) == 12
    assert sum(losses[-3:]) / 3 < 0.7 * sum(losses[:3]) / 3


def test_resume_continues_at_the_right_step_and_matches(tiny_coco: Path, tmp_path: Path) -> None:
    straight = tmp_path / "straight"
    parser = train_mod.get_args_parser()
    assert train_mod.main(parser.parse_args(_args(tiny_coco, straight, 6, threads=1))) == 0
    resumed = tmp_path / "resumed"
    argv = _args(tiny_coco, resumed, 6, threads=1)
    argv += ["--resume", str(straight / "checkpoint_000003.pth")]
    assert train_mod.main(parser.parse_args(argv)) == 0
    a = load_checkpoint(straight / "checkpoint.pth")
    b = load_checkpoint(resumed / "checkpoint.pth")
    assert a["step"] == b["step"] == 6
    assert [h["step"] for h in b["history"]] == [1, 2, 3, 4, 5, 6]
    for k, v in a["model"].items():
        assert torch.allclose(v.float(), b["model"][k].float(), atol=1e-5), k


def test_non_finite_loss_stops_the_run(tiny_coco: Path, tmp_path: Path, capsys) -> None:
    args = train_mod.get_args_parser().parse_args(_args(tiny_coco, tmp_path, 3, lr=1e30))
    assert train_mod.main(args) == 1
    assert "non-finite loss" in capsys.readouterr().err


def test_several_folders_train_as_one_set(tiny_coco: Path, tmp_path: Path) -> None:
    from ocu.train.data import ConcatFolders

    a, b = CocoFolder(tiny_coco), CocoFolder(tiny_coco)
    both = ConcatFolders([a, b])
    assert len(both) == 8 and both.class_names == a.class_names
    img, tgt = both[(5, 123)]
    ref_img, ref_tgt = b[(1, 123)]
    assert torch.equal(img, ref_img) and torch.equal(tgt["boxes"], ref_tgt["boxes"])
    with pytest.raises(IndexError):
        both[8]
    argv = [*_args(tiny_coco, tmp_path, 2), "--data", str(tiny_coco)]
    assert train_mod.main(train_mod.get_args_parser().parse_args(argv)) == 0


def test_init_from_fine_tunes_with_a_new_schedule(tiny_coco: Path, tmp_path: Path, capsys) -> None:
    parser = train_mod.get_args_parser()
    first = tmp_path / "first"
    assert train_mod.main(parser.parse_args(_args(tiny_coco, first, 3))) == 0
    base = load_checkpoint(first / "checkpoint.pth")
    tuned = tmp_path / "tuned"
    argv = [*_args(tiny_coco, tuned, 2, lr=0.0), "--init-from", str(first / "checkpoint.pth")]
    assert train_mod.main(parser.parse_args(argv)) == 0
    out = load_checkpoint(tuned / "checkpoint.pth")
    # A new run (step count from 0), starting from the first run's weights: with
    # lr 0 the convolution weights stay exactly those (BatchNorm statistics move).
    assert out["step"] == 2
    convs = [k for k, v in base["model"].items() if v.ndim == 4]
    assert convs and all(torch.equal(base["model"][k], out["model"][k]) for k in convs)
    # Another model's checkpoint is refused, with the reason.
    wrong = _args(tiny_coco, tmp_path / "wrong", 1, width_mult=0.5)
    wrong += ["--init-from", str(first / "checkpoint.pth")]
    assert train_mod.main(parser.parse_args(wrong)) == 2
    assert "holds another model" in capsys.readouterr().err


def test_weights_file_exports_and_fine_tunes(tiny_coco: Path, tmp_path: Path) -> None:
    from ocu.train.export import load_model, save_weights

    parser = train_mod.get_args_parser()
    assert train_mod.main(parser.parse_args(_args(tiny_coco, tmp_path / "run", 3))) == 0
    full = load_checkpoint(tmp_path / "run" / "checkpoint.pth")
    w = save_weights(full, tmp_path / "detector.pth")
    assert set(load_checkpoint(w)) == {"model_config", "model", "step"}
    assert w.stat().st_size < (tmp_path / "run" / "checkpoint.pth").stat().st_size
    model, _ = load_model(w)
    for k, v in model.state_dict().items():
        assert torch.equal(v, full["model"][k]), k
    argv = [*_args(tiny_coco, tmp_path / "tuned", 1), "--init-from", str(w)]
    assert train_mod.main(parser.parse_args(argv)) == 0
