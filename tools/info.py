"""lt-info: summarise a dataset manifest or a LAS/LAZ file.

    lt-info sample_data/small/dataset.toml
    lt-info strip.laz --scan        # also read the points: time span, field ranges
    lt-info -q dataset.toml --deep  # no output: exit 0 if valid, 2 (one error line) if not
    lt-info velodyne/000000.bin     # a KITTI scan (float32 x y z r); *.pcd.bin: nuScenes (x y z i ring)

A manifest with problems prints every problem on stdout (``problem   KEY: MESSAGE``) and the
first one as the error line on stderr. GPS times that are NaN (some files store them so) are
counted by ``--scan`` and left out of the time span (``time none (1 non-finite)``).
"""

from __future__ import annotations

import json
from pathlib import Path

from toolkit.dataset import MANIFEST_NAME, open_dataset
from toolkit.errors import InputError, ManifestError
from toolkit.io.las import LasSource

from ._options import make_parser, run_tool


def build_parser():
    p = make_parser("lt-info", "Summarise a dataset manifest (dataset.toml or its directory) or a LAS/LAZ file.",
                    overwrite=False)
    p.add_argument("path", type=Path, help="dataset.toml, a dataset directory, a .las/.laz file or a .bin scan")
    p.add_argument("--bin-features", type=int, default=None,
                   help=".bin scans: float32 values per point (default: 5 for *.pcd.bin (nuScenes), else 4 (KITTI))")
    p.add_argument("--scan", action="store_true", help="read all points for time span and field ranges")
    p.add_argument("--deep", action="store_true", help="datasets: also check every image, label and exposure time")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    return p


def _fmt_bounds(lo, hi) -> str:
    return "  ".join(f"{a:.3f}..{b:.3f}" for a, b in zip(lo, hi))


def las_report(path: Path, scan: bool) -> dict:
    s = LasSource(path).summary(scan=scan)
    out = {
        "file": s.path, "version": s.version, "point_format": s.point_format, "points": s.point_count,
        "compressed": s.compressed, "bounds_min": s.bounds_min, "bounds_max": s.bounds_max,
        "scales": s.scales, "offsets": s.offsets, "crs": s.crs, "vlrs": s.vlr_count,
        "standard_fields": list(s.standard_fields), "extra_fields": list(s.extra_fields),
    }
    if scan:
        out["time_span"] = s.time_span
        out["non_finite_times"] = s.non_finite_times
        out["field_ranges"] = {k: list(v) for k, v in s.field_ranges.items()}
    return out


def bin_report(path: Path, features: int | None) -> dict:
    """A raw float32 scan: KITTI velodyne (x, y, z, reflectance) or nuScenes (x, y, z, intensity, ring)."""
    from toolkit.io import kitti, nuscenes

    if features is None:
        features = 5 if path.name.lower().endswith(".pcd.bin") else 4
    if features == 4:
        cloud, kind = kitti.read_velodyne(path), "KITTI velodyne (x, y, z, reflectance)"
    elif 3 <= features <= 5:
        cloud, kind = nuscenes.read_sweep(path, features), f"float32 x {features} (nuScenes layout)"
    else:
        raise InputError("--bin-features", f"must be 3, 4 or 5, got {features}", "give the float32 values per point")
    xyz = cloud.xyz
    ranges = {k: [float(cloud[k].min()), float(cloud[k].max())] for k in cloud.field_names
              if k not in ("gps_time", "strip_id", "campaign_id") and len(cloud)}
    return {"file": str(path), "format": kind, "features": features, "points": len(cloud), "bytes": path.stat().st_size,
            "bounds_min": xyz.min(axis=0).tolist() if len(cloud) else None,
            "bounds_max": xyz.max(axis=0).tolist() if len(cloud) else None, "field_ranges": ranges}


def dataset_report(path: Path, deep: bool) -> dict:
    ds = open_dataset(path, deep=deep)
    campaigns = []
    for c in ds.campaigns:
        traj = c.trajectory
        images = c.images
        sizes = [p.stat().st_size for p in c.strips]
        points = sum(LasSource(p).point_count for p in c.strips)
        campaigns.append({
            "name": c.name, "strips": len(c.strips), "points": points, "bytes": sum(sizes),
            "kind": c.kind,
            "trajectory": None if c.is_frames else {"samples": len(traj), "start": traj.start, "end": traj.end,
                                                    "rate_hz": (len(traj) - 1) / (traj.end - traj.start)},
            "boxes": str(c.boxes_path) if c.boxes_path else None,
            "images": len(images), "cameras": sorted({im.camera for im in images}),
            "ground_truth": c.ground_truth,
        })
    return {
        "manifest": str(ds.path), "name": ds.name, "label_set": ds.label_set.name, "epsg": ds.epsg,
        "origin": ds.origin.tolist(),
        "cameras": {n: {"size": [c.width, c.height], "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
                        "distortion": list(c.distortion), "lever_arm": c.mounting.t.tolist()}
                    for n, c in ds.cameras.items()},
        "campaigns": campaigns,
    }


