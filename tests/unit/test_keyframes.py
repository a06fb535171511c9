import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from curate.config import KeyframeConfig
from curate.stages.keyframes import select_keyframes


def trajectory(n, step=(0.0, 0.0, 0.0), yaw_step_deg=0.0, dt=0.1):
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = np.arange(n)[:, None] * np.asarray(step)
    poses[:, :3, :3] = Rotation.from_euler("z", np.arange(n)[:, None] * yaw_step_deg, degrees=True).as_matrix()
    return poses, np.arange(n) * dt


def test_stationary_sensor_keeps_only_frame_zero():
    poses, times = trajectory(50)
    keyframes = select_keyframes(poses, times, KeyframeConfig(min_time=0.0, min_distance=0.5, min_rotation_deg=5))
    assert keyframes.tolist() == [0]
    assert keyframes.dtype == np.int64


def test_distance_is_measured_from_the_last_keyframe():
    # 0.3 m per frame: 0.9 m after three frames is short of 1 m, 1.2 m after four is not.
    poses, times = trajectory(13, step=(0.3, 0.0, 0.0))
    keyframes = select_keyframes(poses, times, KeyframeConfig(min_time=0.0, min_distance=1.0, min_rotation_deg=90))
    assert keyframes.tolist() == [0, 4, 8, 12]


def test_min_time_delays_keyframes_of_a_fast_sensor():
    # Every frame moves 1 m, but 0.25 s must pass: at 10 Hz that is every third frame.
    poses, times = trajectory(10, step=(1.0, 0.0, 0.0))
    cfg = KeyframeConfig(min_time=0.25, min_distance=1.0, min_rotation_deg=90)
    assert select_keyframes(poses, times, cfg).tolist() == [0, 3, 6, 9]
    # Zero distance and rotation thresholds select by time alone.
    by_time = KeyframeConfig(min_time=0.25, min_distance=0.0, min_rotation_deg=0.0)
    assert select_keyframes(*trajectory(10), by_time).tolist() == [0, 3, 6, 9]


def test_min_time_alone_does_not_select_a_stationary_sensor():
    poses, times = trajectory(30)
    cfg = KeyframeConfig(min_time=0.5, min_distance=0.1, min_rotation_deg=1.0)
    assert select_keyframes(poses, times, cfg).tolist() == [0]


def test_rotation_only_motion():
    # Turning on the spot by 3 degrees per frame: 12 degrees after four frames.
    poses, times = trajectory(13, yaw_step_deg=3.0)
    cfg = KeyframeConfig(min_time=0.0, min_distance=1.0, min_rotation_deg=10.0)
    assert select_keyframes(poses, times, cfg).tolist() == [0, 4, 8, 12]
    no_rotation = KeyframeConfig(min_time=0.0, min_distance=1.0, min_rotation_deg=360.0)
    assert select_keyframes(poses, times, no_rotation).tolist() == [0]


def test_single_frame_and_sorted_output():
    poses, times = trajectory(1)
    assert select_keyframes(poses, times, KeyframeConfig()).tolist() == [0]
    poses, times = trajectory(40, step=(0.7, 0.1, 0.0), yaw_step_deg=4.0)
    keyframes = select_keyframes(poses, times, KeyframeConfig())
    assert keyframes[0] == 0 and np.all(np.diff(keyframes) > 0)


@pytest.mark.parametrize(
    "poses, times, message",
    [
        (np.zeros((3, 3, 3)), np.zeros(3), "poses must have shape"),
        (np.tile(np.eye(4), (3, 1, 1)), np.zeros(4), "times must have shape"),
        (np.zeros((0, 4, 4)), np.zeros(0), "no frames"),
        (np.tile(np.eye(4), (2, 1, 1)), np.array([0.0, np.nan]), "finite"),
    ],
)
def test_bad_input_is_rejected(poses, times, message):
    with pytest.raises(ValueError, match=message):
        select_keyframes(poses, times, KeyframeConfig())


def test_min_frames_is_a_frame_gap():
    """RAP's min_frame_interval: with a gap of 3 frames, a sensor moving 1 m per frame gets every third frame."""
    poses = np.repeat(np.eye(4)[None], 10, axis=0)
    poses[:, 0, 3] = np.arange(10.0)
    np.testing.assert_array_equal(select_keyframes(poses, None, KeyframeConfig()), np.arange(10))
    np.testing.assert_array_equal(select_keyframes(poses, None, KeyframeConfig(min_frames=3)), [0, 3, 6, 9])


def test_default_thresholds_are_the_references():
    from curate.config import build_config

    assert (KeyframeConfig().min_distance, KeyframeConfig().min_rotation_deg, KeyframeConfig().min_frames) == (0.5, 5.0, 1)
    assert build_config("kitti", "scan").keyframes.min_distance == 0.5
    assert build_config("3dmatch", "scan").keyframes.min_distance == 0.1  # indoor presets keep their own
