import numpy as np
import pytest

from toolkit.errors import InputError
from toolkit.labels import CITYSCAPES, NUM_BINS, VOID_BIN, PAPER_EVAL_CLASSES


def test_table_matches_cityscapesscripts():
    labels = pytest.importorskip("cityscapesscripts.helpers.labels")
    train = {l.trainId: l for l in labels.labels if 0 <= l.trainId < 255}
    assert len(train) == 19
    for tid in range(19):
        assert CITYSCAPES.names[tid] == train[tid].name
        assert tuple(CITYSCAPES.colors[tid]) == tuple(train[tid].color)
        assert CITYSCAPES.train_ids[tid] == tid
    for l in labels.labels:
        if 0 <= l.id <= 33:
            expected = l.trainId if 0 <= l.trainId < 255 else 255
            assert CITYSCAPES.train_ids_from_label_ids(np.array([l.id]))[0] == expected, l.name


def test_bins_and_void():
    assert NUM_BINS == CITYSCAPES.num_bins == 20
    bins = CITYSCAPES.bins_from_train_ids(np.array([0, 18, 255], dtype=np.uint8))
    assert bins.tolist() == [0, 18, VOID_BIN]
    assert CITYSCAPES.train_ids_from_bins(bins).tolist() == [0, 18, 255]
    assert CITYSCAPES.field_names[6] == "hist_traffic_light"
    assert all(CITYSCAPES.index(n) < 19 for n in PAPER_EVAL_CLASSES)


def test_out_of_range_ids_are_refused_with_the_file_named():
    with pytest.raises(InputError, match="labels/x.png.*outside the label set"):
        CITYSCAPES.bins_from_train_ids(np.array([0, 19, 200]), where="labels/x.png")
