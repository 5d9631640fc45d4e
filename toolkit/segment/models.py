"""Segmentation models behind one interface: ESPNet (torch), TorchScript files, ONNX files (OpenCV dnn)
and pass-through of label images made elsewhere.

Every :class:`Segmenter` turns a batch of :class:`Frame` (a BGR photo as OpenCV loads it, plus the
camera's focal length when known) into :class:`Segmentation` results: a trainId map at the photo's
size (255 = void) and, when asked, per-class probabilities in histogram-bin order (bins 0..18 =
trainIds, 19 = void), shape (H, W, 20), rows summing to 1.

Network models share the pre- and post-processing of :class:`NetworkSegmenter`:

* pre-processing ``x = (pixel * scale - mean) / std`` per channel (channel order ``bgr`` or
  ``rgb``), in float32 before resizing;
* input scale (``input_scale``): ``train`` resizes to the model's ``input_size`` (ESPNet: 1024 x 512,
  the training size, stretching the aspect ratio); ``focal`` keeps the aspect ratio and scales so
  the camera's focal length matches ``target_focal`` (ESPNet: Cityscapes' 2262.5 px at 2048 px
  wide, halved = 1131.3 px at the training size), i.e. objects appear as large in pixels as in
  training; ``fit`` keeps the aspect ratio and fits the image inside ``input_size``; ``native``
  keeps the image as it is. Non-``train`` inputs are padded (edge replicated) to a multiple of
  ``size_multiple`` and the padding is cut off the output;
* output ``logits`` or ``probabilities`` (N, C, h, w): upsampled bilinearly to the network input
  (align_corners = False), argmax, channel -> trainId through ``classes``, label map resized to the
  photo with nearest-neighbour (``cv2.INTER_NEAREST``) — the protocol the ESPNet reference maps
  were made with; probabilities are softmaxed (``logits``), summed into the 20 bins and resized
  bilinearly; output ``labels`` (N, h, w) class indices are mapped and resized nearest.

``classes``: ``"train_ids"`` (channel c is trainId c; a 20th channel is void), ``"label_ids"``
(channel c is Cityscapes labelId c, converted with ``CITYSCAPES.train_ids_from_label_ids``) or a
list giving the trainId (255 = void) of every channel.

A TorchScript / ONNX model file ``model.pt`` may carry its conventions in a JSON sidecar
``model.json`` (see :class:`ModelConfig`), e.g.::

    {"channel_order": "rgb", "scale": 0.00392156862745098, "mean": [0.485, 0.456, 0.406],
     "std": [0.229, 0.224, 0.225], "input_size": [1024, 512], "output": "logits",
     "classes": "train_ids"}

>>> cfg = ModelConfig.from_dict({"channel_order": "bgr", "input_size": [64, 32]}, where="x.json")
>>> cfg.input_size, cfg.channel_order
((64, 32), 'bgr')
"""

from __future__ import annotations

import copy
import math
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..errors import InputError
from ..io.textfiles import load_json
from ..labels import CITYSCAPES, NUM_BINS, VOID_TRAIN_ID, LabelSet
from ..progress import log
from ._deps import require_torch

INPUT_SCALES = ("train", "focal", "fit", "native")
OUTPUT_KINDS = ("logits", "probabilities", "labels")
CHANNEL_ORDERS = ("rgb", "bgr")
SIZE_ROUNDINGS = ("pad", "nearest")
# Cityscapes' cameras: fx = 2262.52 px at 2048 x 1024; the weights were trained at half that size.
CITYSCAPES_TRAIN_FOCAL = 2262.52 / 2
# Refuse network inputs above this many pixels (a focal-scaled 20 MP photo would need tens of GB).
MAX_INPUT_PIXELS = 16_000_000


def parse_size(text: str, where: str = "--input-size") -> tuple[int, int]:
    """``"WxH"`` -> (width, height).

    >>> parse_size("1024x512")
    (1024, 512)
    """
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise InputError(where, f"expected WIDTHxHEIGHT, got {text!r}", "e.g. 1024x512") from None
    if w <= 0 or h <= 0:
        raise InputError(where, f"expected positive sides, got {text!r}", "e.g. 1024x512")
    return w, h


def parse_input_entry(text: str, where: str = "--scales") -> tuple[str, tuple[int, int] | None]:
    """One network input choice: an input scale name (train, focal, fit, native) or ``WxH``, which
    means ``train`` (stretch) at that size. Returns (input scale, size or None).

    >>> parse_input_entry("native"), parse_input_entry("1024x512")
    (('native', None), ('train', (1024, 512)))
    """
    text = str(text).strip().lower()
    if text in INPUT_SCALES:
        return text, None
    return "train", parse_size(text, where)


def parse_scales(text: str | Sequence[str], where: str = "--scales") -> tuple[str, ...]:
    """``"1024x512,native"`` -> ("1024x512", "native"), each entry checked; duplicates refused."""
    items = [t.strip().lower() for t in (text.split(",") if isinstance(text, str) else text) if str(t).strip()]
    if not items:
        raise InputError(where, "no input sizes given", "e.g. --scales 1024x512,native")
    for t in items:
        parse_input_entry(t, where)
    if len(set(items)) != len(items):
        raise InputError(where, f"lists a size twice ({','.join(items)})", "give each size once")
    return tuple(items)


@dataclass(frozen=True)
class Frame:
    """One photo to segment: ``bgr`` (H, W, 3) uint8 as OpenCV reads it; ``focal`` its fx [px] if known;
    ``name`` the image file (pass-through finds its label image by it)."""

    bgr: np.ndarray
    focal: float | None = None
    name: str = ""

    @property
    def size(self) -> tuple[int, int]:
        return int(self.bgr.shape[1]), int(self.bgr.shape[0])


@dataclass(frozen=True)
class Segmentation:
    """``labels`` (H, W) uint8 trainIds, 255 = void; ``probabilities`` (H, W, 20) float32 in bin order, or None."""

    labels: np.ndarray
    probabilities: np.ndarray | None = None


