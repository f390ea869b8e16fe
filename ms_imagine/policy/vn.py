"""A learned, rotation-equivariant canonical frame (Kaba et al. 2023, with Vector-Neuron layers, Deng et al. 2021).

``VNFrame`` maps a centred cloud (B, N, 3) to a rotation R (B, 3, 3) with R(x Q^T) = Q R(x) for every rotation Q (up
to float error), so ``x @ R`` is the same whatever the cloud's orientation: an encoder fed ``x @ R`` is rotation
invariant by construction, as with the PCA frame, but the frame is learned end to end by the flow loss and moves
continuously with the points, where a PCA frame jumps (sign flips, swapped axes) on near-symmetric shapes.

Vector neurons carry a 3-vector per channel, (B, N, C, 3). A linear layer mixes channels only (a matrix on C), which
commutes with a rotation of the 3-vectors; the nonlinearity keeps each vector where its dot product with a learned
direction is positive and removes the component along that direction elsewhere (leaky); mean pooling over the points
is equivariant too. Two output vectors are orthonormalised (Gram-Schmidt) into the frame's first two columns.
"""

from __future__ import annotations

import torch
from torch import nn

from ms_imagine.frames import rotation_from_6d

__all__ = ["VNLinear", "VNLeakyReLU", "VNFrame"]

_EPS = 1e-6


class VNLinear(nn.Module):
    """(..., C_in, 3) -> (..., C_out, 3): a channel mix, the same for the three coordinates."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(c_out, c_in) / c_in ** 0.5)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return torch.einsum("oc,...ck->...ok", self.weight, v)


class VNLeakyReLU(nn.Module):
    """Each vector v with a learned direction d (a channel mix of the input): v where v.d >= 0, else v with its
    component along d removed; the output is slope * v + (1 - slope) * that."""

    def __init__(self, channels: int, slope: float = 0.2) -> None:
        super().__init__()
        self.direction = VNLinear(channels, channels)
        self.slope = slope

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        d = self.direction(v)
        dot = (v * d).sum(-1, keepdim=True)
        removed = v - (dot / ((d * d).sum(-1, keepdim=True) + _EPS)) * d
        return self.slope * v + (1 - self.slope) * torch.where(dot >= 0, v, removed)


class VNFrame(nn.Module):
    """Centred xyz (B, N, 3) -> an equivariant rotation (B, 3, 3) (see the module docstring). A PointNet of vector
    neurons: per-point layers, a mean-pooled global vector set concatenated back to every point, more per-point
    layers, mean pooling, two output vectors."""

    def __init__(self, width: int = 32) -> None:
        super().__init__()
        self.local = nn.Sequential(VNLinear(1, width), VNLeakyReLU(width), VNLinear(width, width), VNLeakyReLU(width))
        self.mixed = nn.Sequential(VNLinear(2 * width, width), VNLeakyReLU(width), VNLinear(width, width),
                                   VNLeakyReLU(width))
        self.out = VNLinear(width, 2)

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        h = self.local(xyz[:, :, None, :])  # (B, N, W, 3)
        g = h.mean(dim=1, keepdim=True).expand_as(h)
        h = self.mixed(torch.cat([h, g], dim=2))
        v = self.out(h.mean(dim=1))  # (B, 2, 3)
        return rotation_from_6d(v.reshape(v.shape[0], 6))
