"""A small analytic street scene with exact truth, for the transfer's tests and benchmarks.

Independent of :mod:`toolkit.simulate` on purpose: a ground plane (road / sidewalk / terrain by
distance from the centre line), two building blocks, parked cars, poles and walls as axis-aligned
boxes. A profile scanner on a van driving along +x samples the surfaces (each point knows the
class of the surface it hit: the ground truth); cameras on the van render *exact* label images
by casting one ray per pixel through the same geometry (lens distortion included), so the only
label noise left for the transfer is occlusion.

>>> scene = street_scene(seed=0, length=30.0)
>>> t, cls = scene.cast(np.array([[0.0, 0.0, 2.0]]), np.array([[0.0, 0.0, -1.0]]))
>>> float(t[0]), int(cls[0])           # straight down onto the road
(2.0, 0)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry import Camera, Pose, Trajectory, rotation_from_rpy
from ..labels import CITYSCAPES

SKY = CITYSCAPES.index("sky")


@dataclass(frozen=True)
class Scene:
    boxes_lo: np.ndarray      # (m, 3)
    boxes_hi: np.ndarray      # (m, 3)
    boxes_cls: np.ndarray     # (m,) trainIds
    road_half_width: float = 3.5
    sidewalk_half_width: float = 6.0

    def ground_class(self, y: np.ndarray) -> np.ndarray:
        a = np.abs(y)
        return np.where(a < self.road_half_width, CITYSCAPES.index("road"),
                        np.where(a < self.sidewalk_half_width, CITYSCAPES.index("sidewalk"),
                                 CITYSCAPES.index("terrain"))).astype(np.uint8)

    def cast(self, origins: np.ndarray, dirs: np.ndarray, max_t: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """First hit distance (in units of |dir|; inf = none) and trainId (sky where none)."""
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        o = np.broadcast_to(o, d.shape)
        n = len(d)
        best = np.full(n, np.inf)
        cls = np.full(n, SKY, dtype=np.uint8)
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = np.where(d[:, 2] < 0, -o[:, 2] / d[:, 2], np.inf)
            tg = np.where(tg > 1e-9, tg, np.inf)
            hit = tg < best
            best[hit] = tg[hit]
            cls[hit] = self.ground_class(o[hit, 1] + tg[hit] * d[hit, 1])
            inv = 1.0 / d
            for lo, hi, c in zip(self.boxes_lo, self.boxes_hi, self.boxes_cls):
                t1 = (lo - o) * inv
                t2 = (hi - o) * inv
                tmin = np.nanmax(np.minimum(t1, t2), axis=1)
                tmax = np.nanmin(np.maximum(t1, t2), axis=1)
                tb = np.where((tmax >= tmin) & (tmin > 1e-9), tmin, np.inf)
                hit = tb < best
                best[hit] = tb[hit]
                cls[hit] = c
        far = best > max_t
        best[far] = np.inf
        cls[far] = SKY
        return best, cls


def street_scene(seed: int = 0, length: float = 60.0) -> Scene:
    """Buildings on both sides, parked cars at the kerbs, poles and low walls on the sidewalks."""
    rng = np.random.default_rng(seed)
    lo, hi, cls = [], [], []

    def box(a, b, c):
        lo.append(a)
        hi.append(b)
        cls.append(CITYSCAPES.index(c))

    x = -10.0
    while x < length + 10.0:                      # building blocks with gaps between them
        w = rng.uniform(8.0, 16.0)
        for side in (-1, 1):
            depth = rng.uniform(6.0, 10.0)
            y0 = side * 9.0
            box([x, min(y0, y0 + side * depth), 0.0], [x + w, max(y0, y0 + side * depth), rng.uniform(8, 15)],
                "building")
        x += w + rng.uniform(1.0, 4.0)
    x = 2.0
    while x < length:                             # parked cars, both kerbs
        for side in (-1, 1):
            if rng.random() < 0.6:
                yc = side * rng.uniform(2.2, 2.8)
                box([x, yc - 0.9, 0.15], [x + 4.2, yc + 0.9, 1.5], "car")
        x += rng.uniform(5.0, 9.0)
    x = 1.0
    while x < length:                             # poles and short walls on the sidewalks
        side = 1 if rng.random() < 0.5 else -1
        yc = side * rng.uniform(4.2, 5.5)
        if rng.random() < 0.7:
            box([x, yc - 0.08, 0.0], [x + 0.16, yc + 0.08, rng.uniform(3.0, 6.0)], "pole")
        else:
            box([x, yc - 0.15, 0.0], [x + rng.uniform(2.0, 4.0), yc + 0.15, rng.uniform(0.8, 1.6)], "wall")
        x += rng.uniform(4.0, 8.0)
    return Scene(np.array(lo, dtype=float), np.array(hi, dtype=float), np.array(cls, dtype=np.uint8))


def van_trajectory(length: float, speed: float = 8.0, rate: float = 100.0, t0: float = 1000.0,
                   lead: float = 12.0) -> Trajectory:
    """Straight drive along +x at y = -1.5 (right lane), from x = -lead to length + lead."""
    duration = (length + 2 * lead) / speed
    t = t0 + np.arange(0.0, duration + 1.0 / rate, 1.0 / rate)
    pos = np.stack([-lead + (t - t0) * speed, np.full(len(t), -1.5), np.zeros(len(t))], axis=1)
    return Trajectory(t, pos, np.repeat(np.eye(3)[None], len(t), axis=0), source="synthetic trajectory")


def scan(scene: Scene, traj: Trajectory, t_start: float, t_end: float, line_rate: float = 50.0,
         points_per_line: int = 900, height: float = 2.4, max_range: float = 60.0, tilt_deg: float = 0.0):
    """A profile scanner (rotating in the body's y-z plane) -> xyz, gps_time, gt trainId (sky-free)."""
    n_lines = int((t_end - t_start) * line_rate)
    k = np.arange(n_lines * points_per_line)
    t = t_start + k / (line_rate * points_per_line)
    ang = 2 * np.pi * (k % points_per_line) / points_per_line
    pose = traj.pose_at(t)
    tilt = np.radians(tilt_deg)
    d_body = np.stack([np.full(len(k), np.sin(tilt)), np.cos(ang) * np.cos(tilt), np.sin(ang) * np.cos(tilt)], 1)
    d = np.einsum("nij,nj->ni", pose.R, d_body)
    o = pose.t + np.einsum("nij,j->ni", pose.R, np.array([0.0, 0.0, height]))
    dist, cls = scene.cast(o, d, max_t=max_range)
    hit = np.isfinite(dist)
    return o[hit] + dist[hit, None] * d[hit], t[hit], cls[hit]


def camera_rig(width: int = 256, height: int = 192, focal: float = 170.0) -> dict[str, Camera]:
    """A forward camera looking down 10 deg (with barrel distortion) and a rear one looking down 8 deg."""
    cams = {}
    base_fwd = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])   # body_from_camera
    base_rear = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    for name, base, pitch, lever, dist in (("front", base_fwd, 10.0, [1.2, 0.0, 2.2], (-0.08, 0.01, 0, 0, 0)),
                                           ("rear", base_rear, 8.0, [-1.0, 0.2, 2.3], (0, 0, 0, 0, 0))):
        down = rotation_from_rpy(np.radians(-pitch), 0.0, 0.0)   # about the camera's x axis: z towards +y
        R = base @ down
        cams[name] = Camera(name, width, height, focal, focal, (width - 1) / 2, (height - 1) / 2, dist,
                            Pose(R, np.asarray(lever, dtype=float)))
    return cams


