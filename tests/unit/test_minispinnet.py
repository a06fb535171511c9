"""MiniSpinNet: weight loading, exact patch geometry, invariances, determinism and real matching."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch
from minispinnet_reference import RADIUS, dense_voxelization, randomised_net, read_scan, reference_forward

from rap_model.features import Descriptor, KeypointConfig, build_descriptor, select_keypoints
from rap_model.features import minispinnet_geometry as geometry
from rap_model.features.minispinnet import MiniSpinNetDescriptor

WEIGHT_FILES = ("buffer_kitti_desc.pth", "buffer_3dmatch_desc.pth")


@pytest.fixture(scope="module")
def kitti_weights(shared_weights):
    return shared_weights / "buffer_kitti_desc.pth"


@pytest.fixture(scope="module")
def kitti_descriptor(kitti_weights):
    return MiniSpinNetDescriptor(weights=kitti_weights, device="cpu", chunk_size=64)


def lidar_pose(root, frame: int) -> np.ndarray:
    """World-from-LiDAR pose of a KITTI frame: inv(Tr) @ P @ Tr."""
    calib = {}
    for line in (root / "sequences" / "00" / "calib.txt").read_text().splitlines():
        key, _, values = line.partition(":")
        calib[key] = np.array(values.split(), dtype=np.float64)
    tr = np.vstack([calib["Tr"].reshape(3, 4), [0, 0, 0, 1]])
    rows = (root / "poses" / "00.txt").read_text().splitlines()
    camera = np.vstack([np.array(rows[frame].split(), dtype=np.float64).reshape(3, 4), [0, 0, 0, 1]])
    return np.linalg.inv(tr) @ camera @ tr


@pytest.fixture(scope="module")
def kitti_view(kitti_dataset):
    """The downsampled first scan and a subsample of its keypoints, as curation makes them."""
    down, keypoints = select_keypoints(read_scan(kitti_dataset, 0), KeypointConfig(voxel_size=0.25))
    return down, keypoints[:48]


def rotation_z(degrees: float) -> np.ndarray:
    a = np.deg2rad(degrees)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


# ---------------------------------------------------------------- weights


@pytest.mark.parametrize("filename", WEIGHT_FILES)
def test_shipped_weights_load_strictly(shared_weights, filename):
    path = shared_weights / filename
    desc = MiniSpinNetDescriptor(weights=path, device="cpu")
    state = torch.load(path, map_location="cpu", weights_only=True)
    expected = {k[len("Desc."):]: v for k, v in state.items() if k.startswith("Desc.")}
    loaded = desc.net.state_dict()
    assert len(expected) == 58 and set(loaded) == set(expected)
    assert all(torch.equal(loaded[k], expected[k]) for k in expected)
    assert sum(p.numel() for p in desc.net.parameters()) == 425_187
    assert desc.identity() == {
        "name": "minispinnet",
        "dim": 32,
        "weights_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "convention": "buffer",
        "patch_neighbours": 511,
        "align": "z",
    }


def test_packaged_weights_are_the_3dmatch_desc_tensors(shared_weights):
    """The default (no weights given) loads the shipped safetensors file: BUFFER's 3DMatch tensors, bit for
    bit, with its licence beside it, under 2 MB."""
    from rap_model.features.minispinnet import PACKAGED_WEIGHTS

    assert PACKAGED_WEIGHTS.suffix == ".safetensors" and PACKAGED_WEIGHTS.stat().st_size < 2 * 1024 * 1024
    assert "MIT License" in (PACKAGED_WEIGHTS.parent / "LICENSE-BUFFER").read_text()
    packaged = MiniSpinNetDescriptor(device="cpu")
    original = torch.load(shared_weights / "buffer_3dmatch_desc.pth", map_location="cpu", weights_only=True)
    loaded = packaged.net.state_dict()
    assert set(loaded) == {k[len("Desc."):] for k in original if k.startswith("Desc.")}
    assert all(torch.equal(loaded[k], original["Desc." + k]) for k in loaded)
    identity = packaged.identity()
    assert identity["weights"] == "packaged:minispinnet_3dmatch"
    assert identity["weights_sha256"] == hashlib.sha256(PACKAGED_WEIGHTS.read_bytes()).hexdigest()


def test_safetensors_weights_load_like_the_pth(kitti_weights, kitti_view, tmp_path):
    from safetensors.torch import save_file

    down, keypoints = kitti_view
    state = torch.load(kitti_weights, map_location="cpu", weights_only=True)
    save_file({k: v.contiguous() for k, v in state.items() if k.startswith("Desc.")}, tmp_path / "desc.safetensors")
    a = MiniSpinNetDescriptor(weights=kitti_weights, device="cpu").compute(down, keypoints[:8], RADIUS)
    b = MiniSpinNetDescriptor(weights=tmp_path / "desc.safetensors", device="cpu").compute(down, keypoints[:8], RADIUS)
    np.testing.assert_array_equal(a, b)
    (tmp_path / "broken.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}")
    with pytest.raises(ValueError, match=r"broken\.safetensors: cannot read MiniSpinNet weights"):
        MiniSpinNetDescriptor(weights=tmp_path / "broken.safetensors")


def test_bare_state_dict_loads_like_the_whole_model(kitti_weights, kitti_view, tmp_path):
    state = torch.load(kitti_weights, map_location="cpu", weights_only=True)
    bare = tmp_path / "bare.pth"
    torch.save({k[len("Desc."):]: v for k, v in state.items() if k.startswith("Desc.")}, bare)
    down, keypoints = kitti_view
    whole = MiniSpinNetDescriptor(weights=kitti_weights, device="cpu").compute(down, keypoints[:8], RADIUS)
    from_bare = MiniSpinNetDescriptor(weights=bare, device="cpu").compute(down, keypoints[:8], RADIUS)
    np.testing.assert_array_equal(whole, from_bare)


def test_foreign_or_broken_weights_are_refused(kitti_weights, tmp_path):
    state = torch.load(kitti_weights, map_location="cpu", weights_only=True)
    desc = {k[len("Desc."):]: v for k, v in state.items() if k.startswith("Desc.")}

    other = tmp_path / "other.pth"
    torch.save({k: v for k, v in state.items() if k.startswith("Ref.")}, other)
    with pytest.raises(ValueError, match=r"other\.pth: not MiniSpinNet weights; missing 58: .*unexpected"):
        MiniSpinNetDescriptor(weights=other)

    renamed = dict(desc)
    renamed["pnt_layer.0.kernel"] = renamed.pop("pnt_layer.0.weight")
    path = tmp_path / "renamed.pth"
    torch.save(renamed, path)
    with pytest.raises(ValueError, match=r"missing 1: pnt_layer\.0\.weight; unexpected 1: pnt_layer\.0\.kernel"):
        MiniSpinNetDescriptor(weights=path)

    wrong_shape = dict(desc)
    wrong_shape["conv_net.ops.21.weight"] = torch.zeros(16, 32, 3, 3)
    path = tmp_path / "shape.pth"
    torch.save(wrong_shape, path)
    with pytest.raises(ValueError, match=r"wrong shape: conv_net\.ops\.21\.weight"):
        MiniSpinNetDescriptor(weights=path)

    not_a_dict = tmp_path / "tensor.pth"
    torch.save(torch.zeros(3), not_a_dict)
    with pytest.raises(ValueError, match="not a state dict"):
        MiniSpinNetDescriptor(weights=not_a_dict)

    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"definitely not a torch file")
    with pytest.raises(ValueError, match=r"garbage\.pth: cannot read MiniSpinNet weights"):
        MiniSpinNetDescriptor(weights=garbage)
    with pytest.raises(ValueError, match="cannot read"):
        MiniSpinNetDescriptor(weights=tmp_path / "missing.pth")


def test_random_weights_are_recorded_and_seeded(kitti_view):
    down, keypoints = kitti_view
    a = MiniSpinNetDescriptor(weights=None, device="cpu", init_seed=3)
    b = MiniSpinNetDescriptor(weights=None, device="cpu", init_seed=3)
    c = MiniSpinNetDescriptor(weights=None, device="cpu", init_seed=4)
    assert a.identity()["weights_sha256"] == "random" and a.identity()["init_seed"] == 3
    np.testing.assert_array_equal(a.compute(down, keypoints[:4], RADIUS), b.compute(down, keypoints[:4], RADIUS))
    assert not np.allclose(a.compute(down, keypoints[:4], RADIUS), c.compute(down, keypoints[:4], RADIUS))


def test_factory_and_protocol(kitti_weights):
    desc = build_descriptor("minispinnet", weights=kitti_weights, convention="rap", align="pca", device="cpu")
    assert isinstance(desc, Descriptor)
    assert (desc.name, desc.dim) == ("minispinnet", 32)
    assert desc.identity()["convention"] == "rap" and desc.identity()["align"] == "pca"


def test_bad_options_and_inputs_are_refused():
    with pytest.raises(ValueError, match="convention"):
        MiniSpinNetDescriptor(convention="spinnet")
    with pytest.raises(ValueError, match="alignment"):
        MiniSpinNetDescriptor(align="x")
    with pytest.raises(ValueError, match="chunk_size"):
        MiniSpinNetDescriptor(chunk_size=0)
    desc = MiniSpinNetDescriptor(device="cpu")
    cloud = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        desc.compute(cloud[:, :2], cloud[:3], 1.0)
    with pytest.raises(ValueError, match="keypoints contain non-finite"):
        desc.compute(cloud, np.full((2, 3), np.nan), 1.0)
    with pytest.raises(ValueError, match="radius"):
        desc.compute(cloud, cloud[:3], 0.0)
    with pytest.raises(ValueError, match="non-empty point cloud"):
        desc.compute(np.zeros((0, 3)), cloud[:3], 1.0)
    assert desc.compute(cloud, np.zeros((0, 3)), 1.0).shape == (0, 32)


# ---------------------------------------------------------------- exact patch geometry


def brute_force_first_k(points: np.ndarray, queries: np.ndarray, radius: float, k: int) -> np.ndarray:
    r2 = np.float32(radius) * np.float32(radius)
    out = np.full((len(queries), k), -1, dtype=np.int64)
    for i, q in enumerate(queries):
        d = points - q
        inside = np.nonzero(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2] < r2)[0][:k]
        out[i, : len(inside)] = inside
    return out


@pytest.mark.parametrize("convention", ["buffer", "rap"])
def test_ball_query_and_patches_equal_brute_force(convention):
    rng = np.random.default_rng(1)
    # Integer coordinates put many points at exactly the radius, where "strictly below" matters.
    points = rng.integers(-4, 5, size=(4000, 3)).astype(np.float32)
    queries = np.vstack([points[:20], rng.uniform(-6, 6, size=(20, 3)).astype(np.float32), [[40, 40, 40]]])
    k = geometry.neighbours_per_patch(convention)
    for radius in (2.0, 3.0, 4.5):
        # A tiny candidate budget forces one query per batch: batching must not change anything.
        for budget in (1 << 22, 10):
            query = geometry.FirstKBallQuery(points, max_candidates=budget)
            np.testing.assert_array_equal(query(queries, radius, k), brute_force_first_k(points, queries, radius, k))

    idx = brute_force_first_k(points, queries, 3.0, k)
    patches = geometry.assemble_patches(torch.from_numpy(points), torch.from_numpy(queries), torch.from_numpy(idx), convention)
    assert patches.shape == (len(queries), 512, 3)
    for i, q in enumerate(queries):
        found = idx[i][idx[i] >= 0]
        expected = np.repeat(q[None], 512, axis=0)
        expected[: len(found)] = points[found]
        if convention == "buffer":
            expected[-1] = q
        np.testing.assert_array_equal(patches[i].numpy(), expected)
    full = (idx >= 0).all(axis=1)
    assert full.any() and (~full).any()  # both full and partial balls were exercised


def test_rotation_to_z_maps_the_axis_to_z():
    rng = np.random.default_rng(2)
    axes = np.vstack([rng.normal(size=(50, 3)), [[0, 0, 1], [0, 0, -1], [1e-9, 0, -1]]])
    axes = torch.from_numpy(axes / np.linalg.norm(axes, axis=1, keepdims=True)).float()
    rotation = geometry._rotation_to_z(axes)
    torch.testing.assert_close(rotation @ axes[:, :, None], torch.tensor([0.0, 0, 1]).expand(len(axes), 3)[:, :, None], atol=1e-5, rtol=0)
    torch.testing.assert_close(rotation @ rotation.transpose(1, 2), torch.eye(3).expand(len(axes), 3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(rotation), torch.ones(len(axes)), atol=1e-5, rtol=0)


def test_voxelization_equals_dense_reference(kitti_view):
    down, keypoints = kitti_view
    shuffled = down[np.random.default_rng(0).permutation(len(down))]
    idx = geometry.FirstKBallQuery(shuffled)(keypoints[:16], RADIUS, 511)
    idx_t = torch.from_numpy(idx)
    patches = geometry.assemble_patches(torch.from_numpy(shuffled), torch.from_numpy(keypoints[:16]), idx_t, "buffer")
    normalised = geometry.normalise_patches(patches, RADIUS, "z")
    samples = geometry.SphericalVoxelizer(torch.device("cpu"))(normalised, (idx_t >= 0).sum(dim=1))
    reference = dense_voxelization(normalised)  # (B, 3, 420, 10)
    ours = samples.permute(1, 0, 3, 2)
    torch.testing.assert_close(ours, reference, atol=1e-6, rtol=0)
    # The cell membership itself is exact: the same slots are empty.
    assert torch.equal(ours.abs().sum(dim=1) == 0, reference.abs().sum(dim=1) == 0)


def test_network_equals_reference_formulation(kitti_weights):
    samples = torch.randn(3, 6, 10, 420, generator=torch.Generator().manual_seed(0)) * 0.5
    samples[:, :, 7:] = 0  # partially filled cells, as real patches have
    trained = MiniSpinNetDescriptor(weights=kitti_weights, device="cpu").net
    randomised = randomised_net(1)
    assert (randomised.pnt_layer[1].weight < 0).any()  # exercises the max/min exchange of the point MLP
    with torch.inference_mode():
        for net in (trained, randomised):
            torch.testing.assert_close(net(samples), reference_forward(net, samples), atol=2e-6, rtol=1e-5)


def test_conventions_differ_only_on_full_balls(kitti_weights, kitti_view):
    down, keypoints = kitti_view
    shuffled = down[np.random.default_rng(0).permutation(len(down))]
    full = (geometry.FirstKBallQuery(shuffled)(keypoints, RADIUS, 512) >= 0).all(axis=1)
    assert full.any() and (~full).any()
    buffer, rap = (
        MiniSpinNetDescriptor(weights=kitti_weights, device="cpu", convention=c).compute(down, keypoints, RADIUS)
        for c in ("buffer", "rap")
    )
    # A partial ball is centred on the keypoint either way; a full one keeps 511 neighbours plus
    # the keypoint ("buffer") or 512 neighbours centred on the last ("rap").
    np.testing.assert_allclose(buffer[~full], rap[~full], atol=1e-6, rtol=0)
    assert (np.abs(buffer[full] - rap[full]).max(axis=1) > 1e-3).all()


def test_keypoint_far_from_the_cloud_gets_the_empty_patch_descriptor(kitti_descriptor, kitti_view):
    down, _ = kitti_view
    far = np.array([[1e4, 0, 0], [0, 1e4, 0]], dtype=np.float32)
    features = kitti_descriptor.compute(down, far, RADIUS)
    assert np.isfinite(features).all()
    np.testing.assert_allclose(features[0], features[1], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(features, axis=1), 1, atol=1e-6)


# ---------------------------------------------------------------- invariances and determinism


def test_chunk_size_and_seed(kitti_descriptor, kitti_weights, kitti_view):
    down, keypoints = kitti_view
    reference = kitti_descriptor.compute(down, keypoints, RADIUS, seed=5)
    assert reference.shape == (len(keypoints), 32) and reference.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(reference, axis=1), 1, atol=1e-6)
    np.testing.assert_array_equal(kitti_descriptor.compute(down, keypoints, RADIUS, seed=5), reference)
    # Same patches for any chunk size; only the convolution kernels, chosen per batch size, round
    # differently (measured: 7e-7 at most).
    for chunk in (1, 7, 1000):
        other = MiniSpinNetDescriptor(weights=kitti_weights, device="cpu", chunk_size=chunk)
        np.testing.assert_allclose(other.compute(down, keypoints, RADIUS, seed=5), reference, atol=5e-6, rtol=0)
    # Another shuffle samples other 511-point subsets of full balls: close, but not equal.
    other_seed = kitti_descriptor.compute(down, keypoints, RADIUS, seed=6)
    assert not np.array_equal(other_seed, reference)
    assert np.median((other_seed * reference).sum(axis=1)) > 0.9


def test_rotation_about_z(kitti_descriptor, kitti_view):
    down, keypoints = kitti_view
    reference = kitti_descriptor.compute(down, keypoints, RADIUS)
    # Multiples of 18 degrees shift the azimuth columns: equal up to float rounding of the rotated
    # coordinates, which can move a point lying on a cell boundary (measured: max difference 3e-4
    # in one patch, 2e-7 in the others).
    for degrees in (18, 90, 162):
        rot = rotation_z(degrees).astype(np.float32)
        difference = np.abs(kitti_descriptor.compute(down @ rot.T, keypoints @ rot.T, RADIUS) - reference).max(axis=1)
        assert np.median(difference) < 1e-5 and difference.max() < 1e-2, (degrees, np.median(difference), difference.max())
    # Other angles move points between cells (measured: cosine min 0.945, median 0.98).
    for degrees in (7, 33):
        rot = rotation_z(degrees).astype(np.float32)
        cosine = (kitti_descriptor.compute(down @ rot.T, keypoints @ rot.T, RADIUS) * reference).sum(axis=1)
        assert cosine.min() > 0.9 and np.median(cosine) > 0.97, (degrees, cosine.min(), np.median(cosine))


def test_pca_alignment_is_rotation_invariant(kitti_weights, kitti_view):
    down, keypoints = kitti_view
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = (np.eye(3) + np.sin(0.9) * k + (1 - np.cos(0.9)) * k @ k).astype(np.float32)
    cosines = {}
    for align in ("pca", "z"):
        desc = MiniSpinNetDescriptor(weights=kitti_weights, device="cpu", align=align)
        rotated = desc.compute(down @ rot.T, keypoints @ rot.T, RADIUS)
        cosines[align] = (rotated * desc.compute(down, keypoints, RADIUS)).sum(axis=1)
    # A rotation about the sensor off the z axis: the PCA frame follows the surface normal
    # (measured: cosine min 0.94, median 0.99), the z frame does not (median 0.50).
    assert cosines["pca"].min() > 0.85 and np.median(cosines["pca"]) > 0.97
    assert np.median(cosines["z"]) < 0.8


# ---------------------------------------------------------------- matching on real scans


def mutual_inlier_ratio(feat_a, feat_b, kp_a, kp_b_in_a, threshold):
    d = ((feat_a[:, None, :] - feat_b[None, :, :]) ** 2).sum(axis=-1)
    ab, ba = d.argmin(axis=1), d.argmin(axis=0)
    mutual = np.nonzero(ba[ab] == np.arange(len(feat_a)))[0]
    errors = np.linalg.norm(kp_a[mutual] - kp_b_in_a[ab[mutual]], axis=1)
    return float((errors < threshold).mean()), len(mutual)


def test_trained_weights_match_real_scans(kitti_dataset, kitti_weights, capsys):
    cfg = KeypointConfig(voxel_size=0.25)
    down_a, kp_a = select_keypoints(read_scan(kitti_dataset, 0), cfg)
    down_b, kp_b = select_keypoints(read_scan(kitti_dataset, 2), cfg)
    kp_a, kp_b = kp_a[:500], kp_b[:500]
    b_to_a = np.linalg.inv(lidar_pose(kitti_dataset, 0)) @ lidar_pose(kitti_dataset, 2)
    kp_b_in_a = kp_b @ b_to_a[:3, :3].T + b_to_a[:3, 3]
    threshold = 2 * cfg.voxel_size

    # Random initialisations are near-constant maps, some with a dead attention pool (all-zero
    # descriptors, e.g. init_seed 0): the ablation takes the best of three.
    descriptors = {"trained": MiniSpinNetDescriptor(weights=kitti_weights, device="cpu"), "fpfh": build_descriptor("fpfh")}
    descriptors |= {f"random (init {s})": MiniSpinNetDescriptor(weights=None, device="cpu", init_seed=s) for s in range(3)}
    ratios = {}
    for label, desc in descriptors.items():
        fa = desc.compute(down_a, kp_a, cfg.patch_radius)
        fb = desc.compute(down_b, kp_b, cfg.patch_radius)
        ratios[label] = mutual_inlier_ratio(fa, fb, kp_a, kp_b_in_a, threshold)
    reachable = float((np.linalg.norm(kp_a[:, None] - kp_b_in_a[None], axis=-1).min(axis=1) < threshold).mean())
    with capsys.disabled():
        print(
            f"\nKITTI 00 frames 0/2, {len(kp_a)}/{len(kp_b)} keypoints, mutual-NN inlier ratio (inliers of matches): "
            + ", ".join(f"{k} {r:.3f} ({round(r * n)} of {n})" for k, (r, n) in ratios.items())
            + f"; keypoints with a true counterpart within {threshold} m: {reachable:.3f}"
        )
    # Measured: trained 0.132 (16 of 121), FPFH 0.078 (7 of 90), random 0.000 / 0.069 / 0.000; only
    # 7.7 % of the independently sampled keypoints have a counterpart within 0.5 m at all.
    best_random = max(r for k, (r, _) in ratios.items() if k.startswith("random"))
    assert ratios["trained"][0] > max(1.5 * best_random, 0.1)


# ---------------------------------------------------------------- CUDA


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cpu_and_cuda_agree(kitti_weights, kitti_view):
    down, keypoints = kitti_view
    results = {}
    for convention, align in (("buffer", "z"), ("rap", "pca")):
        cpu, gpu = (
            MiniSpinNetDescriptor(weights=kitti_weights, device=device, convention=convention, align=align).compute(
                down, keypoints, RADIUS
            )
            for device in ("cpu", "cuda")
        )
        results[align] = np.abs(gpu - cpu).max(axis=1)
    # Aligned to z, the patch geometry is the same IEEE arithmetic on both devices (TF32 is off
    # inside compute()); only the convolutions' summation order differs.
    assert results["z"].max() < 1e-5, results["z"].max()
    # The PCA frame comes from each device's eigensolver: a point within ~1e-7 of a cell boundary
    # may change cells, so allow rare patches to differ a little.
    assert np.mean(results["pca"] < 1e-5) > 0.9 and results["pca"].max() < 1e-2, results["pca"]
