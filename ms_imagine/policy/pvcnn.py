"""Point-voxel CNN (Liu et al. 2019) in pure PyTorch: no custom kernels.

- `voxelize`: per cloud, centre the coordinates, scale them into [0, r - 1]^3 by 1 / (2 max|x| + eps), round, and
  average the point features of each cell (scatter_add of features and of counts);
- `devoxelize`: trilinear interpolation of the grid at every point's continuous coordinate (F.grid_sample with
  align_corners=True; grid_sample's last axis is ordered (z, y, x) for a [B, C, X, Y, Z] volume);
- `PVConv`: voxel branch (Conv3d, GroupNorm, Swish, dropout, Conv3d, GroupNorm, Swish, squeeze-excitation) read back
  at the points, plus a point branch (shared per-point Linear, GroupNorm, Swish); the two are summed.

Layouts: features (B, C, N), coordinates (B, N, 3).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["voxelize", "devoxelize", "group_norm", "SE3d", "PVConv", "PVCNNEncoder"]


def group_norm(channels: int, groups: int = 8) -> nn.GroupNorm:
    """GroupNorm with `groups` groups where they divide the channels, else one group."""
    return nn.GroupNorm(groups if channels % groups == 0 else 1, channels)


def voxelize(features: torch.Tensor, coords: torch.Tensor, resolution: int, eps: float = 1e-6
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """Average point features into a voxel grid.

    features (B, C, N), coords (B, N, 3) -> (grid (B, C, r, r, r) indexed [x, y, z], norm_coords (B, N, 3) in
    [0, r - 1], continuous).  The normalisation is per cloud: it adapts to the cloud's extent.
    """
    B, C, N = features.shape
    r = resolution
    with torch.no_grad():
        c = coords.detach() - coords.detach().mean(dim=1, keepdim=True)
        scale = 2.0 * c.norm(dim=-1).amax(dim=1).clamp_min(eps) + eps  # (B,)
        norm = ((c / scale[:, None, None]) + 0.5) * r
        norm = norm.clamp(0, r - 1)
        idx = torch.round(norm).long()
        flat = (idx[..., 0] * r + idx[..., 1]) * r + idx[..., 2]  # (B, N)
        counts = torch.zeros(B, 1, r**3, dtype=features.dtype, device=features.device)
        counts.scatter_add_(2, flat.unsqueeze(1), torch.ones(B, 1, N, dtype=features.dtype, device=features.device))
    grid = torch.zeros(B, C, r**3, dtype=features.dtype, device=features.device)
    grid = grid.scatter_add(2, flat.unsqueeze(1).expand(B, C, N), features)
    grid = grid / counts.clamp_min(1.0)
    return grid.view(B, C, r, r, r), norm


def devoxelize(grid: torch.Tensor, norm_coords: torch.Tensor) -> torch.Tensor:
    """Trilinear read-out: grid (B, C, r, r, r) [x, y, z], norm_coords (B, N, 3) in [0, r - 1] -> (B, C, N)."""
    r = grid.shape[-1]
    g = norm_coords / (r - 1) * 2.0 - 1.0  # [-1, 1]; align_corners=True puts -1 / 1 on the end voxels' centres
    g = g[..., [2, 1, 0]]  # grid_sample's (x, y, z) index (W, H, D) = our (z, y, x)
    out = F.grid_sample(grid, g[:, :, None, None, :].to(grid.dtype), mode="bilinear", padding_mode="border",
                        align_corners=True)
    return out[:, :, :, 0, 0]


class SE3d(nn.Module):
    """Squeeze-and-excitation over a voxel grid's channels."""

    def __init__(self, channels: int, reduction: int = 8) -> None:
        super().__init__()
        hidden = max(channels // reduction, 4)
        self.fc = nn.Sequential(nn.Linear(channels, hidden), nn.SiLU(), nn.Linear(hidden, channels), nn.Sigmoid())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.fc(x.mean(dim=(2, 3, 4)))
        return x * w[:, :, None, None, None]


class PVConv(nn.Module):
    """Point-voxel convolution: (features (B, C_in, N), coords (B, N, 3)) -> (B, C_out, N)."""

    def __init__(self, in_channels: int, out_channels: int, resolution: int, kernel_size: int = 3,
                 dropout: float = 0.0, with_se: bool = True) -> None:
        super().__init__()
        self.resolution = resolution
        pad = kernel_size // 2
        layers: list[nn.Module] = [
            nn.Conv3d(in_channels, out_channels, kernel_size, padding=pad),
            group_norm(out_channels),
            nn.SiLU(),
        ]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        layers += [nn.Conv3d(out_channels, out_channels, kernel_size, padding=pad), group_norm(out_channels), nn.SiLU()]
        if with_se:
            layers.append(SE3d(out_channels))
        self.voxel = nn.Sequential(*layers)
        self.point = nn.Sequential(nn.Conv1d(in_channels, out_channels, 1), group_norm(out_channels), nn.SiLU())

    def forward(self, features: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        grid, norm = voxelize(features, coords, self.resolution)
        return devoxelize(self.voxel(grid), norm) + self.point(features)


class PVCNNEncoder(nn.Module):
    """PVCNN segmentation-style per-point encoder.

    A stack of PVConv blocks; the outputs of all blocks plus a max-pooled global feature are concatenated at every
    point and mapped to `out_dim` by a shared MLP.  (points (B, N, C_in), coords (B, N, 3)) -> (B, N, out_dim).
    """

    def __init__(self, in_channels: int, channels: tuple[int, ...], resolutions: tuple[int, ...], global_dim: int,
                 out_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        blocks = []
        prev = in_channels
        for c, r in zip(channels, resolutions):
            blocks.append(PVConv(prev, c, r, dropout=dropout))
            prev = c
        self.blocks = nn.ModuleList(blocks)
        total = sum(channels)
        self.global_mlp = nn.Sequential(nn.Conv1d(total, global_dim, 1), group_norm(global_dim), nn.SiLU())
        head = max(out_dim * 2, 128)
        self.head = nn.Sequential(
            nn.Conv1d(total + global_dim, head, 1), group_norm(head), nn.SiLU(),
            nn.Conv1d(head, out_dim, 1),
        )

    def forward(self, points: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        h = points.transpose(1, 2)
        outs = []
        for block in self.blocks:
            h = block(h, coords)
            outs.append(h)
        cat = torch.cat(outs, dim=1)
        g = self.global_mlp(cat).amax(dim=2, keepdim=True)
        out = self.head(torch.cat([cat, g.expand(-1, -1, cat.shape[2])], dim=1))
        return out.transpose(1, 2)
