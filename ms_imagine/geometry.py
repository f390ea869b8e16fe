"""Geometry core: rigid transforms, quaternions, SO(3) sampling, rigid fits, point-cloud resampling and the
Imagination Policy action formulas.

Conventions:
- transforms are homogeneous (..., 4, 4) matrices acting on column vectors: p' = R p + t;
- quaternions are (w, x, y, z), as in SAPIEN;
- point clouds are (..., N, 3), or (..., N, C) with xyz first where colours ride along;
- every function is pure and batched over leading dims; it takes torch tensors or numpy arrays and returns the
  same kind it was given (numpy in, numpy out).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
import torch

__all__ = [
    "METRES_PER_RADIAN",
    "quat_angle",
    "make_transform",
    "split_transform",
    "invert_transform",
    "compose",
    "transform_points",
    "quat_to_matrix",
    "matrix_to_quat",
    "pose_to_matrix",
    "matrix_to_pose",
    "random_rotations",
    "so3_exp",
    "so3_log",
    "RigidFit",
    "rigid_fit",
    "DegenerateFitError",
    "voxel_downsample",
    "resample",
    "center",
    "distance_histogram",
    "pick_action",
    "place_action",
    "rotation_angle_deg",
]


def _numpy_in_numpy_out(fn):
    """Convert numpy arguments to torch and, if any were numpy, results back to numpy."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        was_numpy = False

        def conv(x):
            nonlocal was_numpy
            if isinstance(x, np.ndarray):
                was_numpy = True
                return torch.from_numpy(np.ascontiguousarray(x))
            return x

        args = tuple(conv(a) for a in args)
        kwargs = {k: conv(v) for k, v in kwargs.items()}
        out = fn(*args, **kwargs)
        if not was_numpy:
            return out
        return _to_numpy(out)

    return wrapper


def _to_numpy(out):
    if isinstance(out, torch.Tensor):
        return out.detach().cpu().numpy()
    if isinstance(out, tuple) and hasattr(out, "_fields"):
        return type(out)(*(_to_numpy(o) for o in out))
    if isinstance(out, tuple):
        return tuple(_to_numpy(o) for o in out)
    return out


# ---------------------------------------------------------------------------------------------------------------
# Homogeneous transforms


@_numpy_in_numpy_out
def make_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3), (..., 3) -> (..., 4, 4)."""
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    dtype = torch.promote_types(R.dtype, t.dtype)
    T = torch.zeros(*batch, 4, 4, dtype=dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


@_numpy_in_numpy_out
def split_transform(T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 4, 4) -> R (..., 3, 3), t (..., 3)."""
    return T[..., :3, :3].clone(), T[..., :3, 3].clone()


@_numpy_in_numpy_out
def invert_transform(T: torch.Tensor) -> torch.Tensor:
    """The true rigid inverse of (..., 4, 4): [R^T, -R^T t] (not the 4x4 transpose)."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    Rt = R.transpose(-1, -2)
    return make_transform(Rt, -(Rt @ t.unsqueeze(-1)).squeeze(-1))


@_numpy_in_numpy_out
def compose(*Ts: torch.Tensor) -> torch.Tensor:
    """compose(A, B, C) = A @ B @ C, broadcasting batch dims."""
    if not Ts:
        raise ValueError("compose needs at least one transform")
    out = Ts[0]
    for T in Ts[1:]:
        out = out @ T
    return out


@_numpy_in_numpy_out
@_numpy_in_numpy_out
def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply (..., 4, 4) to the xyz of (..., N, C) points; columns after xyz (colours) pass through."""
    xyz = points[..., :3] @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]
    if points.shape[-1] == 3:
        return xyz
    return torch.cat([xyz, points[..., 3:].expand(*xyz.shape[:-1], points.shape[-1] - 3)], dim=-1)


# ---------------------------------------------------------------------------------------------------------------
# Quaternions (wxyz) and SAPIEN poses


@_numpy_in_numpy_out
def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz, any norm > 0 -> (..., 3, 3)."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return R.reshape(*q.shape[:-1], 3, 3)


