"""MiniSpinNet (BUFFER, CVPR 2023): the paper's learned, rotation-invariant 32-d patch descriptor.

Pure PyTorch on CPU or CUDA. The module and parameter names follow the reference, so the 58
`Desc.*` entries of a BUFFER / BUFFER-X / RAP weights file load strictly after stripping the prefix.
Patch geometry (ball query, alignment, spherical voxelization) lives in `minispinnet_geometry`; the
descriptor computes with `minispinnet_folded`'s inference form of the loaded network (same function,
BatchNorm folded, channels-last).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.profiler import record_function

from .minispinnet_folded import FoldedMiniSpinNet
from .minispinnet_geometry import (
    ALIGNMENTS,
    AZIMUTH_BINS,
    ELEVATION_BINS,
    RADIAL_BINS,
    FirstKBallQuery,
    SphericalVoxelizer,
    assemble_patches,
    neighbours_per_patch,
    normalise_patches,
)

WEIGHTS_PREFIX = "Desc."
# The patch-centre convention the released weights were trained with (BUFFER's).
TRAINED_CONVENTION = "buffer"
# The weights shipped with the package: the 58 `Desc.*` tensors of BUFFER's 3DMatch-trained model
# (buffer_3dmatch_desc.pth, MIT licence in LICENSE-BUFFER beside them), as safetensors. The paper's
# descriptor, so that curation writes what the released RAP models were trained on with no download.
PACKAGED = "packaged"
PACKAGED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "minispinnet_3dmatch.safetensors"


def default_chunk_size(device: torch.device, threads: int) -> int:
    """Keypoints per batch when none is given.

    CPU, measured on the 2-core development machine (shared, so as medians of alternated rounds):
    - one thread (curation's workers): 64, the best (`python bench/descriptors.py --chunk-sizes 16 32 64 128
      --thread-counts 1 --rounds 3`: median 398 desc/s against 318-326 with 16-32 and 274 with 128; 256 is
      slower still, its activations of ~20 MB per layer leave the core's cache);
    - more threads: 256. Two threads against the previous code (which used 256 there), `--code OLD
      --threads 2`: 0.57x with 64, 0.97x with 256; each batch is a few parallel regions, and fewer of them
      wait less on a thread that another job holds off the core (load 7-8 on the 2 cores then). On that
      shared machine two threads ran at 30-170 desc/s against 250-500 for one: use one thread per process
      (as curation's workers do) where other jobs share the cores.
    CUDA: 1024, large enough to keep the device busy between the CPU's ball queries (~0.5 GB of activations).
    """
    if device.type == "cuda":
        return 1024
    return 64 if threads == 1 else 256


def _circular_azimuth_pad(x: torch.Tensor) -> torch.Tensor:
    return torch.cat([x[..., -1:], x, x[..., :1]], dim=-1)


class CylindricalConvNet(nn.Module):
    """(B, 16, 3, 7, 20) cell features -> (B, 32, 7, 20): a Conv3d collapses the 3 shells, then 3x3
    Conv2d layers on the (elevation, azimuth) cylinder. `ops` indices match the reference.

    Every convolution sees its input padded by 1 circularly in azimuth and with zeros in elevation
    (not in radius). The zeros are the convolutions' own padding, which is the same result as the
    reference's explicit zero rows without their copy of the tensor.
    """

    CHANNELS = (64, 64, 128, 128, 64, 64, 32)

    def __init__(self, in_channels: int = 16, out_channels: int = 32):
        super().__init__()
        ops: list[nn.Module] = [
            nn.Conv3d(in_channels, self.CHANNELS[0], kernel_size=3, padding=(0, 1, 0)),
            nn.BatchNorm3d(self.CHANNELS[0], affine=False),
            nn.ReLU(inplace=True),
        ]
        for c_in, c_out in zip(self.CHANNELS[:-1], self.CHANNELS[1:]):
            ops += [
                nn.Conv2d(c_in, c_out, kernel_size=3, padding=(1, 0)),
                nn.BatchNorm2d(c_out, affine=False),
                nn.ReLU(inplace=True),
            ]
        ops.append(nn.Conv2d(self.CHANNELS[-1], out_channels, kernel_size=3, padding=(1, 0)))
        self.ops = nn.ModuleList(ops)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for op in self.ops:
            if isinstance(op, nn.Conv2d) and x.dim() == 5:
                x = x.squeeze(2)  # the 3-wide Conv3d left a radius dimension of 1
            if isinstance(op, (nn.Conv2d, nn.Conv3d)):
                x = _circular_azimuth_pad(x)
            x = op(x)
        return x


class MiniSpinNet(nn.Module):
    """(3, B, 10, 420) voxelized patches (coordinate, patch, sample, cell) -> (B, 32) descriptors."""

    def __init__(self):
        super().__init__()
        self.pnt_layer = nn.Sequential(nn.Conv2d(3, 16, kernel_size=1), nn.BatchNorm2d(16), nn.ReLU(inplace=True))
        self.conv_net = CylindricalConvNet(16, 32)
        self.pool_layer = nn.Sequential(
            nn.Conv2d(32, 16, kernel_size=1),
            nn.BatchNorm2d(16),
            nn.ReLU(inplace=True),
            nn.Conv2d(16, 1, kernel_size=1),
            nn.BatchNorm2d(1),
            nn.ReLU(inplace=True),
        )

    def forward(self, samples: torch.Tensor) -> torch.Tensor:
        # The record_function labels name the stages for bench/descriptors.py's profile.
        with record_function("minispinnet.point_mlp"):
            x = self._point_mlp_max(samples)
        with record_function("minispinnet.cylindrical_convs"):
            x = x.view(x.shape[0], x.shape[1], RADIAL_BINS, ELEVATION_BINS, AZIMUTH_BINS)
            x = self.conv_net(x)
        with record_function("minispinnet.attention_pool"):
            weights = self.pool_layer(x)
            return F.normalize((x * weights).mean(dim=(2, 3)), p=2, dim=1)

    def _point_mlp_max(self, samples: torch.Tensor) -> torch.Tensor:
        """max over samples of ReLU(BN(conv1x1(sample))) -> (B, 16, 420).

        Evaluated as max (or min, for channels whose BatchNorm scale is negative) of the linear map,
        followed by BatchNorm and ReLU: both are monotone per channel, so this is the same value
        and does the normalisation on 10x fewer elements.
        """
        conv, norm, relu = self.pnt_layer
        if norm.training:
            raise RuntimeError("MiniSpinNet runs in evaluation mode only (BatchNorm running statistics)")
        _, b, s, c = samples.shape
        linear = torch.addmm(conv.bias[:, None], conv.weight.flatten(1), samples.reshape(3, -1)).view(-1, b, s, c)
        increasing = norm.weight >= 0
        extreme = torch.where(increasing[:, None, None], linear.amax(dim=2), linear.amin(dim=2))
        return relu(norm(extreme.transpose(0, 1).contiguous()[..., None]))[..., 0]


def load_minispinnet_weights(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], str]:
    """(state dict with the reference's 58 names, sha256 of the file) from a bare MiniSpinNet state
    dict or a whole BUFFER / BUFFER-X / RAP model (keys prefixed `Desc.`), saved by torch or as
    safetensors (by the `.safetensors` suffix). Keys are not checked here."""
    path = Path(path)
    try:
        data = path.read_bytes()
        if path.suffix == ".safetensors":
            from safetensors.torch import load as load_safetensors

            state = load_safetensors(data)
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a corrupt or foreign file
        raise ValueError(f"{path}: cannot read MiniSpinNet weights ({type(err).__name__}: {err})".splitlines()[0]) from err
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise ValueError(f"{path}: not a state dict of tensors (got {type(state).__name__})")
    if any(k.startswith(WEIGHTS_PREFIX) for k in state):
        state = {k[len(WEIGHTS_PREFIX):]: v for k, v in state.items() if k.startswith(WEIGHTS_PREFIX)}
    return state, hashlib.sha256(data).hexdigest()


def _load_strict(net: MiniSpinNet, state: dict[str, torch.Tensor], path: str | os.PathLike) -> None:
    expected = set(net.state_dict())
    missing, extra = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or extra:
        def show(keys):
            return ", ".join(keys[:5]) + (f" (+{len(keys) - 5} more)" if len(keys) > 5 else "")
        parts = ([f"missing {len(missing)}: {show(missing)}"] if missing else []) + (
            [f"unexpected {len(extra)}: {show(extra)}"] if extra else []
        )
        raise ValueError(f"{path}: not MiniSpinNet weights; {'; '.join(parts)}")
    wrong = [f"{k} {tuple(v.shape)} != {tuple(net.state_dict()[k].shape)}" for k, v in state.items() if v.shape != net.state_dict()[k].shape]
    if wrong:
        raise ValueError(f"{path}: MiniSpinNet weights of the wrong shape: {', '.join(wrong[:3])}")
    net.load_state_dict(state, strict=True)


@contextlib.contextmanager
def _ieee_fp32(device: torch.device):
    """Full fp32 convolutions and matrix products on CUDA: TF32 (cuDNN's default for convolutions)
    would change descriptors by ~1e-3, and curated data must not depend on the card it ran on."""
    if device.type != "cuda":
        yield
        return
    backends = (torch.backends.cudnn.conv, torch.backends.cuda.matmul)
    previous = [backend.fp32_precision for backend in backends]
    for backend in backends:
        backend.fp32_precision = "ieee"
    try:
        yield
    finally:
        for backend, value in zip(backends, previous):
            backend.fp32_precision = value


class MiniSpinNetDescriptor:
    """The `Descriptor` interface over MiniSpinNet.

    weights: "packaged" (the default: BUFFER's 3DMatch weights shipped with the package), a weights
        file (bare 58-key state dict or a whole model with `Desc.` keys), or None for a randomly
        initialised network (seeded by `init_seed`; for ablations only).
    convention: patch-centre convention, "buffer" (511 neighbours + the keypoint as centre) or "rap"
        (512 neighbours, the centre is the last one when the ball is full); None = the convention
        the released weights were trained with ("buffer").
    device: torch device; None = CUDA when available, else CPU.
    chunk_size: keypoints per batch; bounds memory. The patches do not depend on it (one shuffle
        per view); only the convolution kernels, chosen per batch size, round differently (< 1e-6).
        None: `default_chunk_size` of the device (measured there).
    align: "z" (cylinder axis = the view's z axis) or "pca" (smallest principal axis of the patch,
        facing the sensor at the view's origin).
    """

    name = "minispinnet"
    dim = 32

    def __init__(
        self,
        weights: str | os.PathLike | None = PACKAGED,
        convention: str | None = None,
        device: str | torch.device | None = None,
        chunk_size: int | None = None,
        align: str = "z",
        init_seed: int = 0,
    ):
        self.convention = TRAINED_CONVENTION if convention is None else convention
        neighbours_per_patch(self.convention)  # validates
        if align not in ALIGNMENTS:
            raise ValueError(f"unknown MiniSpinNet alignment {align!r}; expected one of {ALIGNMENTS}")
        if chunk_size is not None and int(chunk_size) < 1:
            raise ValueError(f"MiniSpinNet chunk_size must be >= 1, got {chunk_size}")
        self.align = align
        self.chunk_size = None if chunk_size is None else int(chunk_size)
        self.device = _resolve_device(device)
        self.init_seed = int(init_seed)

        self.packaged = False
        if weights is None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.init_seed)
                net = MiniSpinNet()
            self.weights_sha256 = "random"
        else:
            self.packaged = weights == PACKAGED
            if self.packaged:
                weights = PACKAGED_WEIGHTS
            net = MiniSpinNet()
            state, self.weights_sha256 = load_minispinnet_weights(weights)
            _load_strict(net, state, weights)
        self.net = net.to(self.device).eval()
        # What compute() runs: the same function, BatchNorm folded and channels-last (a snapshot of `net`).
        self.folded_net = FoldedMiniSpinNet(self.net)
        self.voxelizer = SphericalVoxelizer(self.device)

    def identity(self) -> dict:
        identity = {
            "name": self.name,
            "dim": self.dim,
            "weights_sha256": self.weights_sha256,
            "convention": self.convention,
            "patch_neighbours": neighbours_per_patch(self.convention),
            "align": self.align,
        }
        if self.weights_sha256 == "random":
            identity["init_seed"] = self.init_seed
        if self.packaged:
            identity["weights"] = f"{PACKAGED}:{PACKAGED_WEIGHTS.stem}"
        return identity

    def compute(self, points: np.ndarray, keypoints: np.ndarray, radius: float, seed: int = 0) -> np.ndarray:
        points = _as_cloud(points, "points")
        keypoints = _as_cloud(keypoints, "keypoints")
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"MiniSpinNet radius must be a positive finite number, got {radius}")
        if len(keypoints) == 0:
            return np.zeros((0, self.dim), np.float32)
        if len(points) == 0:
            raise ValueError("MiniSpinNet needs a non-empty point cloud to describe keypoints")

        # One shuffle for the whole view: the first-K ball query then samples each ball uniformly,
        # and a per-chunk shuffle would make descriptors depend on the chunk size.
        shuffled = points[np.random.default_rng(seed).permutation(len(points))]
        with record_function("minispinnet.ball_query"):
            query = FirstKBallQuery(shuffled, workers=torch.get_num_threads())
        cloud = torch.from_numpy(shuffled).to(self.device)
        centres = torch.from_numpy(keypoints).to(self.device)
        k = neighbours_per_patch(self.convention)
        chunk = self.chunk_size or default_chunk_size(self.device, torch.get_num_threads())
        # Descriptors stay on the device until the end: one device-to-host copy per view, not per batch.
        out = torch.empty((len(keypoints), self.dim), dtype=torch.float32, device=self.device)
        with torch.inference_mode(), _ieee_fp32(self.device):
            for lo in range(0, len(keypoints), chunk):
                hi = lo + chunk
                with record_function("minispinnet.ball_query"):
                    neighbours = query(keypoints[lo:hi], radius, k)
                with record_function("minispinnet.patches"):
                    idx = torch.from_numpy(neighbours).to(self.device)
                    patches = normalise_patches(assemble_patches(cloud, centres[lo:hi], idx, self.convention), radius, self.align)
                with record_function("minispinnet.voxelize"):
                    samples = self.voxelizer(patches, (idx >= 0).sum(dim=1))
                out[lo:hi] = self.folded_net(samples)
        return out.cpu().numpy()


def _resolve_device(device: str | torch.device | None) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"unknown MiniSpinNet device {device!r}; expected e.g. 'cpu', 'cuda' or 'cuda:1'") from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"MiniSpinNet device {device!r}: CUDA is not available to this torch ({torch.__version__})")
    if resolved.type not in ("cpu", "cuda"):
        raise ValueError(f"MiniSpinNet device {device!r}: only cpu and cuda are supported")
    return resolved


def _as_cloud(array: np.ndarray, what: str) -> np.ndarray:
    array = np.ascontiguousarray(array, dtype=np.float32)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"MiniSpinNet {what} must have shape (N, 3), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"MiniSpinNet {what} contain non-finite coordinates")
    return array
