"""The ground-truth-free block cleaners of toolkit/cleaning/smoothing.py (issue 19, part 4)."""

import numpy as np
import pytest

from toolkit.cleaning.smoothing import (SmoothOptions, VoxelNeighbourhood, cloud_arrays, smooth_labels,
                                        smooth_scores)
from toolkit.errors import InputError
from toolkit.histogram import majority_label
from toolkit.records import PointCloud

ROAD, SIDEWALK, CAR = 0, 1, 13


def _street(seed=0, campaigns=3, n=1500, flip=0.25, patch=True):
    """Road points (z = 0) on 10 x 4 m, seen by ``campaigns`` campaigns. Every point's votes go to
    road, except: a random ``flip`` share of isolated points voted sidewalk (segmenter noise),
    and, with ``patch``, campaign 0's points of a 2 x 2 m patch voted car (a car mask spilled
    over the road in that campaign's images only). Truth: road everywhere."""
    rng = np.random.default_rng(seed)
    parts = []
    for c in range(campaigns):
        xyz = np.c_[rng.uniform(0, 10, n), rng.uniform(0, 4, n), rng.normal(0, 0.01, n)]
        hist = np.zeros((n, 20), np.uint16)
        hist[:, ROAD] = 3
        bad = rng.random(n) < flip
        hist[bad, ROAD] = 1
        hist[bad, SIDEWALK] = 3
        if patch and c == 0:
            inside = (xyz[:, 0] > 4) & (xyz[:, 0] < 6) & (xyz[:, 1] > 1) & (xyz[:, 1] < 3)
            hist[inside] = 0
            hist[inside, CAR] = 4
        parts.append(PointCloud.from_fields(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], campaign_id=np.full(n, c, np.uint16),
                                            n_views=hist.sum(axis=1).astype(np.uint16),
                                            v_count=np.full(n, campaigns, np.uint8),
                                            gt_label=np.zeros(n, np.uint8), gt_instance=np.zeros(n, np.uint32),
                                            **{f: hist[:, i] for i, f in enumerate(_hist_fields())}))
    return PointCloud.concatenate(parts)


def _hist_fields():
    from toolkit.labels import CITYSCAPES
    return CITYSCAPES.field_names


def test_neighbourhood_mean_matches_brute_force():
    """The voxel-cube weighted mean (itself left out) against an explicit double loop."""
    rng = np.random.default_rng(3)
    xyz = rng.uniform(0, 2.0, (300, 3))
    vals = rng.random((300, 4))
    w = rng.random(300)
    cell, reach, sigma = 0.5, 1, 0.8
    nb = VoxelNeighbourhood(xyz, cell, reach, sigma)
    got, den = nb.mean(vals, w)
    vox = np.floor(xyz / cell).astype(int)
    for i in range(0, 300, 7):
        d = np.abs(vox - vox[i])
        near = (d <= reach).all(axis=1)
        near[i] = False
        k = np.exp(-(d ** 2).sum(axis=1) / (2 * sigma ** 2)) * w * near
        np.testing.assert_allclose(den[i], k.sum(), rtol=1e-9)
        np.testing.assert_allclose(got[i], (k[:, None] * vals).sum(axis=0) / k.sum(), rtol=1e-9)


def test_smoothing_reads_no_truth_field():
    """Truth fields removed or scrambled: the same labels, for every mode."""
    pc = _street()
    rng = np.random.default_rng(1)
    scrambled = pc.with_fields(gt_label=rng.integers(0, 19, len(pc)).astype(np.uint8),
                               gt_instance=rng.integers(0, 9, len(pc)).astype(np.uint32))
    dropped = pc.drop_fields("gt_label", "gt_instance")
    for o in (SmoothOptions(), SmoothOptions(campaigns=False, confidence="entropy", iterations=2),
              SmoothOptions(mode="crf", iterations=3), SmoothOptions(static_only=True, confidence="views")):
        ref = smooth_labels(**cloud_arrays(pc), options=o)
        assert np.array_equal(ref, smooth_labels(**cloud_arrays(dropped), options=o))
        assert np.array_equal(ref, smooth_labels(**cloud_arrays(scrambled), options=o))


