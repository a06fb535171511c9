"""End to end on CPU: train the tiny model on one synthetic sample, then register that sample.

Any sign or convention slip between training (canonicalize with poses -> flow-matching loss) and
inference (canonicalize without poses -> rigidity-forcing sampler -> lift) shows up as errors of
tens of degrees or tens of percent. The bounds: RE below 2 degrees on every view pair, TE below 1 %
of the scene extent averaged over the view pairs (the paper reports mean errors), and every pair
below the paper's success threshold (2.5 %). With 2400 training steps and the best of 4 generations
(selected by rigidity RMSE, as at inference) this model reaches, over 8 sampler seeds, RE <= 1.2
degrees and mean TE 0.42-0.79 % (largest pair 0.99 %). What limits it is a small leak of each view's
mean noise into that view's translation, which single generations show more (largest pair up to 2 %)
and only longer training shrinks.
"""

import numpy as np
import pytest
import torch

from rap_model.canonical import canonicalize, pack_samples
from rap_model.flow import build_time_sampler, flow_matching_step
from rap_model.geometry import make_transform, rotation_from_euler
from rap_model.metrics import bbox_longest_axis, registered_cloud, relative_pose_errors, valid_edges
from rap_model.model import build_model
from rap_model.registration import register_keypoints
from rap_model.sampling import SamplerConfig, sample_flow

DESCRIPTOR_DIM = 8
MAX_RE_DEG = 2.0
MAX_MEAN_NORMALIZED_TE = 0.01
MAX_NORMALIZED_TE = 0.025
SAMPLER = SamplerConfig(steps=10, rigidity_forcing=True, n_generations=4)


def synthetic_sample(seed=0, sizes=(128, 112, 96)):
    """Three overlapping windows of a random smooth terrain with a wall, each seen from a random
    sensor pose (yaw, +-10 degree tilt, origin near the window): keypoints (K_i, 3) in the view
    frames, descriptors (K_i, D), world-from-view poses (N, 4, 4)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform([0, 0], [38, 10], (6000, 2))
    wave = rng.uniform(0.2, 0.8, (4, 2))
    phase, amplitude = rng.uniform(0, 2 * np.pi, 4), rng.uniform(0.5, 1.5, 4)
    ground = np.column_stack([xy, sum(a * np.sin(xy @ k + p) for a, k, p in zip(amplitude, wave, phase))])
    wall_x = rng.uniform(0, 38, 2000)
    wall = np.column_stack([wall_x, 10 + 0.8 * np.sin(0.5 * wall_x), rng.uniform(-1, 4, 2000)])
    world = np.concatenate([ground, wall])
    keypoints, poses = [], []
    for size, start in zip(sizes, (0.0, 12.0, 24.0)):
        window = world[(world[:, 0] >= start) & (world[:, 0] < start + 14)]
        points = window[rng.choice(len(window), size, replace=False)]
        tilt = np.radians(10.0)
        rotation = rotation_from_euler(rng.uniform(0, 2 * np.pi), rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt))
        pose = make_transform(rotation, points.mean(axis=0) + rng.uniform(-1, 1, 3))
        keypoints.append((points - pose[:3, 3]) @ pose[:3, :3])
        poses.append(pose)
    return keypoints, [neighbour_distances(k) for k in keypoints], np.stack(poses)


def neighbour_distances(points):
    """A rotation-invariant local descriptor: sorted distances to the D nearest neighbours in the
    view, over the view's mean nearest-neighbour distance."""
    distances = np.sort(np.linalg.norm(points[:, None] - points[None], axis=-1), axis=1)[:, 1 : DESCRIPTOR_DIM + 1]
    return (distances / distances[:, 0].mean()).astype(np.float32)


def train_tiny_model(keypoints, features, poses, steps=2400, seed=0):
    """Adam with a one-cycle schedule and the reference's gradient clipping (0.5), on the sample
    canonicalized as at inference. Times are logit-normal: with a single sample the registration
    error is set by the mid-range times where the 10 Euler steps hand over from the condition to
    x_t, which the u-shaped law (meant for many samples) visits rarely."""
    torch.manual_seed(seed)
    model = build_model("tiny", descriptor_dim=DESCRIPTOR_DIM)
    batch = pack_samples([canonicalize(keypoints, features, poses)])
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=1e-2, total_steps=steps, pct_start=0.1)
    times = build_time_sampler("logit_normal", t_min=0.05)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        step = flow_matching_step(model, batch, times, generator)
        optimizer.zero_grad()
        step.loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.5)
        optimizer.step()
        schedule.step()
    return model.eval(), float(step.per_sample_loss.mean())


def relative_errors(poses_gt, poses_est, keypoints):
    edges = valid_edges(len(poses_gt))
    re, te = relative_pose_errors(poses_gt, poses_est, edges)
    return re, te / bbox_longest_axis(registered_cloud(keypoints, poses_gt))


@pytest.fixture(scope="module")
def trained():
    keypoints, features, poses = synthetic_sample()
    model, last_loss = train_tiny_model(keypoints, features, poses)
    return keypoints, features, poses, model, last_loss


@pytest.mark.slow
def test_trained_tiny_model_registers_its_sample(trained):
    keypoints, features, poses, model, last_loss = trained
    assert last_loss < 0.05
    result = register_keypoints(keypoints, features, model, sampler=SAMPLER, seed=0)
    re, te = relative_errors(poses, result.poses, keypoints)
    assert re.max() < MAX_RE_DEG, re
    assert te.mean() < MAX_MEAN_NORMALIZED_TE and te.max() < MAX_NORMALIZED_TE, te
    # An untrained model of the same shape is far off: the bounds do test the training.
    untrained = build_model("tiny", descriptor_dim=DESCRIPTOR_DIM).eval()
    re0, te0 = relative_errors(poses, register_keypoints(keypoints, features, untrained, seed=0).poses, keypoints)
    assert re0.max() > 10 * MAX_RE_DEG or te0.max() > 4 * MAX_NORMALIZED_TE


@pytest.mark.slow
def test_permuting_the_views_only_permutes_the_output(trained):
    keypoints, features, poses, model, _ = trained
    order = [2, 0, 1]
    permuted = register_keypoints([keypoints[i] for i in order], [features[i] for i in order], model,
                                  sampler=SAMPLER, seed=0)
    re, te = relative_errors(poses[order], permuted.poses, [keypoints[i] for i in order])
    assert re.max() < MAX_RE_DEG and te.mean() < MAX_MEAN_NORMALIZED_TE and te.max() < MAX_NORMALIZED_TE

    # With the noise permuted alongside, the sampler's output is the permuted output.
    sample = canonicalize(keypoints, features)
    moved = canonicalize([keypoints[i] for i in order], [features[i] for i in order])
    offsets = sample.view_offsets
    tokens = torch.from_numpy(np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in order]))
    noise = torch.randn(1, sample.n_tokens, 3, generator=torch.Generator().manual_seed(1))
    a = sample_flow(model, pack_samples([sample]), noise=noise)
    b = sample_flow(model, pack_samples([moved]), noise=noise[:, tokens])
    torch.testing.assert_close(b.points, a.points[tokens], atol=1e-4, rtol=0)
    torch.testing.assert_close(b.rotations, a.rotations[order], atol=1e-4, rtol=0)
