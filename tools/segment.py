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
one pass, about half the time), ESPNet 1024x512.

Images already done are skipped unless --overwrite; an unreadable image is reported and skipped;
the exit status is 2 when any image failed.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from toolkit.errors import InputError
from toolkit.io.atomic import write_text_atomic
from toolkit.segment.models import (CHANNEL_ORDERS, INPUT_SCALES, LABEL_KINDS, MODEL_KINDS,
                                    OUTPUT_KINDS, ModelSpec, detect_model_kind, parse_scales, parse_size)
from toolkit.parallel import executor_from_args
from toolkit.segment.jobs import jobs_for_dataset, jobs_for_folder, segment_in_blocks, segment_jobs

from ._options import EXIT_BAD_INPUT, add_execution_options, make_parser, run_tool


def build_parser():
    p = make_parser("lt-segment", "Segment a dataset's images (or a folder) into trainId label PNGs (255 = void).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--dataset", type=Path, help="dataset directory or dataset.toml: labels go where its manifest expects them")
    src.add_argument("--images", type=Path, help="a folder of photos (recursive); needs --out")
    p.add_argument("--out", type=Path, help="with --images: output folder (mirrors the photo tree)")
    p.add_argument("--campaign", action="append", default=None, help="with --dataset: only this campaign (repeatable)")
    p.add_argument("--model", choices=("auto",) + MODEL_KINDS, default="auto",
                   help="auto (default): from --weights (ESPNetv2 or ESPNet by the checkpoint's keys, TorchScript "
                        "archive, .onnx) or --labels-from; espnetv2: ESPNetv2 s=2.0/1.5 Cityscapes weights; espnet: "
                        "ESPNet/ESPNet-C weights; torchscript / onnx: a model file; labels: pass-through")
    p.add_argument("--weights", type=Path,
                   help="ESPNetv2 / ESPNet checkpoint (.pth) or the TorchScript / ONNX model file")
    p.add_argument("--variant", choices=("decoder", "encoder"), default=None,
                   help="ESPNet (decoder) or ESPNet-C (encoder); checked against the checkpoint, read from it if omitted")
    p.add_argument("--device", default="cpu", help="cpu or cuda (torch models)")
    p.add_argument("--batch", type=int, default=1, help="images per network call")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's, one per core, in-process; 1 per Dask worker; on cores busy "
                        "with other work 1 is often faster)")
    p.add_argument("--input-size", type=str, default=None,
                   help="WIDTHxHEIGHT every photo is stretched to, or native: each photo at its own size rounded to "
                        "the model's stride (none of --input-size/--input-scale/--scales: the model's default, ESPNetv2 "
                        "1024x512 and native fused, ESPNet 1024x512)")
    p.add_argument("--input-scale", choices=INPUT_SCALES, default=None,
                   help="train: stretch to --input-size; focal: keep the aspect ratio at Cityscapes' pixel scale (each "
                        "image's fx); fit: keep the aspect ratio inside --input-size; native: = --input-size native")
    p.add_argument("--scales", type=str, default=None,
                   help="several input sizes, comma-separated (WxH or a scale name, e.g. 1024x512,native): class "
                        "probabilities averaged at the photo's size")
    p.add_argument("--focal", type=float, default=None, help="with --images and --input-scale focal: the photos' fx [px]")
    p.add_argument("--probabilities", action="store_true",
                   help="also write <label>.npy: float16 (H, W, 20) class probabilities in histogram-bin order")
    p.add_argument("--previews", action="store_true", help="also write preview/<label>.png in Cityscapes colours")
    p.add_argument("--report", type=Path, default=None, help="write the run's JSON report here")
    add_execution_options(p)
    p.add_argument("--block", type=int, default=16,
                   help="images per Dask task (each worker loads the model once and keeps it)")
    g = p.add_argument_group("TorchScript / ONNX conventions (override the model's JSON sidecar)")
    g.add_argument("--model-config", type=Path, default=None, help="JSON sidecar (default: the model file with .json)")
    g.add_argument("--channel-order", choices=CHANNEL_ORDERS, default=None)
    g.add_argument("--pixel-scale", type=float, default=None, help="x = (pixel * scale - mean) / std, pixels 0..255")
    g.add_argument("--mean", type=float, nargs=3, default=None)
    g.add_argument("--std", type=float, nargs=3, default=None)
    g.add_argument("--output-kind", choices=OUTPUT_KINDS, default=None)
    g.add_argument("--classes", choices=("train_ids", "label_ids"), default=None,
                   help="what the output channels are (a list of trainIds goes in the sidecar)")
    g = p.add_argument_group("pass-through (--model labels)")
    g.add_argument("--labels-from", type=Path, default=None, help="folder of label PNGs named like the photos")
    g.add_argument("--label-kind", choices=LABEL_KINDS, default="auto",
                   help="train_ids / label_ids (8-bit grey or palette) or color (Cityscapes colours)")
    return p


