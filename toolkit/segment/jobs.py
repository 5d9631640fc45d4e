"""Segment every image of a dataset (or of a folder) and write what later stages read.

Outputs per image, all written atomically (a killed run leaves whole files or none):

* ``<label>.png`` — 8-bit trainIds, 255 = void, at the photo's size, where the manifest expects
  it (:meth:`toolkit.dataset.Campaign.label_path_for`); written last, so its presence with the
  other requested outputs means the image is done;
* ``<label>.npy`` (``probabilities=True``) — float16 (H, W, 20) per-class probabilities in
  histogram-bin order (bins 0..18 = trainIds, 19 = void), rows summing to ~1, ``np.save`` format
  (read with ``np.load(path, allow_pickle=False)``), for soft voting in the transfer;
* ``<label dir>/preview/<label name>`` (``previews=True``) — the map in Cityscapes colours;
* ``<label dir>/confidence/<label name>`` (``confidence=True``) — the network's confidence in each
  pixel's label: an 8-bit grey PNG of ``round(255 * p)``, ``p`` the largest class probability at
  the pixel (after the multi-scale and flip averaging: the probability of the pixel's label where
  labels are the argmax of those averages, as with ``--scales`` and ``--flip``), so 255 = certain; the transfer's ``min_confidence`` reads it (:func:`read_confidence`). 1/255 steps: a
  threshold given to two decimals means the same pixels as on the float probabilities.

``flip=True`` (test-time augmentation) also segments every photo mirrored left-right and averages
the two class probabilities (mirrored back) before the labels are taken (:class:`FlipAveraged`).

:func:`segment_jobs` is a pure function over a list of :class:`SegmentJob` and a serialisable
:class:`~toolkit.segment.models.ModelSpec`, so a scheduler can map it over chunks of images:
:func:`segment_in_blocks` cuts the images into blocks and maps :func:`segment_block` over an
:class:`~toolkit.parallel.Executor` (one task per block; each worker builds the model once and
keeps it for the next blocks, and runs torch on ``threads`` threads, 1 by default, so N workers
use N cores). An image's outputs do not depend on the block or worker that made them.
An image that cannot be read (missing, corrupt, wrong size) is reported and skipped; the others
go on.

>>> probability_path("labels/0001.png").as_posix(), preview_path("labels/0001.png").as_posix()
('labels/0001.npy', 'labels/preview/0001.png')
>>> confidence_path("labels/0001.png").as_posix()
'labels/confidence/0001.png'
"""

from __future__ import annotations

import io
import json
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..dataset import open_dataset
from ..errors import InputError, ToolkitError
from ..io.atomic import atomic_path
from ..io.images import check_image_file, colorize, write_label_image, write_rgb
from ..labels import CITYSCAPES
from ..progress import log, progress
from .models import Frame, ModelSpec, Segmentation, Segmenter

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
PROBABILITY_DTYPE = np.float16
PREVIEW_DIR = "preview"
CONFIDENCE_DIR = "confidence"


def probability_path(label_path) -> Path:
    """Where the probabilities of a label PNG go: same directory and stem, ``.npy``."""
    return Path(label_path).with_suffix(".npy")


def preview_path(label_path) -> Path:
    """Where the colour preview of a label PNG goes: ``preview/`` beside it, same name."""
    label_path = Path(label_path)
    return label_path.parent / PREVIEW_DIR / label_path.name


def confidence_path(label_path) -> Path:
    """Where the confidence PNG of a label PNG goes: ``confidence/`` beside it, same name."""
    label_path = Path(label_path)
    return label_path.parent / CONFIDENCE_DIR / label_path.name


def confidence_image(probs: np.ndarray) -> np.ndarray:
    """(H, W) uint8 ``round(255 * max class probability)`` of (H, W, 20) probabilities."""
    p = np.asarray(probs, dtype=np.float32).max(axis=2)
    return np.clip(np.floor(p * np.float32(255.0) + np.float32(0.5)), 0, 255).astype(np.uint8)


