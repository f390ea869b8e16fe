"""Geometry core: recover known transforms in float64, det(R) = +1, degenerate inputs, voxel downsampling,
and the exact bi-equivariance of the SVD action step (paper, Propositions 1 and 2)."""

import numpy as np
import pytest
import torch

from ms_imagine import geometry as G



@pytest.fixture(autouse=True)
def float64_default():
    """These tests run in float64; restore the default so other test modules (the simulator) are unaffected."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def _random_transforms(n, gen):
    R = G.random_rotations(n, generator=gen, dtype=torch.float64)
    t = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return G.make_transform(R, t)


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)


def test_make_split_roundtrip_and_inverse(gen):
    T = _random_transforms(8, gen)
    R, t = G.split_transform(T)
    assert torch.allclose(G.make_transform(R, t), T)
    eye = torch.eye(4, dtype=torch.float64).expand(8, 4, 4)
    assert torch.allclose(G.compose(T, G.invert_transform(T)), eye, atol=1e-12)
    assert torch.allclose(G.compose(G.invert_transform(T), T), eye, atol=1e-12)


def test_inverse_is_not_the_transpose(gen):
    T = _random_transforms(1, gen)[0]
    assert not torch.allclose(G.invert_transform(T), T.T)


def test_compose_matches_sequential_application(gen):
    A, B = _random_transforms(2, gen)
    p = torch.randn(5, 3, generator=gen)
    assert torch.allclose(G.transform_points(G.compose(A, B), p), G.transform_points(A, G.transform_points(B, p)))


def test_transform_points_keeps_colours(gen):
    T = _random_transforms(1, gen)[0]
    pts = torch.rand(6, 6, generator=gen)
    out = G.transform_points(T, pts)
    assert torch.equal(out[:, 3:], pts[:, 3:])


def test_quaternion_roundtrip(gen):
    R = G.random_rotations(500, generator=gen, dtype=torch.float64)
    q = G.matrix_to_quat(R)
    assert torch.allclose(q.norm(dim=-1), torch.ones(500))
    assert (q[:, 0] >= 0).all()
    assert torch.allclose(G.quat_to_matrix(q), R, atol=1e-12)
    # 180-degree rotations (trace = -1) are the hard case for the conversion
    for axis in torch.eye(3):
        R180 = 2 * torch.outer(axis, axis) - torch.eye(3)
        assert torch.allclose(G.quat_to_matrix(G.matrix_to_quat(R180)), R180, atol=1e-12)


def test_sapien_pose_roundtrip():
    import sapien

    pose = sapien.Pose(p=[0.1, -0.2, 0.3], q=[0.5, 0.5, -0.5, 0.5])
    T = G.pose_to_matrix(pose)
    assert isinstance(T, np.ndarray) and T.shape == (4, 4)
    back = G.matrix_to_pose(T)
    assert np.allclose(back.p, pose.p, atol=1e-6)
    assert np.allclose(back.q, pose.q, atol=1e-6) or np.allclose(back.q, -np.asarray(pose.q), atol=1e-6)
    assert np.allclose(back.to_transformation_matrix(), T, atol=1e-6)


def test_random_rotations_are_proper_and_uniform():
    R = G.random_rotations(20000, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    eye = torch.eye(3).expand_as(R)
    assert torch.allclose(R @ R.transpose(-1, -2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(20000), atol=1e-12)
    # Haar measure: E[R] = 0, and the rotation angle has density (1 - cos a) / pi, mean pi/2 + 2/pi
    assert R.mean(0).abs().max() < 0.02
    angle = torch.deg2rad(G.rotation_angle_deg(R))
    assert abs(angle.mean().item() - (np.pi / 2 + 2 / np.pi)) < 0.02


@pytest.mark.parametrize("noise", [0.0, 1e-3])
@pytest.mark.parametrize("weighted", [False, True])
def test_rigid_fit_recovers_transform(gen, noise, weighted):
    T = _random_transforms(16, gen)
    X = torch.randn(16, 100, 3, generator=gen)
    Y = G.transform_points(T, X)
    w = torch.rand(16, 100, generator=gen) if weighted else None
    if noise == 0:
        fit = G.rigid_fit(X, Y, w)
        assert torch.allclose(fit.T, T, atol=1e-5)
        assert fit.rmse.max() < 1e-10
    else:
        Yn = Y + noise * torch.randn(Y.shape, generator=gen)
        fit = G.rigid_fit(X, Yn, w)
        assert G.rotation_angle_deg(fit.R @ T[:, :3, :3].transpose(-1, -2)).max() < 0.1
        assert (fit.t - T[:, :3, 3]).norm(dim=-1).max() < 1e-3
    assert torch.allclose(torch.linalg.det(fit.R), torch.ones(16), atol=1e-12)


def test_rigid_fit_weights_ignore_outliers(gen):
    T = _random_transforms(1, gen)[0]
    X = torch.randn(50, 3, generator=gen)
    Y = G.transform_points(T, X)
    Y[:10] += 5.0  # outliers with zero weight
    w = torch.ones(50)
    w[:10] = 0
    assert torch.allclose(G.rigid_fit(X, Y, w).T, T, atol=1e-5)


def test_rigid_fit_never_reflects(gen):
    X = torch.randn(40, 3, generator=gen)
    Y = X * torch.tensor([1.0, 1.0, -1.0])  # a mirror image: best orthogonal fit is a reflection
    fit = G.rigid_fit(X, Y)
    assert torch.isclose(torch.linalg.det(fit.R), torch.tensor(1.0), atol=1e-12)


def test_rigid_fit_numpy_in_numpy_out():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(30, 3))
    R = G.random_rotations(1, generator=torch.Generator().manual_seed(3), dtype=torch.float64)[0].numpy()
    Y = X @ R.T + np.array([0.1, 0.2, 0.3])
    fit = G.rigid_fit(X, Y)
    assert isinstance(fit.R, np.ndarray)
    assert np.allclose(fit.R, R, atol=1e-5) and np.allclose(fit.t, [0.1, 0.2, 0.3], atol=1e-5)


def test_rigid_fit_degenerate_inputs():
    with pytest.raises(G.DegenerateFitError, match="at least 3"):
        G.rigid_fit(torch.randn(2, 3), torch.randn(2, 3))
    line = torch.linspace(0, 1, 20)[:, None] * torch.tensor([[1.0, 2.0, 3.0]])
    with pytest.raises(G.DegenerateFitError, match="collinear"):
        G.rigid_fit(line, line + 1)
    with pytest.raises(G.DegenerateFitError):
        G.rigid_fit(torch.ones(10, 3), torch.ones(10, 3))
    with pytest.raises(ValueError, match="same shape"):
        G.rigid_fit(torch.randn(5, 3), torch.randn(6, 3))


def test_voxel_downsample_one_point_per_cell(gen):
    pts = torch.cat([torch.rand(5000, 3, generator=gen) * 0.1, torch.rand(5000, 3, generator=gen)], dim=1)
    out = G.voxel_downsample(pts, voxel_size=0.01)
    cells = torch.floor(out[:, :3] / 0.01).long()
    assert torch.unique(cells, dim=0).shape[0] == out.shape[0]  # at most one point per cell
    assert torch.unique(torch.floor(pts[:, :3] / 0.01).long(), dim=0).shape[0] == out.shape[0]  # every cell kept
    # every kept row is an input row, colours included
    assert (out[:, None, :] == pts[None]).all(-1).any(1).all()
    # the kept point of a cell is its first one in input order, and the input order is kept
    rows = (out[:, None, :] == pts[None]).all(-1).float().argmax(1)
    first = {}
    for i, c in enumerate(map(tuple, torch.floor(pts[:, :3] / 0.01).long().tolist())):
        first.setdefault(c, i)
    assert rows.tolist() == sorted(first.values())
    # cells too many for one int64 key (a huge extent at a tiny voxel) take the slower exact path
    far = torch.tensor([[0.0, 0.0, 0.0], [1e6, 1e6, 1e6], [1e6, 1e6, 1e6], [-1e6, 0.0, 1e6]], dtype=torch.float64)
    assert torch.equal(G.voxel_downsample(far, voxel_size=1e-6), far[[0, 1, 3]])


def test_resample_and_center(gen):
    pts = torch.randn(100, 6, generator=gen)
    sub = G.resample(pts, 64, generator=gen)
    assert sub.shape == (64, 6) and torch.unique(sub, dim=0).shape[0] == 64
    dup = G.resample(pts, 150, generator=gen)
    assert dup.shape == (150, 6) and torch.unique(dup, dim=0).shape[0] == 100
    with pytest.raises(ValueError, match="empty"):
        G.resample(pts[:0], 10)
    c, centroid = G.center(pts)
    assert torch.allclose(c[:, :3].mean(0), torch.zeros(3), atol=1e-12)
    assert torch.equal(c[:, 3:], pts[:, 3:]) and torch.allclose(centroid, pts[:, :3].mean(0))


def _svd_place(Pa, Pb, Pa_hat, Pb_hat):
    return G.place_action(G.rigid_fit(Pa, Pa_hat).T, G.rigid_fit(Pb, Pb_hat).T)


def _svd_pick(Pb, Pb_hat):
    return G.pick_action(G.rigid_fit(Pb, Pb_hat).T)


def test_place_action_is_bi_equivariant(gen):
    """Same generated points: f(g_a P_a, g_b P_b) = g_a f(P_a, P_b) g_b^-1 (exact up to float error)."""
    Pa, Pb = torch.randn(200, 3, generator=gen), torch.randn(150, 3, generator=gen)
    # generated points need not be rigid images of the inputs
    Pa_hat = G.transform_points(_random_transforms(1, gen)[0], Pa) + 0.01 * torch.randn(200, 3, generator=gen)
    Pb_hat = G.transform_points(_random_transforms(1, gen)[0], Pb) + 0.01 * torch.randn(150, 3, generator=gen)
    a = _svd_place(Pa, Pb, Pa_hat, Pb_hat)
    for g_a, g_b in zip(_random_transforms(5, gen), _random_transforms(5, gen)):
        a2 = _svd_place(G.transform_points(g_a, Pa), G.transform_points(g_b, Pb), Pa_hat, Pb_hat)
        assert torch.allclose(a2, g_a @ a @ G.invert_transform(g_b), atol=1e-9)


def test_pick_action_is_equivariant(gen):
    Pb = torch.randn(150, 3, generator=gen)
    Pb_hat = G.transform_points(_random_transforms(1, gen)[0], Pb) + 0.01 * torch.randn(150, 3, generator=gen)
    a = _svd_pick(Pb, Pb_hat)
    for g_b in _random_transforms(5, gen):
        assert torch.allclose(_svd_pick(G.transform_points(g_b, Pb), Pb_hat), g_b @ a, atol=1e-9)


def test_place_action_uses_true_inverse(gen):
    T_a, T_b = _random_transforms(2, gen)
    a = G.place_action(T_a, T_b)
    assert torch.allclose(T_a @ a, T_b, atol=1e-12)
    assert not torch.allclose(a, T_a.transpose(-1, -2) @ T_b)


def test_quat_angle_is_the_rotation_between_two_quaternions_of_either_sign():
    from scipy.spatial.transform import Rotation

    a, b = Rotation.random(16, random_state=0), Rotation.random(16, random_state=1)
    want = (a.inv() * b).magnitude()
    qa, qb = a.as_quat(), b.as_quat()
    assert np.allclose(G.quat_angle(qa, qb), want, atol=1e-9)
    assert np.allclose(G.quat_angle(qa, -qb), want, atol=1e-9)  # q and -q are one rotation
    assert G.quat_angle(qa[0], qa[0]) == pytest.approx(0.0, abs=1e-6) and isinstance(G.quat_angle(qa[0], qb[0]), float)


def test_distance_histogram_is_rigid_invariant_batched_and_sees_size(gen):
    box = torch.rand(2, 300, 6, generator=gen, dtype=torch.float64) * torch.tensor([0.2, 0.1, 0.05, 1, 1, 1])
    moved = G.transform_points(_random_transforms(1, gen)[0], box)
    h = G.distance_histogram(box)
    assert h.shape == (2, 32) and torch.allclose(h.sum(-1), torch.ones(2, dtype=torch.float64))
    assert torch.allclose(G.distance_histogram(moved), h, atol=1e-12)  # the pair distances do not change
    assert torch.allclose(G.distance_histogram(box[1]), h[1])  # batched = one by one
    big = box[0].clone()
    big[:, :3] *= 2
    assert (G.distance_histogram(big) - h[0]).abs().sum() > 0.5  # twice the size: another distribution
    assert np.allclose(G.distance_histogram(box[0].numpy()), h[0].numpy())  # numpy in, numpy out
