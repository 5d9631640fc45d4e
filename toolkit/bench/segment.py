"""Segmentation throughput, for ``lt-bench`` and for reports.

:func:`segmenter_throughput` times a built segmenter end to end (pre-processing, network, argmax,
resize back, optionally probabilities) on synthetic photos of a given size;
:func:`espnet_throughput` does that for an ESPNet checkpoint at the training size (1024 x 512)
and also times the bare network forward. Medians over ``repeats`` after ``warmup`` runs, wall
and process CPU time; the machine's load average is recorded because shared CPUs make wall
numbers noisy (and torch's spinning worker threads make multi-threaded runs on busy cores slow:
compare ``threads=1``).

    python -m toolkit.bench.segment ../shared/data/espnet_cityscapes/decoder/espnet_p_2_q_8.pth
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from ..segment.models import ESPNetSegmenter, Frame, Segmenter
from .harness import Measurement, timed


def _median_seconds(fn, repeats: int, warmup: int) -> tuple[float, float]:
    """Median (wall seconds, process CPU seconds) of ``fn()``."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def _photo(size: tuple[int, int], seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    w, h = size
    # Smooth blobs plus a little noise: a photo-like input (the network's cost does not depend on content).
    base = cv2.resize(rng.integers(0, 256, (h // 16 + 1, w // 16 + 1, 3)).astype(np.uint8), (w, h))
    return np.clip(base.astype(np.int16) + rng.integers(-8, 9, base.shape), 0, 255).astype(np.uint8)


def segmenter_throughput(segmenter: Segmenter, size: tuple[int, int] = (1024, 512), batch: int = 1,
                         repeats: int = 3, warmup: int = 1, probabilities: bool = False) -> dict:
    """Images per second of ``segmenter.segment`` on ``batch`` photos of ``size`` (width, height)."""
    frames = [Frame(_photo(size, i), focal=1131.26, name=f"synthetic_{i}") for i in range(batch)]
    wall, cpu = _median_seconds(lambda: segmenter.segment(frames, probabilities), repeats, warmup)
    return {"size": list(size), "batch": batch, "probabilities": probabilities, "seconds_per_batch": wall,
            "images_per_second": batch / wall, "cpu_seconds_per_image": cpu / batch}


def espnet_throughput(weights, size: tuple[int, int] = (1024, 512), batch: int = 1, repeats: int = 3,
                      warmup: int = 1, threads: int | None = None, device: str = "cpu") -> dict:
    """ESPNet / ESPNet-C images per second at ``size``: network forward alone and end to end."""
    seg = ESPNetSegmenter(weights, device=device)
    torch = seg._torch
    x = torch.zeros(batch, 3, size[1], size[0], device=seg.device)

    def forward():
        with torch.inference_mode():
            seg.module(x)
            if seg.device != "cpu":
                torch.cuda.synchronize()

    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        net, net_cpu = _median_seconds(forward, repeats, warmup)
        end_to_end = segmenter_throughput(seg, size, batch, repeats, warmup)
        used = torch.get_num_threads()
    finally:
        torch.set_num_threads(previous)
    return {"model": f"espnet {seg.info.variant} p={seg.info.p} q={seg.info.q}", "weights": str(weights),
            "parameters": seg.info.parameters, "device": seg.device, "threads": used,
            "size": list(size), "batch": batch, "network_images_per_second": batch / net,
            "network_cpu_seconds_per_image": net_cpu / batch,
            "end_to_end_images_per_second": end_to_end["images_per_second"],
            "end_to_end_cpu_seconds_per_image": end_to_end["cpu_seconds_per_image"],
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


def default_weights(variant: str = "decoder", q: int = 8) -> Path | None:
    """The authors' checkpoint in ``$LT_ESPNET_DIR`` or ``../shared/data/espnet_cityscapes`` beside the checkout."""
    roots = [Path(os.environ["LT_ESPNET_DIR"])] if os.environ.get("LT_ESPNET_DIR") else []
    roots.append(Path(__file__).resolve().parents[3] / "shared" / "data" / "espnet_cityscapes")
    for root in roots:
        path = root / variant / f"espnet_p_2_q_{q}.pth"
        if path.is_file():
            return path
    return None


def _random_weights(variant: str, directory: Path) -> Path:
    """A checkpoint of a randomly initialised network (same cost per image as the trained one)."""
    from ..segment import espnet

    torch = espnet.torch
    torch.manual_seed(0)
    model = espnet.ESPNet(2, 8) if variant == "decoder" else espnet.ESPNetC(2, 8)
    path = directory / f"random_{variant}_p_2_q_8.pth"
    torch.save(model.state_dict(), path)
    return path


def bench_espnet_variants(scale: float = 1.0):
    """ESPNet (q = 8) end to end at 1024 x 512 on one thread, images/s per core, against the bare
    network forward in the same run (the ratio is the pre/post-processing overhead); ESPNet-C and
    torch's default thread count in ``extra``. Not in ``CASES`` (:func:`bench_segmentation` is the
    pipeline's photo-sized case); kept for comparing the two variants."""
    import tempfile

    repeats = max(1, round(3 * scale))
    with tempfile.TemporaryDirectory() as tmp:
        found = {v: default_weights(v) for v in ("decoder", "encoder")}
        paths = {v: w or _random_weights(v, Path(tmp)) for v, w in found.items()}
        dec = espnet_throughput(paths["decoder"], repeats=repeats, threads=1)
        enc = espnet_throughput(paths["encoder"], repeats=repeats, threads=1)
        dec_default = espnet_throughput(paths["decoder"], repeats=repeats)
    return Measurement("segmentation", "images/s", dec["end_to_end_images_per_second"],
                       dec["network_images_per_second"], "ESPNet network forward alone", "",
                       extra={"weights": "authors' Cityscapes" if found["decoder"] else "random (same cost)",
                              "decoder_cpu_seconds_per_image": dec["end_to_end_cpu_seconds_per_image"],
                              "encoder_images_per_second": enc["end_to_end_images_per_second"],
                              "encoder_cpu_seconds_per_image": enc["end_to_end_cpu_seconds_per_image"],
                              "decoder_images_per_second_default_threads": dec_default["end_to_end_images_per_second"],
                              "default_threads": dec_default["threads"], "load_average": dec["load_average"]})


if __name__ == "__main__":
    # On a shared machine torch's default thread count spins on busy cores: compare with 1 thread.
    print(json.dumps([espnet_throughput(w, threads=t) for w in sys.argv[1:] for t in (1, None)], indent=1))


def default_espnetv2_weights(width: str = "2.0") -> Path | None:
    """ESPNetv2's checkpoint in ``$LT_ESPNETV2_DIR`` or ``../shared/data/espnetv2_cityscapes`` beside the checkout."""
    roots = [Path(os.environ["LT_ESPNETV2_DIR"])] if os.environ.get("LT_ESPNETV2_DIR") else []
    roots.append(Path(__file__).resolve().parents[3] / "shared" / "data" / "espnetv2_cityscapes")
    for root in roots:
        path = root / f"espnetv2_s_{width}_city_1024x512.pth"
        if path.is_file():
            return path
    return None


# KITTI's photo size: the real frames the ESPNetv2 default was chosen on.
KITTI_PHOTO_SIZE = (1242, 375)


def bench_segmentation_espnetv2(scale: float = 1.0):
    """lt-bench case ``segmentation_espnetv2``: ESPNetv2 s = 2.0 at 1024 x 512 on one thread, end to
    end in lt-segment's path (:func:`~toolkit.segment.jobs.segment_jobs` with the default segmenter,
    i.e. the CPU inference graph of :func:`~toolkit.segment.espnetv2.optimize_for_cpu`: read a
    KITTI-sized PNG, resize, normalise, network, argmax, labels back at the photo's size, label PNG
    written) in images per CPU-second, against the bare forward pass of the network as specified
    (BatchNorm separate, NCHW, torch's own kernels) in the same run. ``extra`` gives the optimized
    graph's bare forward and the earlier default (BatchNorm folded, channels-last), and how many
    label pixels the optimized and the plain graph share on the photo. Random weights where the
    checkpoint is absent (same cost)."""
    import tempfile

    from ..io.images import read_label_image
    from ..segment import espnetv2
    from ..segment.jobs import SegmentJob, segment_jobs
    from ..segment.models import ESPNetv2Segmenter, Frame, ModelSpec

    torch = espnetv2.torch
    repeats = max(1, round(4 * scale))
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            found = default_espnetv2_weights("2.0")
            if found is None:
                torch.manual_seed(0)
                weights = Path(tmp) / "random_espnetv2_s_2.0.pth"
                torch.save(espnetv2.ESPNetv2(espnetv2.WIDTHS[2.0]).state_dict(), weights)
            else:
                weights = found
            spec = ModelSpec("espnetv2", str(weights), input_scale="train", input_size=espnetv2.TRAIN_SIZE)
            seg = spec.build()
            photo = Path(tmp) / "000000.png"
            image = _photo(KITTI_PHOTO_SIZE)
            cv2.imwrite(str(photo), image)
            job = SegmentJob(str(photo), str(Path(tmp) / "labels" / "000000.png"))

            def one_image():
                report = segment_jobs(seg, [job], overwrite=True, show_progress=False)
                assert report.segmented == 1, report.failed

            w, h = espnetv2.TRAIN_SIZE
            x_cl = torch.zeros(1, 3, h, w).contiguous(memory_format=torch.channels_last)
            x_plain = torch.zeros(1, 3, h, w)
            plain, _ = espnetv2.load_espnetv2(weights)
            folded, _ = espnetv2.load_espnetv2(weights, fuse=True)
            folded = folded.to(memory_format=torch.channels_last)

            def forward(module, x):
                def run():
                    with torch.inference_mode():
                        module(x)
                return run

            e2e_wall, e2e_cpu = _median_seconds(one_image, repeats, 1)
            net_wall, net_cpu = _median_seconds(forward(seg.module, x_cl), repeats, 1)
            plain_wall, plain_cpu = _median_seconds(forward(plain, x_plain), repeats, 1)
            _, folded_cpu = _median_seconds(forward(folded, x_cl), repeats, 1)
            ours_labels = read_label_image(job.label)
            reference = ESPNetv2Segmenter(weights, input_size=espnetv2.TRAIN_SIZE, optimized=False, fuse=False,
                                          channels_last=False)
            plain_labels = reference.segment([Frame(image, name="photo")])[0].labels
            agreement = float((ours_labels == plain_labels).mean())
    finally:
        torch.set_num_threads(previous)
    return Measurement("segmentation_espnetv2", "images/s", 1.0 / e2e_cpu, 1.0 / plain_cpu,
                       "ESPNetv2 as specified (BatchNorm separate, NCHW), bare forward at 1024 x 512",
                       ">= 3 images/s per core at 1024 x 512",
                       extra={"model": "ESPNetv2 s=2.0", "weights": "authors' Cityscapes" if found else "random (same cost)",
                              # The fastest path measured (int8, ONNX Runtime, OpenVINO, torch.compile were slower
                              # here: docs/results/espnetv2_speed.md), so the one this case times.
                              "path": "fp32 optimize_for_cpu, half-size logits + label kernel",
                              "photo_size": list(KITTI_PHOTO_SIZE), "photo_format": "PNG", "network_size": [w, h],
                              "threads": 1, "images": repeats, "cpu_seconds_per_image": e2e_cpu,
                              "optimized_network_images_per_s": 1.0 / net_cpu,
                              "folded_channels_last_network_images_per_s": 1.0 / folded_cpu,
                              "plain_network_cpu_seconds": plain_cpu,
                              "label_agreement_with_plain_graph": agreement,
                              "wall_images_per_s": 1.0 / e2e_wall, "wall_network_images_per_s": 1.0 / net_wall,
                              "wall_plain_network_images_per_s": 1.0 / plain_wall,
                              "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None})


# A paper-like photo: the VMX-250's cameras take 5-megapixel images (2452 x 2056 is an assumption
# of this benchmark; the cost beyond the network grows with the photo's pixels).
PHOTO_SIZE = (2452, 2056)


def bench_segmentation(scale: float = 1.0) -> Measurement:
    """What lt-segment does per image with the pipeline's model — ESPNet (decoder, p = 2, q = 8) at its
    default input scale ``train`` (the network runs at 1024 x 512) — on a paper-sized JPEG photo
    (:data:`PHOTO_SIZE`): decode, resize, network, argmax, labels back at the photo's size, label PNG.
    Images per CPU-second of one thread; baseline: the bare network forward in the same run.

    The authors' Cityscapes weights when they lie beside the checkout, else random ones (a forward
    pass costs the same whatever the weights: the benchmark runs where the checkpoints are absent).
    """
    import cv2
    import torch

    from ..io.images import write_label_image
    from ..segment.espnet import TRAIN_SIZE

    repeats = max(1, int(round(3 * scale)))
    with tempfile.TemporaryDirectory() as tmp:
        found = default_weights("decoder")
        weights = found or _random_weights("decoder", Path(tmp))
        seg = ESPNetSegmenter(weights, "decoder", "cpu", "train")
        ok, jpeg = cv2.imencode(".jpg", _photo(PHOTO_SIZE), [cv2.IMWRITE_JPEG_QUALITY, 90])
        photo_path = Path(tmp) / "photo.jpg"
        photo_path.write_bytes(jpeg.tobytes())

        def one_image(i: int) -> None:
            img = cv2.imread(str(photo_path), cv2.IMREAD_COLOR)
            result = seg.segment([Frame(img, 2262.0, "photo")])[0]
            write_label_image(Path(tmp) / f"label_{i}.png", result.labels)

        x = torch.zeros(1, 3, TRAIN_SIZE[1], TRAIN_SIZE[0])

        def forward() -> None:
            with torch.inference_mode():
                seg.module(x)

        one_image(-1)                       # warm-up: allocations, first-call costs
        forward()
        c0 = time.process_time()
        t_e2e, _ = timed(lambda: [one_image(i) for i in range(repeats)])
        c1 = time.process_time()
        t_net, _ = timed(lambda: [forward() for _ in range(repeats)])
        c2 = time.process_time()
    return Measurement("segmentation", "images/s", repeats / (c1 - c0), repeats / (c2 - c1),
                       "ESPNet network forward alone at 1024 x 512",
                       extra={"model": "ESPNet p=2 q=8 (decoder)",
                              "weights": "authors' Cityscapes" if found else "random (same cost)",
                              "photo_size": list(PHOTO_SIZE), "photo_format": "JPEG (quality 90)",
                              "input_scale": "train", "network_size": list(TRAIN_SIZE),
                              "cpu_seconds_per_image": (c1 - c0) / repeats,
                              "wall_images_per_s": repeats / t_e2e, "wall_network_images_per_s": repeats / t_net,
                              "torch_threads": torch.get_num_threads(), "images": repeats})
