"""Rigid registration of one segmented cloud onto another (small_gicp), for the training-free match policy and for
refining imagined clouds.

    src, tgt = prepare(points_a), prepare(points_b)        # (n, 3) world points -> downsampled, covariances, KdTree
    fit = register(src, tgt)                               # fit.T: (4, 4) with T @ src ~ tgt; fit.fit in [0, 1]
    fit = register_parts(src, tgt, src_part, tgt_part, fit)  # ... moved so that two marked parts coincide too

small_gicp's GICP is local: it needs a start near the answer. ``register`` is global by trying many starts, each
with the centroids aligned: the 24 proper sign / axis-order variants of a PCA-frame alignment (what a PCA frame leaves
undetermined) and a sweep of turns about the world z axis (objects on a table differ mostly by a yaw). Every start
runs a short GICP with a wide correspondence radius on the clouds at twice the voxel size; the best few are refined at
full resolution with a tight one, and the one with the largest ``fit`` wins. ``fit`` is the smaller of the two shares of points lying within ``inlier_dist`` of the other
cloud, so a small cloud matched inside a large one, or a flipped match of a near-symmetric one, scores low.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

__all__ = ["Prepared", "Fit", "prepare", "register", "register_parts", "register_yaw", "fit_share",
           "start_rotations", "yaw_rotations", "chamfer_distance"]


@dataclass(frozen=True)
class Prepared:
    """A cloud ready to register: the downsampled points (float64), small_gicp's cloud (with covariances) and KdTree,
    the centroid, the PCA axes (columns, largest variance first, right-handed), and the same at twice the voxel size
    for the global search."""

    points: np.ndarray
    cloud: object
    tree: object
    centroid: np.ndarray
    axes: np.ndarray
    coarse: "Prepared | None" = None


@dataclass(frozen=True)
class Fit:
    T: np.ndarray
    """(4, 4) float64: T @ source ~ target"""
    fit: float
    """min over the two directions of the share of points within inlier_dist of the other cloud"""
    rmse: float
    """m, root mean square distance of the source inliers to the target"""


def prepare(points: np.ndarray, voxel: float = 0.004, coarse: bool = True) -> Prepared:
    """(n, >= 3) points (xyz first) -> a Prepared cloud, downsampled on a ``voxel`` m grid."""
    import small_gicp

    xyz = np.ascontiguousarray(np.asarray(points, dtype=np.float64)[:, :3])
    if len(xyz) < 10:
        raise ValueError(f"a cloud to register needs at least 10 points; got {len(xyz)}")
    cloud, tree = small_gicp.preprocess_points(xyz, downsampling_resolution=voxel, num_neighbors=10)
    pts = np.asarray(cloud.points())[:, :3].copy()
    c = pts.mean(0)
    _, v = np.linalg.eigh(np.cov((pts - c).T))
    axes = v[:, ::-1].copy()
    axes[:, 2] *= np.sign(np.linalg.det(axes))  # a right-handed frame: the starts built from two must be rotations
    return Prepared(pts, cloud, tree, c, axes, prepare(xyz, 2 * voxel, coarse=False) if coarse else None)


def _proper_signed_permutations() -> list[np.ndarray]:
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[range(3), perm] = signs
            if np.linalg.det(M) > 0:
                out.append(M)
    return out


_SIGNED_PERMUTATIONS = _proper_signed_permutations()  # the 24 rotations of the cube


def start_rotations(source: Prepared, target: Prepared, yaw_steps: int = 12) -> list[np.ndarray]:
    """(3, 3) rotations to start from: the PCA-frame alignments (target axes M source axes^T for the 24 proper
    signed permutations M) and ``yaw_steps`` turns about the world z axis."""
    return [target.axes @ M @ source.axes.T for M in _SIGNED_PERMUTATIONS] + yaw_rotations(yaw_steps)


def yaw_rotations(steps: int, first: float = 0.0) -> list[np.ndarray]:
    """``steps`` (3, 3) turns about the world z axis, evenly spaced from ``first`` (rad)."""
    out = []
    for a in first + np.arange(steps) * 2 * np.pi / steps:
        c, s = np.cos(a), np.sin(a)
        out.append(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))
    return out


def fit_share(T: np.ndarray, source: Prepared, target: Prepared, inlier_dist: float,
              part: bool = False) -> tuple[float, float]:
    """(fit, rmse) of ``T @ source`` against ``target`` (see Fit); ``part``: the source is a part of the target's
    scene (a crop), so the fit is the share of the source's points near the target alone."""
    moved = source.points @ T[:3, :3].T + T[:3, 3]
    _, d_st = target.tree.batch_nearest_neighbor_search(moved)
    d_st = np.sqrt(np.asarray(d_st, dtype=np.float64))
    inl = d_st <= inlier_dist
    fit = float(inl.mean())
    if not part:
        back = (target.points - T[:3, 3]) @ T[:3, :3]  # T^-1 @ target
        _, d_ts = source.tree.batch_nearest_neighbor_search(back)
        fit = min(fit, float((np.sqrt(np.asarray(d_ts, dtype=np.float64)) <= inlier_dist).mean()))
    rmse = float(np.sqrt(np.mean(d_st[inl] ** 2))) if inl.any() else float("inf")
    return fit, rmse


