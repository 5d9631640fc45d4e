"""The pipeline report: the 3-D view's data, the page's layout fixes (issue 18), without a browser
(tests/test_report_browser.py loads the page in Chromium)."""

import json
import re

import numpy as np

from _report_scene import write_street
from toolkit.io.las import LasSource
from toolkit.labels import CITYSCAPES
from toolkit.records import PointCloud
from viz import cloud3d
from viz.colors import colorize
from viz.report import Report


def _all_points(paths) -> PointCloud:
    return PointCloud.concatenate([LasSource(p).read() for p in paths])


def test_subsample_is_seeded_bounded_and_made_of_input_points(tmp_path):
    paths = write_street(tmp_path)
    a, total = cloud3d.sample_points(paths, max_points=1500, seed=4)
    b, _ = cloud3d.sample_points(paths, max_points=1500, seed=4, chunk_size=700)     # other chunking
    c, _ = cloud3d.sample_points(paths, max_points=1500, seed=5)
    every = _all_points(paths)
    assert total == len(every) == 6000 and len(a) == 1500
    assert np.array_equal(a.xyz, b.xyz) and not np.array_equal(a.xyz, c.xyz)
    # Each picked point is an input point with all its fields, in file order.
    key = {tuple(p): i for i, p in enumerate(np.round(every.xyz, 3).tolist())}
    idx = np.array([key[tuple(p)] for p in np.round(a.xyz, 3).tolist()])
    assert np.all(np.diff(idx) > 0)
    for name in ("label", "cluster", "clean_label", "hist_road", "v_norm"):
        assert np.array_equal(a[name], every[name][idx]), name
    small, total = cloud3d.sample_points(paths[:1], max_points=10 ** 6)
    assert len(small) == total == 1500                                # fewer points than asked: all of them


def test_view_codes_give_the_renders_colours_and_sparse_histograms_the_votes(tmp_path):
    cloud, _ = cloud3d.sample_points(write_street(tmp_path), max_points=2000, seed=0)
    data = cloud3d.view_data(cloud)
    assert [m["key"] for m in data["modes"]] == ["label", "clean", "cluster", "v_norm", "gt", "error"]
    for m in data["modes"]:
        if m["ramp"]:
            assert np.allclose(m["codes"] / 255, cloud["v_norm"], atol=0.5 / 255)
            continue
        rgb, legend = colorize(cloud, m["key"])
        shown = np.array([[int(h[i:i + 2], 16) for i in (1, 3, 5)] for h in m["palette"]])[m["codes"]]
        assert np.array_equal(shown, rgb), m["key"]            # the same colour as in the renders
        named = {n for n, _ in legend.entries}
        assert set(m["names"]) - {""} <= named | {f"cluster {i}" for i in range(256)}
    # The label mode names each colour by its class.
    lab = data["modes"][0]
    road = lab["names"].index("road")
    assert lab["palette"][road] == "#804080" and np.all(cloud["label"][lab["codes"] == road] == 0)
    hist = cloud.histogram()
    off, bins, votes = data["hist_offsets"], data["hist_bins"], data["hist_votes"]
    dense = np.zeros_like(hist)
    for p in range(len(cloud)):
        dense[p, bins[off[p]:off[p + 1]]] = votes[off[p]:off[p + 1]]
    assert np.array_equal(dense, hist) and off[-1] == int((hist > 0).sum())


def test_fragment_embeds_the_data_and_the_page_plotly_once(tmp_path):
    paths = write_street(tmp_path)
    frag, summary = cloud3d.cloud_view_html(paths, max_points=800, seed=1, div_id="v1")
    frag2, _ = cloud3d.cloud_view_html(paths, max_points=800, seed=1, div_id="v2")
    assert summary["points"] == 800 and summary["total"] == 6000
    blob = re.search(r"<script type='application/json' id='v1-data'>(.*?)</script>", frag, re.S).group(1)
    payload = json.loads(blob)
    assert payload["n"] == 800 and len(payload["modes"]) == 6 and payload["bin_names"] == list(CITYSCAPES.names)
    assert "plotly.js" not in frag and "Plotly.newPlot" in frag
    rep = Report("t")
    rep.html_block(frag, "*3-D view in the HTML*", cloud3d.head_parts())
    rep.html_block(frag2, "*3-D view in the HTML*", cloud3d.head_parts())
    page = rep.html()
    bundle = cloud3d.plotly_bundle()
    assert page.count(bundle[:2000]) == 1 and len(bundle) > 1_000_000     # inline, once
    assert not re.search(r"<script[^>]+src=", page) and "cdn.plot.ly" not in page.replace(bundle, "")
    assert page.index("window.addEventListener('error'") < page.index(bundle[:200])   # catches its errors too
    assert "*3-D view in the HTML*" in rep.markdown()


