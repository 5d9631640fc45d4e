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

from .report import Report

_RENDERS = [
    ("labels.png", "Majority label (Cityscapes colours), chase view of the first campaign"),
    ("clusters.png", "Histogram clusters (k-means, random colours; paper fig. 4)"),
    ("v_norm.png", "Voxel occupancy v: black = seen in one campaign, bright = in every campaign (paper fig. 6c)"),
    ("cleaning.png", "Before / after cleaning, and what was done to each point (kept, flipped, removed)"),
    ("errors.png", "Ground truth and the errors of the majority label"),
    ("overlay.png", "Labelled points projected into a photo at its exposure pose"),
]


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

    # Label quality and Table 1
    for stage, title in (("evaluate", "Label quality after transfer"), ("evaluate_clean", "Label quality after cleaning")):
        d = stage_dirs.get(stage)
        if d is None or not (d / "evaluation.json").exists():   # boxes only: see box_scorecard_section
            continue
        rep.heading(title)
        md = _read(d / "evaluation.md")
        if md:
            rep.markdown_text(md, shift=2)
        for png in sorted(d.glob("*.png")):
            rep.image(_copy_image(png, out_dir, f"{stage}_{png.name}"), f"{title}: {png.stem.replace('_', ' ')}")
    box_scorecard_section(rep, stage_dirs)
    clean = stage_dirs.get("clean")
    if clean is not None and (clean / "table" / "table1.md").exists():
        rep.heading("Cleaning methods compared (the paper's Table 1 layout)")
        rep.markdown_text(_read(clean / "table" / "table1.md"), shift=2)
        for png in sorted((clean / "table").glob("*.png")):
            rep.image(_copy_image(png, out_dir, f"table_{png.name}"), png.stem.replace("_", " "))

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
            rep.table(["class", "points"], [[k, f"{v:,}"] for k, v in counts.items()])

    # Timings are not part of the report: identical runs give identical bytes (docs/reliability.md);
    # each stage's seconds are in provenance.json and the stage markers.
    rep.heading("Timings")
    rep.paragraph("Stage timings of every run are in provenance.json beside the stage folders "
                  "(kept out of this report so that identical runs give identical reports).")
    return rep.write(out_dir)
