"""The label set as one data table.

The histogram has 20 bins: the 19 Cityscapes trainIds (0 road ... 18 bicycle) and a 20th bin for
void / unlabelled (trainId 255 in label images). Every module takes ids, names and colours from
:data:`CITYSCAPES`, never from its own copy.

>>> CITYSCAPES.names[13], CITYSCAPES.color_of(13)
('car', (0, 0, 142))
>>> int(CITYSCAPES.bins_from_train_ids(np.array([0, 255, 18]))[1])
19
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError

# The one definition of these numbers: every module imports them from here (VOID_TRAIN_ID is
# imported as VOID where a module says VOID).
VOID_TRAIN_ID = 255                 # void / unlabelled in label images and label fields
NUM_CLASSES = 19                    # Cityscapes trainIds 0..18, the evaluated classes
NUM_BINS = NUM_CLASSES + 1          # histogram bins: the classes and void
VOID_BIN = NUM_CLASSES              # the void bin's index

# (trainId, name, RGB colour) for the 19 evaluated Cityscapes classes, in trainId order.
_TRAIN_CLASSES = [
    (0, "road", (128, 64, 128)),
    (1, "sidewalk", (244, 35, 232)),
    (2, "building", (70, 70, 70)),
    (3, "wall", (102, 102, 156)),
    (4, "fence", (190, 153, 153)),
    (5, "pole", (153, 153, 153)),
    (6, "traffic light", (250, 170, 30)),
    (7, "traffic sign", (220, 220, 0)),
    (8, "vegetation", (107, 142, 35)),
    (9, "terrain", (152, 251, 152)),
    (10, "sky", (70, 130, 180)),
    (11, "person", (220, 20, 60)),
    (12, "rider", (255, 0, 0)),
    (13, "car", (0, 0, 142)),
    (14, "truck", (0, 0, 70)),
    (15, "bus", (0, 60, 100)),
    (16, "train", (0, 80, 100)),
    (17, "motorcycle", (0, 0, 230)),
    (18, "bicycle", (119, 11, 32)),
]

# Cityscapes labelId -> trainId (255 = ignored in evaluation). labelIds 0..33.
_LABEL_ID_TO_TRAIN_ID = {
    0: 255, 1: 255, 2: 255, 3: 255, 4: 255, 5: 255, 6: 255, 7: 0, 8: 1, 9: 255, 10: 255,
    11: 2, 12: 3, 13: 4, 14: 255, 15: 255, 16: 255, 17: 5, 18: 255, 19: 6, 20: 7, 21: 8,
    22: 9, 23: 10, 24: 11, 25: 12, 26: 13, 27: 14, 28: 15, 29: 255, 30: 255, 31: 16,
    32: 17, 33: 18,
}

# The paper's 14 evaluated classes (sky is not measurable by a laser; truck, bus, train and
# motorcycle were too rare in its ground truth).
PAPER_EVAL_CLASSES = ("road", "sidewalk", "building", "wall", "fence", "pole", "traffic light",
                      "traffic sign", "vegetation", "terrain", "person", "rider", "car", "bicycle")


@dataclass(frozen=True)
class LabelSet:
    """A label set: per-bin names, colours and ids, plus conversions.

    Bin ``b`` (0..19) holds trainId ``b`` for b < 19; bin 19 holds void (trainId 255).
    """

    name: str
    train_ids: np.ndarray          # (20,) uint8, the trainId each bin stands for (255 for void)
    names: tuple[str, ...]         # (20,) class names, "void" last
    colors: np.ndarray             # (20, 3) uint8 RGB; void is black
    label_id_lut: np.ndarray = field(repr=False)  # (256,) uint8 labelId -> trainId

    @property
    def num_bins(self) -> int:
        return len(self.names)

    @property
    def field_names(self) -> tuple[str, ...]:
        """Per-bin extra-byte field names: ``hist_road`` ... ``hist_void``."""
        return tuple("hist_" + n.replace(" ", "_") for n in self.names)

    def index(self, name: str) -> int:
        """Bin / trainId of a class name (spaces or underscores)."""
        key = name.replace("_", " ").lower()
        try:
            return self.names.index(key)
        except ValueError:
            raise InputError("label set", f"unknown class name {name!r}",
                             f"use one of {', '.join(self.names)}") from None

    def color_of(self, train_id: int) -> tuple[int, int, int]:
        return tuple(int(c) for c in self.colors[self.bins_from_train_ids(np.asarray([train_id]))[0]])

    def bins_from_train_ids(self, train_ids: np.ndarray, where: str = "label image") -> np.ndarray:
        """Map trainIds (0..18, 255) to histogram bins (0..19); raises on any other id."""
        ids = np.asarray(train_ids)
        bins = self._bin_lut[ids.astype(np.intp, copy=False) & 0xFF] if ids.size else ids.astype(np.uint8)
        if ids.size and ((ids < 0) | (ids > 255)).any() or (bins == 0xFF).any():
            bad = np.unique(ids[(ids < 0) | (ids > 255) | (bins == 0xFF)])[:8]
            raise InputError(where, f"label ids {bad.tolist()} are outside the label set "
                             f"(trainIds 0..{self.num_bins - 2} and 255)",
                             "convert Cityscapes labelIds with --label-ids, or fix the segmenter output")
        return bins.astype(np.uint8)

    def train_ids_from_bins(self, bins: np.ndarray) -> np.ndarray:
        return self.train_ids[np.asarray(bins, dtype=np.intp)]

    def train_ids_from_label_ids(self, label_ids: np.ndarray) -> np.ndarray:
        """Cityscapes labelIds (0..33; anything else is void) -> trainIds."""
        ids = np.asarray(label_ids)
        out = self.label_id_lut[np.clip(ids, 0, 255).astype(np.intp)]
        return np.where((ids < 0) | (ids > 255), VOID_TRAIN_ID, out).astype(np.uint8)

    @property
    def _bin_lut(self) -> np.ndarray:
        lut = np.full(256, 0xFF, dtype=np.uint8)
        lut[self.train_ids] = np.arange(self.num_bins, dtype=np.uint8)
        return lut

    def palette(self) -> np.ndarray:
        """(256, 3) uint8 RGB palette indexed by trainId (unknown ids black)."""
        pal = np.zeros((256, 3), dtype=np.uint8)
        pal[self.train_ids] = self.colors
        return pal


def _build_cityscapes() -> LabelSet:
    train_ids = np.array([t for t, _, _ in _TRAIN_CLASSES] + [VOID_TRAIN_ID], dtype=np.uint8)
    names = tuple(n for _, n, _ in _TRAIN_CLASSES) + ("void",)
    colors = np.array([c for _, _, c in _TRAIN_CLASSES] + [(0, 0, 0)], dtype=np.uint8)
    lut = np.full(256, VOID_TRAIN_ID, dtype=np.uint8)
    for label_id, train_id in _LABEL_ID_TO_TRAIN_ID.items():
        lut[label_id] = train_id
    return LabelSet("cityscapes", train_ids, names, colors, lut)


CITYSCAPES = _build_cityscapes()
LABEL_SETS = {"cityscapes": CITYSCAPES}


def get_label_set(name: str) -> LabelSet:
    try:
        return LABEL_SETS[name]
    except KeyError:
        raise InputError("label_set", f"unknown label set {name!r}",
                         f"use one of {', '.join(LABEL_SETS)}") from None


# -- Cityscapes -> ASPRS LAS classification ------------------------------------------------------

@dataclass(frozen=True)
class AsprsTable:
    """trainId -> ASPRS class code, read from ``asprs_classes.csv`` beside this module.

    >>> ASPRS.from_train_ids([0, 2, 8, 9, 13, 255]).tolist()
    [11, 6, 5, 2, 77, 1]
    """

    code: np.ndarray                 # (256,) uint8 LUT indexed by trainId; unknown ids -> 1
    names: dict                      # ASPRS code -> its name

    def from_train_ids(self, train_ids: np.ndarray) -> np.ndarray:
        return self.code[np.asarray(train_ids).astype(np.intp, copy=False) & 0xFF]


def load_asprs_table(path=None) -> AsprsTable:
    import csv
    from pathlib import Path

    path = Path(path) if path else Path(__file__).with_name("asprs_classes.csv")
    lut = np.ones(256, dtype=np.uint8)
    names: dict = {}
    seen = set()
    with open(path, encoding="utf-8", newline="") as fh:
        rows = csv.DictReader(line for line in fh if not line.startswith("#"))
        for row in rows:
            tid, code = int(row["train_id"]), int(row["asprs"])
            if tid not in CITYSCAPES.train_ids or not 0 <= code <= 255:
                raise InputError(str(path), f"row {row}: trainId must be 0-18 or 255 and asprs 0-255",
                                 "fix the table")
            lut[tid] = code
            names[code] = row["asprs_name"]
            seen.add(tid)
    missing = sorted(set(int(t) for t in CITYSCAPES.train_ids) - seen)
    if missing:
        raise InputError(str(path), f"no ASPRS code for trainIds {missing}", "add a row for each")
    return AsprsTable(lut, names)


ASPRS = load_asprs_table()