def read_confidence(path, size: tuple[int, int] | None = None) -> np.ndarray:
    """A confidence PNG written by lt-segment as (H, W) uint8 (255 = certain); InputError if it is
    missing, not 8-bit grey, or not ``size`` (width, height) when given."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "confidence image not found", "run lt-segment (it writes confidence/ beside the labels)")
    check_image_file(path, "confidence image")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint8:
        what = "cannot be decoded" if img is None else f"is {img.dtype} with shape {img.shape}"
        raise InputError(path, f"confidence image {what}, need 8-bit grey", "rerun lt-segment --overwrite")
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise InputError(path, f"confidence image is {img.shape[1]}x{img.shape[0]}, the label image is "
                         f"{size[0]}x{size[1]}", "rerun lt-segment --overwrite")
    return img


def read_probabilities(path) -> np.ndarray:
    """Load a probability file written by lt-segment: (H, W, 20) float16, no pickles."""
    path = Path(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot read probabilities ({exc})", "rerun lt-segment --probabilities --overwrite") from None
    if arr.ndim != 3 or arr.shape[2] != 20:
        raise InputError(path, f"probabilities have shape {arr.shape}, expected (H, W, 20)", "rerun lt-segment")
    return arr


@dataclass(frozen=True)
class SegmentJob:
    """One image to segment: the photo, where its label PNG goes, its camera's focal length [px]
    and the size (width, height) the manifest's camera says it has (checked when given)."""

    image: str
    label: str
    focal: float | None = None
    expected_size: tuple[int, int] | None = None
    camera: str | None = None


@dataclass(frozen=True)
class SegmentReport:
    """What a run did: counts, the images that failed with their one-line reasons, timings."""

    model: dict
    total: int = 0
    segmented: int = 0
    skipped: int = 0
    failed: tuple[tuple[str, str], ...] = ()
    seconds: float = 0.0
    outputs: dict = field(default_factory=dict)

    @property
    def images_per_second(self) -> float:
        return self.segmented / self.seconds if self.seconds > 0 else 0.0

    def merge(self, other: "SegmentReport") -> "SegmentReport":
        """This report and ``other`` added up (a new report)."""
        return replace(self, total=self.total + other.total, segmented=self.segmented + other.segmented,
                       skipped=self.skipped + other.skipped, failed=tuple(self.failed) + tuple(other.failed),
                       seconds=self.seconds + other.seconds)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["failed"] = [{"image": p, "error": e} for p, e in self.failed]
        d["images_per_second"] = round(self.images_per_second, 4)
        return d

    def summary(self) -> str:
        line = (f"{self.segmented} segmented, {self.skipped} already done, {len(self.failed)} failed "
                f"of {self.total} images in {self.seconds:.1f} s")
        if self.segmented:
            line += f" ({self.images_per_second:.2f} images/s)"
        return line

    summary_line = summary

    def markdown(self) -> str:
        """The report as a short Markdown section."""
        where = self.model.get("path", self.model.get("weights", ""))
        lines = ["# Segmentation", "", f"Model: {self.model.get('kind', '?')} ({where})", "", self.summary() + ".", ""]
        if self.failed:
            lines += ["| image | error |", "|---|---|"] + [f"| {p} | {e} |" for p, e in self.failed] + [""]
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Jobs
# ---------------------------------------------------------------------------------------------

def jobs_for_dataset(dataset, campaigns: Sequence[str] | None = None) -> list[SegmentJob]:
    """One job per listed image of the dataset's campaigns (all, or those named)."""
    ds = open_dataset(dataset) if not hasattr(dataset, "campaigns") else dataset
    chosen = [ds.campaign(c) for c in campaigns] if campaigns else ds.campaigns
    jobs = []
    root = Path(ds.root).resolve()
    for c in chosen:
        if c.images_path is None:
            raise InputError(f"{ds.path}: campaigns[{c.index}].images", "this campaign lists no images",
                             "add an image list (image,camera,time) to segment it")
        for im in c.images:
            cam = ds.cameras.get(im.camera)
            if cam is None:
                raise InputError(f"{c.images_path} row {im.index + 2}", f"camera {im.camera!r} is not in the manifest",
                                 f"use one of {', '.join(ds.cameras)}")
            label = c.label_path_for(im)
            if im.label_path is not None and not _is_under(label.resolve(), root):
                raise InputError(f"{c.images_path} row {im.index + 2}",
                                 f"label {label} lies outside the dataset directory {ds.root}",
                                 "give a label path inside the dataset (relative, no '..'), or drop the 'label' "
                                 "column so labels go to the campaign's labels_dir")
            jobs.append(SegmentJob(str(im.path), str(label), float(cam.fx),
                                   (int(cam.width), int(cam.height)), im.camera))
    _check_unique_labels(jobs)
    return jobs


