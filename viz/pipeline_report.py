"""The pipeline's report: dataset summary, Table 1, confusion matrices, distributions, renders,
alignment, timings — one self-contained HTML page and the same content as Markdown.

It reads only what the stages wrote (their JSON/Markdown reports, PNGs and ``.stage.json``
markers), so it can be rebuilt from an output directory at any time.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from toolkit import __version__
from toolkit.labels import CITYSCAPES

from .report import Report

_RENDERS = [
    ("labels.png", "Majority label (Cityscapes colours), chase view of the first campaign"),
    ("clusters.png", "Histogram clusters (k-means, random colours; paper fig. 4)"),
    ("v_norm.png", "Voxel occupancy v: black = seen in one campaign, bright = in every campaign (paper fig. 6c)"),
    ("cleaning.png", "Before / after cleaning, and what was done to each point (kept, flipped, removed)"),
    ("errors.png", "Ground truth and the errors of the majority label"),
    ("overlay.png", "Labelled points projected into a photo at its exposure pose"),
]

# Paper figures that repeat a picture of the evaluation sections: fig07 / fig09 are the original's
# distribution and confusion matrices, fig08b is lt-evaluate's iou.png, fig_cleaned the cleaned one's.
_REPEATED_FIGURES = {"fig07_distribution", "fig08b_best_case", "fig09a_confusion_col", "fig09b_confusion_row",
                     "fig_cleaned"}
DEFAULT_VIEW_POINTS = 60_000


def _read(path: Path):
    try:
        text = path.read_text(encoding="utf-8")
    except OSError:
        return None
    return json.loads(text) if path.suffix == ".json" else text


def _copy_image(src: Path, out_dir: Path, name: str) -> Path:
    dst = out_dir / "images" / name
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    return dst


def box_scorecard_section(rep: Report, stage_dirs: dict[str, Path]) -> None:
    """The scorecard against 3-D boxes (lt-evaluate --boxes), when the evaluate stage wrote one."""
    d = stage_dirs.get("evaluate")
    md = _read(d / "scorecard.md") if d is not None else None
    if not md:
        return
    rep.heading("Label quality against 3-D boxes (partial truth)")
    rep.paragraph("Points inside boxes against the in-image points in range that lie in no box; coverage is the "
                  "share of in-image points in range that got a vote, shown next to precision.")
    rep.markdown_text(md, shift=2)


def build_report(out_dir: Path, stage_dirs: dict[str, Path], config: dict) -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    rep = Report("Label transfer and cleaning report")
    rep.paragraph(f"lidar-label-transfer {__version__}. Stages and their outputs are under "
                  f"{Path(config.get('out_dir', out_dir.parent)).name}/; every number here comes from those files.")

    # Dataset summary
    rep.heading("Dataset")
    sim = stage_dirs.get("simulate")
    if sim is not None and (sim / "dataset" / "truth.json").exists():
        truth = _read(sim / "dataset" / "truth.json") or {}
        rep.paragraph(f"Simulated dataset: preset {truth.get('preset', '?')}, seed {truth.get('seed', '?')}, "
                      f"noise {truth.get('noise', '')}.")
    transfer = stage_dirs.get("transfer")
    if transfer is not None:
        md = _read(transfer / "transfer.md")
        if md:
            rep.markdown_text(md, shift=2)

    skipped = config.get("_skipped", {})
    if skipped:
        rep.heading("Stages that could not apply")
        rep.table(["stage", "why it was skipped"], [[name, reason] for name, reason in skipped.items()])
    _cloud_view(rep, stage_dirs, config)

    # Label quality and Table 1
    shown_original = False
    for stage, title in (("evaluate", "Label quality after transfer"), ("evaluate_clean", "Label quality after cleaning")):
        d = stage_dirs.get(stage)
        if d is None or not (d / "evaluation.json").exists():   # boxes only: see box_scorecard_section
            continue
        rep.heading(title)
        md = _read(d / "evaluation.md")
        if md:
            rep.markdown_text(_without_original(md) if shown_original else md, shift=2)
        for png in sorted(d.glob("*.png")):
            # The original's confusion matrices and distributions once (lt-evaluate of cleaned
            # strips draws them again).
            if shown_original and "_original" in png.stem:
                continue
            rep.image(_copy_image(png, out_dir, f"{stage}_{png.name}"), f"{title}: {png.stem.replace('_', ' ')}")
        shown_original = shown_original or bool(md)
    box_scorecard_section(rep, stage_dirs)
    clean = stage_dirs.get("clean")
    if clean is not None and (clean / "table" / "table1.json").exists():
        _table1(rep, _read(clean / "table" / "table1.json"), out_dir)

    # Renders
    render = stage_dirs.get("render")
    if render is not None:
        rep.heading("Pictures")
        for name, caption in _RENDERS:
            if (render / name).exists():
                rep.image(_copy_image(render / name, out_dir, name), caption)
        figures = render / "figures"
        if figures.is_dir():
            for png in sorted(figures.glob("*.png")):
                if png.stem in _REPEATED_FIGURES and stage_dirs.get("evaluate") is not None:
                    continue
                rep.image(_copy_image(png, out_dir, f"figure_{png.name}"), png.stem.replace("_", " "))

    # Alignment and occupancy
    align = stage_dirs.get("align")
    if align is not None:
        rep.heading("Alignment (ICP per tile)")
        md = _read(align / "align_report.md")
        if md:
            rep.markdown_text(md, shift=2)
    occ = stage_dirs.get("occupancy")
    if occ is not None:
        md = _read(occ / "occupancy_report.md")
        if md:
            rep.heading("Voxel occupancy")
            rep.markdown_text(md, shift=2)

    export = stage_dirs.get("export")
    if export is not None:
        marker = _read(export / ".stage.json") or {}
        s = marker.get("summary", {})
        rep.heading("Training set")
        tiles = (f"{s.get('tiles', 0)} frames (one tile per frame, in its sensor coordinates)" if s.get("per_frame")
                 else f"{s.get('tiles', 0)} tiles of {s.get('tile_size', '?')} m")
        rep.paragraph(f"{s.get('points', 0):,} points in {tiles}; "
                      f"{s.get('kept', 0):,} kept for training. LAZ tiles under export/laz/, NumPy tiles under "
                      f"export/npy/ (points.npy, features.npy, labels.npy per tile; class_map.json).")
        counts = s.get("class_counts", {})
        if counts:
            # The stage marker's JSON sorts keys by name: back into trainId order (void last).
            order = {name: i for i, name in enumerate(CITYSCAPES.names)}
            total = max(1, sum(counts.values()))
            rows = sorted(counts.items(), key=lambda kv: order.get(kv[0], len(order)))
            rep.table(["trainId", "class", "points", "share %"],
                      [[_train_id(k), k, f"{v:,}", f"{100 * v / total:.2f}"] for k, v in rows])

    # Timings are not part of the report: identical runs give identical bytes (docs/reliability.md);
    # each stage's seconds are in provenance.json and the stage markers.
    rep.heading("Timings")
    rep.paragraph("Stage timings of every run are in provenance.json beside the stage folders "
                  "(kept out of this report so that identical runs give identical reports).")
    return rep.write(out_dir)


def _train_id(name: str) -> str:
    return str(int(CITYSCAPES.train_ids[CITYSCAPES.names.index(name)])) if name in CITYSCAPES.names else "?"


def _without_original(md: str) -> str:
    """evaluation.md without its "## original" section (already shown above)."""
    out, skip = [], False
    for line in md.splitlines():
        if line.startswith("## "):
            skip = line.strip() == "## original"
            if skip:
                out += ["The original labels (the same points, the same evaluation) are in the section above.", ""]
        if not skip:
            out.append(line)
    return "\n".join(out) + "\n"


def _latest_points(stage_dirs: dict[str, Path]) -> Path | None:
    for name in ("clean", "cluster", "occupancy", "transfer"):
        d = stage_dirs.get(name)
        if d is not None:
            d = d / "points" if name == "clean" else d
            if d.is_dir():
                return d
    return None


def _cloud_view(rep: Report, stage_dirs: dict[str, Path], config: dict) -> None:
    """The interactive 3-D view of the first campaign's final points (a subsample)."""
    from toolkit.errors import InputError
    from toolkit.io.strips import find_strips

    from . import cloud3d
    from .colors import cluster_names_from_report

    max_points = int((config.get("report") or {}).get("view_points", DEFAULT_VIEW_POINTS))
    points = _latest_points(stage_dirs)
    if max_points <= 0 or points is None:
        return
    try:
        found = find_strips(points)
    except InputError:
        return
    campaign = found[0][0].parts[0] if len(found[0][0].parts) > 1 else None
    strips = [p for rel, p in found if campaign is None or rel.parts[0] == campaign]
    names = None
    cluster = stage_dirs.get("cluster")
    if cluster is not None and (cluster / "clusters.json").exists():
        names = cluster_names_from_report(cluster / "clusters.json")
    fragment, summary = cloud3d.cloud_view_html(strips, max_points, int(config.get("seed", 0)), names)
    rep.heading("The labelled cloud in 3-D")
    where = (campaign if campaign.lower().startswith("campaign") else f"campaign {campaign}") if campaign \
        else "the points"
    rep.paragraph(f"{summary['points']:,} of the {summary['total']:,} points of {where} ({points.parent.name}/"
                  f"{points.name}), a seeded random subsample; coordinates in metres from "
                  f"({', '.join(f'{v:.0f}' for v in summary.get('origin', []))}). Choose a colouring on the right; "
                  "click a point for its label histogram.")
    rep.html_block(fragment, "*An interactive 3-D view of these points is in report.html.*", cloud3d.head_parts())


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def _table1(rep: Report, table: dict, out_dir: Path) -> None:
    """Table 1 as it reads on one screen: a summary row per method, then per-class IoUs grouped
    by the features the methods use (each group beside Original and the support), one chart of
    every method, and the paper's table."""
    from toolkit.evaluation import PAPER_TABLE1, PAPER_TABLE1_COLUMNS, PAPER_TABLE1_MEAN

    from .figures import GROUPS, method_group, table1_heatmap

    cols, classes = table["columns"], table["classes"]
    support = table.get("support") or {}
    rep.heading("Cleaning methods compared (the paper's Table 1 layout)")
    rep.paragraph(f"{table.get('points', 0):,} sampled points with ground truth ({table.get('train_points', 0):,} "
                  f"train, {table.get('test_points', 0):,} test); v_norm "
                  f"{'used' if table.get('has_v_norm') else 'absent'}. IoU % on the test split; the full "
                  "25-column table is clean's table/table1.md.")
    best = max((m for m in cols if cols[m].get("mean_iou") is not None), key=lambda m: cols[m]["mean_iou"],
               default=None)
    rep.heading("Every method", 3)
    rep.table(["method", "features", "mean IoU % (test)", "mean IoU % (train)", "removed %", "flipped %"],
              [[m + (" (best)" if m == best else ""), method_group(m), _pct(c.get("mean_iou")),
                _pct(c.get("train_mean_iou")), _pct(c.get("removed_share")), _pct(c.get("flipped_share"))]
               for m, c in cols.items()])
    for group in GROUPS:
        members = [m for m in cols if method_group(m) == group and m != "Original"]
        if not members:
            continue
        shown = ["Original"] + members if "Original" in cols else members
        rep.heading(f"Per class: {group}", 3)
        header = ["class", "test points"] + shown
        rows = [[c, f"{support[c]:,}" if c in support else "–"] + [_pct(cols[m]["iou"].get(c)) for m in shown]
                for c in classes]
        rows.append(["mean IoU", f"{sum(support.values()):,}" if support else "–"]
                    + [_pct(cols[m].get("mean_iou")) for m in shown])
        rows.append(["removed %", ""] + [_pct(cols[m].get("removed_share")) for m in shown])
        rows.append(["flipped %", ""] + [_pct(cols[m].get("flipped_share")) for m in shown])
        rep.table(header, rows)
    heat = out_dir / "images" / "table1_every_method.png"
    heat.parent.mkdir(parents=True, exist_ok=True)
    rep.image(table1_heatmap(table, heat), "IoU per class, every Table 1 method (test split)")
    rep.heading("The paper's Table 1 (real data, for comparison)", 3)
    rows = [[c] + [f"{v:.2f}" for v in PAPER_TABLE1[c]] for c in classes if c in PAPER_TABLE1]
    rows.append(["mean IoU"] + [f"{v:.2f}" for v in PAPER_TABLE1_MEAN])
    rep.table(["class"] + list(PAPER_TABLE1_COLUMNS), rows)
