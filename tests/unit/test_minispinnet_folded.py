"""MiniSpinNet's fast inference form (BatchNorm folded, channels-last) computes the reference's descriptors.

The reference here is the straightforward formulation of tests/unit/test_minispinnet.py: the dense 512 x 420
voxelization and the network as the reference code writes it (Sequential point MLP, pad by concatenation,
BatchNorm as its own layer), on a real KITTI scan with the trained weights.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from minispinnet_reference import RADIUS, dense_voxelization, randomised_net, read_scan, reference_forward

from rap_model.features import KeypointConfig, select_keypoints
from rap_model.features import minispinnet_geometry as geometry
from rap_model.features.minispinnet import MiniSpinNet, MiniSpinNetDescriptor
from rap_model.features.minispinnet_folded import FoldedMiniSpinNet


@pytest.fixture(scope="module")
def view(kitti_dataset):
    down, keypoints = select_keypoints(read_scan(kitti_dataset, 0), KeypointConfig(voxel_size=0.25))
    return down, keypoints[:40]


def straightforward_descriptors(net: MiniSpinNet, down, keypoints, convention: str, align: str, seed: int) -> np.ndarray:
    shuffled = down[np.random.default_rng(seed).permutation(len(down))]
    idx = torch.from_numpy(geometry.FirstKBallQuery(shuffled)(keypoints, RADIUS, geometry.neighbours_per_patch(convention)))
    patches = geometry.assemble_patches(torch.from_numpy(shuffled), torch.from_numpy(keypoints), idx, convention)
    samples = dense_voxelization(geometry.normalise_patches(patches, RADIUS, align))  # (B, 3, 420, 10)
    with torch.inference_mode():
        return reference_forward(net, samples.permute(1, 0, 3, 2).contiguous()).numpy()


@pytest.mark.parametrize("convention, align", [("rap", "z"), ("buffer", "z"), ("rap", "pca")])
def test_descriptors_equal_the_straightforward_reference_on_a_real_scan(view, convention, align):
    down, keypoints = view
    desc = MiniSpinNetDescriptor(device="cpu", convention=convention, align=align, chunk_size=16)
    ours = desc.compute(down, keypoints, RADIUS, seed=2)
    reference = straightforward_descriptors(desc.net, down, keypoints, convention, align, seed=2)
    assert np.abs(ours - reference).max() < 1e-5, np.abs(ours - reference).max()
    # Not a vacuous comparison: the descriptors differ between keypoints.
    assert np.abs(reference[:, None] - reference[None]).max(axis=-1).sum() > len(keypoints)


def test_folded_network_equals_the_reference_formulation():
    g = torch.Generator().manual_seed(4)
    samples = torch.randn(3, 5, 10, 420, generator=g) * 0.5
    samples[:, :, 6:] = 0  # partially filled cells
    trained = MiniSpinNetDescriptor(device="cpu").net
    randomised = randomised_net(7)  # negative BatchNorm scales and non-trivial statistics everywhere
    assert (randomised.pnt_layer[1].weight < 0).any()
    with torch.inference_mode():
        for net in (trained, randomised):
            folded = FoldedMiniSpinNet(net)
            torch.testing.assert_close(folded(samples), reference_forward(net, samples), atol=2e-6, rtol=1e-5)
            # Any batch size, including one patch, computes the same rows.
            torch.testing.assert_close(folded(samples[:, 2:3]), folded(samples)[2:3], atol=1e-6, rtol=0)


def test_folding_refuses_training_mode_and_bad_samples():
    net = MiniSpinNet().train()
    with pytest.raises(RuntimeError, match="evaluation mode"):
        FoldedMiniSpinNet(net)
    folded = FoldedMiniSpinNet(net.eval())
    with pytest.raises(ValueError, match=r"samples must have shape \(3, B, 10, 420\)"):
        folded(torch.zeros(3, 2, 10, 400))


def test_device_option(view):
    down, keypoints = view
    by_name = MiniSpinNetDescriptor(device="cpu", chunk_size=8).compute(down, keypoints[:12], RADIUS)
    by_device = MiniSpinNetDescriptor(device=torch.device("cpu"), chunk_size=8).compute(down, keypoints[:12], RADIUS)
    np.testing.assert_array_equal(by_name, by_device)
    assert MiniSpinNetDescriptor(device="cpu").folded_net.point_weight.device.type == "cpu"
    with pytest.raises(ValueError, match="unknown MiniSpinNet device 'gpu0'"):
        MiniSpinNetDescriptor(device="gpu0")
    with pytest.raises(ValueError, match="only cpu and cuda"):
        MiniSpinNetDescriptor(device="meta")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            MiniSpinNetDescriptor(device="cuda")