def print_text(rep: dict) -> None:
    if "features" in rep:
        print(f"file      {rep['file']}")
        print(f"format    {rep['format']}, {rep['bytes']:,} bytes")
        print(f"points    {rep['points']:,}")
        if rep["bounds_min"] is not None:
            print(f"bounds    {_fmt_bounds(rep['bounds_min'], rep['bounds_max'])}")
        for k, (lo, hi) in rep["field_ranges"].items():
            print(f"  {k:<20} {lo:g} .. {hi:g}")
        return
    if "manifest" in rep:
        print(f"dataset   {rep['name']}  ({rep['manifest']})")
        print(f"labels    {rep['label_set']}   crs EPSG:{rep['epsg']}   origin {rep['origin']}")
        for n, c in rep["cameras"].items():
            print(f"camera    {n}: {c['size'][0]}x{c['size'][1]} f=({c['fx']:.1f},{c['fy']:.1f}) "
                  f"c=({c['cx']:.1f},{c['cy']:.1f}) dist={c['distortion']} lever={c['lever_arm']}")
        for c in rep["campaigns"]:
            t = c["trajectory"]
            motion = (f"trajectory {t['samples']} samples {t['start']:.3f}..{t['end']:.3f} s at {t['rate_hz']:.0f} Hz"
                      if t else "single frames (no trajectory)")
            print(f"campaign  {c['name']}: {c['strips']} strips, {c['points']:,} points, {c['bytes'] / 1e6:.1f} MB; "
                  f"{c['images']} images ({', '.join(c['cameras'])}); {motion}; "
                  f"ground truth: {c['ground_truth'] or 'none'}" + (f"; boxes: {c['boxes']}" if c["boxes"] else ""))
        return
    print(f"file      {rep['file']}")
    print(f"format    LAS {rep['version']}, point format {rep['point_format']}, "
          f"{'LAZ (compressed)' if rep['compressed'] else 'uncompressed'}, {rep['vlrs']} VLRs, crs {rep['crs'] or 'unknown'}")
    print(f"points    {rep['points']:,}")
    print(f"bounds    {_fmt_bounds(rep['bounds_min'], rep['bounds_max'])}")
    print(f"scale     {rep['scales']}  offset {rep['offsets']}")
    print(f"fields    {', '.join(rep['standard_fields'])}")
    if rep["extra_fields"]:
        print(f"extra     {', '.join(rep['extra_fields'])}")
    if "time_span" in rep:
        ts = rep["time_span"]
        print(f"time      {'%.6f..%.6f s' % tuple(ts) if ts else 'none'}"
              + (f"  ({rep['non_finite_times']} non-finite)" if rep["non_finite_times"] else ""))
        for k, (lo, hi) in rep["field_ranges"].items():
            print(f"  {k:<20} {lo:g} .. {hi:g}")


def main(args) -> int:
    path: Path = args.path
    if path.is_dir() or path.suffix.lower() == ".toml":
        try:
            rep = dataset_report(path, args.deep)
        except ManifestError as exc:
            # The error line names the first problem; the full list goes to stdout, one per line.
            if not args.quiet:
                for key, message in exc.problems:
                    print(f"problem   {key}: {message}")
            raise
    elif path.suffix.lower() in (".las", ".laz"):
        rep = las_report(path, args.scan)
    elif path.suffix.lower() == ".bin" and path.is_file():
        rep = bin_report(path, args.bin_features)
    elif not path.exists():
        raise InputError(path, "not found", "pass a dataset directory, dataset.toml, a LAS/LAZ file or a .bin scan")
    else:
        raise InputError(path, f"unknown file type {path.suffix!r}",
                         "pass a dataset directory, dataset.toml, .las/.laz or a .bin scan")
    if args.quiet:
        return 0   # -q: a silent check; the exit status says whether the input is valid
    if args.json:
        print(json.dumps(rep, indent=2, default=str))
    else:
        print_text(rep)
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "info")


if __name__ == "__main__":
    raise SystemExit(run())