def test_smoothing_fixes_isolated_noise():
    pc = _street(patch=False)
    label = majority_label(pc.histogram())
    assert (label != ROAD).mean() > 0.2
    new = smooth_labels(**cloud_arrays(pc), options=SmoothOptions(campaigns=False))
    assert (new != ROAD).mean() < 0.02


def test_other_campaigns_fix_a_one_campaign_patch():
    """A patch voted car by one campaign only: its own strip's neighbours agree with it (the whole
    patch is car there), the other campaigns' points at the same place do not."""
    pc = _street(flip=0.0)
    a = cloud_arrays(pc)
    patch = (pc["campaign_id"] == 0) & (majority_label(pc.histogram()) == CAR)
    assert patch.sum() > 50
    # own votes at a quarter of the neighbours' mean: two campaigns of road outvote one of car
    own = smooth_labels(**a, options=SmoothOptions(campaigns=False, self_weight=0.25, cell=0.5))
    pooled = smooth_labels(**a, options=SmoothOptions(campaigns=True, self_weight=0.25, cell=0.5))
    assert (own[patch] == CAR).mean() > 0.9          # one strip alone keeps the patch
    assert (pooled[patch] == ROAD).mean() > 0.9      # three campaigns vote it away
    # static_only with the patch seen by one campaign only (v_count 1): the others do not vote there
    one = a | {"v_count": np.where(patch, 1, 3)}
    kept = smooth_labels(**one, options=SmoothOptions(static_only=True, self_weight=0.25, cell=0.5))
    assert (kept[patch] == CAR).mean() > 0.9


def test_unvoted_points_stay_void_and_options_are_checked():
    pc = _street(n=200, campaigns=1, patch=False)
    h = pc.histogram()
    h[:5] = 0
    new = smooth_labels(pc.xyz, h, SmoothOptions())
    assert (new[:5] == 255).all() and (new[5:] != 255).all()
    q = smooth_scores(pc.xyz, h, SmoothOptions(mode="crf", iterations=2))
    np.testing.assert_allclose(q[5:].sum(axis=1), 1.0)
    for bad in (dict(mode="graph"), dict(reach=0), dict(iterations=0), dict(cell=-1.0), dict(confidence="x"),
                dict(sigma=0.0)):
        with pytest.raises(InputError):
            SmoothOptions(**bad).check()
    with pytest.raises(InputError):
        smooth_scores(pc.xyz, h, SmoothOptions(static_only=True), group=np.r_[np.zeros(100), np.ones(100)])


def test_smooth_strip_writes_the_block_labels(tmp_path):
    """One strip cleaned as a file: the labels of smooth_labels on its points (one chunk), every
    field kept, clean_action = flip where the label changed; the same with the truth removed."""
    from toolkit.cleaning.smoothing import smooth_strip
    from toolkit.io.las import LasSource, LasWriter

    pc = _street(campaigns=1, n=800, patch=False)
    outs = []
    for name, cloud in (("with_truth", pc), ("no_truth", pc.drop_fields("gt_label", "gt_instance"))):
        src = tmp_path / f"{name}.laz"
        with LasWriter(src) as w:
            w.write(cloud)
        out = tmp_path / f"{name}_clean.laz"
        o = SmoothOptions(campaigns=False, iterations=2)
        report = smooth_strip((str(src), str(out)), o.to_dict())
        back = PointCloud(np.concatenate([c.data for c in LasSource(out).chunks(10_000)]))
        read = PointCloud(np.concatenate([c.data for c in LasSource(src).chunks(10_000)]))
        expect = smooth_labels(**cloud_arrays(read, group=np.zeros(len(read), np.int64)), options=o)
        assert np.array_equal(back["clean_label"], expect)
        flips = back["clean_label"] != majority_label(back.histogram())
        assert np.array_equal(back["clean_action"] == 1, flips) and report["flipped"] == flips.sum() > 0
        assert set(cloud.field_names) <= set(back.field_names)
        outs.append(back["clean_label"])
    assert np.array_equal(*outs)