@dataclass(frozen=True)
class ModelConfig:
    """Input/output conventions of a network model (the JSON sidecar's keys).

    ``x = (pixel * scale - mean) / std`` with pixels 0..255 in ``channel_order``, computed in
    float32 before resizing, or on the photo resized as uint8 when ``resize_first`` (ESPNetv2's
    protocol); ``size_rounding`` how the non-``train`` input scales meet ``size_multiple``: ``pad``
    (edge-replicate up to the multiple, cut off the output) or ``nearest`` (stretch to the nearest
    multiple, W' = m * floor(W / m + 0.5));
    ``input_size`` (width, height) or None; ``output`` one of logits | probabilities | labels;
    ``classes`` see the module docstring; ``output_key`` picks one entry of a dict output
    (torchvision's ``{"out": ...}``), ``output_index`` one of a tuple output.
    """

    channel_order: str = "rgb"
    scale: float = 1.0 / 255.0
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    input_size: tuple[int, int] | None = None
    size_multiple: int = 1
    output: str = "logits"
    classes: str | tuple[int, ...] = "train_ids"
    target_focal: float = CITYSCAPES_TRAIN_FOCAL
    output_key: str | None = None
    output_index: int = 0
    resize_first: bool = False
    size_rounding: str = "pad"

    @classmethod
    def from_dict(cls, data: dict, where: str = "model config", base: "ModelConfig | None" = None) -> "ModelConfig":
        """Validate a dict (the sidecar or command options) over ``base`` (defaults)."""
        base = base or cls()
        if not isinstance(data, dict):
            raise InputError(where, "must be a JSON object", "write {\"key\": value, ...}")
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(where, f"unknown key(s) {unknown}", f"use {', '.join(sorted(known))}")
        values = {}
        for key, value in data.items():
            if value is None and key not in ("input_size", "output_key"):
                continue
            values[key] = _check_config_value(key, value, f"{where}: {key}")
        return replace(base, **values)

    @classmethod
    def read(cls, path, base: "ModelConfig | None" = None) -> "ModelConfig":
        path = Path(path)
        data = load_json(path, "model config", "pass --model-config with a JSON file", "fix the sidecar's syntax")
        return cls.from_dict(data, str(path), base)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["classes"] = self.classes if isinstance(self.classes, str) else list(self.classes)
        return d


def _check_config_value(key: str, value, where: str):
    def triple(v):
        arr = np.asarray(v, dtype=np.float64) if isinstance(v, (list, tuple)) else np.full(3, v, dtype=np.float64)
        if arr.shape != (3,) or not np.isfinite(arr).all():
            raise InputError(where, f"expected 3 numbers, got {v!r}", "give one value per colour channel")
        return tuple(float(a) for a in arr)

    if key == "channel_order":
        if value not in CHANNEL_ORDERS:
            raise InputError(where, f"unknown channel order {value!r}", "use rgb or bgr")
        return value
    if key in ("mean", "std"):
        t = triple(value)
        if key == "std" and min(abs(s) for s in t) == 0:
            raise InputError(where, "a standard deviation of 0", "give non-zero std values")
        return t
    if key in ("scale", "target_focal"):
        if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise InputError(where, f"expected a positive number, got {value!r}", "")
        return float(value)
    if key == "input_size":
        if value is None:
            return None
        if (not isinstance(value, (list, tuple)) or len(value) != 2
                or not all(isinstance(v, int) and v > 0 for v in value)):
            raise InputError(where, f"expected [width, height] in pixels, got {value!r}", "e.g. [1024, 512]")
        return (int(value[0]), int(value[1]))
    if key in ("size_multiple", "output_index"):
        if not isinstance(value, int) or value < (1 if key == "size_multiple" else 0):
            raise InputError(where, f"expected a {'positive' if key == 'size_multiple' else 'non-negative'} integer, "
                             f"got {value!r}", "")
        return int(value)
    if key == "output":
        if value not in OUTPUT_KINDS:
            raise InputError(where, f"unknown output kind {value!r}", f"use one of {', '.join(OUTPUT_KINDS)}")
        return value
    if key == "classes":
        if value in ("train_ids", "label_ids"):
            return value
        if (isinstance(value, (list, tuple)) and value
                and all(isinstance(v, int) and (0 <= v < NUM_BINS - 1 or v == VOID_TRAIN_ID) for v in value)):
            return tuple(int(v) for v in value)
        raise InputError(where, f"expected 'train_ids', 'label_ids' or a list of trainIds (0..18, 255), got {value!r}",
                         "name the trainId of every output channel")
    if key == "output_key":
        return None if value is None else str(value)
    if key == "resize_first":
        if not isinstance(value, bool):
            raise InputError(where, f"expected true or false, got {value!r}", "")
        return value
    if key == "size_rounding":
        if value not in SIZE_ROUNDINGS:
            raise InputError(where, f"unknown size rounding {value!r}", f"use one of {', '.join(SIZE_ROUNDINGS)}")
        return value
    raise AssertionError(key)


def channel_train_ids(classes, n_channels: int, label_set: LabelSet = CITYSCAPES, where: str = "model") -> np.ndarray:
    """(n_channels,) uint8 trainId of each output channel.

    >>> channel_train_ids("train_ids", 20).tolist()[-2:]
    [18, 255]
    >>> channel_train_ids("label_ids", 34).tolist()[7], channel_train_ids("label_ids", 34).tolist()[26]
    (0, 13)
    """
    n_train = label_set.num_bins - 1
    if classes == "train_ids":
        if n_channels not in (n_train, n_train + 1):
            raise InputError(where, f"has {n_channels} output channels; 'train_ids' needs {n_train} or {n_train + 1}",
                             "set 'classes' in the model config to the trainId of every channel")
        ids = np.arange(n_channels, dtype=np.intp)
        return np.where(ids < n_train, ids, VOID_TRAIN_ID).astype(np.uint8)
    if classes == "label_ids":
        return label_set.train_ids_from_label_ids(np.arange(n_channels))
    ids = np.asarray(classes, dtype=np.intp)
    if ids.size != n_channels:
        raise InputError(where, f"has {n_channels} output channels but 'classes' lists {ids.size}",
                         "give one trainId per output channel")
    return ids.astype(np.uint8)