def _is_under(path: Path, root: Path) -> bool:
    try:
        path.relative_to(root)
        return True
    except ValueError:
        return False


def kitti_focal(image_path) -> float | None:
    """fx [px] of a KITTI object photo ``.../image_2/NNNNNN.png`` from ``.../calib/NNNNNN.txt`` (P2),
    None when there is no such calibration: KITTI's frames mix cameras (fx 707.0 and 721.5 px), so
    each frame's own calibration gives its focal length."""
    path = Path(image_path)
    if path.parent.name != "image_2":
        return None
    calib = path.parent.parent / "calib" / f"{path.stem}.txt"
    if not calib.is_file():
        return None
    from ..geometry import kitti

    return float(kitti.read_calib(calib).camera.fx)


def jobs_for_folder(images_dir, out_dir, focal: float | None = None) -> list[SegmentJob]:
    """One job per photo under ``images_dir`` (recursive); labels mirror the tree under ``out_dir``.

    Each photo's focal length is ``focal`` when given, else its KITTI calibration
    (:func:`kitti_focal`) when the folder has KITTI's layout, else unknown."""
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    if not images_dir.is_dir():
        raise InputError(images_dir, "image directory not found", "pass --images with a directory of photos")
    root, out_root = images_dir.resolve(), out_dir.resolve()
    if out_root == root:
        raise InputError(out_dir, "is the photo folder itself: label PNGs would be taken for photos on the next run",
                         "pass an --out directory other than --images (a subfolder is fine)")
    jobs = []
    for path in sorted(images_dir.rglob("*")):
        if not path.is_file() or path.suffix.lower() not in IMAGE_SUFFIXES or path.name.startswith("."):
            continue
        resolved = path.resolve()
        if _is_under(resolved, out_root):
            continue   # our own outputs, when --out lies inside --images
        label = out_dir / path.relative_to(images_dir).with_suffix(".png")
        jobs.append(SegmentJob(str(path), str(label), focal if focal is not None else kitti_focal(path)))
    if not jobs:
        raise InputError(images_dir, f"holds no images ({', '.join(IMAGE_SUFFIXES)})", "check --images")
    _check_unique_labels(jobs)
    return jobs


def _check_unique_labels(jobs: Sequence[SegmentJob]) -> None:
    seen: dict[str, str] = {}
    for j in jobs:
        key = str(Path(j.label).resolve())
        if key in seen and seen[key] != j.image:
            raise InputError(j.label, f"two images would write this label: {seen[key]} and {j.image}",
                             "give the images distinct stems, or a 'label' column in the image list")
        seen[key] = j.image


def is_done(job: SegmentJob, probabilities: bool = False, previews: bool = False, confidence: bool = False) -> bool:
    """Every requested output of ``job`` exists (the label PNG is written last)."""
    label = Path(job.label)
    return (label.is_file() and (not probabilities or probability_path(label).is_file())
            and (not previews or preview_path(label).is_file())
            and (not confidence or confidence_path(label).is_file()))


# ---------------------------------------------------------------------------------------------
# Reading and writing
# ---------------------------------------------------------------------------------------------

def read_photo(job: SegmentJob) -> Frame:
    """The photo of ``job`` as a :class:`Frame`; InputError if missing, corrupt or not the camera's size."""
    import cv2

    path = Path(job.image)
    if not path.is_file():
        raise InputError(path, "image not found", "check the image list / --images")
    check_image_file(path, "image")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise InputError(path, "cannot decode image (corrupt, truncated or unsupported format)", "re-export it as PNG or JPEG")
    if job.expected_size is not None and (img.shape[1], img.shape[0]) != tuple(job.expected_size):
        raise InputError(path, f"image is {img.shape[1]}x{img.shape[0]}, but camera {job.camera!r} is "
                         f"{job.expected_size[0]}x{job.expected_size[1]}", "fix the camera's size in the manifest")
    return Frame(img, job.focal, str(path))


def write_probabilities(path, probs: np.ndarray, overwrite: bool = True) -> None:
    """Save (H, W, 20) probabilities as float16 .npy, atomically."""
    probs = np.asarray(probs)
    if probs.ndim != 3 or probs.shape[2] != 20:
        raise ValueError(f"probabilities must be (H, W, 20), got {probs.shape}")
    buf = io.BytesIO()
    np.save(buf, probs.astype(PROBABILITY_DTYPE), allow_pickle=False)
    with atomic_path(path, overwrite) as tmp:
        Path(tmp).write_bytes(buf.getvalue())