def test_tiles_with_their_halo_give_the_labels_of_one_block():
    from toolkit.cleaning.smoothing import smooth_blocks
    pc = _street(seed=5)
    a = cloud_arrays(pc)
    for o in (SmoothOptions(cell=0.25, confidence="entropy"), SmoothOptions(mode="crf", iterations=3, reach=2,
                                                                            sigma=1.0)):
        whole = smooth_labels(**a, options=o)
        tiled = smooth_blocks(a["xyz"], a["hist"], o, tile=1.7, group=a["group"], v_count=a["v_count"],
                              n_views=a["n_views"])
        assert np.array_equal(whole, tiled)


def test_smooth_campaigns_writes_every_strip(tmp_path):
    from toolkit.cleaning.smoothing import smooth_campaigns
    from toolkit.io.las import LasSource, LasWriter

    pc = _street(seed=2, flip=0.0)
    for c in range(3):
        p = tmp_path / "in" / f"campaign_{c:02d}" / "strip_000.laz"
        p.parent.mkdir(parents=True)
        with LasWriter(p) as w:
            w.write(pc[pc["campaign_id"] == c].drop_fields("gt_label", "gt_instance"))
    o = SmoothOptions(cell=0.5, self_weight=0.25)
    report = smooth_campaigns(tmp_path / "in", tmp_path / "out", o, tile=3.0)
    back = [PointCloud(np.concatenate([c.data for c in LasSource(tmp_path / "out" / f"campaign_{c:02d}" /
                                                                  "strip_000.laz").chunks(10 ** 6)])) for c in range(3)]
    cloud = PointCloud.concatenate(back)
    expect = smooth_labels(**cloud_arrays(cloud), options=o)   # campaign_id as the groups: the same here
    assert np.array_equal(cloud["clean_label"], expect)
    patch = (cloud["campaign_id"] == 0) & (majority_label(cloud.histogram()) == CAR)
    assert (cloud["clean_label"][patch] == ROAD).mean() > 0.9 and report["flipped"] >= patch.sum() * 0.9


def _write_campaign_strips(root, pc):
    from toolkit.io.las import LasWriter
    for c in range(3):
        p = root / f"campaign_{c:02d}" / "strip_000.laz"
        p.parent.mkdir(parents=True)
        with LasWriter(p) as w:
            w.write(pc[pc["campaign_id"] == c].drop_fields("gt_label", "gt_instance"))


def test_lt_clean_smooth_is_the_library_call_and_refuses_bad_input(tmp_path, capsys):
    """`lt-clean smooth` writes what smooth_campaigns writes for the same options; a second run
    without --overwrite and a bad cell are exit 2 with one error line, nothing half-written."""
    from toolkit.cleaning.smoothing import smooth_campaigns
    from toolkit.io.las import LasSource
    from tools import clean as clean_tool

    _write_campaign_strips(tmp_path / "in", _street(seed=4, flip=0.1))
    assert clean_tool.run(["smooth", "--in", str(tmp_path / "in"), "--out", str(tmp_path / "cli"),
                           "--smooth-cell", "0.5", "-q"]) == 0
    smooth_campaigns(tmp_path / "in", tmp_path / "lib", SmoothOptions(cell=0.5), tile=25.0)
    for c in range(3):
        rel = f"campaign_{c:02d}/strip_000.laz"
        a = np.concatenate([x["clean_label"] for x in LasSource(tmp_path / "cli" / rel).chunks(10 ** 6)])
        b = np.concatenate([x["clean_label"] for x in LasSource(tmp_path / "lib" / rel).chunks(10 ** 6)])
        assert np.array_equal(a, b) and len(a) == 1500
    capsys.readouterr()
    before = sorted(p.stat().st_mtime_ns for p in (tmp_path / "cli").rglob("*.laz"))
    assert clean_tool.run(["smooth", "--in", str(tmp_path / "in"), "--out", str(tmp_path / "cli"), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "--overwrite" in err[0], err
    assert sorted(p.stat().st_mtime_ns for p in (tmp_path / "cli").rglob("*.laz")) == before
    assert clean_tool.run(["smooth", "--in", str(tmp_path / "in"), "--out", str(tmp_path / "bad"),
                           "--smooth-cell", "-1", "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cell" in err[0], err
    assert not (tmp_path / "bad").exists() or not any((tmp_path / "bad").rglob("*.laz"))