def input_choice(args) -> tuple[str | None, tuple[int, int] | None, tuple[str, ...]]:
    """(input scale, network size, scales) from --input-size / --input-scale / --scales, checked together."""
    scale, size = args.input_scale, None
    if args.input_size is not None:
        if str(args.input_size).strip().lower() == "native":
            if scale not in (None, "native"):
                raise InputError("--input-size native", f"contradicts --input-scale {scale}", "give one of them")
            scale = "native"
        else:
            size = parse_size(args.input_size)
            if scale in ("focal", "native"):
                raise InputError("--input-size", f"a fixed size does not apply to --input-scale {scale}",
                                 "drop --input-size, or use --input-scale train/fit")
    if args.scales is not None:
        if args.input_size is not None or args.input_scale is not None:
            raise InputError("--scales", "lists the input sizes itself", "drop --input-size / --input-scale")
        return None, None, parse_scales(args.scales)
    return scale, size, ()


def model_spec(args) -> ModelSpec:
    kind = args.model
    if kind == "auto":
        if args.weights is not None:
            kind = detect_model_kind(args.weights)
        elif args.labels_from is not None:
            kind = "labels"
        else:
            raise InputError("--weights", "no model given", "pass --weights FILE (e.g. an ESPNetv2 checkpoint "
                             "espnetv2_s_2.0_city_1024x512.pth), or --labels-from DIR for label images made elsewhere")
    if kind == "labels":
        if args.labels_from is None:
            raise InputError("--labels-from", "--model labels needs the folder of label images", "pass --labels-from DIR")
        return ModelSpec("labels", str(args.labels_from), label_kind=args.label_kind)
    if args.weights is None:
        what = f"an {kind} checkpoint (.pth)" if kind.startswith("espnet") else f"the {kind} model file"
        raise InputError("--weights", f"--model {kind} needs {what}", "pass --weights FILE")
    scale, size, scales = input_choice(args)
    overrides = {"channel_order": args.channel_order, "scale": args.pixel_scale, "mean": args.mean, "std": args.std,
                 "output": args.output_kind, "classes": args.classes}
    if kind.startswith("espnet") and (any(v is not None for v in overrides.values()) or args.model_config):
        raise InputError(f"--model {kind}", f"takes its conventions from the {kind} specification",
                         "drop the TorchScript/ONNX convention options")
    if args.variant is not None and kind != "espnet":
        raise InputError("--variant", f"applies to ESPNet checkpoints, not to {kind}", "drop --variant")
    return ModelSpec(kind, str(args.weights), args.variant, args.device, scale,
                     {k: v for k, v in overrides.items() if v is not None},
                     str(args.model_config) if args.model_config else None,
                     input_size=size, scales=scales)


def main(args) -> int:
    if args.batch < 1:
        raise InputError("--batch", f"must be >= 1, got {args.batch}", "")
    if args.images is not None:
        if args.out is None:
            raise InputError("--images", "needs --out, the folder for the label PNGs", "pass --out DIR")
        jobs = jobs_for_folder(args.images, args.out, args.focal)
    else:
        if args.out is not None or args.focal is not None:
            raise InputError("--dataset", "labels go where the manifest says and fx comes from its cameras",
                             "drop --out / --focal, or use --images")
        jobs = jobs_for_dataset(args.dataset, args.campaign)
    wants_focal = args.input_scale == "focal" or (args.scales is not None and "focal" in parse_scales(args.scales))
    if wants_focal and any(j.focal is None for j in jobs):
        missing = next(j.image for j in jobs if j.focal is None)
        raise InputError("--input-scale focal", f"needs each photo's focal length ({missing} has none)",
                         "pass --focal PX (the camera's fx), or keep KITTI's calib/ beside image_2/")
    if args.report is not None and args.report.exists() and not args.overwrite:
        raise InputError(args.report, "report exists already", "pass --overwrite or another --report path")
    if args.block < 1:
        raise InputError("--block", f"must be >= 1, got {args.block}", "pass a positive number of images per task")
    spec = model_spec(args)
    executor = executor_from_args(args)
    if executor.mode == "sync":
        if args.threads is not None and spec.kind in ("espnetv2", "espnet", "torchscript"):
            from toolkit.segment._deps import require_torch

            require_torch().set_num_threads(max(1, args.threads))
        report = segment_jobs(spec, jobs, batch=args.batch, probabilities=args.probabilities,
                              previews=args.previews, overwrite=args.overwrite)
    else:
        with executor:
            report = segment_in_blocks(spec, jobs, executor, block=args.block, batch=args.batch,
                                       probabilities=args.probabilities, previews=args.previews,
                                       overwrite=args.overwrite, threads=args.threads or 1)
    if args.report is not None:
        write_text_atomic(args.report, json.dumps(report.to_dict(), indent=2, default=str) + "\n", overwrite=True)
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
