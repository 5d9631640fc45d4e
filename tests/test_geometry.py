import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from toolkit.errors import InputError, TrajectoryError
from toolkit.geometry import Camera, Pose, Trajectory, rotation_from_rpy, rpy_from_rotation


def random_camera(rng, distorted=True):
    w, h = int(rng.integers(320, 2500)), int(rng.integers(240, 2000))
    f = rng.uniform(0.6, 1.5) * w
    dist = (rng.uniform(-0.3, 0.1), rng.uniform(-0.05, 0.1), rng.uniform(-1e-3, 1e-3),
            rng.uniform(-1e-3, 1e-3), rng.uniform(-0.01, 0.01)) if distorted else (0,) * 5
    return Camera("c", w, h, f, f * rng.uniform(0.98, 1.02), w / 2 + rng.normal(0, 10), h / 2 + rng.normal(0, 10), dist)


@pytest.mark.parametrize("trial", range(5))
def test_projection_matches_opencv(rng, trial):
    cam = random_camera(rng)
    # Local coordinates: cv2 composes R X + t, which loses ~1e-6 px at UTM magnitudes (our
    # kernel subtracts the centre first; see test_projection_is_exact_at_utm_scale).
    pose = Pose(Rotation.random(random_state=trial).as_matrix(), rng.normal(0, 100, 3))
    pts_cam = np.column_stack([rng.uniform(-1, 1, (20000, 2)) * 0.6, np.ones(20000)]) * rng.uniform(1, 80, (20000, 1))
    world = pose.apply(pts_cam)
    ours = cam.project(world, pose)
    rvec, _ = cv2.Rodrigues(pose.R.T)
    tvec = -pose.R.T @ pose.t
    ref, _ = cv2.projectPoints(world.reshape(-1, 1, 3), rvec, tvec, cam.K, cam.dist_coeffs)
    ref = ref.reshape(-1, 2)
    assert np.abs(ours.u - ref[:, 0]).max() < 1e-6
    assert np.abs(ours.v - ref[:, 1]).max() < 1e-6
    np.testing.assert_allclose(ours.depth, pts_cam[:, 2], rtol=1e-9)
    np.testing.assert_array_equal(ours.valid, cam.project_numpy(world, pose).valid)


def test_projection_is_exact_at_utm_scale(rng):
    cam = random_camera(rng)
    R = Rotation.random(random_state=7).as_matrix()
    local = Pose(R, np.array([1.0, 2.0, 3.0]))
    offset = np.array([5.5e5, 5.8e6, 40.0])
    utm = Pose(R, local.t + offset)
    pts = local.apply(np.column_stack([rng.uniform(-0.5, 0.5, (1000, 2)), np.ones(1000)]) * 20)
    a, b = cam.project(pts, local), cam.project(pts + offset, utm)
    assert np.abs(a.u - b.u).max() < 1e-6 and np.abs(a.v - b.v).max() < 1e-6


def test_points_behind_or_beyond_distortion_fold_are_invalid():
    cam = Camera("c", 640, 480, 300.0, 300.0, 320, 240, (-0.4, 0.1, 0, 0, 0))
    pts = np.array([[0, 0, -5.0], [0, 0, 5.0], [40.0, 0, 1.0]])  # behind, centre, 88 deg off axis
    proj = cam.project(pts, Pose.identity())
    assert proj.valid.tolist() == [False, True, False]


def test_rpy_convention_roundtrip(rng):
    rpy = rng.uniform([-0.5, -0.5, -3], [0.5, 0.5, 3], (100, 3))
    R = rotation_from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    np.testing.assert_allclose(rpy_from_rotation(R), rpy, atol=1e-12)
    # yaw = 90 deg turns the body's forward axis (x) to world +y.
    np.testing.assert_allclose(rotation_from_rpy(0, 0, np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def make_traj(max_gap=1.0):
    t = np.array([0.0, 1.0, 2.0, 5.0])
    pos = np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0], [50, 0, 0]], dtype=float)
    R = rotation_from_rpy(np.zeros(4), np.zeros(4), np.array([0, np.pi / 2, np.pi / 2, np.pi / 2]))
    return Trajectory(t, pos, R, max_gap=max_gap, source="traj.csv")


def test_trajectory_interpolation_linear_and_slerp():
    traj = make_traj(max_gap=5)
    pose = traj.pose_at(0.5)
    np.testing.assert_allclose(pose.t, [5, 0, 0])
    np.testing.assert_allclose(rpy_from_rotation(pose.R)[2], np.pi / 4, atol=1e-12)
    batch = traj.pose_at(np.array([0.25, 1.5]))
    assert batch.R.shape == (2, 3, 3)
    np.testing.assert_allclose(batch.t[:, 0], [2.5, 15])


def test_trajectory_refuses_outside_and_gaps():
    traj = make_traj(max_gap=1.0)
    with pytest.raises(TrajectoryError, match="traj.csv: time 5.500000 s is outside"):
        traj.pose_at(5.5)
    with pytest.raises(TrajectoryError, match="gap longer than 1.0 s"):
        traj.pose_at(3.0)
    assert traj.covers([0.5, 3.0, -1]).tolist() == [True, False, False]


def test_trajectory_files_roundtrip(tmp_path):
    traj = make_traj()
    traj.write_csv(tmp_path / "t.csv")
    traj.write_tum(tmp_path / "t.tum")
    for name in ("t.csv", "t.tum"):
        back = Trajectory.read(tmp_path / name)
        np.testing.assert_allclose(back.positions, traj.positions)
        np.testing.assert_allclose(back.rotations.as_matrix(), traj.rotations.as_matrix(), atol=1e-8)
    (tmp_path / "bad.csv").write_text("t,x,y\n0,1,2\n")
    with pytest.raises(InputError, match="bad.csv: CSV header lacks columns"):
        Trajectory.read(tmp_path / "bad.csv")
    (tmp_path / "unsorted.csv").write_text("t,x,y,z,roll,pitch,yaw\n1,0,0,0,0,0,0\n0,0,0,0,0,0,0\n")
    with pytest.raises(InputError, match="not strictly increasing"):
        Trajectory.read(tmp_path / "unsorted.csv")


def test_camera_pose_is_trajectory_composed_with_mounting():
    traj = make_traj(max_gap=5)
    # Camera looking backwards: optical axis (camera z) = body -x.
    R_bc = np.array([[0, 0, -1], [1, 0, 0], [0, -1, 0]], dtype=float)
    cam = Camera("rear", 100, 100, 50, 50, 49.5, 49.5, mounting=Pose(R_bc, np.array([-1.0, 0.5, 2.0])))
    pose = cam.pose_at(traj, 0.0)
    np.testing.assert_allclose(pose.t, [-1.0, 0.5, 2.0])
    np.testing.assert_allclose(pose.R @ [0, 0, 1], [-1, 0, 0], atol=1e-12)
    proj = cam.project(np.array([[-11.0, 0.5, 2.0]]), pose)
    assert proj.valid[0] and abs(proj.u[0] - 49.5) < 1e-9 and abs(proj.depth[0] - 10) < 1e-12
