"""Small synthetic source layouts (KITTI object, KITTI odometry, nuScenes) for tests without real data.

Each writer builds the source files from the formats' own definitions — KITTI's projection
formula ``P2 · R0_rect · Tr_velo_to_cam · X`` for the 2-D boxes, label_2 boxes defined in
rectified camera-0 coordinates with their bottom centre, nuScenes boxes with gravity centres —
and returns what it put there, so a test can check an import against facts that do not go
through the importer's own conversions.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

#: A real KITTI Velodyne -> camera-0 transform and rectification (drive of frames 000001/000002).
KITTI_TR = np.array([[7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
                     [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
                     [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01]])
KITTI_R0 = np.array([[9.999239e-01, 9.837760e-03, -7.445048e-03],
                     [-9.869795e-03, 9.999421e-01, -4.278459e-03],
                     [7.402527e-03, 4.351614e-03, 9.999631e-01]])


def _png(path: Path, size: tuple[int, int], rng) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(path)


def _fmt(values) -> str:
    return " ".join(f"{v:.12e}" for v in np.ravel(values))


def kitti_p2(f: float, size: tuple[int, int]) -> np.ndarray:
    return np.array([[f, 0, size[0] / 2, 4.4e-2 * f], [0, f, size[1] / 2, 2.0e-4 * f], [0, 0, 1, 3.0e-3]])


def _rect_to_velo(rect: np.ndarray) -> np.ndarray:
    cam0 = np.linalg.solve(KITTI_R0, rect.T).T
    return np.linalg.solve(KITTI_TR[:, :3], (cam0 - KITTI_TR[:, 3]).T).T


def _box_points_rect(loc, dims, ry, n, rng) -> np.ndarray:
    """n points inside a label_2 box (bottom centre ``loc``, dims h w l, rotation_y ``ry``)."""
    h, w, l = dims
    local = np.column_stack([rng.uniform(-l / 2, l / 2, n) * 0.9, -rng.uniform(0.05, 0.95, n) * h,
                             rng.uniform(-w / 2, w / 2, n) * 0.9])
    c, s = np.cos(ry), np.sin(ry)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return local @ R.T + np.asarray(loc)


def _box_corners_rect(loc, dims, ry) -> np.ndarray:
    h, w, l = dims
    x = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * l / 2
    y = np.array([0, 0, 0, 0, -1, -1, -1, -1]) * h
    z = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
    c, s = np.cos(ry), np.sin(ry)
    return np.stack([c * x + s * z, y, -s * x + c * z], axis=1) + np.asarray(loc)


def _ground(rng, n: int, half: float = 20.0) -> np.ndarray:
    return np.column_stack([rng.uniform(2.0, 40.0, n), rng.uniform(-half, half, n), np.full(n, -1.73)
                            + rng.normal(0, 0.01, n)])


def write_kitti_object(root, frames: int = 3, seed: int = 0, points: int = 4000, labels: bool = True) -> dict:
    """A KITTI object ``training`` directory of ``frames`` frames under ``root``.

    Frames alternate between two calibrations (fx 70.7 px on 124 x 37, fx 72.15 px on 126 x 38 —
    KITTI's two focal lengths at a tenth of the resolution). Each frame holds a ground plane, one
    Car box and one Pedestrian box filled with points, and a DontCare row. Returns
    ``{frame: {"points", "size", "P2", "objects": [(type, loc, dims, ry, n_points, bbox2d)]}}``.
    """
    rng = np.random.default_rng(seed)
    root = Path(root)
    for d in ("velodyne", "calib", "image_2") + (("label_2",) if labels else ()):
        (root / d).mkdir(parents=True, exist_ok=True)
    out = {}
    for k in range(frames):
        frame = f"{k:06d}"
        f, size = ((70.7, (124, 37)), (72.15, (126, 38)))[k % 2]
        P2 = kitti_p2(f, size)
        objects = []
        clouds = [_ground(rng, points)]
        for typ, loc, dims, ry in (("Car", (rng.uniform(-3, 3), 1.65, rng.uniform(12, 20)), (1.6, 1.8, 4.0),
                                    rng.uniform(-np.pi, np.pi)),
                                   ("Pedestrian", (rng.uniform(-3, 3), 1.65, rng.uniform(8, 11)), (1.8, 0.6, 0.8),
                                    rng.uniform(-np.pi, np.pi))):
            n = 300
            rect = _box_points_rect(loc, dims, ry, n, rng)
            clouds.append(_rect_to_velo(rect))
            corners = _box_corners_rect(loc, dims, ry)
            h = np.c_[corners, np.ones(8)] @ np.vstack([P2, [0, 0, 0, 1]]).T
            u, v = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]
            bbox = (max(0.0, u.min()), max(0.0, v.min()), min(size[0] - 1.0, u.max()), min(size[1] - 1.0, v.max()))
            objects.append((typ, loc, dims, ry, n, bbox))
        xyz = np.concatenate(clouds)
        raw = np.column_stack([xyz, rng.uniform(0, 1, len(xyz))]).astype("<f4")
        raw.tofile(root / "velodyne" / f"{frame}.bin")
        (root / "calib" / f"{frame}.txt").write_text(
            f"P0: {_fmt(P2)}\nP1: {_fmt(P2)}\nP2: {_fmt(P2)}\nP3: {_fmt(P2)}\nR0_rect: {_fmt(KITTI_R0)}\n"
            f"Tr_velo_to_cam: {_fmt(KITTI_TR)}\nTr_imu_to_velo: {_fmt(np.eye(3, 4))}\n")
        _png(root / "image_2" / f"{frame}.png", size, rng)
        if labels:
            rows = []
            for typ, loc, dims, ry, _, bbox in objects:
                rows.append(f"{typ} 0.00 0 0.0 {bbox[0]:.2f} {bbox[1]:.2f} {bbox[2]:.2f} {bbox[3]:.2f} "
                            f"{dims[0]:.2f} {dims[1]:.2f} {dims[2]:.2f} {loc[0]:.2f} {loc[1]:.2f} {loc[2]:.2f} {ry:.2f}")
            rows.append("DontCare -1 -1 -10 10.00 5.00 30.00 20.00 -1 -1 -1 -1000 -1000 -1000 -10")
            (root / "label_2" / f"{frame}.txt").write_text("\n".join(rows) + "\n")
        # the label rows are rounded to 2 decimals: report what the file says
        objects = [(typ, tuple(round(v, 2) for v in loc), dims, round(ry, 2), n, tuple(round(b, 2) for b in bbox))
                   for typ, loc, dims, ry, n, bbox in objects]
        out[frame] = {"points": len(raw), "size": size, "P2": P2, "objects": objects}
    return out


def write_nuscenes(root, seed: int = 0, points: int = 3000) -> dict:
    """A nuScenes keyframe directory: 2 cameras (front, back), one 5-feature sweep, a car and a pedestrian box.

    Returns ``{"points", "boxes": [(label, centre, lwh, yaw, n_points)], "sizes": {camera: (w, h)}}``.
    """
    rng = np.random.default_rng(seed)
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    # LiDAR x right, y forward, z up; cameras OpenCV: front looks along +y, back along -y
    front = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])      # rows: cam x, y, z in lidar coordinates
    back = np.array([[-1.0, 0, 0], [0, 0, -1], [0, -1, 0]])
    sizes = {"CAM_FRONT": (160, 90), "CAM_BACK": (150, 90)}
    cams = {}
    for name, R, f in (("CAM_FRONT", front, 126.6), ("CAM_BACK", back, 80.9)):
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ np.array([0.0, 0.5, -0.3])
        K = [[f, 0, sizes[name][0] / 2], [0, f, sizes[name][1] / 2], [0, 0, 1]]
        file = f"x__{name}__1.jpg"
        from PIL import Image
        Image.fromarray(rng.integers(0, 255, (sizes[name][1], sizes[name][0], 3), dtype=np.uint8)).save(root / file)
        cams[name] = {"file": file, "cam2img": K, "lidar2cam": T.tolist(), "timestamp": 1.0}
    boxes = [("car", (2.0, 15.0, -0.9), (4.2, 1.9, 1.6), 0.4, 250), ("pedestrian", (-1.5, -9.0, -0.8), (0.7, 0.6, 1.8),
                                                                      -1.2, 120)]
    clouds = [np.column_stack([rng.uniform(-20, 20, points), rng.uniform(-30, 30, points), np.full(points, -1.8)])]
    for _, c, (l, w, h), yaw, n in boxes:
        local = np.column_stack([rng.uniform(-l / 2, l / 2, n) * 0.9, rng.uniform(-w / 2, w / 2, n) * 0.9,
                                 rng.uniform(-h / 2, h / 2, n) * 0.9])
        cy, sy = np.cos(yaw), np.sin(yaw)
        clouds.append(local @ np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]).T + np.asarray(c))
    xyz = np.concatenate(clouds)
    raw = np.column_stack([xyz, rng.uniform(0, 255, len(xyz)), rng.integers(0, 32, len(xyz))]).astype("<f4")
    sweep = "x__LIDAR_TOP__1.pcd.bin"
    raw.tofile(root / sweep)
    (root / "calib.json").write_text(json.dumps({"lidar": {"file": sweep, "num_pts_feats": 5}, "cameras": cams}))
    (root / "boxes.json").write_text(json.dumps({"boxes": [
        {"label": lab, "bbox_3d_lidar_xyz_lwh_yaw": [*c, *s, yaw], "num_lidar_pts": n, "valid": True}
        for lab, c, s, yaw, n in boxes]}))
    return {"points": len(raw), "boxes": boxes, "sizes": sizes}


def write_kitti_odometry(root, scans: int = 4, seed: int = 0, points: int = 2000, images: bool = True,
                         poses: bool = True, labels: bool = True, step: float = 1.0) -> dict:
    """A KITTI odometry / SemanticKITTI sequence directory: the car drives ``step`` m forward per scan
    (0.1 s) past a static wall at world Velodyne x = 30 m (SemanticKITTI id 50, building) over ground
    (id 40, road). Returns ``{"points": [per scan], "labels": [uint32 arrays], "wall_x": 30.0}``."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    (root / "velodyne").mkdir(parents=True, exist_ok=True)
    if labels:
        (root / "labels").mkdir(exist_ok=True)
    size = (124, 37)
    P2 = kitti_p2(70.7, size)
    Tr = KITTI_TR
    (root / "calib.txt").write_text(f"P0: {_fmt(P2)}\nP1: {_fmt(P2)}\nP2: {_fmt(P2)}\nP3: {_fmt(P2)}\nTr: {_fmt(Tr)}\n")
    T = np.vstack([Tr, [0, 0, 0, 1]])
    counts, label_arrays, pose_rows = [], [], []
    for i in range(scans):
        # the Velodyne moves along world x: velo_i -> world = translation (i * step, 0, 0)
        V = np.eye(4)
        V[0, 3] = i * step
        P = T @ V @ np.linalg.inv(T)          # camera-0 pose of scan i in the first scan's camera-0 frame
        pose_rows.append(_fmt(P[:3]))
        n_g, n_w = points // 2, points - points // 2
        ground = np.column_stack([rng.uniform(3, 25, n_g), rng.uniform(-8, 8, n_g), np.full(n_g, -1.73)])
        wall_world = np.column_stack([np.full(n_w, 30.0), rng.uniform(-8, 8, n_w), rng.uniform(-1.7, 3.0, n_w)])
        wall = wall_world - np.array([i * step, 0, 0])
        xyz = np.concatenate([ground, wall])
        np.column_stack([xyz, rng.uniform(0, 1, len(xyz))]).astype("<f4").tofile(root / "velodyne" / f"{i:06d}.bin")
        lab = np.concatenate([np.full(n_g, 40), np.full(n_w, 50)]).astype("<u4") | (np.uint32(3) << 16)
        if labels:
            lab.tofile(root / "labels" / f"{i:06d}.label")
        if images:
            _png(root / "image_2" / f"{i:06d}.png", size, rng)
        counts.append(len(xyz))
        label_arrays.append(lab)
    (root / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(scans)))
    if poses:
        (root / "poses.txt").write_text("\n".join(pose_rows) + "\n")
    return {"points": counts, "labels": label_arrays, "wall_x": 30.0, "size": size}