def write_outputs(job: SegmentJob, result: Segmentation, probabilities: bool, previews: bool,
                  confidence: bool = False) -> None:
    """Write the outputs of one image (the label PNG last)."""
    label = Path(job.label)
    if (probabilities or confidence) and result.probabilities is None:
        raise AssertionError("segmenter returned no probabilities")
    if probabilities:
        write_probabilities(probability_path(label), result.probabilities)
    if confidence:
        write_label_image(confidence_path(label), confidence_image(result.probabilities))
    if previews:
        write_rgb(preview_path(label), colorize(result.labels))
    write_label_image(label, result.labels)


# ---------------------------------------------------------------------------------------------
# Test-time flip
# ---------------------------------------------------------------------------------------------

class FlipAveraged(Segmenter):
    """A segmenter's class probabilities averaged over the photo and its left-right mirror image
    (mirrored back); labels = the argmax bin of the average (bin 19 -> 255). Works over any
    segmenter that returns probabilities (a network at one size or several); a street scene is
    left-right symmetric in its statistics, so the mirror image is a second, nearly independent
    look at every pixel, and a pixel the two looks disagree on gets a low confidence."""

    kind = "flip"

    def __init__(self, base: Segmenter, label_set=CITYSCAPES):
        if getattr(base, "kind", "") == "labels":
            raise InputError("--flip", "averages a network's probabilities; label images made elsewhere have none",
                             "drop --flip with --model labels")
        self.base = base
        self.label_set = getattr(base, "label_set", label_set)

    def segment(self, frames: Sequence[Frame], probabilities: bool = False) -> list[Segmentation]:
        mirrored = [Frame(np.ascontiguousarray(f.bgr[:, ::-1]), f.focal, f.name) for f in frames]
        plain = self.base.segment(list(frames), probabilities=True)
        flipped = self.base.segment(mirrored, probabilities=True)
        out = []
        for a, b in zip(plain, flipped):
            total = np.add(a.probabilities, b.probabilities[:, ::-1], dtype=np.float32)
            total *= np.float32(0.5)
            labels = self.label_set.train_ids[total.argmax(axis=-1)].astype(np.uint8)
            out.append(Segmentation(labels, total if probabilities else None))
        return out

    def describe(self) -> dict:
        d = dict(self.base.describe())
        d["flip"] = True
        return d


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------

def _batches(items: Sequence, n: int) -> Iterable[Sequence]:
    for i in range(0, len(items), n):
        yield items[i:i + n]


def _segment_isolating(segmenter: Segmenter, ready, probabilities: bool, fail):
    """Segment a batch; if it raises a user-caused error, retry one by one so only the image at fault fails."""
    try:
        return list(zip([j for j, _ in ready], segmenter.segment([f for _, f in ready], probabilities)))
    except ToolkitError as exc:
        if len(ready) == 1:
            fail(ready[0][0], exc)
            return []
    pairs = []
    for job, frame in ready:
        try:
            pairs.append((job, segmenter.segment([frame], probabilities)[0]))
        except ToolkitError as exc:
            fail(job, exc)
    return pairs


def segment_jobs(model: Segmenter | ModelSpec, jobs: Sequence[SegmentJob], batch: int = 1,
                 probabilities: bool = False, previews: bool = False, overwrite: bool = False,
                 show_progress: bool = True, confidence: bool = False, flip: bool = False) -> SegmentReport:
    """Segment ``jobs`` with ``model`` (a built segmenter, or a spec to build one in this process).

    Images already done are skipped unless ``overwrite``. Per-image problems (unreadable photo,
    missing pass-through label, ...) are logged as one line and listed in the report.
    ``confidence``: also write the confidence PNG; ``flip``: average with the mirrored photo
    (:class:`FlipAveraged`).
    """
    if batch < 1:
        raise InputError("--batch", f"must be >= 1, got {batch}", "")
    segmenter = model.build() if isinstance(model, ModelSpec) else model
    if flip and not isinstance(segmenter, FlipAveraged):
        segmenter = FlipAveraged(segmenter)
    pending = [j for j in jobs if overwrite or not is_done(j, probabilities, previews, confidence)]
    failed: list[tuple[str, str]] = []
    segmented = 0
    start = time.perf_counter()
    bar = progress(total=len(pending), desc="segment", unit="img") if show_progress else None

    def fail(job: SegmentJob, exc: ToolkitError) -> None:
        line = exc.line() if hasattr(exc, "line") else str(exc)
        log.warning("skipped %s: %s", job.image, line)
        failed.append((job.image, line))

    try:
        for chunk in _batches(pending, batch):
            ready: list[tuple[SegmentJob, Frame]] = []
            for job in chunk:
                try:
                    ready.append((job, read_photo(job)))
                except ToolkitError as exc:
                    fail(job, exc)
            if ready:
                for job, result in _segment_isolating(segmenter, ready, probabilities or confidence, fail):
                    try:
                        write_outputs(job, result, probabilities, previews, confidence)
                        segmented += 1
                    except ToolkitError as exc:
                        fail(job, exc)
            if bar is not None:
                bar.update(len(chunk))
    finally:
        if bar is not None:
            bar.close()
    return SegmentReport(segmenter.describe(), total=len(jobs), segmented=segmented, skipped=len(jobs) - len(pending),
                         failed=tuple(failed), seconds=time.perf_counter() - start,
                         outputs={"labels": True, "probabilities": probabilities, "previews": previews,
                                  "confidence": confidence})


