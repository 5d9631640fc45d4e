"""The segment stage as one library call: :func:`run` with :class:`SegmentOptions`.

    >>> from toolkit.segment import SegmentOptions, run
    >>> opts = SegmentOptions(weights="espnetv2_s_2.0_city_1024x512.pth", probabilities=True)
    >>> opts.batch, opts.model
    (1, 'auto')

``run(dataset, options)`` writes each listed image's label PNG where the dataset's manifest expects
it (:meth:`toolkit.dataset.Campaign.label_path_for`); ``run(images=FOLDER, out=DIR, options=...)``
segments a folder of photos (recursive) into ``DIR``, mirroring its tree. ``lt-segment`` and the
pipeline's ``[segment]`` stage are thin faces of this function. The per-image work, the outputs and
the report are :mod:`toolkit.segment.jobs`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from ..dataset import open_dataset
from ..io.atomic import write_text_atomic
from ..io.lock import output_lock
from .jobs import SegmentReport, is_done, jobs_for_dataset, jobs_for_folder, segment_in_blocks, segment_jobs
from .models import ModelSpec, detect_model_kind, parse_scales, parse_size

__all__ = ["SegmentOptions", "SegmentReport", "flip_choice", "input_choice", "model_spec", "run"]


@dataclass(frozen=True)
class SegmentOptions:
    """Everything ``lt-segment`` can be told, one field per option (``""`` / ``None`` / ``()``: not given).

    Model:
      ``model`` — auto (from ``weights``: ESPNetv2 or ESPNet by the checkpoint's keys, a TorchScript
      archive, ``.onnx``; or ``labels`` when ``labels_from`` is set) | espnetv2 | espnet |
      torchscript | onnx | labels (pass-through of label images made elsewhere);
      ``weights`` — the checkpoint (.pth) or model file; ``variant`` — ESPNet only: decoder (ESPNet) or
      encoder (ESPNet-C), checked against the checkpoint, read from it when ``""``;
      ``device`` — cpu or cuda (torch models); ``batch`` — images per network call;
      ``threads`` — torch CPU threads (None: torch's default in-process, 1 per Dask worker).
    Network input:
      ``input_size`` — ``WxH`` every photo is stretched to, or ``native``; ``input_scale`` — train |
      focal | fit | native; ``scales`` — several sizes, comma-separated (``1024x512,native``), the class
      probabilities averaged at the photo's size; all ``""``: the model's default. ``focal`` — with a
      folder of photos and ``input_scale="focal"``: the photos' fx [px].
    Outputs:
      ``probabilities`` — also ``<label>.npy`` (float16 (H, W, 20)); ``previews`` — also
      ``preview/<label>.png`` in Cityscapes colours; ``confidence`` — also ``confidence/<label>.png``
      (8-bit, 255 x the largest class probability; on by default: the transfer's ``min_confidence``
      reads it; ``--no-confidence`` off).
    Test-time augmentation: ``flip`` — also segment every photo mirrored left-right and average the
      class probabilities (twice the network time). None (default): off. On the real frames the
      flip gained person IoU (+4.1) but lost car IoU (-2.0) at twice the network time
      (docs/results/precision_real.md), so it is the user's choice, not a default; label images
      made elsewhere are never flipped. True / False: as said (True with ``model="labels"`` is refused).
    Execution: ``block`` — images per Dask task (each worker loads the model once).
    Dataset: ``campaigns`` — only these campaigns (empty: all).
    TorchScript / ONNX conventions (override the model's JSON sidecar): ``model_config`` (the
      sidecar; default the model file with .json), ``channel_order``, ``pixel_scale``, ``mean``,
      ``std``, ``output_kind``, ``classes``.
    Pass-through: ``labels_from`` — folder of label PNGs named like the photos; ``label_kind`` —
      auto | train_ids | label_ids | color.
    """

    model: str = "auto"
    weights: str = ""
    variant: str = ""
    device: str = "cpu"
    batch: int = 1
    threads: int | None = None
    input_size: str = ""
    input_scale: str = ""
    scales: str = ""
    focal: float | None = None
    probabilities: bool = False
    previews: bool = False
    block: int = 16
    campaigns: tuple[str, ...] = ()
    model_config: str = ""
    channel_order: str = ""
    pixel_scale: float | None = None
    mean: tuple[float, ...] = ()
    std: tuple[float, ...] = ()
    output_kind: str = ""
    classes: str = ""
    labels_from: str = ""
    label_kind: str = "auto"
    confidence: bool = True
    flip: bool | None = None

    def __post_init__(self):
        # Plain, JSON-able values whatever the caller passed (paths as text, lists as tuples, None as unset).
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            default = f.default
            if value is None and default is not None:
                object.__setattr__(self, f.name, default)
            elif isinstance(value, Path):
                object.__setattr__(self, f.name, str(value))
            elif isinstance(value, list):
                object.__setattr__(self, f.name, tuple(value))


def input_choice(options: SegmentOptions) -> tuple[str | None, tuple[int, int] | None, tuple[str, ...]]:
    """(input scale, network size, scales) from ``input_size`` / ``input_scale`` / ``scales``, checked together."""
    scale, size = options.input_scale or None, None
    if options.input_size:
        if str(options.input_size).strip().lower() == "native":
            if scale not in (None, "native"):
                raise InputError("--input-size native", f"contradicts --input-scale {scale}", "give one of them")
            scale = "native"
        else:
            size = parse_size(options.input_size)
            if scale in ("focal", "native"):
                raise InputError("--input-size", f"a fixed size does not apply to --input-scale {scale}",
                                 "drop --input-size, or use --input-scale train/fit")
    if options.scales:
        if options.input_size or options.input_scale:
            raise InputError("--scales", "lists the input sizes itself", "drop --input-size / --input-scale")
        return None, None, parse_scales(options.scales)
    return scale, size, ()


def flip_choice(options: SegmentOptions, spec: ModelSpec) -> bool:
    """Whether to average a left-right flip (``SegmentOptions.flip``; None: off — on the four real
    frames it traded car IoU for person IoU at twice the network time, docs/results/precision_real.md)."""
    if options.flip is not None:
        return bool(options.flip)
    return False


def model_spec(options: SegmentOptions) -> ModelSpec:
    """The serialisable :class:`~toolkit.segment.models.ModelSpec` the options describe (checked)."""
    kind = options.model
    if kind == "auto":
        if options.weights:
            kind = detect_model_kind(options.weights)
        elif options.labels_from:
            kind = "labels"
        else:
            raise InputError("--weights", "no model given", "pass --weights FILE (e.g. an ESPNetv2 checkpoint "
                             "espnetv2_s_2.0_city_1024x512.pth), or --labels-from DIR for label images made elsewhere")
    if kind == "labels":
        if not options.labels_from:
            raise InputError("--labels-from", "--model labels needs the folder of label images", "pass --labels-from DIR")
        return ModelSpec("labels", str(options.labels_from), label_kind=options.label_kind)
    if not options.weights:
        what = f"an {kind} checkpoint (.pth)" if kind.startswith("espnet") else f"the {kind} model file"
        raise InputError("--weights", f"--model {kind} needs {what}", "pass --weights FILE")
    scale, size, scales = input_choice(options)
    overrides = {"channel_order": options.channel_order or None, "scale": options.pixel_scale,
                 "mean": list(options.mean) if options.mean else None, "std": list(options.std) if options.std else None,
                 "output": options.output_kind or None, "classes": options.classes or None}
    if kind.startswith("espnet") and (any(v is not None for v in overrides.values()) or options.model_config):
        raise InputError(f"--model {kind}", f"takes its conventions from the {kind} specification",
                         "drop the TorchScript/ONNX convention options")
    if options.variant and kind != "espnet":
        raise InputError("--variant", f"applies to ESPNet checkpoints, not to {kind}", "drop --variant")
    return ModelSpec(kind, str(options.weights), options.variant or None, options.device, scale,
                     {k: v for k, v in overrides.items() if v is not None},
                     str(options.model_config) if options.model_config else None,
                     input_size=size, scales=scales)


def run(dataset=None, options: SegmentOptions | None = None, *, images=None, out=None, executor=None,
        overwrite: bool = False, report=None) -> SegmentReport:
    """Segment a dataset's images (``dataset``: a path or an opened Dataset) or a folder of photos
    (``images`` with ``out``, the folder for the label PNGs; exactly one of the two sources).

    Images already done are skipped unless ``overwrite``; an image that cannot be read is one line in
    the log and in ``SegmentReport.failed``, the others go on (the caller decides what a failure means:
    lt-segment exits 2). ``executor``: a :class:`toolkit.parallel.Executor` for blocks of
    ``options.block`` images as tasks, None (or a sync one) in-process; the caller owns it (opens and
    closes it). ``report``: also write the report's JSON there. Bad input raises
    :class:`~toolkit.errors.InputError` before anything is written.
    """
    options = SegmentOptions() if options is None else options
    if options.batch < 1:
        raise InputError("--batch", f"must be >= 1, got {options.batch}", "")
    if (dataset is None) == (images is None):
        raise InputError("segment", "needs one source: a dataset or a folder of images", "pass --dataset or --images")
    if images is not None:
        if out is None:
            raise InputError("--images", "needs --out, the folder for the label PNGs", "pass --out DIR")
        jobs = jobs_for_folder(images, out, options.focal)
    else:
        if out is not None or options.focal is not None:
            raise InputError("--dataset", "labels go where the manifest says and fx comes from its cameras",
                             "drop --out / --focal, or use --images")
        dataset = dataset if hasattr(dataset, "campaigns") else open_dataset(dataset)
        jobs = jobs_for_dataset(dataset, list(options.campaigns) or None)
    wants_focal = options.input_scale == "focal" or (bool(options.scales) and "focal" in parse_scales(options.scales))
    if wants_focal and any(j.focal is None for j in jobs):
        missing = next(j.image for j in jobs if j.focal is None)
        raise InputError("--input-scale focal", f"needs each photo's focal length ({missing} has none)",
                         "pass --focal PX (the camera's fx), or keep KITTI's calib/ beside image_2/")
    if report is not None and Path(report).exists() and not overwrite:
        raise InputError(report, "report exists already", "pass --overwrite or another --report path")
    if options.block < 1:
        raise InputError("--block", f"must be >= 1, got {options.block}", "pass a positive number of images per task")
    spec = model_spec(options)
    if options.flip and spec.kind == "labels":
        raise InputError("--flip", "averages a network's probabilities; label images made elsewhere have none",
                         "drop --flip with --model labels")
    # Label images made elsewhere carry no probabilities: a confidence PNG of them would say 255
    # everywhere and claim a certainty nobody measured, so they get none (the transfer then votes
    # unfiltered, as documented for views without one).
    confidence = options.confidence and spec.kind != "labels"
    kwargs = dict(batch=options.batch, probabilities=options.probabilities, previews=options.previews,
                  overwrite=overwrite, confidence=confidence, flip=flip_choice(options, spec))
    with _lock(dataset, out, jobs, options, overwrite):
        if executor is None or executor.mode == "sync":
            if options.threads is not None and spec.kind in ("espnetv2", "espnet", "torchscript"):
                from ._deps import require_torch

                require_torch().set_num_threads(max(1, options.threads))
            result = segment_jobs(spec, jobs, **kwargs)
        else:
            result = segment_in_blocks(spec, jobs, executor, block=options.block, threads=options.threads or 1, **kwargs)
    if report is not None:
        write_text_atomic(report, json.dumps(result.to_dict(), indent=2, default=str) + "\n", overwrite=True)
    return result


def _lock(dataset, out, jobs, options: SegmentOptions, overwrite: bool):
    """One writer of the label PNGs: the ``out`` folder, or the dataset directory (labels go inside
    it). The dataset is not swept for temporaries (other tools' outputs may live in it) and is not
    locked when every label exists already (a read-only dataset that is done stays usable)."""
    if out is not None:
        return output_lock(out, "lt-segment")
    confidence = options.confidence and options.model != "labels"
    if not overwrite and all(is_done(j, options.probabilities, options.previews, confidence) for j in jobs):
        return contextlib.nullcontext()
    return output_lock(dataset.root, "lt-segment", where="--dataset", sweep=False)
