"""Canonical frames: the PCA frame (the rotation-invariant input of the cpu config's encoders) and the rotation a
network's 6-d output stands for.

For a cloud X (N, 3) with centroid c and covariance eigenvectors e1, e2, e3 (eigenvalues descending), the frame
E = [s1 e1, s2 e2, s3 e3] with s_i = sign(sum_k ((x_k - c) . e_i)^3) (the third moment along the axis) read on
the two most skewed axes, and the third sign chosen so that det E = +1.  E turns with the cloud: E(g X) = g E(X)
for every rotation g, so the canonical coordinates (X - c) E are unchanged by rotating and translating the input.
It is well defined while the three eigenvalues are distinct and at most one axis is mirror-symmetric; near such
degeneracies (bodies of revolution, shapes with a 180 deg symmetry, very partial views) the frame can flip between
samples, which is why this is an option, not the paper's recipe.
"""

from __future__ import annotations

import torch

__all__ = ["pca_frame", "to_canonical", "SIGN_FLIPS", "flipped", "rotation_from_6d"]

# The proper sign changes of a PCA frame's axes: the frame set that frame averaging (Puny et al. 2022) runs over when
# the third-moment signs are unreliable.  Index 0 is the identity.
SIGN_FLIPS = torch.tensor([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])


def flipped(frame: torch.Tensor, index: torch.Tensor | int) -> torch.Tensor:
    """(..., 3, 3) frames with their columns' signs changed by SIGN_FLIPS[index] (still proper rotations)."""
    signs = SIGN_FLIPS.to(frame)[index]
    return frame * signs.unsqueeze(-2)


def pca_frame(xyz: torch.Tensor, weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, 3) points (optionally (B, N) weights >= 0) -> (centroid (B, 3), frame (B, 3, 3) with columns e1 e2 e3).

    Computed in float64; the frame is a proper rotation.
    """
    x = xyz.double()
    if weights is None:
        w = torch.ones(x.shape[:-1], dtype=x.dtype, device=x.device)
    else:
        w = weights.double()
    w = w / w.sum(-1, keepdim=True).clamp_min(1e-12)
    c = (w.unsqueeze(-1) * x).sum(-2)
    d = x - c.unsqueeze(-2)
    cov = (d * w.unsqueeze(-1)).transpose(-1, -2) @ d
    _, vecs = torch.linalg.eigh(cov)  # ascending eigenvalues
    vecs = vecs.flip(-1)  # descending: e1 has the largest variance
    proj = d @ vecs  # (B, N, 3)
    third = (w.unsqueeze(-1) * proj**3).sum(-2)  # (B, 3)
    # The two axes along which the cloud is most skewed (third moment / std^3) fix their signs; the remaining axis
    # follows from handedness.  A mirror-symmetric axis (third moment ~0) is then never the one whose sign is read
    # off noise, unless two of the three are (a shape with a true 180 deg symmetry).
    std = (w.unsqueeze(-1) * proj**2).sum(-2).clamp_min(1e-18).sqrt()
    skew = (third / std**3).abs()
    sign = torch.where(third >= 0, 1.0, -1.0).to(x.dtype)
    axes = vecs * sign.unsqueeze(-2)  # (B, 3, 3), columns: signed e1 e2 e3
    weakest = skew.argmin(-1)  # (B,)
    e = [axes[..., k] for k in range(3)]
    derived = [torch.linalg.cross(e[1], e[2]), torch.linalg.cross(e[2], e[0]), torch.linalg.cross(e[0], e[1])]
    pick = lambda k: torch.where((weakest == k).unsqueeze(-1), derived[k], e[k])  # noqa: E731
    e1, e2, e3 = pick(0), pick(1), pick(2)
    frame = torch.stack([e1, e2, e3], dim=-1)
    return c.to(xyz.dtype), frame.to(xyz.dtype)


def to_canonical(xyz: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) -> (B, N, 3) coordinates in the cloud's own PCA frame (invariant to rotating / translating xyz)."""
    c, frame = pca_frame(xyz)
    return (xyz - c.unsqueeze(-2)) @ frame


def rotation_from_6d(a: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) rotations: Gram-Schmidt on the two 3-vectors, the columns b1, b2, b1 x b2."""
    b1 = torch.nn.functional.normalize(a[..., :3], dim=-1)
    b2 = torch.nn.functional.normalize(a[..., 3:] - (b1 * a[..., 3:]).sum(-1, keepdim=True) * b1, dim=-1)
    return torch.stack([b1, b2, torch.linalg.cross(b1, b2)], dim=-1)