# ---------------------------------------------------------------------------------------------
# Blocks of images as tasks (Dask)
# ---------------------------------------------------------------------------------------------

_BUILT: dict[str, Segmenter] = {}   # this process's model, reused by the blocks it runs


def _model_key(spec: ModelSpec) -> str:
    """The spec plus the model file's size and mtime (a long-lived worker notices a new file)."""
    try:
        st = os.stat(spec.path)
        stamp = [st.st_size, st.st_mtime_ns]
    except OSError:
        stamp = None
    return json.dumps([asdict(spec), stamp], sort_keys=True, default=str)


def segmenter_for(spec: ModelSpec) -> Segmenter:
    """The segmenter ``spec`` describes, built once per process (one model kept at a time)."""
    key = _model_key(spec)
    seg = _BUILT.get(key)
    if seg is None:
        _BUILT.clear()
        seg = _BUILT[key] = spec.build()
    return seg


def segment_block(jobs: Sequence[SegmentJob], spec: ModelSpec, batch: int = 1, probabilities: bool = False,
                  previews: bool = False, overwrite: bool = False, threads: int | None = 1,
                  confidence: bool = False, flip: bool = False) -> SegmentReport:
    """One task: segment ``jobs`` with this process's model for ``spec``; writes the outputs, returns the report.

    ``threads``: torch CPU threads for this process (None: leave torch's setting).
    """
    if threads is not None and spec.kind in ("espnetv2", "espnet", "torchscript"):
        from ._deps import require_torch

        require_torch().set_num_threads(max(1, int(threads)))
    return segment_jobs(segmenter_for(spec), list(jobs), batch=batch, probabilities=probabilities,
                        previews=previews, overwrite=overwrite, show_progress=False, confidence=confidence, flip=flip)


def segment_in_blocks(spec: ModelSpec, jobs: Sequence[SegmentJob], executor, block: int = 16, batch: int = 1,
                      probabilities: bool = False, previews: bool = False, overwrite: bool = False,
                      threads: int | None = 1, confidence: bool = False, flip: bool = False) -> SegmentReport:
    """:func:`segment_block` mapped over blocks of ``block`` images on ``executor``; one merged report.

    Images already done are left out before the blocks are cut, so a rerun's tasks are all work.
    """
    if block < 1:
        raise InputError("--block", f"must be >= 1, got {block}", "pass a positive number of images per task")
    jobs = list(jobs)
    pending = [j for j in jobs if overwrite or not is_done(j, probabilities, previews, confidence)]
    blocks = [pending[i:i + block] for i in range(0, len(pending), block)]
    start = time.perf_counter()
    parts = executor.map(segment_block, blocks, desc="segment", unit="block", spec=spec, batch=batch,
                         probabilities=probabilities, previews=previews, overwrite=overwrite, threads=threads,
                         confidence=confidence, flip=flip)
    return SegmentReport(parts[0].model if parts else {"kind": spec.kind, "path": spec.path}, total=len(jobs),
                         segmented=sum(p.segmented for p in parts), skipped=len(jobs) - len(pending),
                         failed=tuple(f for p in parts for f in p.failed), seconds=time.perf_counter() - start,
                         outputs={"labels": True, "probabilities": probabilities, "previews": previews,
                                  "confidence": confidence, "blocks": len(blocks)})