def _gicp(source: Prepared, target: Prepared, T0: np.ndarray, radius: float, iterations: int) -> np.ndarray:
    import small_gicp

    r = small_gicp.align(target.cloud, source.cloud, target.tree, init_T_target_source=T0, registration_type="GICP",
                         max_correspondence_distance=radius, max_iterations=iterations)
    return np.asarray(r.T_target_source, dtype=np.float64)


def _yaw_step(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The (4, 4) turn about the z axis and translation that best moves the (n, 3) points ``src`` onto their matches
    ``dst`` in least squares (the 2-D Procrustes solution in xy; z by the mean offset)."""
    cs, cd = src.mean(0), dst.mean(0)
    a, b = src[:, :2] - cs[:2], dst[:, :2] - cd[:2]
    (R,) = yaw_rotations(1, np.arctan2((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum(), (a * b).sum()))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, cd - R @ cs
    return T


def register_yaw(source: Prepared, target: Prepared, T0: np.ndarray, *, inlier_dist: float = 0.005,
                 coarse_radius: float = 0.03, iterations: int = 30, part: bool = False) -> Fit:
    """The rigid T with T @ source ~ target that differs from ``T0`` by a turn about the world z axis and a
    translation only (point-to-point ICP in those 4 degrees of freedom, its correspondence radius shrinking from
    ``coarse_radius`` to 2 ``inlier_dist``): for clouds that both stand on the table, where a part that is symmetric
    about its own axis (a branch, a peg) leaves that roll to a 6-DoF fit. ``part`` as in fit_share."""
    T = np.asarray(T0, dtype=np.float64).copy()
    for radius in np.geomspace(coarse_radius, 2 * inlier_dist, iterations):
        moved = source.points @ T[:3, :3].T + T[:3, 3]
        found, d2 = target.tree.batch_nearest_neighbor_search(moved)
        near = np.sqrt(np.asarray(d2, dtype=np.float64)) <= radius
        if near.sum() < 3:
            break
        T = _yaw_step(moved[near], target.points[np.asarray(found)[near]]) @ T
    fit, rmse = fit_share(T, source, target, inlier_dist, part)
    return Fit(T, fit, rmse)


def register(source: Prepared, target: Prepared, *, inlier_dist: float = 0.005, coarse_radius: float = 0.03,
             refine: int = 3, yaw_steps: int = 12, starts: list[np.ndarray] | None = None) -> Fit:
    """The rigid T with T @ source ~ target (see the module docstring). ``starts``: (4, 4) starting transforms to
    use instead of the global search (e.g. a prediction to refine)."""
    if starts is None:
        starts = []
        for R in start_rotations(source, target, yaw_steps):
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = target.centroid - R @ source.centroid
            starts.append(T)
    cs, ct = source.coarse or source, target.coarse or target
    coarse = []
    for T0 in starts:
        T = _gicp(cs, ct, np.asarray(T0, dtype=np.float64), coarse_radius, 15)
        coarse.append((fit_share(T, cs, ct, 2 * inlier_dist)[0], T))
    coarse.sort(key=lambda x: -x[0])
    best = None
    for _, T in coarse[:refine]:
        T = _gicp(source, target, T, 2 * inlier_dist, 30)
        fit, rmse = fit_share(T, source, target, inlier_dist)
        if best is None or (fit, -rmse) > (best.fit, -best.rmse):
            best = Fit(T, fit, rmse)
    return best


def register_parts(source: Prepared, target: Prepared, source_part: Prepared, target_part: Prepared, fit: Fit, *,
                   inlier_dist: float = 0.005) -> Fit:
    """``fit`` (a registration of source onto target) moved so that two marked parts coincide as well: the points of
    the colour an instruction names, on a placement whose parts repeat (the dish rack's slots), which a registration
    of the whole cloud aligns to the wrong repeat as readily as to the right one.

    From ``fit`` translated so that the parts' centroids coincide (a view sees a part's near side, so this is
    centimetres off), three local GICPs settle into the repeat there: on the whole clouds with a tight radius; with a
    wide one first; on the parts first. The original fit competes with them, and the one with the largest sum of the
    parts' inlier share and the whole clouds' fit wins (its ``fit`` and ``rmse`` are the whole clouds')."""
    T0 = fit.T.copy()
    T0[:3, 3] += target_part.centroid - (fit.T[:3, :3] @ source_part.centroid + fit.T[:3, 3])
    tight = 2 * inlier_dist
    candidates = [fit.T,
                  _gicp(source, target, T0, tight, 30),
                  _gicp(source, target, _gicp(source, target, T0, 4 * tight, 30), tight, 30),
                  _gicp(source, target, _gicp(source_part, target_part, T0, 3 * tight, 30), tight, 30)]
    best, best_score = fit, -1.0
    for T in candidates:
        whole, rmse = fit_share(T, source, target, inlier_dist)
        score = fit_share(T, source_part, target_part, tight)[0] + whole
        if score > best_score:
            best, best_score = Fit(T, whole, rmse), score
    return best


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """The symmetric chamfer distance (m) of two (n, 3) point sets: the mean of the two mean nearest-neighbour
    distances (a spin of a body of revolution about its axis costs nothing)."""
    from scipy.spatial import cKDTree

    return float((cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2)