def fold_matrix(channel_ids: np.ndarray, label_set: LabelSet = CITYSCAPES) -> np.ndarray:
    """(C, 20) 0/1 matrix that sums channel probabilities into histogram bins."""
    bins = label_set.bins_from_train_ids(channel_ids, where="model classes")
    m = np.zeros((channel_ids.size, label_set.num_bins), dtype=np.float32)
    m[np.arange(channel_ids.size), bins] = 1.0
    return m


def one_hot_bins(train_ids: np.ndarray, label_set: LabelSet = CITYSCAPES) -> np.ndarray:
    """(H, W, 20) float32 probabilities that put all mass on each pixel's label (hard labels).

    >>> one_hot_bins(np.array([[13, 255]], dtype=np.uint8))[0, :, [13, 19]].tolist()
    [[1.0, 0.0], [0.0, 1.0]]
    """
    bins = label_set.bins_from_train_ids(train_ids)
    probs = np.zeros(bins.shape + (label_set.num_bins,), dtype=np.float32)
    np.put_along_axis(probs, bins[..., None].astype(np.intp), 1.0, axis=-1)
    return probs


def _softmax_last(x: np.ndarray) -> np.ndarray:
    x = x - x.max(axis=-1, keepdims=True)
    np.exp(x, out=x)
    x /= x.sum(axis=-1, keepdims=True)
    return x


def _resize(arr: np.ndarray, size: tuple[int, int], interpolation: int) -> np.ndarray:
    """cv2.resize for any channel count (cv2 handles up to 512), keeping a 3-D shape for (h, w, 1)."""
    if (arr.shape[1], arr.shape[0]) == tuple(size):
        return arr
    out = cv2.resize(arr, size, interpolation=interpolation)
    return out[..., None] if arr.ndim == 3 and out.ndim == 2 else out


class Segmenter:
    """The interface: ``segment(frames, probabilities) -> list[Segmentation]`` and ``describe() -> dict``."""

    kind = "base"

    def segment(self, frames: Sequence[Frame], probabilities: bool = False) -> list[Segmentation]:
        raise NotImplementedError

    def describe(self) -> dict:
        return {"kind": self.kind}


@dataclass(frozen=True)
class _Geometry:
    """Where a photo lies in the network input: scaled to ``valid`` (w, h), padded to ``padded`` (w, h)."""

    valid: tuple[int, int]
    padded: tuple[int, int]


