"""The measurements of docs/results/transfer_speed.md (run from the checkout root, PYTHONPATH=.,
NUMBA_NUM_THREADS=1, nice -n 10).

    python docs/results/transfer_speed.py street DIR        # cache lt-bench's 250 m street (scale 0.25 headline)
    python docs/results/transfer_speed.py profile DIR [cprofile]
    python docs/results/transfer_speed.py naive DIR OUT.json  # bench.transfer._transfer_vs_naive_at on it
    python docs/results/transfer_speed.py agree DIR [JSON]    # default vs exact tracer, 4 views; JSON: option overrides
"""
import io
import json
import pickle
import sys
import time

import numba


def main() -> None:
    cmd, folder = sys.argv[1], sys.argv[2]
    path = f"{folder}/street_250.pkl"
    numba.set_num_threads(1)
    from toolkit.bench import transfer as bt
    from toolkit.transfer.core import TransferOptions, transfer_labels
    if cmd == "street":
        pickle.dump(bt._drive_prefix(250.0, 250.0, bt.NAIVE_VIEW_SAMPLE), open(path, "wb"), protocol=5)
        return
    xyz, t, views, m = pickle.load(open(path, "rb"))
    if cmd == "agree":
        from dataclasses import replace
        from toolkit.transfer.core import occlusion_decisions
        opts = replace(TransferOptions(), **(json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}))
        origin = opts.grid_origin(xyz.min(axis=0))
        same = total = 0
        cpu = [0.0, 0.0]
        for v in views[1::4]:
            kw = dict(grid_origin=origin, times=t, exposure_time=v.time, baseline=20.0)
            c0 = time.process_time()
            exact = occlusion_decisions(xyz, v.camera, v.pose, replace(opts, trace_per_voxel=False), **kw)
            c1 = time.process_time()
            got = occlusion_decisions(xyz, v.camera, v.pose, opts, **kw)
            cpu[0] += c1 - c0
            cpu[1] += time.process_time() - c1
            same += int((got.hidden == exact.hidden)[exact.in_image].sum())
            total += int(exact.in_image.sum())
        print(f"decisions {total} identical {same / total:.6f} cpu exact {cpu[0]:.2f}s probes {cpu[1]:.2f}s")
        return
    if cmd == "naive":
        row = bt._transfer_vs_naive_at(xyz, t, views, m, 250.0)
        json.dump(row, open(sys.argv[3], "w"), indent=1, default=float)
        for mode in ("raytrace", "raytrace_exact", "none"):
            r = row[mode]
            print(mode, "ours", r["votes"] / r["seconds_ours"], "naive", r["votes"] / r["seconds_naive"],
                  "ratio", r["ratio"], r["seconds_by_phase_ours"])
        return
    opts = TransferOptions()
    transfer_labels(xyz[:1000], views[:1], times=t[:1000], options=opts)          # compile
    c0 = time.process_time()
    transfer_labels(xyz, [], times=t, options=opts)
    fix = time.process_time() - c0
    c0 = time.process_time()
    h, st = transfer_labels(xyz, views, times=t, options=opts, return_stats=True)
    c = time.process_time() - c0
    k = len(views)
    print(f"points {len(xyz)} images {m} timed {k} fixed {fix:.3f}s views {c - fix:.3f}s per view {(c - fix) / k:.3f}s")
    print("rate votes/s (scaled):", st.votes * m / k / (fix + (c - fix) * m / k))
    if len(sys.argv) > 3:
        import cProfile
        import pstats
        pr = cProfile.Profile()
        pr.enable()
        transfer_labels(xyz, views, times=t, options=opts)
        pr.disable()
        s = io.StringIO()
        pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(30)
        print(s.getvalue())


if __name__ == "__main__":
    main()
