"""The camera-margin comparison of docs/results/occlusion_real.md, on the datasets ``make real`` left.

    make real                                    # import + segment + transfer + score into real_out/
    PYTHONPATH=. nice python docs/results/occlusion_real_variants.py [--out real_out]

For KITTI (000000–000002) and the nuScenes keyframe it reruns lt-transfer (``toolkit.transfer.run``)
with each setting on the segmented datasets and scores it with ``lt-evaluate --boxes``
(``toolkit.evaluation.run(boxes=True)``); prints one markdown table (per source, pooled over its
frames): coverage, car / person precision and IoU, and the largest camera margin a view used.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from toolkit import evaluation, transfer
from toolkit.evaluation_boxes import BoxCounts, BoxScore

SETTINGS = {
    "new default (derived camera margin)": {},
    "old default (`--no-ego-margin`)": {"ego_margin": False},
    "`--no-ego-margin --camera-margin 1.5` (the old hand-set margin)": {"ego_margin": False, "camera_margin": 1.5},
}


def _pct(v):
    return "–" if v is None else f"{100 * v:.1f}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("real_out"))
    args = p.parse_args(argv)
    rows = ["| source | setting | coverage % | car P / IoU % | person P / IoU % | truck P / IoU % | "
            "largest camera margin m |", "|---|---|---:|---:|---:|---:|---:|"]
    for name in ("kitti", "nuscenes"):
        ds = args.out / name
        for label, kw in SETTINGS.items():
            dest = args.out / f"variant_{name}_{len(rows)}"
            transfer.run(ds, dest, replace(transfer.TransferOptions(), **kw), overwrite=True)
            score = evaluation.run(dest, args.out / f"variant_{name}_{len(rows)}_score", dataset=ds, boxes=True,
                                   overwrite=True).to_dict()
            pooled = None
            for s in score["strips"].values():
                c = BoxCounts.from_dict(s["counts"])
                pooled = c if pooled is None else pooled + c
            t = BoxScore.from_counts(pooled)
            info = json.loads((dest / "transfer.json").read_text(encoding="utf-8"))
            cm = max((s.get("camera_margin_max_m", 0.0) for s in info.get("strips", [])), default=None)
            f = {k: t.classes.get(k, {}) for k in ("car", "person", "truck")}
            rows.append(f"| {name} | {label} | {_pct(t.coverage)} | "
                        + " | ".join(f"{_pct(f[k].get('precision'))} / {_pct(f[k].get('iou'))}" for k in f)
                        + f" | {'–' if cm is None else f'{cm:.2f}'} |")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
