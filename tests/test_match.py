"""Point-cloud registration (small_gicp) and the training-free match policy's action math."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ms_imagine.geometry import invert_transform
from ms_imagine.point_registration import prepare, register


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _l_shape(n: int = 4000) -> np.ndarray:
    """An asymmetric object (a bar, a foot and a post), so the motion is unique."""
    import trimesh

    parts = [trimesh.creation.box(extents=[0.12, 0.03, 0.02]),
             trimesh.creation.box(extents=[0.03, 0.08, 0.02]).apply_translation([0.045, 0.025, 0]),
             trimesh.creation.cylinder(0.012, 0.05).apply_translation([-0.04, 0, 0.025])]
    pts, _ = trimesh.sample.sample_surface(trimesh.util.concatenate(parts), n, seed=1)
    return np.asarray(pts)


@pytest.mark.parametrize("seed", range(5))
def test_registration_recovers_a_rigid_motion_of_a_subsampled_noisy_copy(seed):
    """Any rotation (not only yaw), 10 cm of translation, half the points, 1 mm noise: within 2 mm and 1 deg."""
    rng = np.random.default_rng(seed)
    pts = _l_shape()
    R, t = Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 0.1, 3)
    keep = rng.choice(len(pts), len(pts) // 2, replace=False)
    moved = (pts @ R.T + t)[keep] + rng.normal(0, 0.001, (len(keep), 3))
    fit = register(prepare(pts), prepare(moved))
    assert _angle_deg(fit.T[:3, :3] @ R.T) < 1.0
    assert np.linalg.norm(fit.T[:3, 3] - t) < 0.002
    assert fit.fit > 0.9 and np.linalg.det(fit.T[:3, :3]) == pytest.approx(1.0)


def test_registration_of_a_different_shape_fits_poorly():
    import trimesh

    box, _ = trimesh.sample.sample_surface(trimesh.creation.box(extents=[0.2, 0.2, 0.2]), 4000, seed=2)
    assert register(prepare(_l_shape()), prepare(np.asarray(box))).fit < 0.5


def test_a_match_on_a_training_episode_reproduces_its_keyframes(phone_training_set):
    """Observing exactly a demo's clouds, the match policy returns that demo's grasp and that demo's motion."""
    from ms_imagine.dataset import read_training_set
    from ms_imagine.policy.match import MatchPolicy

    samples, _ = read_training_set(phone_training_set)
    policy = MatchPolicy.from_training_set(phone_training_set)
    by_kind = {s.kind: s for s in samples if s.episode_id == samples[0].episode_id}
    pick = by_kind["pick"]
    grasp = policy.predict_pick(pick.pb, pick.instruction, candidates=2)
    want = invert_transform(pick.Tb.astype(np.float64)) @ policy.tcp_in_gripper
    assert np.linalg.norm(grasp.pose[:3, 3] - want[:3, 3]) < 0.002
    assert _angle_deg(grasp.pose[:3, :3] @ want[:3, :3].T) < 1.0
    assert grasp.extra["demo"] == pick.source and grasp.extra["fit"] > 0.95
    assert len(grasp.extra["alternatives"]) == 1
    tcp = np.eye(4)
    for kind in ("preplace", "place"):
        s = by_kind[kind]
        im = policy.predict_place(s.pa, s.pb, s.instruction, tcp, stage=kind)
        want = invert_transform(s.Ta.astype(np.float64)) @ s.Tb.astype(np.float64)
        assert np.linalg.norm(im.motion[:3, 3] - want[:3, 3]) < 0.002
        assert _angle_deg(im.motion[:3, :3] @ want[:3, :3].T) < 1.0
        np.testing.assert_allclose(im.pose, im.motion @ tcp)


def test_an_unseen_instruction_falls_back_to_the_demos_with_the_most_words_in_common():
    """No demo has the instruction: the candidates are the demos whose instruction is nearest in words (the same
    task with another colour), not every demo of the key-frame kind."""
    from ms_imagine.dataset import Sample
    from ms_imagine.policy.match import MatchPolicy

    cloud = np.zeros((8, 6), np.float32)

    def sample(instruction, episode):
        return Sample(pa=cloud, pb=cloud, Ta=np.eye(4, dtype=np.float32), Tb=np.eye(4, dtype=np.float32),
                      pab=np.zeros((16, 3), np.float32), kind="place", instruction=instruction, env_id="Toy-v1",
                      episode_id=episode)

    policy = MatchPolicy([sample("put the plate in the red rack", 0), sample("put the plate in the blue rack", 1),
                          sample("stack the wine bottle", 2)])
    near = policy._candidates("place", "place: put the plate in the green rack")
    assert sorted(d.sample.episode_id for d in near) == [0, 1]
    assert [d.sample.episode_id for d in policy._candidates("place", "place: put the plate in the red rack")] == [0]


def test_eval_match_needs_its_data(tmp_path):
    from ms_imagine.eval import run as R
    from ms_imagine.usage import UsageError

    with pytest.raises(UsageError, match="--policy match needs --data"):
        R.main(R.Args(env_id="PhoneOnBase-v1", policy="match", num_episodes=1, quiet=True))
    with pytest.raises(UsageError, match="--data .*no such file"):
        R.main(R.Args(env_id="PhoneOnBase-v1", policy="match", data=str(tmp_path / "no.h5"), quiet=True))


def test_icp_refinement_pulls_a_perturbed_fit_onto_the_imagined_cloud():
    """Policy(refine="icp"): a Kabsch fit 3 deg / 5 mm off is refined to within 0.5 deg / 1 mm of the motion that
    carries the observed cloud onto the imagined one."""
    from types import SimpleNamespace

    import torch

    from ms_imagine.policy.policy import Policy

    pts = _l_shape(1500)
    R, t = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix(), np.array([0.01, -0.02, 0.03])
    imagined = pts @ R.T + t
    off = Rotation.from_euler("z", 3, degrees=True).as_matrix()
    T0 = np.eye(4)
    T0[:3, :3], T0[:3, 3] = off @ R, t + 0.005
    T = Policy._refined(SimpleNamespace(refine="icp"), torch.from_numpy(pts)[None], torch.from_numpy(imagined)[None],
                        torch.from_numpy(T0)[None])[0].numpy()
    assert _angle_deg(T[:3, :3] @ R.T) < 0.5 and np.linalg.norm(T[:3, 3] - t) < 0.001
    unrefined = Policy._refined(SimpleNamespace(refine="none"), None, None, torch.from_numpy(T0)[None])[0].numpy()
    np.testing.assert_array_equal(unrefined, T0)


def test_eval_poses_scores_the_match_policy_on_its_own_demos_near_zero(phone_training_set, tmp_path):
    """The proxy's math: predicting a demo's key-frames from that demo's clouds, by registration to the same demos,
    gives (near) zero error on every key-frame kind."""
    import json

    from ms_imagine.eval import poses as E

    out = tmp_path / "poses.json"
    assert E.main(E.Args(data=str(phone_training_set), policy="match", demos=str(phone_training_set), limit=3,
                         json=str(out))) == 0
    data = json.loads(out.read_text())
    assert {r["kind"] for r in data["samples"]} == {"pick", "preplace", "place"}
    for r in data["samples"]:
        assert r["rot_deg"] < 1.0 and r["trans_cm"] < 0.2 and r["chamfer_mm"] < 2.0, r
