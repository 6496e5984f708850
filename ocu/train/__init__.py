"""Training, export and evaluation of the OCU's obstacle detector.

Entry points (each ``get_args_parser()`` + ``main(args) -> int``, and
``cli(argv) -> int``): `ocu.train.train` (train), `ocu.train.export`
(checkpoint -> ONNX), `ocu.train.evaluate` (COCO and window mAP, RAW and
JPEG), `ocu.train.record` (deck frames -> COCO folder; 80/10/10 split).
Needs torch, torchvision, onnx and pycocotools (or faster-coco-eval) beside
the OCU's own dependencies.
"""
