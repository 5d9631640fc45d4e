"""lt-segment: segment every image of a dataset (or a folder) into Cityscapes trainId label PNGs.

    lt-segment --dataset DIR --weights espnetv2_s_2.0_city_1024x512.pth    # ESPNetv2 (recognised by its keys)
    lt-segment --dataset DIR --weights espnetv2_s_2.0_city_1024x512.pth --input-size native   # the photo's own size
    lt-segment --dataset DIR --weights W.pth --scales 1024x512,native   # average probabilities over two sizes
    lt-segment --dataset DIR --model espnet --weights decoder/espnet_p_2_q_8.pth --probabilities --previews
    lt-segment --dataset DIR --weights W.pth --input-scale focal     # keep aspect, Cityscapes pixel scale (each image's fx)
    lt-segment --images photos/ --out labels/ --model torchscript --weights model.pt   # model.json sidecar
    lt-segment --images photos/ --out labels/ --model onnx --weights model.onnx --input-size 1024x512
    lt-segment --dataset DIR --model labels --labels-from cityscapes_style_pngs/ --label-kind label_ids
    lt-segment --dataset DIR --weights W.pth --workers 16 --block 32   # blocks of 32 images as Dask tasks

Network input: --input-size WxH is the size every photo is stretched to (the model's training
size, 1024x512, with --input-scale train or fit); --input-size native runs each photo at its own
size (rounded to the model's stride; the same as --input-scale native). --input-scale says how a
photo maps into the network where that is not a stretch: focal (keep the aspect ratio, scale so
the camera's fx matches Cityscapes' 1131 px; fx from each image's camera in the manifest, or
--focal / KITTI calib/ files with --images), fit (keep the aspect ratio inside --input-size).
--scales LIST runs several of these (entries WxH or a scale name) and averages the class
probabilities at the photo's size. Without any of them the model's default is used: ESPNetv2
1024x512 and native fused (chosen in docs/results/espnetv2_input_size.md; --input-size 1024x512 is
one pass, about half the time), ESPNet 1024x512. Each size's probabilities are also averaged
with the photo mirrored left-right with --flip (off by default: on the real frames it gained
person IoU and lost car IoU at twice the network time, docs/results/precision_real.md), and
confidence/<label>.png (255 x the largest class probability) is written beside every label for
lt-transfer --min-confidence (docs/results/precision_real.md; --no-confidence: labels only).

Images already done are skipped unless --overwrite; an unreadable image is reported and skipped;
the exit status is 2 when any image failed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from toolkit import segment
from toolkit.options import default_of
from toolkit.parallel import executor_from_args
from toolkit.segment.models import CHANNEL_ORDERS, INPUT_SCALES, LABEL_KINDS, MODEL_KINDS, OUTPUT_KINDS, ModelSpec
from toolkit.segment.stage import SegmentOptions

from ._options import EXIT_BAD_INPUT, add_execution_options, add_out, make_parser, options_from_args, run_tool


def _default(name):
    return default_of(SegmentOptions, name)


def build_parser():
    p = make_parser("lt-segment", "Segment a dataset's images (or a folder) into trainId label PNGs (255 = void).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--dataset", type=Path, help="dataset directory or dataset.toml: labels go where its manifest expects them")
    src.add_argument("--images", type=Path, help="a folder of photos (recursive); needs --out")
    add_out(p, required=False, help="with --images: output folder (mirrors the photo tree)")
    p.add_argument("--campaign", action="append", default=None,
                   help="with --dataset: only this campaign (repeatable)")
    p.add_argument("--model", choices=("auto",) + MODEL_KINDS, default=_default("model"),
                   help="auto: from --weights (ESPNetv2 or ESPNet by the checkpoint's keys, TorchScript "
                        "archive, .onnx) or --labels-from; espnetv2: ESPNetv2 s=2.0/1.5 Cityscapes weights; espnet: "
                        "ESPNet/ESPNet-C weights; torchscript / onnx: a model file; labels: pass-through")
    p.add_argument("--weights", type=Path,
                   help="ESPNetv2 / ESPNet checkpoint (.pth) or the TorchScript / ONNX model file")
    p.add_argument("--variant", choices=("decoder", "encoder"), default=_default("variant"),
                   help="ESPNet (decoder) or ESPNet-C (encoder); checked against the checkpoint, read from it if omitted")
    p.add_argument("--device", default=_default("device"), help="cpu or cuda (torch models)")
    p.add_argument("--batch", type=int, default=_default("batch"), help="images per network call")
    p.add_argument("--threads", type=int, default=_default("threads"),
                   help="torch CPU threads (default: torch's, one per core, in-process; 1 per Dask worker; on cores busy "
                        "with other work 1 is often faster)")
    p.add_argument("--input-size", type=str, default=_default("input_size"),
                   help="WIDTHxHEIGHT every photo is stretched to, or native: each photo at its own size rounded to "
                        "the model's stride (none of --input-size/--input-scale/--scales: the model's default, ESPNetv2 "
                        "1024x512 and native fused, ESPNet 1024x512)")
    p.add_argument("--input-scale", choices=INPUT_SCALES, default=_default("input_scale"),
                   help="train: stretch to --input-size; focal: keep the aspect ratio at Cityscapes' pixel scale (each "
                        "image's fx); fit: keep the aspect ratio inside --input-size; native: = --input-size native")
    p.add_argument("--scales", type=str, default=_default("scales"),
                   help="several input sizes, comma-separated (WxH or a scale name, e.g. 1024x512,native): class "
                        "probabilities averaged at the photo's size")
    p.add_argument("--focal", type=float, default=_default("focal"),
                   help="with --images and --input-scale focal: the photos' fx [px]")
    p.add_argument("--probabilities", action="store_true",
                   help="also write <label>.npy: float16 (H, W, 20) class probabilities in histogram-bin order")
    p.add_argument("--previews", action="store_true", help="also write preview/<label>.png in Cityscapes colours")
    p.add_argument("--confidence", action=argparse.BooleanOptionalAction, default=_default("confidence"),
                   help="write confidence/<label>.png: 8-bit, 255 x the largest class probability per pixel, what "
                        "lt-transfer --min-confidence reads (default: on; --no-confidence: labels only)")
    p.add_argument("--flip", action=argparse.BooleanOptionalAction, default=_default("flip"),
                   help="test-time flip: also segment each photo mirrored left-right and average the class "
                        "probabilities (twice the network time; default: off; docs/results/precision_real.md)")
    p.add_argument("--report", type=Path, default=None, help="write the run's JSON report here")
    add_execution_options(p)
    p.add_argument("--block", type=int, default=_default("block"),
                   help="images per Dask task (each worker loads the model once and keeps it)")
    g = p.add_argument_group("TorchScript / ONNX conventions (override the model's JSON sidecar)")
    g.add_argument("--model-config", type=Path, default=None, help="JSON sidecar (default: the model file with .json)")
    g.add_argument("--channel-order", choices=CHANNEL_ORDERS, default=_default("channel_order"))
    g.add_argument("--pixel-scale", type=float, default=_default("pixel_scale"),
                   help="x = (pixel * scale - mean) / std, pixels 0..255")
    g.add_argument("--mean", type=float, nargs=3, default=None)
    g.add_argument("--std", type=float, nargs=3, default=None)
    g.add_argument("--output-kind", choices=OUTPUT_KINDS, default=_default("output_kind"))
    g.add_argument("--classes", choices=("train_ids", "label_ids"), default=_default("classes"),
                   help="what the output channels are (a list of trainIds goes in the sidecar)")
    g = p.add_argument_group("pass-through (--model labels)")
    g.add_argument("--labels-from", type=Path, default=None, help="folder of label PNGs named like the photos")
    g.add_argument("--label-kind", choices=LABEL_KINDS, default=_default("label_kind"),
                   help="train_ids / label_ids (8-bit grey or palette) or color (Cityscapes colours)")
    return p


def options(args) -> SegmentOptions:
    """The stage's options from parsed arguments (--campaign, repeatable, is ``campaigns``)."""
    return options_from_args(SegmentOptions, args, campaigns=args.campaign)


def model_spec(args) -> ModelSpec:
    """The model spec of parsed arguments (see :func:`toolkit.segment.stage.model_spec`)."""
    return segment.model_spec(options(args))


def main(args) -> int:
    report = segment.run(args.dataset, options(args), images=args.images, out=args.out,
                         executor=executor_from_args(args), overwrite=args.overwrite, report=args.report)
    if not args.quiet:
        print(report.summary())
    if report.failed:
        print(f"error: {len(report.failed)} image(s) failed, e.g. {report.failed[0][1]}; "
              "fix or remove them and rerun (finished images are kept)", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "segment")


if __name__ == "__main__":
    raise SystemExit(run())
