"""The paper's evaluation figures (7–13) from ``lt-evaluate`` output.

``evaluation.json`` (written by :func:`toolkit.evaluation.write_report`) maps an evaluation name
(``original``, ``entropy``, ``remove``, ``flip``, ...) to its IoUs, confusion matrix and counts.
:func:`paper_figures` draws, from one or more such files, the figures in the paper's order with
the plotting functions of :mod:`toolkit.evaluation` (one implementation of each plot):

========================== ===================================================================
fig07_distribution.png     class shares of the data set and of the ground truth (fig. 7)
fig08a_iou.png             IoU of the majority label, next to the paper's (fig. 8a)
fig08b_best_case.png       "best case" IoU — any vote for the true class counts (fig. 8b)
fig09a_confusion_col.png   confusion normalised per column: precision on the diagonal (fig. 9a)
fig09b_confusion_row.png   confusion normalised per row: recall on the diagonal (fig. 9b)
fig10_entropy.png          original vs entropy filtering (fig. 10)
fig11_removed.png          original vs learned removal (fig. 11)
fig13_entropy_vs_learned.png entropy filtering vs learned removal (fig. 13)
fig_cleaned.png            original vs an evaluation named ``cleaned`` (any method)
fig_methods.png            every evaluation side by side (three or more evaluations given)
========================== ===================================================================

:func:`table1_heatmap` draws every column of ``lt-clean table``'s Table 1 as one grid.

A figure whose evaluations are missing is skipped and listed with the reason.
"""

from __future__ import annotations

from pathlib import Path

from toolkit.errors import InputError
from toolkit.io.textfiles import load_json

# Names an evaluation may have in evaluation.json, per role (first match wins).
ROLES = {
    "original": ("original", "transfer", "majority", "before"),
    "entropy": ("entropy",),
    "remove": ("remove", "removed", "gbdt", "gbdt-remove", "learned"),
    "flip": ("flip", "flipped", "gbdt-flip"),
    "cleaned": ("cleaned",),
}
PAPER_COLUMN = {"original": 0, "entropy": 1, "remove": 2, "flip": 3, "pspnet": 4}


def load_evaluations(paths) -> dict[str, dict]:
    """Merge evaluation.json files (or directories holding one) into {name: evaluation dict}.

    ``NAME=PATH`` names the cleaned evaluation of that file (``lt-evaluate`` on cleaned strips
    writes ``original`` and ``cleaned``): ``entropy=eval_entropy/`` makes its ``cleaned`` the
    ``entropy`` evaluation; ``original`` is taken from the first file that has it.
    """
    out: dict[str, dict] = {}
    for item in paths:
        label = None
        text = str(item)
        if "=" in text and not Path(text).exists():
            label, text = text.split("=", 1)
        p = Path(text)
        if p.is_dir():
            p = p / "evaluation.json"
        data = load_json(p, "evaluation file", "run lt-evaluate first and pass its evaluation.json",
                         "pass the evaluation.json that lt-evaluate wrote")
        if not isinstance(data, dict) or not data:
            raise InputError(p, "holds no evaluations", "pass the evaluation.json that lt-evaluate wrote")
        if "iou" in data:                       # a single evaluation, not a {name: evaluation} map
            data = {p.parent.name or "evaluation": data}
        for name, ev in data.items():
            if not isinstance(ev, dict) or "iou" not in ev or "confusion" not in ev:
                raise InputError(f"{p}: {name}", "is not an evaluation (no 'iou'/'confusion')",
                                 "pass the evaluation.json that lt-evaluate wrote")
            if name == "original" and "original" in out:
                continue                      # every evaluation of cleaned strips repeats the original
            key = label if (label and name != "original") else name
            if key in out:
                key = f"{key} ({p.parent.name})"
            out[key] = ev
    return out


def find_role(evaluations: dict, role: str) -> str | None:
    lowered = {k.lower(): k for k in evaluations}
    for alias in ROLES[role]:
        if alias in lowered:
            return lowered[alias]
    return None


def paper_series(classes, column: str) -> dict:
    """The paper's Table 1 column as {class: IoU fraction} for the classes it has."""
    from toolkit.evaluation import PAPER_TABLE1

    i = PAPER_COLUMN[column]
    return {c: PAPER_TABLE1[c][i] / 100.0 if c in PAPER_TABLE1 else None for c in classes}