class NetworkSegmenter(Segmenter):
    """Shared pre/post-processing of CNNs; subclasses implement ``_forward(batch NCHW float32) -> array``."""

    kind = "network"

    def __init__(self, config: ModelConfig, input_scale: str = "train", where: str = "model",
                 label_set: LabelSet = CITYSCAPES):
        if input_scale not in INPUT_SCALES:
            raise InputError("--input-scale", f"unknown input scale {input_scale!r}", f"use one of {', '.join(INPUT_SCALES)}")
        if input_scale in ("train", "fit") and config.input_size is None:
            raise InputError(where, f"input scale {input_scale!r} needs the model's input_size",
                             "set input_size [width, height] in the model config, or use --input-scale native/focal")
        if input_scale == "train" and any(v % config.size_multiple for v in config.input_size):
            raise InputError("--input-size", f"{config.input_size[0]}x{config.input_size[1]} is no multiple of the "
                             f"model's stride {config.size_multiple}", f"use sides divisible by {config.size_multiple}, "
                             "e.g. 1024x512")
        self.config = config
        self.input_scale = input_scale
        self.where = where
        self.label_set = label_set
        self._mean = np.asarray(config.mean, dtype=np.float32)
        self._std = np.asarray(config.std, dtype=np.float32)

    def with_input_scale(self, input_scale: str, input_size: tuple[int, int] | None = None) -> "NetworkSegmenter":
        """The same model (weights shared, not copied) run at another input scale (and network size)."""
        other = copy.copy(self)
        config = self.config if input_size is None else replace(self.config, input_size=tuple(input_size))
        NetworkSegmenter.__init__(other, config, input_scale, self.where, self.label_set)
        return other

    def with_input(self, entry: str) -> "NetworkSegmenter":
        """The same model at one ``--scales`` entry: ``WxH`` (stretch to that size) or an input scale name."""
        scale, size = parse_input_entry(entry)
        return self.with_input_scale(scale, size)

    # -- pre-processing ------------------------------------------------------------------
    def geometry(self, frame: Frame) -> _Geometry:
        w, h = frame.size
        cfg = self.config
        if self.input_scale == "train":
            return _Geometry(cfg.input_size, cfg.input_size)
        if self.input_scale == "native":
            factor = 1.0
        elif self.input_scale == "fit":
            factor = min(cfg.input_size[0] / w, cfg.input_size[1] / h)
        else:
            if frame.focal is None or not frame.focal > 0:
                raise InputError("--input-scale focal", f"needs the focal length of {frame.name or 'the image'}",
                                 "segment a dataset (its cameras give fx) or pass --focal PX")
            factor = cfg.target_focal / frame.focal
        m = cfg.size_multiple
        if cfg.size_rounding == "nearest":   # stretch to the nearest multiple: no padding
            valid = padded = (m * max(1, math.floor(w * factor / m + 0.5)), m * max(1, math.floor(h * factor / m + 0.5)))
        else:
            valid = (max(1, int(round(w * factor))), max(1, int(round(h * factor))))
            padded = (-(-valid[0] // m) * m, -(-valid[1] // m) * m)
        if padded[0] * padded[1] > MAX_INPUT_PIXELS:
            raise InputError("--input-scale", f"{self.input_scale} scaling makes a {padded[0]}x{padded[1]} network input "
                             f"for {frame.name or 'an image'} (limit {MAX_INPUT_PIXELS:,} pixels)",
                             "use --input-scale train or fit")
        return _Geometry(valid, padded)

    def prepare(self, frame: Frame, geom: _Geometry) -> np.ndarray:
        """(3, h, w) float32 network input of one photo."""
        rgb = self.config.channel_order == "rgb"
        if self.config.resize_first:
            # Resize the uint8 photo (cheap: the normalisation then runs on the small image only).
            small = _resize(frame.bgr, geom.valid, cv2.INTER_LINEAR)
            mean, std = (self._mean[::-1], self._std[::-1]) if rgb else (self._mean, self._std)
            img = small.astype(np.float32)
            np.multiply(img, np.float32(self.config.scale), out=img)
            np.subtract(img, mean, out=img)
            np.divide(img, std, out=img)
            planes = img.transpose(2, 0, 1)
            planes = planes[::-1] if rgb else planes
            pad_w, pad_h = geom.padded[0] - geom.valid[0], geom.padded[1] - geom.valid[1]
            if pad_w or pad_h:
                return np.ascontiguousarray(np.pad(planes, ((0, 0), (0, pad_h), (0, pad_w)), mode="edge"))
            return np.ascontiguousarray(planes)
        img = frame.bgr.astype(np.float32)
        mean, std = (self._mean[::-1], self._std[::-1]) if rgb else (self._mean, self._std)
        # Normalise before resizing (float interpolation, no uint8 rounding), as the ESPNet authors do;
        # in place and in the photo's BGR order (the same float operations on the same values: a
        # photo-sized image is several passes of tens of MB), channels swapped on the small image.
        np.multiply(img, np.float32(self.config.scale), out=img)
        np.subtract(img, mean, out=img)
        np.divide(img, std, out=img)
        img = _resize(img, geom.valid, cv2.INTER_LINEAR)
        if rgb:
            img = np.ascontiguousarray(img[..., ::-1])
        pad_w, pad_h = geom.padded[0] - geom.valid[0], geom.padded[1] - geom.valid[1]
        if pad_w or pad_h:
            img = cv2.copyMakeBorder(img, 0, pad_h, 0, pad_w, cv2.BORDER_REPLICATE)
        return np.ascontiguousarray(img.transpose(2, 0, 1))

    # -- post-processing -----------------------------------------------------------------
    def finish(self, output: np.ndarray, frame: Frame, geom: _Geometry, probabilities: bool) -> Segmentation:
        """One image's network output (C, h, w) or (h, w) -> Segmentation at the photo's size."""
        size = frame.size
        kind = self.config.output
        if kind == "labels" or output.ndim == 2:
            classes = np.asarray(output).reshape(output.shape[-2:])
            if not np.issubdtype(classes.dtype, np.integer):
                if not np.allclose(classes, np.round(classes)):
                    raise InputError(self.where, "output 'labels' holds non-integer values",
                                     "set output to 'logits' in the model config")
                classes = np.round(classes).astype(np.int64)
            # Cut the padding at the output's own resolution.
            fy, fx = classes.shape[0] / geom.padded[1], classes.shape[1] / geom.padded[0]
            classes = classes[:max(1, round(geom.valid[1] * fy)), :max(1, round(geom.valid[0] * fx))]
            lut = self._label_lut()
            if classes.min() < 0 or classes.max() >= lut.size:
                raise InputError(self.where, f"label output holds class {int(classes.max())}, beyond its {lut.size} classes",
                                 "fix 'classes' in the model config")
            train_ids = lut[classes]
            labels = _resize(train_ids, size, cv2.INTER_NEAREST)
            return Segmentation(labels, one_hot_bins(labels, self.label_set) if probabilities else None)
        scores = np.ascontiguousarray(np.asarray(output, dtype=np.float32).transpose(1, 2, 0))   # (h, w, C)
        lut = channel_train_ids(self.config.classes, scores.shape[-1], self.label_set, self.where)
        scores = _resize(scores, geom.padded, cv2.INTER_LINEAR)[:geom.valid[1], :geom.valid[0]]
        labels = _resize(lut[scores.argmax(axis=-1)], size, cv2.INTER_NEAREST)
        probs = None
        if probabilities:
            p = _softmax_last(scores.copy()) if kind == "logits" else np.clip(scores, 0, None)
            if kind == "probabilities":
                p /= np.maximum(p.sum(axis=-1, keepdims=True), 1e-12)
            binned = np.ascontiguousarray(p.reshape(-1, p.shape[-1]) @ fold_matrix(lut, self.label_set))
            probs = _resize(binned.reshape(p.shape[:2] + (self.label_set.num_bins,)), size, cv2.INTER_LINEAR)
        return Segmentation(labels, probs)

    def _label_lut(self) -> np.ndarray:
        """trainId of each class index a ``labels`` output may hold."""
        c = self.config.classes
        if c == "train_ids":   # 0..18 as they are; 19 (ESPNet's ignore channel) and above -> void
            ids = np.arange(256)
            return np.where(ids < self.label_set.num_bins - 1, ids, VOID_TRAIN_ID).astype(np.uint8)
        if c == "label_ids":
            return self.label_set.train_ids_from_label_ids(np.arange(256))
        return np.asarray(c, dtype=np.uint8)

    # -- the batch loop --------------------------------------------------------------------
    def segment(self, frames: Sequence[Frame], probabilities: bool = False) -> list[Segmentation]:
        """Segment ``frames`` in one batch per distinct network input size."""
        geoms = [self.geometry(f) for f in frames]
        results: list[Segmentation | None] = [None] * len(frames)
        groups: dict[tuple[int, int], list[int]] = {}
        for i, g in enumerate(geoms):
            groups.setdefault(g.padded, []).append(i)
        for idx in groups.values():
            batch = np.stack([self.prepare(frames[i], geoms[i]) for i in idx])
            out = self._forward(batch)
            if out.ndim == 4 and self.config.output == "labels" and out.shape[1] == 1:
                out = out[:, 0]
            if out.shape[0] != len(idx) or out.ndim not in (3, 4):
                raise InputError(self.where, f"returned shape {tuple(out.shape)} for a batch of {tuple(batch.shape)}",
                                 "the model must return (N, C, h, w) scores or (N, h, w) labels")
            for k, i in enumerate(idx):
                results[i] = self.finish(out[k], frames[i], geoms[i], probabilities)
        return results

    def _forward(self, batch: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def describe(self) -> dict:
        return {"kind": self.kind, "input_scale": self.input_scale, "config": self.config.to_dict()}


def _torch_device(torch, device: str) -> str:
    if device not in ("cpu", "cuda") and not str(device).startswith("cuda:"):
        raise InputError("--device", f"unknown device {device!r}", "use cpu or cuda")
    if device != "cpu" and not torch.cuda.is_available():
        raise InputError("--device", f"{device} asked for, but torch sees no CUDA device", "use --device cpu")
    return device


class _TorchForward:
    """Run a torch module on numpy batches (no autograd), returning numpy."""

    def _torch_forward(self, batch: np.ndarray) -> np.ndarray:
        torch = self._torch
        with torch.inference_mode():
            out = self.module(torch.from_numpy(batch).to(self.device))
            out = self._select_output(out)
            return out.float().cpu().numpy() if out.is_floating_point() else out.cpu().numpy()

    def _select_output(self, out):
        if isinstance(out, dict):
            key = self.config.output_key or ("out" if "out" in out else next(iter(out)))
            if key not in out:
                raise InputError(self.where, f"output dict has no key {key!r} (has {sorted(out)})", "set output_key")
            return out[key]
        if isinstance(out, (tuple, list)):
            return out[self.config.output_index]
        return out


class ESPNetSegmenter(_TorchForward, NetworkSegmenter):
    """ESPNet / ESPNet-C with the authors' Cityscapes weights and their pre-processing.

    Their normalisation ``((bgr - mean) / std) / 255`` is ``(bgr - mean) / (255 std)`` here.
    """

    kind = "espnet"

    def __init__(self, weights, variant: str | None = None, device: str = "cpu", input_scale: str = "train"):
        self._torch = require_torch("the ESPNet segmenter")
        from .espnet import MEAN_BGR, SIZE_MULTIPLE, STD_BGR, TRAIN_SIZE, load_espnet

        self.device = _torch_device(self._torch, device)
        self.module, self.info = load_espnet(weights, variant, self.device)
        config = ModelConfig(channel_order="bgr", scale=1.0, mean=MEAN_BGR,
                             std=tuple(255.0 * s for s in STD_BGR), input_size=TRAIN_SIZE,
                             size_multiple=SIZE_MULTIPLE, output="logits", classes="train_ids")
        super().__init__(config, input_scale, where=str(weights))

    def _forward(self, batch):
        return self._torch_forward(batch)

    def describe(self) -> dict:
        d = super().describe()
        d.update(weights=self.info.path, variant=self.info.variant, p=self.info.p, q=self.info.q,
                 parameters=self.info.parameters, device=self.device)
        return d


class ESPNetv2Segmenter(_TorchForward, NetworkSegmenter):
    """ESPNetv2 (s = 2.0 or 1.5, read from the checkpoint) with the preprocessing of its README:
    RGB resized as uint8 (INTER_LINEAR), / 255, ImageNet mean/std; ``native`` and the other
    aspect-keeping scales stretch to the nearest multiple of 16. BatchNorms are folded into the
    convolutions at load (``fuse``) and the network runs in channels-last memory order: the same
    labels up to float rounding, faster on CPUs. On the CPU, ``optimized`` (default) runs the
    inference graph of :func:`~toolkit.segment.espnetv2.optimize_for_cpu` (no channel shuffle,
    oneDNN convolutions); ``optimized=False, fuse=False, channels_last=False`` is the network
    exactly as specified (for checking).
    """

    kind = "espnetv2"

    def __init__(self, weights, device: str = "cpu", input_scale: str = "train",
                 input_size: tuple[int, int] | None = None, fuse: bool = True, channels_last: bool = True,
                 optimized: bool = True):
        self._torch = require_torch("the ESPNetv2 segmenter")
        from .espnetv2 import MEAN_RGB, SIZE_MULTIPLE, STD_RGB, TRAIN_SIZE, load_espnetv2, optimize_for_cpu

        self.device = _torch_device(self._torch, device)
        self.optimized = bool(optimized and self.device == "cpu")
        self.module, self.info = load_espnetv2(weights, self.device, fuse=fuse and not self.optimized)
        if self.optimized:
            optimize_for_cpu(self.module)
            fuse = channels_last = True
        self.fused = fuse
        self.channels_last = channels_last
        if channels_last:
            self.module = self.module.to(memory_format=self._torch.channels_last)
        config = ModelConfig(channel_order="rgb", scale=1.0 / 255.0, mean=MEAN_RGB, std=STD_RGB,
                             input_size=tuple(input_size) if input_size else TRAIN_SIZE,
                             size_multiple=SIZE_MULTIPLE, output="logits", classes="train_ids",
                             resize_first=True, size_rounding="nearest")
        super().__init__(config, input_scale, where=str(weights))

    def _forward(self, batch):
        torch = self._torch
        with torch.inference_mode():
            x = torch.from_numpy(batch).to(self.device)
            if self.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            # The optimized graph stops before the final up-sampling: finish() does it, for labels
            # only at the pixels the label map needs.
            out = (self.module(x, full_size=False) if self.optimized else self.module(x)).float().cpu()
            if self.channels_last:
                # The channels-last output as an (N, C, h, w) view of its NHWC memory: no copy here,
                # and the (h, w, C) transpose that post-processing makes is contiguous already.
                return out.permute(0, 2, 3, 1).contiguous().numpy().transpose(0, 3, 1, 2)
            return out.contiguous().numpy()

    def finish(self, output, frame, geom, probabilities):
        if output.shape[-2:] == (geom.padded[1], geom.padded[0]):
            return super().finish(output, frame, geom, probabilities)
        from .espnetv2 import labels_from_half

        if probabilities or geom.valid != geom.padded:
            torch = self._torch
            full = torch.nn.functional.interpolate(torch.from_numpy(np.ascontiguousarray(output))[None],
                                                   size=(geom.padded[1], geom.padded[0]), mode="bilinear",
                                                   align_corners=True)[0].numpy()
            return super().finish(full, frame, geom, probabilities)
        lut = channel_train_ids(self.config.classes, output.shape[0], self.label_set, self.where)
        return Segmentation(labels_from_half(output, geom.padded, frame.size, lut))

    def describe(self) -> dict:
        d = super().describe()
        d.update(weights=self.info.path, width=self.info.width, channels=list(self.info.channels),
                 parameters=self.info.parameters, device=self.device, fused_batchnorm=self.fused, channels_last=self.channels_last,
                 optimized=self.optimized)
        return d


class MultiScaleSegmenter(Segmenter):
    """One network at several input sizes: class probabilities of every size, resized back to the
    photo (bilinear), averaged; labels = the argmax bin (bin 19 -> 255)."""

    kind = "multiscale"

    def __init__(self, base: NetworkSegmenter, entries: Sequence[str]):
        self.entries = parse_scales(list(entries))
        self.parts = [base.with_input(e) for e in self.entries]
        self.label_set = base.label_set

    def segment(self, frames: Sequence[Frame], probabilities: bool = False) -> list[Segmentation]:
        out = []
        for frame in frames:
            total = None
            for part in self.parts:
                p = part.segment([frame], probabilities=True)[0].probabilities
                total = p if total is None else np.add(total, p, out=total)
            total /= np.float32(len(self.parts))
            labels = self.label_set.train_ids[total.argmax(axis=-1)].astype(np.uint8)
            out.append(Segmentation(labels, total if probabilities else None))
        return out

    def describe(self) -> dict:
        d = self.parts[0].describe()
        d.update(kind=self.parts[0].kind, scales=list(self.entries), input_scale="multiscale")
        return d


def sidecar_path(model_path) -> Path:
    """The JSON sidecar of a model file: same name, ``.json`` suffix (``model.pt`` -> ``model.json``)."""
    return Path(model_path).with_suffix(".json")


def model_config_for(model_path, config_path=None, overrides: dict | None = None) -> ModelConfig:
    """Config from the explicit file, else the sidecar if present, else defaults; then ``overrides``."""
    cfg = ModelConfig()
    path = Path(config_path) if config_path else sidecar_path(model_path)
    if config_path or path.is_file():
        cfg = ModelConfig.read(path)
    if overrides:
        cfg = ModelConfig.from_dict({k: v for k, v in overrides.items() if v is not None}, "command options", cfg)
    return cfg


def _default_scale(config: ModelConfig, input_scale: str | None) -> str:
    return input_scale or ("train" if config.input_size is not None else "native")


class TorchScriptSegmenter(_TorchForward, NetworkSegmenter):
    """Any TorchScript model file (``torch.jit.save``); conventions from :class:`ModelConfig`."""

    kind = "torchscript"

    def __init__(self, path, config: ModelConfig | None = None, device: str = "cpu", input_scale: str | None = None):
        self._torch = require_torch("TorchScript models")
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "TorchScript model not found", "pass --weights with the model file")
        self.device = _torch_device(self._torch, device)
        try:
            with warnings.catch_warnings():   # torch >= 2.10 deprecates TorchScript; users still have such files
                warnings.simplefilter("ignore", DeprecationWarning)
                self.module = self._torch.jit.load(str(path), map_location=self.device).eval()
        except Exception as exc:  # torch raises RuntimeError / ValueError variants for foreign files
            raise InputError(path, f"cannot load as TorchScript ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})",
                             "save the model with torch.jit.script/trace + torch.jit.save") from None
        self.path = path
        config = config or model_config_for(path)
        super().__init__(config, _default_scale(config, input_scale), where=str(path))

    def _forward(self, batch):
        try:
            return self._torch_forward(batch)
        except InputError:
            raise
        except Exception as exc:
            raise InputError(self.where, f"failed on an input of shape {tuple(batch.shape)} "
                             f"({type(exc).__name__}: {str(exc).splitlines()[0][:160]})",
                             "check input_size / channel conventions in the model config") from None

    def describe(self) -> dict:
        return {**super().describe(), "model": str(self.path), "device": self.device}


class OnnxSegmenter(NetworkSegmenter):
    """Any ONNX model, run with OpenCV's dnn module (CPU); conventions from :class:`ModelConfig`."""

    kind = "onnx"

    def __init__(self, path, config: ModelConfig | None = None, device: str = "cpu", input_scale: str | None = None):
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "ONNX model not found", "pass --weights with the model file")
        if device != "cpu":
            raise InputError("--device", f"ONNX models run on the CPU through OpenCV here, not {device}",
                             "use --device cpu, or export the model to TorchScript for a GPU")
        try:
            self.net = cv2.dnn.readNetFromONNX(str(path))
        except cv2.error as exc:
            raise InputError(path, f"OpenCV cannot read this ONNX model ({str(exc).strip().splitlines()[-1][:160]})",
                             "export with a standard opset (e.g. torch.onnx.export(..., opset_version=17))") from None
        self.path = path
        config = config or model_config_for(path)
        super().__init__(config, _default_scale(config, input_scale), where=str(path))

    def _forward(self, batch):
        try:
            self.net.setInput(batch)
            out = self.net.forward()
        except cv2.error as exc:
            raise InputError(self.where, f"OpenCV dnn failed on an input of shape {tuple(batch.shape)} "
                             f"({str(exc).strip().splitlines()[-1][:160]})",
                             "check input_size in the model config") from None
        return np.asarray(out)

    def describe(self) -> dict:
        return {**super().describe(), "model": str(self.path), "device": "cpu"}


# --------------------------------------------------------------------------------------------
# Pass-through: label images made elsewhere
# --------------------------------------------------------------------------------------------

LABEL_KINDS = ("auto", "train_ids", "label_ids", "color")
# Cityscapes' file-name endings, which say what a label image holds.
_NAME_HINTS = (("_labelTrainIds", "train_ids"), ("_labelIds", "label_ids"), ("_color", "color"))
# Endings a label image may carry after the photo's stem; Cityscapes photos end in _leftImg8bit.
_LABEL_SUFFIXES = ("", "_gtFine_labelTrainIds", "_gtFine_labelIds", "_gtFine_color", "_labelTrainIds",
                   "_labelIds", "_color", "_gtCoarse_labelTrainIds", "_gtCoarse_labelIds", "_gtCoarse_color")
# A colour image whose pixels mostly match no class colour is not in Cityscapes colours.
MAX_UNKNOWN_COLOR_SHARE = 0.5


def read_label_file(path) -> tuple[np.ndarray, str]:
    """Read a label PNG as stored: (ids (H, W) or colours (H, W, 3) RGB, storage "grey" | "palette" | "rgb").

    Palette PNGs give their palette indices (OpenCV would expand them to colours).
    """
    path = Path(path)
    from ..io.images import check_image_file
    check_image_file(path, "label image")
    try:
        from PIL import Image

        with Image.open(path) as im:
            if im.mode == "P":
                return np.asarray(im), "palette"
    except ImportError:  # Pillow comes with matplotlib; without it palette PNGs read as colours
        pass
    except OSError:
        raise InputError(path, "cannot decode label image", "write labels as PNG") from None
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "cannot decode label image", "write labels as PNG")
    if img.dtype != np.uint8:
        if img.max() > 255:
            raise InputError(path, f"label ids up to {int(img.max())} do not fit 8 bits", "write 8-bit label images")
        img = img.astype(np.uint8)
    if img.ndim == 3:
        img = img[..., :3]
        if (img[..., 0] == img[..., 1]).all() and (img[..., 1] == img[..., 2]).all():
            return img[..., 0], "grey"
        return np.ascontiguousarray(img[..., ::-1]), "rgb"
    return img, "grey"


