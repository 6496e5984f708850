"""``nanonav quantise``: static int8 quantisation of the detector with ONNX Runtime.

The float model (``nanonav export``'s file) is quantised by ONNX Runtime's
quantizer: weights int8 per output channel, activations uint8 with ranges
calibrated on real frames (a COCO folder, such as a generated validation
split: never the test split that scores the result), in the QDQ format that
ONNX Runtime fuses into integer kernels on the CPU.

The SSD heads stay float by default (``--quantise-heads`` quantises them
too): their outputs are logits and box deltas, whose one 8-bit range per
tensor cannot hold both the rare confident logit and the many background
ones. Measured on the shipped model (docs/performance.md), quantising the
heads as well cost 13 points of mAP and made the scores under-confident
(recall at 0.5 fell from 84 % to 37 %); the backbone alone costs under one.

The result keeps the float model's metadata (class names, activation,
model config, training step) and adds ``quantisation``, so the OCU loads
it as any model (``nanonav fly --model``, ``nanonav eval --model``).

    nanonav quantise --calibration VAL_FOLDER [--model IN.onnx] [--output OUT.onnx]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

import ocu

__all__ = ["cli", "get_args_parser", "main", "quantise_model"]

DEFAULT_MODEL = Path(ocu.__file__).resolve().parent / "models" / "detector.onnx"
#: Calibration frames: ranges settle within a hundred frames of varied scenes.
DEFAULT_FRAMES = 100
#: Nodes of the SSD heads, as the exporter names them.
_HEAD_MARK = "/head/"


class QuantiseError(ValueError):
    """Input the quantiser cannot use (a missing model, an empty folder)."""


def _calibration_frames(folder: str | Path, n: int) -> list[np.ndarray]:
    """Up to ``n`` frames of a COCO folder, spread evenly over it."""
    from ocu.train.data import CocoFolder, annotations_path

    if not annotations_path(folder).is_file():
        raise QuantiseError(f"calibration folder {folder}: no annotations.json")
    ds = CocoFolder(folder)
    if len(ds) == 0:
        raise QuantiseError(f"calibration folder {folder}: no images")
    picks = np.linspace(0, len(ds) - 1, num=min(n, len(ds))).round().astype(int)
    return [ds.raw(int(i))[0] for i in picks]


def quantise_model(
    model: str | Path,
    output: str | Path,
    calibration: str | Path,
    frames: int = DEFAULT_FRAMES,
    quantise_heads: bool = False,
) -> Path:
    """Writes the int8 model of ``model`` to ``output``; returns its path."""
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from ocu.detector import OnnxDetector

    model, output = Path(model), Path(output)
    if not model.is_file():
        raise QuantiseError(f"model {model}: no such file")
    if frames < 1:
        raise QuantiseError(f"frames must be >= 1, got {frames}")
    # The float model's own loader checks it and gives its input size.
    det = OnnxDetector(model)
    grays = _calibration_frames(calibration, frames)

    class Frames(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(grays)

        def get_next(self) -> dict[str, np.ndarray] | None:
            gray = next(self._it, None)
            return None if gray is None else {"image": det._input(gray)[None, None]}

    output.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        # Shape inference and graph clean-up the quantizer expects first.
        quant_pre_process(str(model), str(pre), skip_symbolic_shape=True)
        graph = onnx.load(str(pre)).graph
        exclude = [] if quantise_heads else [n.name for n in graph.node if _HEAD_MARK in n.name]
        quantize_static(
            str(pre),
            str(output),
            Frames(),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            nodes_to_exclude=exclude,
        )
    proto = onnx.load(str(output))
    source = {
        p.key: p.value for p in onnx.load(str(model), load_external_data=False).metadata_props
    }
    source["quantisation"] = json.dumps(
        {
            "weights": "int8 per channel",
            "activations": "uint8",
            "format": "QDQ",
            "heads": "int8" if quantise_heads else "float",
            "calibration": Path(calibration).name,
            "frames": len(grays),
            "float_model": model.name,
        }
    )
    del proto.metadata_props[:]
    for k, v in source.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(proto, str(output))
    OnnxDetector(output)  # the OCU's loader accepts it, or this raises
    return output


def get_args_parser(add_help: bool = True) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Static int8 quantisation of the detector (ONNX Runtime), "
        "calibrated on a COCO folder's frames",
        add_help=add_help,
    )
    p.add_argument(
        "--model", type=Path, default=DEFAULT_MODEL, help="the float model (default: the shipped)"
    )
    p.add_argument(
        "--calibration",
        required=True,
        help="COCO folder whose frames calibrate the activations (a validation split, "
        "not the test split)",
    )
    p.add_argument("--output", "-o", type=Path, default=Path("detector_int8.onnx"))
    p.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="calibration frames")
    p.add_argument(
        "--quantise-heads",
        action="store_true",
        help="quantise the SSD heads too (faster, and much less accurate: see the module)",
    )
    return p


def main(args: argparse.Namespace) -> int:
    from ocu.detector import DetectorError

    try:
        out = quantise_model(
            args.model, args.output, args.calibration, args.frames, args.quantise_heads
        )
    except (QuantiseError, DetectorError) as exc:
        print(f"nanonav quantise: {exc}", file=sys.stderr)
        return 2
    size = out.stat().st_size / 1024
    print(f"{out}: int8 ({'heads int8' if args.quantise_heads else 'heads float'}), {size:.0f} KiB")
    return 0


def cli(argv: list[str] | None = None) -> int:
    return main(get_args_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(cli())