@_numpy_in_numpy_out
def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (..., 4) unit wxyz with w >= 0.

    Uses the largest of the four candidate denominators per element, so it is stable for every rotation.
    """
    m = R
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = torch.stack(
        [
            1 + trace,
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
        ],
        dim=-1,
    )
    best = cands.argmax(dim=-1, keepdim=True)
    # Each row is 4 * q_i * q for the candidate i, from the symmetric/antisymmetric parts of R.
    rows = torch.stack(
        [
            torch.stack([cands[..., 0], m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            torch.stack([m[..., 2, 1] - m[..., 1, 2], cands[..., 1], m[..., 1, 0] + m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0]], -1),
            torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1], cands[..., 2], m[..., 2, 1] + m[..., 1, 2]], -1),
            torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] + m[..., 1, 2], cands[..., 3]], -1),
        ],
        dim=-2,
    )
    q = torch.gather(rows, -2, best.unsqueeze(-1).expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def pose_to_matrix(pose) -> np.ndarray | torch.Tensor:
    """A sapien.Pose -> (4, 4) float64 numpy; a ManiSkill batched Pose (.p, .q tensors) -> (B, 4, 4) tensor."""
    p, q = pose.p, pose.q
    if isinstance(p, torch.Tensor):
        return make_transform(quat_to_matrix(q), p)
    return make_transform(quat_to_matrix(np.asarray(q, dtype=np.float64)), np.asarray(p, dtype=np.float64))


def matrix_to_pose(T):
    """(4, 4) -> sapien.Pose (wxyz). Batched (B, 4, 4) -> a list of sapien.Pose."""
    import sapien

    T = T.detach().cpu().numpy() if isinstance(T, torch.Tensor) else np.asarray(T)
    if T.ndim == 3:
        return [matrix_to_pose(Ti) for Ti in T]
    det = float(np.linalg.det(T[:3, :3].astype(np.float64)))
    if det < 0.5:  # a mirror image has no pose; its "quaternion" would be some unrelated rotation
        raise ValueError(f"matrix_to_pose: the 3x3 block is not a rotation (det {det:.3f})")
    q = matrix_to_quat(T[:3, :3].astype(np.float64))
    return sapien.Pose(p=T[:3, 3].astype(np.float32), q=q.astype(np.float32))


# ---------------------------------------------------------------------------------------------------------------
# Sampling


def random_rotations(
    n: int, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float32, device=None
) -> torch.Tensor:
    """n rotations (n, 3, 3) uniform on SO(3) (Haar measure): normalised 4-d Gaussians are uniform on S^3."""
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64, device=device)
    return quat_to_matrix(q).to(dtype)


@_numpy_in_numpy_out
def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors (axis * angle, rad) -> (..., 3, 3) rotations: the matrix exponential of [w]_x."""
    zero = torch.zeros_like(w[..., 0])
    K = torch.stack([zero, -w[..., 2], w[..., 1], w[..., 2], zero, -w[..., 0], -w[..., 1], w[..., 0], zero],
                    dim=-1).reshape(*w.shape[:-1], 3, 3)
    return torch.linalg.matrix_exp(K)