def paper_figures(evaluations: dict[str, dict], out_dir, overwrite: bool = False,
                  with_paper: bool = True) -> tuple[dict[str, Path], dict[str, str]]:
    """Draw figures 7–13 into ``out_dir``; returns ({figure: path}, {figure: why skipped})."""
    import numpy as np

    from toolkit.evaluation import Counts, plot_confusion, plot_distributions, plot_iou_bars
    from toolkit.io.atomic import check_writable

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    skipped: dict[str, str] = {}
    if not evaluations:
        raise InputError("evaluations", "none given", "pass evaluation.json files")
    roles = {r: find_role(evaluations, r) for r in ROLES}
    base_key = roles["original"] or next(iter(evaluations))
    base = evaluations[base_key]
    classes = list(base["iou"])

    def target(name: str) -> Path:
        return check_writable(out_dir / f"{name}.png", overwrite)

    def bars(name: str, series: dict, title: str) -> None:
        written[name] = plot_iou_bars(series, target(name), title)

    if "counts" in base:
        written["fig07_distribution"] = plot_distributions(Counts.from_dict(base["counts"]), target("fig07_distribution"))
    else:
        skipped["fig07_distribution"] = f"{base_key} has no counts"
    series = {base_key: base["iou"]}
    if with_paper:
        series["paper: original"] = paper_series(classes, "original")
        series["paper: PSPNet"] = paper_series(classes, "pspnet")
    bars("fig08a_iou", series, f"IoU of the majority label (mean {100 * base['mean_iou']:.1f} %)")
    if base.get("best_iou"):
        bars("fig08b_best_case", {base_key: base["iou"], "best case": base["best_iou"]},
             f"best case: any vote for the true class (mean {100 * (base.get('best_mean_iou') or 0):.1f} %)")
    else:
        skipped["fig08b_best_case"] = f"{base_key} has no best-case IoU (no histograms)"
    cm = np.asarray(base["confusion"]["counts"])
    ids = [i for i, n in enumerate(base["confusion"]["rows_truth_cols_pred"]) if n in classes]
    written["fig09a_confusion_col"] = plot_confusion(cm, ids, target("fig09a_confusion_col"), 0,
                                                     "normalised per column: precision on the diagonal")
    written["fig09b_confusion_row"] = plot_confusion(cm, ids, target("fig09b_confusion_row"), 1,
                                                     "normalised per row: recall on the diagonal")
    for name, a, b, title in (("fig10_entropy", "original", "entropy", "after entropy filtering"),
                              ("fig11_removed", "original", "remove", "after learned removal (GBDT)"),
                              ("fig13_entropy_vs_learned", "entropy", "remove", "entropy filter vs learned removal")):
        ka, kb = roles[a], roles[b]
        if ka and kb:
            bars(name, {ka: evaluations[ka]["iou"], kb: evaluations[kb]["iou"]}, title)
        else:
            missing = [r for r, k in ((a, ka), (b, kb)) if not k]
            skipped[name] = f"no evaluation named like {' or '.join(ROLES[missing[0]])}"
    if roles["cleaned"]:
        kc = roles["cleaned"]
        bars("fig_cleaned", {base_key: base["iou"], kc: evaluations[kc]["iou"]},
             f"before and after cleaning (mean {100 * base['mean_iou']:.1f} % -> {100 * evaluations[kc]['mean_iou']:.1f} %)")
    if len(evaluations) > 2:      # with two it would repeat fig_cleaned
        bars("fig_methods", {k: ev["iou"] for k, ev in evaluations.items()},
             f"IoU per class, all {len(evaluations)} evaluations given")
    else:
        skipped["fig_methods"] = "fewer than three evaluations (Table 1's methods: table1_heatmap)"
    return written, skipped


def table1_heatmap(table: dict, path, title: str = "") -> Path:
    """Every Table 1 method (rows) × class IoU and the mean (columns) from ``table1.json``, as
    one colour-coded grid with the values written in: 25 methods stay readable where grouped
    bars would not."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    methods = list(table["columns"])
    classes = list(table["classes"])
    grid = np.array([[100 * (table["columns"][m]["iou"].get(c) if table["columns"][m]["iou"].get(c) is not None
                             else np.nan) for c in classes] + [100 * (table["columns"][m]["mean_iou"] or np.nan)]
                     for m in methods], dtype=float)
    fig, ax = plt.subplots(figsize=(12, 0.34 * len(methods) + 2.4))
    ax.imshow(grid, cmap="viridis", vmin=0, vmax=100, aspect="auto")
    for (r, c), v in np.ndenumerate(grid):
        if np.isfinite(v):
            ax.text(c, r, f"{v:.0f}", ha="center", va="center", fontsize=8,
                    color="black" if v > 60 else "white", fontweight="bold" if c == len(classes) else None)
    ax.axvline(len(classes) - 0.5, color="white", lw=3)
    for r in range(1, len(methods)):
        if method_group(methods[r]) != method_group(methods[r - 1]):
            ax.axhline(r - 0.5, color="white", lw=3)
    ax.set_xticks(range(len(classes) + 1), classes + ["mean IoU"], rotation=50, ha="right", fontsize=9)
    ax.set_yticks(range(len(methods)), methods, fontsize=9)
    ax.tick_params(length=0)
    ax.set_title(title or f"IoU % per class, every Table 1 method (test split, {table.get('test_points', 0):,} points)",
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


# Table 1's columns by the features they use (the report prints one table per group).
GROUPS = ("baselines", "histogram + v", "+ neighbourhood", "+ neighbourhood + shape", "without ground truth")


def method_group(name: str) -> str:
    """The group of a Table 1 column name (see :data:`GROUPS`).

    >>> [method_group(n) for n in ("Original", "Flipped tuned", "Removed +nb", "Remove-or-flip +nb +geo",
    ...                            "GT-free +geo")]
    ['baselines', 'histogram + v', '+ neighbourhood', '+ neighbourhood + shape', 'without ground truth']
    """
    if name.startswith("GT-free"):
        return GROUPS[4]
    if name in ("Original", "Entropy", "Entropy per class") or "(h only)" in name:
        return GROUPS[0]
    if name.endswith(" +nb +geo"):
        return GROUPS[3]
    if name.endswith(" +nb"):
        return GROUPS[2]
    return GROUPS[1]
