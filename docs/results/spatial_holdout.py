"""Spatial hold-out check of Table 1's learned columns (13 December 2026 run, see spatial_holdout.txt).

The table splits its sample at random, so test points have training points beside them. Here the
strips whose centre lies in the last 20 % of the street (along its main direction, every campaign)
are the test area and the rest train: 80 k / 20 k sampled points, LightGBM defaults, seed 7.
Run after `make table1`: `.venv/bin/python docs/results/spatial_holdout.py`.
"""
import glob, numpy as np, laspy
from toolkit.cleaning.table1 import _specs
from toolkit.cleaning.training import collect, make_estimator, evaluate_decision
from toolkit.cleaning.model_io import CleaningModel
from toolkit.parallel import Executor


def main():
    paths = sorted(glob.glob("table1_out/05_occupancy/campaign_*/strip_*.laz"))
    cent = []
    for p in paths:
        h = laspy.read_header(p) if hasattr(laspy, "read_header") else laspy.open(p).header
        cent.append((np.asarray(h.mins) + np.asarray(h.maxs)) / 2)
    cent = np.array(cent)[:, :2]
    c = cent - cent.mean(0)
    u = np.linalg.svd(c, full_matrices=False)[2][0]
    s = c @ u
    cut = np.quantile(s, 0.8)
    test_paths = [p for p, v in zip(paths, s) if v >= cut]
    train_paths = [p for p, v in zip(paths, s) if v < cut]
    print(len(train_paths), "train strips", len(test_paths), "test strips", flush=True)
    specs = _specs(True, 0.5)
    keys = ["hv", "hv_nb", "hv_nb_geo", "gtfree", "gtfree_geo"]
    with Executor("auto", 2) as ex:
        tr = collect(train_paths, [specs[k] for k in keys], 80000, 7, ex)
        te = collect(test_paths, [specs[k] for k in keys], 20000, 8, ex)
    print("samples", len(tr), len(te), flush=True)
    orig = evaluate_decision(te.truth, te.label, te.hist, te.label, np.ones(len(te), bool))
    print(f"Original test {100*orig['mean_iou']:.2f}", flush=True)
    for name, method, key in [("Removed", "remove", "hv"), ("Flipped", "flip", "hv"), ("Removed +nb", "remove", "hv_nb"),
                              ("Flipped +nb", "flip", "hv_nb"), ("Removed +nb +geo", "remove", "hv_nb_geo"),
                              ("Flipped +nb +geo", "flip", "hv_nb_geo"), ("GT-free", "confident", "gtfree"),
                              ("GT-free +geo", "confident", "gtfree_geo")]:
        i = keys.index(key)
        est = make_estimator(method, 0, 7)
        if method == "remove":
            est.fit(tr.X[i], tr.label, tr.truth)
        elif method == "flip":
            est.fit(tr.X[i], tr.truth)
        else:
            est.fit(tr.X[i], tr.label)
        model = CleaningModel(method, specs[key], est, tuple(int(c) for c in np.unique(tr.label) if c != 255),
                              tuple(int(c) for c in est.classes_) if method in ("flip", "confident") else (), params={}, info={})
        clean, keep, _ = model.decide(te.hist, te.X[i], unknown="keep")
        r = evaluate_decision(te.truth, te.label, te.hist, clean, keep)
        print(f"{name:18s} test {100*r['mean_iou']:.2f} removed {100*r['removed_share']:.1f} %", flush=True)


if __name__ == '__main__':
    main()
