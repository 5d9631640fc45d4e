"""Label images and photos: 8-bit trainId PNGs (255 = void), colour previews, RGB images."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..labels import CITYSCAPES, LabelSet
from .atomic import atomic_path

#: Largest image we decode (pixels); bigger headers are refused before OpenCV allocates for them.
MAX_IMAGE_PIXELS = 1 << 28
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# OpenCV writes its own warnings (a second, unprefixed stderr line) for files it cannot read;
# the toolkit reports every such case itself, in one line.
try:
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
except AttributeError:  # very old OpenCV builds without the logging module
    pass


def check_image_file(path, kind: str = "image", expected_size: tuple[int, int] | None = None) -> None:
    """Cheap checks before decoding: a PNG's header size against :data:`MAX_IMAGE_PIXELS` (and the
    camera's size), and that the file is complete (ends with the IEND chunk)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(33)
            fh.seek(max(0, size - 12))
            tail = fh.read(12)
    except OSError as exc:
        raise InputError(path, f"cannot read {kind} ({exc.strerror})", "check the file and its permissions") from None
    if not head.startswith(_PNG_SIGNATURE):
        return
    if len(head) < 33 or head[12:16] != b"IHDR":
        raise InputError(path, f"cannot decode {kind}: a truncated PNG (no header)", "copy it again or write it anew")
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if width * height > MAX_IMAGE_PIXELS:
        raise InputError(path, f"{kind} is {width}x{height} pixels, more than the {MAX_IMAGE_PIXELS:,} this "
                         "toolkit decodes", "scale the image down (cameras are at most a few thousand pixels wide)")
    if expected_size is not None and (width, height) != tuple(expected_size):
        return  # the caller reports the size mismatch with its own context after decoding
    if b"IEND" not in tail:
        raise InputError(path, f"cannot decode {kind}: a truncated PNG (no IEND chunk at its end)",
                         "copy it again or write it anew (lt-segment rewrites label images)")


def read_label_image(path, expected_size: tuple[int, int] | None = None,
                     label_set: LabelSet = CITYSCAPES, as_bins: bool = True) -> np.ndarray:
    """Read a trainId label PNG; returns histogram bins (0..19) or raw trainIds.

    ``expected_size`` is (width, height); a mismatch or an id outside the label set is an
    :class:`InputError` naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "label image not found", "run lt-segment first, or fix labels_dir in the manifest")
    check_image_file(path, "label image")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "cannot decode label image", "write labels as 8-bit single-channel PNGs")
    if img.ndim == 3:
        if img.shape[2] in (3, 4) and (img[..., 0] == img[..., 1]).all() and (img[..., 1] == img[..., 2]).all():
            img = img[..., 0]
        else:
            raise InputError(path, f"label image has {img.shape[2]} channels", "write single-channel trainId PNGs")
    if img.dtype != np.uint8:
        if img.max() > 255:
            raise InputError(path, f"label ids up to {int(img.max())} do not fit trainIds", "write 8-bit trainIds")
        img = img.astype(np.uint8)
    if expected_size is not None and (img.shape[1], img.shape[0]) != tuple(expected_size):
        raise InputError(path, f"label image is {img.shape[1]}x{img.shape[0]}, the camera's images are "
                         f"{expected_size[0]}x{expected_size[1]}", "segment the images at their own size")
    bins = label_set.bins_from_train_ids(img, where=str(path))
    return bins if as_bins else img


def write_label_image(path, train_ids: np.ndarray, overwrite: bool = True) -> None:
    """Write an 8-bit trainId PNG atomically."""
    ids = np.asarray(train_ids)
    if ids.ndim != 2:
        raise InputError(path, f"label image must be 2-D, got shape {ids.shape}", "")
    with atomic_path(path, overwrite) as tmp:
        if not cv2.imwrite(str(tmp), ids.astype(np.uint8)):
            raise InputError(path, "could not write PNG", "check the directory is writable")


def colorize(train_ids: np.ndarray, label_set: LabelSet = CITYSCAPES) -> np.ndarray:
    """(h, w, 3) RGB preview of a trainId map in the label set's colours."""
    return label_set.palette()[np.asarray(train_ids, dtype=np.uint8)]


def read_rgb(path) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image not found", "check the image list")
    check_image_file(path, "image")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "cannot decode image (corrupt or unsupported format)", "re-export it as PNG or JPEG")
    return img[..., ::-1].copy()


def write_rgb(path, rgb: np.ndarray, overwrite: bool = True) -> None:
    with atomic_path(path, overwrite) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8)[..., ::-1])):
            raise InputError(path, "could not write image", "check the directory is writable")
