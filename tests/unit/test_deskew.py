import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from curate.config import DeskewConfig
from curate.errors import FrameError
from curate.frames import Frame
from curate.sources.trajectory import interpolate_pose
from curate.stages.deskew import crop_frame, deskew_frame, deskew_points, range_mask, wants_deskew

EPOCH = 1.7e9  # absolute timestamps, as recordings have them
VELOCITY = np.array([8.0, 1.5, 0.2])  # m/s, world frame
YAW_RATE = 0.8  # rad/s
SWEEP = 0.1  # s


def sensor_pose(t):
    """Known motion: constant world velocity and yaw rate (interpolated exactly by SLERP + linear)."""
    t = np.atleast_1d(t) - EPOCH
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(np.outer(t, [0.0, 0.0, YAW_RATE])).as_matrix()
    poses[:, :3, 3] = np.array([3.0, -2.0, 1.8]) + np.outer(t, VELOCITY)
    return poses


def known_trajectory(n=8):
    times = EPOCH + np.arange(n) * SWEEP
    return times, sensor_pose(times)


def room(n=6000, seed=0):
    """Points on the walls and floor of a 40 m x 30 m room around the trajectory."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(size=(n, 2))
    wall = rng.integers(0, 5, size=n)
    x = np.where(wall == 0, -10.0, np.where(wall == 1, 30.0, -10.0 + 40.0 * u[:, 0]))
    y = np.where(wall == 2, -15.0, np.where(wall == 3, 15.0, -15.0 + 30.0 * u[:, 1]))
    z = np.where(wall == 4, 0.0, 4.0 * u[:, 1])
    x = np.where(wall == 4, -10.0 + 40.0 * u[:, 0], x)
    return np.stack([x, y, z], axis=1)


def distorted_scan(frame_time, sweep_start, sweep_end, seed=0):
    """Each point seen from the sensor pose at its own time (its azimuth column's time), plus the
    undistorted truth in the sensor frame at frame_time."""
    world = room(seed=seed)
    at_frame = sensor_pose(frame_time)[0]
    truth = (world - at_frame[:3, 3]) @ at_frame[:3, :3]
    azimuth = np.arctan2(truth[:, 1], truth[:, 0])
    point_time = sweep_start + (sweep_end - sweep_start) * (azimuth + np.pi) / (2 * np.pi)
    poses = sensor_pose(point_time)
    seen = np.einsum("pji,pj->pi", poses[:, :3, :3], world - poses[:, :3, 3])
    return seen, point_time, truth


def test_kiss_icp_convention_output_in_latest_frame_with_min_max_normalized_time():
    # Pins the library behaviour deskew.py relies on: p' = exp((s - 1) log(M)) p with
    # s = (t - min) / (max - min); the sensor moved +1 m in x over the sweep.
    from kiss_icp.preprocess import Preprocessor

    preprocessor = Preprocessor(max_range=np.inf, min_range=-1.0, deskew=True, max_num_threads=1)
    motion = np.eye(4)
    motion[0, 3] = 1.0
    out = preprocessor.preprocess(np.tile([[5.0, 0.0, 0.0]], (3, 1)), np.array([100.0, 150.0, 200.0]), motion)
    np.testing.assert_allclose(out, [[4.0, 0, 0], [4.5, 0, 0], [5.0, 0, 0]], atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_deskew_points_equals_kiss_icp_preprocessor(seed):
    # The numpy evaluation (once per distinct time) against the library's per-point one, for a
    # sweep with a real rotation and translation, many points sharing each firing time.
    from kiss_icp.preprocess import Preprocessor

    rng = np.random.default_rng(seed)
    start, end = np.eye(4), np.eye(4)
    start[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    start[:3, 3] = rng.normal(size=3) * 10
    end[:3, :3] = start[:3, :3] @ Rotation.from_rotvec(rng.normal(size=3) * 0.2).as_matrix()
    end[:3, 3] = start[:3, 3] + rng.normal(size=3) * 2
    times = np.array([EPOCH, EPOCH + SWEEP])
    points = rng.normal(size=(3000, 3)) * 20
    point_time = EPOCH + rng.integers(0, 300, size=3000) / 299 * SWEEP
    point_time[:2] = times  # the sweep spans exactly the two poses
    motion = np.linalg.solve(start, end)
    preprocessor = Preprocessor(max_range=np.inf, min_range=-1.0, deskew=True, max_num_threads=1)
    expected = preprocessor.preprocess(points, point_time - EPOCH, motion)
    got = deskew_points(points, point_time, end, times, np.stack([start, end]))
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, expected, atol=1e-4)  # float32 points of up to ~80 m


def test_interpolate_pose_at_knots_between_and_beyond():
    times, poses = known_trajectory()
    np.testing.assert_allclose(interpolate_pose(times, poses, times), poses, atol=1e-12)
    queries = np.array([times[0] - 0.07, times[2] + 0.031, times[-1] + 0.25])
    np.testing.assert_allclose(interpolate_pose(times, poses, queries), sensor_pose(queries), atol=1e-9)
    assert interpolate_pose(times, poses, times[3]).shape == (4, 4)
    single = interpolate_pose(times[:1], poses[:1], times[0] + 5.0)
    np.testing.assert_array_equal(single, poses[0])


def test_interpolate_pose_rejects_bad_times():
    times, poses = known_trajectory(3)
    with pytest.raises(ValueError, match="strictly increasing"):
        interpolate_pose(times[[0, 0, 2]], poses, times[1])
    with pytest.raises(ValueError, match="need times"):
        interpolate_pose(times[:2], poses, times[1])


@pytest.mark.parametrize(
    "frame_offset, sweep",
    [
        (0.0, (-SWEEP, 0.0)),  # frame time = end of sweep (the synthetic recordings' convention)
        (0.0, (-SWEEP / 2, SWEEP / 2)),  # frame time mid-sweep
        (0.0, (0.0, SWEEP)),  # frame time = start of sweep
    ],
)
def test_deskew_lowers_the_error_at_least_tenfold(frame_offset, sweep):
    times, poses = known_trajectory()
    frame_time = times[4] + frame_offset
    seen, point_time, truth = distorted_scan(frame_time, frame_time + sweep[0], frame_time + sweep[1])
    before = np.linalg.norm(seen - truth, axis=1).mean()
    deskewed = deskew_points(seen, point_time, sensor_pose(frame_time)[0], times, poses)
    after = np.linalg.norm(deskewed - truth, axis=1).mean()
    assert before > 0.3  # the distortion is real: metres of motion and degrees of turn per sweep
    assert after * 10 <= before, (before, after)


def test_deskew_frame_crops_by_range_in_order_and_drops_point_time():
    times, poses = known_trajectory()
    seen, point_time, truth = distorted_scan(times[5], times[5] - SWEEP, times[5])
    frame = Frame(index=5, time=times[5], pose=poses[5], points=seen.astype(np.float32), point_time=point_time)
    cfg = DeskewConfig(mode="on", min_range=6.0, max_range=18.0)
    out = deskew_frame(frame, times, poses, cfg)
    full = deskew_points(frame.points, point_time, poses[5], times, poses)
    kept = range_mask(full, 6.0, 18.0)
    assert 0 < kept.sum() < len(full)
    np.testing.assert_array_equal(out.points, full[kept].astype(np.float32))
    assert out.points.dtype == np.float32 and out.point_time is None
    assert (out.index, out.time) == (5, times[5]) and out.pose is frame.pose
    assert np.linalg.norm(out.points - truth[kept], axis=1).mean() < 0.05


def test_range_mask_is_strict_and_drops_zero_returns():
    points = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 4.0, 0.0], [10.0, 0.0, 0.0]])
    assert range_mask(points, 0.0, 10.0).tolist() == [False, True, True, False]


def test_nearly_orthonormal_poses_and_equal_point_times():
    times, poses = known_trajectory()
    noisy = poses.copy()
    noisy[:, 0, 1] += 1e-7
    seen, point_time, truth = distorted_scan(times[5], times[5] - SWEEP, times[5])
    deskewed = deskew_points(seen, point_time, noisy[5], times, noisy)
    assert np.linalg.norm(deskewed - truth, axis=1).mean() < 0.05

    points = np.random.default_rng(1).normal(size=(50, 3)) * 10
    at_time = np.full(50, times[2])
    moved = deskew_points(points, at_time, poses[5], times, poses)
    expected = np.linalg.solve(poses[5], poses[2])
    np.testing.assert_allclose(moved, points @ expected[:3, :3].T + expected[:3, 3], atol=1e-5)


def test_bad_frames_raise_frame_error():
    times, poses = known_trajectory()
    points = np.ones((4, 3), dtype=np.float32)
    cfg = DeskewConfig()
    cases = [
        (Frame(3, times[3], poses[3], points, None), "no per-point|has none"),
        (Frame(3, times[3], poses[3], points, np.zeros(3)), "point_time has shape"),
        (Frame(3, times[3], poses[3], points, np.array([0.0, 1.0, np.nan, 2.0])), "non-finite"),
        (Frame(3, times[3], poses[3], np.zeros((0, 3), np.float32), np.zeros(0)), "non-empty"),
    ]
    for frame, message in cases:
        with pytest.raises(FrameError, match=message) as error:
            deskew_frame(frame, times, poses, cfg)
        assert error.value.frame == 3 and "frame 3" in str(error.value)


def test_wants_deskew_modes():
    times, poses = known_trajectory(1)
    timed = Frame(0, times[0], poses[0], np.ones((2, 3), np.float32), np.zeros(2))
    untimed = Frame(0, times[0], poses[0], np.ones((2, 3), np.float32), None)
    assert wants_deskew(DeskewConfig(mode="auto"), False, timed)
    assert not wants_deskew(DeskewConfig(mode="auto"), True, timed)
    assert not wants_deskew(DeskewConfig(mode="auto"), False, untimed)
    assert wants_deskew(DeskewConfig(mode="on"), True, untimed)
    assert not wants_deskew(DeskewConfig(mode="off"), False, timed)


def test_crop_frame_crops_a_frame_without_point_times_and_keeps_order():
    points = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 30.0, 0.0], [2.0, 2.0, 1.0], [50.0, 0.0, 0.0]],
                      dtype=np.float32)
    frame = Frame(index=3, time=1.0, pose=np.eye(4), points=points)
    out = crop_frame(frame, DeskewConfig(min_range=1.0, max_range=40.0))
    np.testing.assert_array_equal(out.points, points[[1, 2, 3]])
    assert (out.index, out.time, out.point_time) == (3, 1.0, None)


def test_crop_frame_keeps_the_point_times_of_the_kept_points_and_returns_an_uncropped_frame_as_is():
    points = np.array([[1.0, 0.0, 0.0], [20.0, 0.0, 0.0], [3.0, 0.0, 0.0]], dtype=np.float32)
    frame = Frame(index=0, time=2.0, pose=np.eye(4), points=points, point_time=np.array([1.9, 1.95, 2.0]))
    np.testing.assert_array_equal(crop_frame(frame, DeskewConfig(max_range=10.0)).point_time, [1.9, 2.0])
    assert crop_frame(frame, DeskewConfig()) is frame