def test_tables_scroll_instead_of_running_off_the_page():
    rep = Report("t")
    rep.table(["a"] + [f"c{i}" for i in range(25)], [["x"] + list(range(25))])
    rep.markdown_text("| a | b |\n|---|---|\n| 1 | 2 |\n")
    page = rep.html()
    assert page.count("<div class='tw'><table>") == 2 and ".tw{overflow-x:auto" in page


def _table1_result() -> dict:
    """A table1.json as lt-clean table writes it (column names of toolkit.cleaning.table)."""
    names = ["Original", "Entropy", "Entropy per class", "Removed (h only)"]
    for sfx in ("", " +nb", " +nb +geo"):
        names += [f"Removed{sfx}", f"Flipped{sfx}", f"Removed tuned{sfx}", f"Flipped tuned{sfx}",
                  f"Remove-or-flip{sfx}", f"Remove-or-flip tuned{sfx}"]
    names += ["GT-free (confident learning)", "GT-free +geo"]
    classes = ["road", "sidewalk", "building", "car"]
    rng = np.random.default_rng(0)
    cols = {m: {"iou": {c: float(rng.uniform(0.2, 0.9)) for c in classes}, "mean_iou": 0.3 + 0.01 * i,
                "train_mean_iou": 0.5, "removed_share": 0.1, "flipped_share": 0.05}
            for i, m in enumerate(names)}
    cols["Remove-or-flip tuned +nb +geo"]["mean_iou"] = 0.9
    return {"classes": classes, "columns": cols, "support": {"road": 900, "sidewalk": 120, "building": 700, "car": 3},
            "has_v_norm": True, "points": 10000, "train_points": 8500, "test_points": 1500}


def test_pipeline_report_layout(tmp_path):
    from viz.pipeline_report import build_report

    out = tmp_path / "out"
    clean = out / "08_clean"
    (clean / "table").mkdir(parents=True)
    (clean / "table" / "table1.json").write_text(json.dumps(_table1_result()))
    write_street(clean / "points")
    export = out / "10_export"
    export.mkdir(parents=True)
    counts = {"building": 30, "car": 5, "road": 50, "void": 7, "vegetation": 8}     # sorted by name, as the marker is
    (export / ".stage.json").write_text(json.dumps({"summary": {"class_counts": counts, "points": 100, "tiles": 1}}))
    html_path, md_path = build_report(out / "12_report", {"clean": clean, "export": export},
                                      {"out_dir": str(out), "seed": 0, "report": {"view_points": 1000}})
    md = md_path.read_text()
    # The training-set table in trainId order: road 0, building 2, vegetation 8, car 13, void 255.
    rows = re.findall(r"^\| (\d+) \| (\w+) \|", md, re.M)
    assert rows == [("0", "road"), ("2", "building"), ("8", "vegetation"), ("13", "car"), ("255", "void")]
    # Table 1: no table is wider than 9 columns, every per-class one shows the support.
    widths = [len(line.split("|")) - 2 for line in md.splitlines() if line.startswith("| ")]
    assert max(widths) <= 9
    per_class = re.findall(r"\| class \| test points \| Original \|", md)
    assert len(per_class) == 5                   # baselines, histogram + v, +nb, +nb +geo, GT-free
    assert "| car | 3 |" in md and "| mean IoU | 1,723 |" in md
    assert "Remove-or-flip tuned +nb +geo (best)" in md       # the highest mean IoU is marked
    assert (out / "12_report" / "images" / "table1_every_method.png").stat().st_size > 20_000
    page = html_path.read_text()
    assert "id='cloud3d-data'" in page and "The labelled cloud in 3-D" in md
    assert "1,000 of the 3,000 points of campaign c0" in md      # the first campaign only


def test_original_evaluation_is_shown_once(tmp_path):
    from toolkit.evaluation import Evaluation, count_labels, write_report
    from viz.pipeline_report import build_report

    rng = np.random.default_rng(2)
    truth = rng.choice([0, 2, 13], 3000).astype(np.uint8)
    pred = np.where(rng.random(3000) < 0.2, 0, truth).astype(np.uint8)
    ev = {"original": Evaluation.from_counts(count_labels(truth, pred)),
          "cleaned": Evaluation.from_counts(count_labels(truth, truth))}
    out = tmp_path / "out"
    write_report(out / "07_evaluate", {"original": ev["original"]})
    write_report(out / "09_evaluate_clean", ev)
    html_path, md_path = build_report(out / "12_report", {"evaluate": out / "07_evaluate",
                                                          "evaluate_clean": out / "09_evaluate_clean"},
                                      {"out_dir": str(out), "report": {"view_points": 0}})
    md = md_path.read_text()
    assert md.count("confusion_original_precision") == 1 and md.count("distribution_original") == 1
    assert md.count("confusion_cleaned_precision") == 1 and md.count("#### original") == 1
    assert md.count("#### cleaned") == 1 and "3-D" not in md