def train_ids_from_colors(rgb: np.ndarray, label_set: LabelSet = CITYSCAPES, where: str = "label image") -> np.ndarray:
    """Map Cityscapes class colours to trainIds; any other colour (Cityscapes' void classes) -> 255.

    >>> c = CITYSCAPES.colors
    >>> train_ids_from_colors(np.array([[c[0], c[13], [81, 0, 81]]], dtype=np.uint8)).tolist()
    [[0, 13, 255]]
    """
    rgb = np.asarray(rgb, dtype=np.uint8)
    code = (rgb[..., 0].astype(np.uint32) << 16) | (rgb[..., 1].astype(np.uint32) << 8) | rgb[..., 2]
    colors = label_set.colors[:-1].astype(np.uint32)
    keys = (colors[:, 0] << 16) | (colors[:, 1] << 8) | colors[:, 2]
    order = np.argsort(keys)
    pos = np.clip(np.searchsorted(keys[order], code), 0, keys.size - 1)
    hit = keys[order][pos] == code
    out = np.where(hit, label_set.train_ids[order][pos], VOID_TRAIN_ID).astype(np.uint8)
    unknown = (~hit & (code != 0)).mean() if code.size else 0.0
    if unknown > MAX_UNKNOWN_COLOR_SHARE:
        raise InputError(where, f"{unknown:.0%} of the pixels have colours that are no Cityscapes class colour",
                         "pass --label-kind train_ids/label_ids for id images, or convert the colours")
    return out


