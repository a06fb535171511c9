"""The straightforward MiniSpinNet the tests compare against: the reference code's formulation of the spherical
voxelization (all 512 x 420 pairs) and of the network (Sequential point MLP, pad by concatenation, BatchNorm as
its own layer), a network with non-trivial BatchNorm statistics, and the KITTI scan reader."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from rap_model.features import minispinnet_geometry as geometry
from rap_model.features.minispinnet import MiniSpinNet

RADIUS = 5.0  # des_r = 20 * v_d for KITTI's v_d = 0.25 m


def read_scan(root, frame: int) -> np.ndarray:
    path = root / "sequences" / "00" / "velodyne" / f"{frame:06d}.bin"
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3]


def dense_voxelization(patches: torch.Tensor) -> torch.Tensor:
    """The reference's spherical voxelization, all 420 x 512 pairs, in its (B, 3, 420, 10) layout."""
    b, n, _ = patches.shape
    centres = torch.from_numpy(geometry.cell_centres().astype(np.float32))
    d = patches[:, None, :, :] - centres[None, :, None, :]
    r2 = np.float32(geometry.CELL_RADIUS) * np.float32(geometry.CELL_RADIUS)
    inside = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2] < torch.tensor(r2)
    first = torch.where(inside, torch.arange(n), n).sort(dim=-1).values[..., :10]
    source = torch.cat([patches, torch.zeros(b, 1, 3)], dim=1)
    source[:, 0] = 0  # the reference zeroes the slot of patch point 0
    samples = torch.gather(source, 1, first.reshape(b, -1, 1).expand(-1, -1, 3)).view(b, 420, 10, 3)
    angle = torch.from_numpy(-np.arange(20) * 2 * np.pi / 20).float()
    rotation = torch.zeros(20, 3, 3)
    rotation[:, 0, 0], rotation[:, 0, 1] = torch.cos(angle), -torch.sin(angle)
    rotation[:, 1, 0], rotation[:, 1, 1] = torch.sin(angle), torch.cos(angle)
    rotation[:, 2, 2] = 1
    samples = samples.view(b, 21, 20, 10, 3) @ rotation.transpose(1, 2)  # column j rotated by -j * 18 deg
    return samples.view(b, 420, 10, 3).permute(0, 3, 1, 2)


def reference_forward(net: MiniSpinNet, samples: torch.Tensor) -> torch.Tensor:
    """MiniSpinNet as the reference writes it: Sequential point MLP on (B, 3, 420, 10), pad-by-concat."""
    def pad(x):  # circular in azimuth, zeros in elevation
        x = torch.cat([x[..., -1:], x, x[..., :1]], dim=-1)
        zeros = torch.zeros(*x.shape[:-2], 1, x.shape[-1])
        return torch.cat([zeros, x, zeros], dim=-2)

    x = net.pnt_layer(samples.permute(1, 0, 3, 2).contiguous())
    x = F.max_pool2d(x, kernel_size=(1, x.shape[-1])).squeeze(3).view(x.shape[0], 16, 3, 7, 20)
    for op in net.conv_net.ops:
        if isinstance(op, torch.nn.Conv3d):
            x = F.conv3d(pad(x), op.weight, op.bias)
        elif isinstance(op, torch.nn.Conv2d):
            x = F.conv2d(pad(x.squeeze(2) if x.dim() == 5 else x), op.weight, op.bias)
        else:
            x = op(x)
    w = net.pool_layer(x)
    f = F.avg_pool2d(x * w, kernel_size=(x.shape[2], x.shape[3]))
    return F.normalize(f.view(f.shape[0], -1), p=2, dim=1)


def randomised_net(seed: int) -> MiniSpinNet:
    """A network with non-trivial BatchNorm statistics and negative scales (trained nets may have them)."""
    g = torch.Generator().manual_seed(seed)
    net = MiniSpinNet()
    with torch.no_grad():
        for module in net.modules():
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                module.running_mean.normal_(0, 0.3, generator=g)
                module.running_var.uniform_(0.5, 2.0, generator=g)
                if module.affine:
                    module.weight.normal_(0, 1, generator=g)
                    module.bias.normal_(0, 0.5, generator=g)
    return net.eval()
