"""Label images and photos: 8-bit trainId PNGs (255 = void), colour previews, RGB images."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..labels import CITYSCAPES, LabelSet
from .atomic import atomic_path


def read_label_image(path, expected_size: tuple[int, int] | None = None,
                     label_set: LabelSet = CITYSCAPES, as_bins: bool = True) -> np.ndarray:
    """Read a trainId label PNG; returns histogram bins (0..19) or raw trainIds.

    ``expected_size`` is (width, height); a mismatch or an id outside the label set is an
    :class:`InputError` naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "label image not found", "run lt-segment first, or fix labels_dir in the manifest")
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
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "cannot decode image (corrupt or unsupported format)", "re-export it as PNG or JPEG")
    return img[..., ::-1].copy()


def write_rgb(path, rgb: np.ndarray, overwrite: bool = True) -> None:
    with atomic_path(path, overwrite) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8)[..., ::-1])):
            raise InputError(path, "could not write image", "check the directory is writable")