def guess_label_kind(path, ids: np.ndarray, storage: str) -> str:
    """Label kind of a label image: from its Cityscapes file name, else from its content.

    Grey/palette images holding any value 19..254 must be labelIds (trainIds stop at 18, void is 255);
    otherwise they are taken as trainIds — name files ``*_labelIds.png`` or pass the kind when unsure.
    """
    stem = Path(path).stem
    for ending, kind in _NAME_HINTS:
        if stem.endswith(ending):
            return kind
    if storage == "rgb":
        return "color"
    return "label_ids" if ((ids >= 19) & (ids <= 254)).any() else "train_ids"


def convert_label_image(path, kind: str = "auto", label_set: LabelSet = CITYSCAPES) -> tuple[np.ndarray, str]:
    """A label image made elsewhere -> (trainIds (H, W) uint8 with 255 = void, the kind it was read as)."""
    if kind not in LABEL_KINDS:
        raise InputError("--label-kind", f"unknown label kind {kind!r}", f"use one of {', '.join(LABEL_KINDS)}")
    data, storage = read_label_file(path)
    if kind == "auto":
        kind = guess_label_kind(path, data, storage)
    if kind == "color":
        if storage != "rgb":
            raise InputError(path, f"is a {storage} image, not a colour image", "pass --label-kind train_ids or label_ids")
        return train_ids_from_colors(data, label_set, str(path)), kind
    if storage == "rgb":
        raise InputError(path, f"is a colour image, but --label-kind {kind} expects ids", "pass --label-kind color")
    if kind == "label_ids":
        return label_set.train_ids_from_label_ids(data), kind
    label_set.bins_from_train_ids(data, where=str(path))   # raises on ids outside 0..18, 255
    return data.astype(np.uint8), kind