@_numpy_in_numpy_out
def so3_log(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 3) rotation vectors with angle in [0, pi] (scipy's, stable near pi)."""
    from scipy.spatial.transform import Rotation

    flat = R.detach().cpu().double().reshape(-1, 3, 3).numpy()
    w = torch.from_numpy(Rotation.from_matrix(flat).as_rotvec())
    return w.reshape(*R.shape[:-2], 3).to(R.dtype).to(R.device)


# ---------------------------------------------------------------------------------------------------------------
# Rigid fit


class DegenerateFitError(ValueError):
    """The points do not determine a rotation (fewer than 3, or all on one line)."""


class RigidFit(NamedTuple):
    R: torch.Tensor  # (..., 3, 3), det = +1
    t: torch.Tensor  # (..., 3)
    T: torch.Tensor  # (..., 4, 4): Y ~ T X
    rmse: torch.Tensor  # (...,) weighted root-mean-square residual


@_numpy_in_numpy_out
def rigid_fit(X: torch.Tensor, Y: torch.Tensor, weights: torch.Tensor | None = None, eps: float = 1e-9) -> RigidFit:
    """Weighted Kabsch/Umeyama fit without scale or reflection: argmin_{R,t} sum_i w_i |R x_i + t - y_i|^2.

    X, Y: (..., N, 3) with index correspondence; weights: (..., N) >= 0 or None.
    Raises DegenerateFitError for fewer than 3 points with weight, or collinear points.
    """
    if X.shape != Y.shape or X.shape[-1] != 3:
        raise ValueError(f"rigid_fit needs X, Y of the same shape (..., N, 3); got {tuple(X.shape)}, {tuple(Y.shape)}")
    dtype = torch.promote_types(X.dtype, Y.dtype)
    X, Y = X.to(dtype), Y.to(dtype)
    if weights is None:
        w = torch.ones(X.shape[:-1], dtype=dtype, device=X.device)
    else:
        w = weights.to(dtype).expand(X.shape[:-1])
        if (w < 0).any():
            raise ValueError("rigid_fit weights must be non-negative")
    n_eff = (w > 0).sum(-1)
    if (n_eff < 3).any():
        raise DegenerateFitError(f"rigid_fit needs at least 3 points with positive weight; got {int(n_eff.min())}")
    wsum = w.sum(-1, keepdim=True)
    wn = (w / wsum).unsqueeze(-1)  # (..., N, 1)
    mx = (wn * X).sum(-2, keepdim=True)
    my = (wn * Y).sum(-2, keepdim=True)
    Xc, Yc = X - mx, Y - my
    cov = (Xc * wn).transpose(-1, -2) @ Yc  # (..., 3, 3) = sum w x y^T
    U, S, Vh = torch.linalg.svd(cov)
    # The spread of X alone decides whether the rotation is determined: rank(X) < 2 means collinear.
    sx = torch.linalg.svdvals((Xc * wn.sqrt()).transpose(-1, -2) @ (Xc * wn.sqrt()))
    scale = sx[..., 0].clamp_min(torch.finfo(dtype).tiny)
    if (sx[..., 1] / scale < eps).any() or (sx[..., 0] <= torch.finfo(dtype).tiny).any():
        raise DegenerateFitError("rigid_fit: the source points are collinear (or coincident); rotation is undetermined")
    V = Vh.transpose(-1, -2)
    d = torch.sign(torch.linalg.det(V @ U.transpose(-1, -2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    R = V @ D @ U.transpose(-1, -2)
    t = my.squeeze(-2) - (R @ mx.squeeze(-2).unsqueeze(-1)).squeeze(-1)
    resid = ((X @ R.transpose(-1, -2) + t.unsqueeze(-2) - Y) ** 2).sum(-1)
    rmse = ((resid * w).sum(-1) / wsum.squeeze(-1)).sqrt()
    return RigidFit(R, t, make_transform(R, t), rmse)


METRES_PER_RADIAN = 0.05
"""How a turn weighs against a distance where two poses are compared as one number (1 rad counted as 5 cm)."""


def quat_angle(q1, q2) -> float | np.ndarray:
    """The angle (rad) of the rotation between unit quaternions (..., 4), either sign of either; a float for one
    pair."""
    d = np.abs(np.sum(np.asarray(q1, dtype=np.float64) * np.asarray(q2, dtype=np.float64), -1))
    out = 2 * np.arccos(np.minimum(d, 1.0))
    return float(out) if out.ndim == 0 else out


def rotation_angle_deg(R: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Geodesic angle in degrees of (..., 3, 3) rotations (e.g. R_pred @ R_true^T for an error)."""
    if isinstance(R, np.ndarray):
        c = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
        return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    c = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.rad2deg(torch.arccos(c.clamp(-1.0, 1.0)))


# ---------------------------------------------------------------------------------------------------------------
# Point-cloud resampling (unbatched: clouds differ in size before resampling)


@_numpy_in_numpy_out
def voxel_downsample(points: torch.Tensor, voxel_size: float = 0.004) -> torch.Tensor:
    """(N, C) -> (M, C): keep the first point (in input order) of every occupied voxel, so M <= #cells."""
    if points.ndim != 2 or points.shape[-1] < 3:
        raise ValueError(f"voxel_downsample needs (N, C>=3) points; got {tuple(points.shape)}")
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0; got {voxel_size}")
    if points.shape[0] == 0:
        return points
    cells = torch.floor(points[:, :3].double() / voxel_size).long()
    cells = cells - cells.min(0).values
    ext = (cells.max(0).values + 1).tolist()
    if ext[0] * ext[1] * ext[2] < 2**62:  # one int64 key per cell: a 1-D unique, ~20x faster than unique(dim=0)
        _, inverse = torch.unique((cells[:, 0] * ext[1] + cells[:, 1]) * ext[2] + cells[:, 2], return_inverse=True)
    else:
        _, inverse = torch.unique(cells, dim=0, return_inverse=True)
    n = points.shape[0]
    first = torch.full((int(inverse.max()) + 1,), n, dtype=torch.long, device=points.device)
    first.scatter_reduce_(0, inverse, torch.arange(n, device=points.device), reduce="amin")
    return points[first.sort().values]


@_numpy_in_numpy_out
def resample(points: torch.Tensor, num_points: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """(N, C) -> (num_points, C): a random subset without replacement if N >= num_points, else every point once
    plus random duplicates."""
    n = points.shape[0]
    if n == 0:
        raise ValueError("resample got an empty point cloud")
    if n >= num_points:
        idx = torch.randperm(n, generator=generator)[:num_points]
    else:
        extra = torch.randint(0, n, (num_points - n,), generator=generator)
        idx = torch.cat([torch.arange(n), extra])
    return points[idx.to(points.device)]


@_numpy_in_numpy_out
def center(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., N, C) -> (centred points, centroid (..., 3)); only xyz is shifted."""
    c = points[..., :3].mean(-2)
    out = points.clone()
    out[..., :3] = points[..., :3] - c.unsqueeze(-2)
    return out, c


@_numpy_in_numpy_out
def distance_histogram(points: torch.Tensor, bins: int = 32, max_distance: float = 0.4,
                       max_points: int = 256) -> torch.Tensor:
    """(..., N, C) -> (..., bins): the shape distribution of a cloud (Osada et al.'s D2): the share of its point pairs
    at each distance, in ``bins`` equal bins over [0, max_distance] m (farther pairs in the last). Invariant to any
    rigid motion, and in metres, so size counts; a global descriptor to rank clouds by before registering them. At
    most ``max_points`` points, evenly strided in input order (deterministic)."""
    if points.shape[-2] < 2:
        raise ValueError(f"distance_histogram needs >= 2 points; got {points.shape[-2]}")
    n = points.shape[-2]
    xyz = points[..., torch.linspace(0, n - 1, min(n, max_points)).round().long(), :3].double()
    d = torch.cdist(xyz, xyz)
    i, j = torch.triu_indices(d.shape[-1], d.shape[-1], offset=1)
    d = d[..., i, j]
    idx = (d / max_distance * bins).long().clamp(max=bins - 1)
    hist = torch.zeros(*d.shape[:-1], bins, dtype=torch.float64).scatter_add_(-1, idx, torch.ones_like(d))
    return hist / d.shape[-1]


# ---------------------------------------------------------------------------------------------------------------
# Imagination Policy actions (paper, Method)


@_numpy_in_numpy_out
def pick_action(T_b: torch.Tensor) -> torch.Tensor:
    """a_pick = T_b^-1.

    T_b (..., 4, 4) maps the observed object cloud P_b into the canonical gripper frame (object as held), so its
    inverse is the gripper pose in P_b's frame (the world frame when P_b is given in world coordinates).
    """
    return invert_transform(T_b)


@_numpy_in_numpy_out
def place_action(T_a: torch.Tensor, T_b: torch.Tensor) -> torch.Tensor:
    """a_place = T_a^-1 T_b: the rigid motion of object b in the frame P_a and P_b are observed in.

    Uses the true inverse; the authors' code transposes the 4x4, which is wrong once T_a has a translation.
    """
    return invert_transform(T_a) @ T_b
