"""The point record: the FIELDS table agrees with LAS and the label set; PointCloud behaves as documented."""

from __future__ import annotations

import laspy
import numpy as np
import pytest

from toolkit.errors import InputError
from toolkit.labels import CITYSCAPES
from toolkit.records import CORE_DTYPE, FIELDS, HIST_FIELDS, PASSTHROUGH_FIELDS, PointCloud

LAS_EXTRA_KINDS = {"u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f4", "f8"}


def test_fields_table_matches_las_and_labels():
    assert [f.name for f in HIST_FIELDS] == list(CITYSCAPES.field_names)
    assert len(HIST_FIELDS) == 20 and all(f.dtype == "u2" for f in HIST_FIELDS)
    assert CORE_DTYPE["x"] == np.float64 and CORE_DTYPE["gps_time"] == np.float64
    las_dims = set(laspy.PointFormat(8).dimension_names)
    for f in PASSTHROUGH_FIELDS:
        assert f.las_dimension in las_dims, f.name
    for name, spec in FIELDS.items():
        assert np.dtype(spec.dtype).str.lstrip("<>|=") in LAS_EXTRA_KINDS, name
        assert name.isidentifier() and spec.description


def test_construction_and_access(rng):
    pc = PointCloud.from_fields(x=[1.0, 2.0, 3.0], y=[0.0, 0.0, 1.0], z=[5.0, 5.0, 5.0],
                                label=np.array([0, 13, 255], np.uint8), ring=np.array([1, 2, 3]))
    assert pc.field_names[:7] == CORE_DTYPE.names
    assert pc["label"].dtype == np.uint8 and pc["ring"].dtype == np.uint8   # dtype from FIELDS
    assert pc["strip_id"].tolist() == [0, 0, 0]
    np.testing.assert_array_equal(pc.xyz, [[1, 0, 5], [2, 0, 5], [3, 1, 5]])
    sub = pc[pc["label"] == 13]
    assert isinstance(sub, PointCloud) and len(sub) == 1 and sub["x"][0] == 2.0
    assert len(pc[2]) == 1 and "label" in pc and "nope" not in pc
    with pytest.raises(KeyError):
        pc["nope"] = 1
    with pytest.raises(InputError, match="column 'y' has 2 values"):
        PointCloud.from_fields(x=[1.0, 2.0, 3.0], y=[0.0, 0.0], z=[0.0, 0.0, 0.0])
    with pytest.raises(InputError, match="'z' is required"):
        PointCloud.from_fields(x=[1.0], y=[1.0])


def test_with_fields_rebuilds_and_refuses_values_that_do_not_fit(rng):
    pc = PointCloud.empty(4)
    out = pc.with_fields(entropy=np.array([0.0, 1, 2, 3]), cluster=np.arange(4))
    assert out["entropy"].dtype == np.float32 and out["cluster"].dtype == np.uint16
    assert "entropy" not in pc   # the original is untouched
    with pytest.raises(InputError, match="outside uint8"):
        pc.with_fields(label=np.array([1, 2, 300, 4]))
    with pytest.raises(InputError, match="outside uint16"):
        PointCloud.from_fields(x=np.zeros(2), y=np.zeros(2), z=np.zeros(2), hist_road=np.array([-1, 5]))
    with pytest.raises(InputError, match="shape"):
        pc.with_fields(label=np.zeros(3, np.uint8))
    hist = rng.integers(0, 100, (4, 20)).astype(np.uint16)
    np.testing.assert_array_equal(pc.with_histogram(hist).histogram(), hist)
    with pytest.raises(InputError, match="no label histogram"):
        pc.histogram()


def test_concatenate_drop_and_finite(rng):
    a = PointCloud.empty(3).with_fields(label=np.zeros(3, np.uint8))
    b = PointCloud.empty(2).with_fields(label=np.ones(2, np.uint8))
    both = PointCloud.concatenate([a, b])
    assert len(both) == 5 and both["label"].tolist() == [0, 0, 0, 1, 1]
    with pytest.raises(InputError, match="different fields"):
        PointCloud.concatenate([a, PointCloud.empty(2)])
    assert len(PointCloud.concatenate([])) == 0
    assert "label" not in both.drop_fields("label")
    with pytest.raises(InputError, match="core"):
        both.drop_fields("x")
    both.check_finite("here")
    both["y"][3] = np.inf
    with pytest.raises(InputError, match=r"here: 1 point\(s\) have a non-finite y \(first at index 3\)"):
        both.check_finite("here")
    with pytest.raises(InputError, match="missing core fields"):
        PointCloud(np.zeros(2, dtype=[("x", "f8")]))