def find_label_file(directory: Path, image_name: str) -> Path | None:
    """The label image for photo ``image_name`` in ``directory`` (same stem, optional Cityscapes endings)."""
    stem = Path(image_name).stem
    stems = [stem] + ([stem[: -len("_leftImg8bit")]] if stem.endswith("_leftImg8bit") else [])
    for s in stems:
        for suffix in _LABEL_SUFFIXES:
            candidate = directory / f"{s}{suffix}.png"
            if candidate.is_file():
                return candidate
    return None


class PassThroughSegmenter(Segmenter):
    """Label images made elsewhere, converted to trainIds and checked against the photo's size.

    A label image of another size is resized nearest-neighbour (a segmenter run at a lower
    resolution); probabilities are one-hot.
    """

    kind = "labels"

    def __init__(self, directory, label_kind: str = "auto", label_set: LabelSet = CITYSCAPES):
        directory = Path(directory)
        if not directory.is_dir():
            raise InputError(directory, "label directory not found", "pass --labels-from with the directory of label PNGs")
        if label_kind not in LABEL_KINDS:
            raise InputError("--label-kind", f"unknown label kind {label_kind!r}", f"use one of {', '.join(LABEL_KINDS)}")
        self.directory = directory
        self.label_kind = label_kind
        self.label_set = label_set
        self.kinds_seen: dict[str, int] = {}
        self.resized = 0

    def segment(self, frames: Sequence[Frame], probabilities: bool = False) -> list[Segmentation]:
        return [self.segment_one(f, probabilities) for f in frames]

    def segment_one(self, frame: Frame, probabilities: bool = False) -> Segmentation:
        path = find_label_file(self.directory, frame.name)
        if path is None:
            raise InputError(self.directory, f"no label image for {Path(frame.name).name}",
                             "name label PNGs like the photos (optionally with _labelIds / _labelTrainIds / _color)")
        ids, kind = convert_label_image(path, self.label_kind, self.label_set)
        self.kinds_seen[kind] = self.kinds_seen.get(kind, 0) + 1
        if (ids.shape[1], ids.shape[0]) != frame.size:
            log.info("%s: %dx%d label image resized to the photo's %dx%d", path, ids.shape[1], ids.shape[0], *frame.size)
            ids = _resize(ids, frame.size, cv2.INTER_NEAREST)
            self.resized += 1
        return Segmentation(ids, one_hot_bins(ids, self.label_set) if probabilities else None)

    def describe(self) -> dict:
        return {"kind": self.kind, "directory": str(self.directory), "label_kind": self.label_kind,
                "kinds_seen": dict(self.kinds_seen), "resized": self.resized}