def render_labels(scene: Scene, camera: Camera, pose: Pose) -> np.ndarray:
    """Exact trainId image: the class of the first surface along each pixel's ray."""
    rays = camera.pixel_rays().reshape(-1, 3)
    d = rays @ pose.R.T
    _, cls = scene.cast(pose.t[None, :], d)
    return cls.reshape(camera.height, camera.width)


def write_dataset(root, seed: int = 0, length: float = 40.0, speed: float = 8.0, trigger: float = 4.0,
                  line_rate: float = 50.0, points_per_line: int = 900, strips: int = 1,
                  image_size: tuple = (256, 192), focal: float = 170.0) -> Path:
    """Write a one-campaign dataset (manifest, trajectory, strips with gt_label, label PNGs, photos)."""
    from ..io.images import write_label_image, write_rgb, colorize
    from ..io.las import write_points
    from ..records import PointCloud
    import tomli_w

    root = Path(root)
    scene = street_scene(seed, length)
    traj = van_trajectory(length, speed)
    cams = camera_rig(*image_size, focal)
    camp = root / "c0"
    (camp / "labels").mkdir(parents=True, exist_ok=True)
    (camp / "images").mkdir(parents=True, exist_ok=True)
    traj.write_csv(camp / "trajectory.csv")
    t0, t1 = traj.start + 0.5, traj.end - 0.5
    bounds = np.linspace(t0, t1, strips + 1)
    strip_files = []
    for s in range(strips):
        # Two profile scanners tilted +-30 deg about the vertical (as on real vans), one strip for
        # both, points in time order: faces across the road are sampled too.
        parts = [scan(scene, traj, bounds[s], bounds[s + 1], line_rate, points_per_line, tilt_deg=tilt)
                 for tilt in (30.0, -30.0)]
        xyz, t, gt = (np.concatenate(a) for a in zip(*parts))
        order = np.argsort(t, kind="stable")
        xyz, t, gt = xyz[order], t[order], gt[order]
        pc = PointCloud.from_fields(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], gps_time=t,
                                    intensity=np.full(len(t), 100, np.uint16), strip_id=np.full(len(t), s, np.uint16),
                                    gt_label=gt)
        path = camp / f"strip_{s:03d}.laz"
        write_points(path, pc, overwrite=True, offset=[-20.0, -20.0, 0.0])
        strip_files.append(path.relative_to(root).as_posix())
    rows = ["image,camera,time"]
    n_img = int((traj.end - traj.start - 1.0) * speed / trigger) + 1     # the whole drive, every `trigger` m
    for i in range(n_img):
        t = traj.start + 0.5 + i * trigger / speed
        for name, cam in cams.items():
            stem = f"{name}_{i:04d}"
            labels = render_labels(scene, cam, cam.pose_at(traj, t))
            write_label_image(camp / "labels" / f"{stem}.png", labels)
            write_rgb(camp / "images" / f"{stem}.png", colorize(labels))
            rows.append(f"c0/images/{stem}.png,{name},{t:.6f}")
    (camp / "images.csv").write_text("\n".join(rows) + "\n")
    manifest = {
        "dataset": {"name": f"synthetic-street-{seed}", "format_version": 1, "label_set": "cityscapes"},
        "crs": {"origin": [0.0, 0.0, 0.0]},
        "cameras": {n: {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
                        "distortion": list(c.distortion), "lever_arm": c.mounting.t.tolist(),
                        "rotation": c.mounting.R.tolist()} for n, c in cams.items()},
        "campaigns": [{"name": "c0", "trajectory": "c0/trajectory.csv", "images": "c0/images.csv",
                       "labels_dir": "c0/labels", "strips": strip_files, "ground_truth": "field:gt_label"}],
    }
    (root / "dataset.toml").write_text(tomli_w.dumps(manifest))
    return root