# --------------------------------------------------------------------------------------------
# A serialisable description of a model, so a worker process can build its own copy
# --------------------------------------------------------------------------------------------

MODEL_KINDS = ("espnetv2", "espnet", "torchscript", "onnx", "labels")
# The input size(s) a model runs at when the user chooses none (ESPNetv2: see
# docs/results/espnetv2_input_size.md for the measurement behind it).
DEFAULT_SCALES = {"espnetv2": ("1024x512", "native"), "espnet": ("train",)}


def detect_model_kind(path) -> str:
    """The model kind of a weights / model file: ``onnx`` by suffix; a torch state dict with
    ESPNetv2's or ESPNet's keys (loaded ``weights_only``); a TorchScript archive (a zip with code/)."""
    import zipfile

    path = Path(path)
    if path.suffix.lower() == ".onnx":
        return "onnx"
    require_torch("the ESPNetv2 / ESPNet / TorchScript segmenters")   # every other kind runs on torch
    if not path.is_file():
        raise InputError(path, "weight file not found", "pass --weights with an existing file")
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
        if any("/code/" in n or n.startswith("code/") for n in names) and any(n.endswith("constants.pkl") for n in names):
            return "torchscript"
    from .espnetv2 import is_espnetv2_state, read_state_dict

    state = read_state_dict(path)
    if is_espnetv2_state(state):
        return "espnetv2"
    keys = list(state)
    if any(k in ("level1.conv.weight", "encoder.level1.conv.weight") for k in keys):
        return "espnet"
    raise InputError(path, f"a state dict of {len(keys)} tensors that is neither ESPNetv2 nor ESPNet "
                     f"(first key {keys[0] if keys else 'none'!r})",
                     "pass an ESPNetv2 / ESPNet Cityscapes checkpoint, or a TorchScript / ONNX model with --model")


@dataclass(frozen=True)
class ModelSpec:
    """Everything needed to build a :class:`Segmenter`; plain values only (a Dask task can carry it).

    ``path``: the weight / model file, or the label directory for ``kind="labels"``.
    """

    kind: str
    path: str
    variant: str | None = None
    device: str = "cpu"
    input_scale: str | None = None
    config: dict = field(default_factory=dict)
    config_path: str | None = None
    label_kind: str = "auto"
    input_size: tuple[int, int] | None = None
    scales: tuple[str, ...] = ()

    def build(self) -> Segmenter:
        return build_segmenter(self)


def build_segmenter(spec: ModelSpec) -> Segmenter:
    """Construct the segmenter a :class:`ModelSpec` describes."""
    if spec.kind == "labels":
        return PassThroughSegmenter(spec.path, spec.label_kind)
    if spec.kind == "espnet":
        base = ESPNetSegmenter(spec.path, spec.variant, spec.device, "train")
    elif spec.kind == "espnetv2":
        base = ESPNetv2Segmenter(spec.path, spec.device, "train")
    elif spec.kind in ("torchscript", "onnx"):
        cfg = model_config_for(spec.path, spec.config_path, spec.config)
        cls = TorchScriptSegmenter if spec.kind == "torchscript" else OnnxSegmenter
        base = cls(spec.path, cfg, spec.device, None)
    else:
        raise InputError("--model", f"unknown model kind {spec.kind!r}", f"use one of {', '.join(MODEL_KINDS)}")
    scales = tuple(spec.scales)
    if not scales and spec.input_scale is None and spec.input_size is None:
        scales = DEFAULT_SCALES.get(spec.kind, ())
    if len(scales) > 1:
        return MultiScaleSegmenter(base, scales)
    if len(scales) == 1:
        return base.with_input(scales[0])
    if spec.input_scale is None and spec.input_size is None:
        return base
    return base.with_input_scale(spec.input_scale or "train", spec.input_size)
