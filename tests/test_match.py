"""Point-cloud registration (small_gicp) and the training-free match policy's action math."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ms_imagine.geometry import invert_transform, transform_points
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


def _flower(n: int = 3000) -> np.ndarray:
    """A stem with a ball at one end and a pair of leaves: a mirror image of it is itself."""
    import trimesh

    parts = [trimesh.creation.capsule(0.2, 0.004).apply_translation([0, 0, 0.1]),
             trimesh.creation.icosphere(radius=0.035).apply_translation([0, 0, 0.22]),
             trimesh.creation.box(extents=[0.003, 0.06, 0.016]).apply_translation([0, 0, 0.09])]
    pts, _ = trimesh.sample.sample_surface(trimesh.util.concatenate(parts), n, seed=3)
    return np.asarray(pts)


@pytest.mark.parametrize("seed", range(6))
def test_a_mirror_symmetric_object_is_registered_by_a_rotation_not_by_its_mirror_image(seed):
    """A reflection fits a mirror-symmetric object as well as the rotation does, so a start that is a reflection (two
    PCA frames of opposite handedness) ends as one, and the key-frame built from it is no pose: every start and every
    fit must be a rotation, and the stem must point the right way."""
    from ms_imagine.point_registration import start_rotations

    pts = _flower()
    R, t = Rotation.random(random_state=seed).as_matrix(), np.random.default_rng(seed).normal(0, 0.1, 3)
    source, target = prepare(pts), prepare(pts @ R.T + t)
    assert np.linalg.det(source.axes) == pytest.approx(1.0) and np.linalg.det(target.axes) == pytest.approx(1.0)
    assert all(np.linalg.det(S) == pytest.approx(1.0) for S in start_rotations(source, target))
    fit = register(source, target)
    assert np.linalg.det(fit.T[:3, :3]) == pytest.approx(1.0)
    stem = np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(np.clip((fit.T[:3, :3] @ stem) @ (R @ stem), -1, 1))) < 2.0
    assert fit.fit > 0.9


def test_a_mirror_image_has_no_pose():
    from ms_imagine.geometry import matrix_to_pose

    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="not a rotation"):
        matrix_to_pose(mirror)
    assert np.allclose(matrix_to_pose(np.eye(4)).q, [1, 0, 0, 0])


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
    assert len(grasp.alternatives) == 1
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


def test_a_shortlist_registers_only_the_demos_whose_shapes_are_nearest(monkeypatch):
    """--shortlist K: of the candidate demos, only the K whose clouds' distance histograms are nearest the observed
    one are registered (the others cost nothing), and the nearest in shape is the one of the observed size."""
    import ms_imagine.policy.match as match
    from ms_imagine.dataset import Sample

    def demo(scale, i):
        pb = np.concatenate([_l_shape(600) * scale, np.full((600, 3), 0.5)], 1)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec([0.3 * i, -0.2, 0.1 * i]).as_matrix()
        return Sample(pa=pb.astype(np.float32), pb=transform_points(T, pb).astype(np.float32), Ta=np.eye(4, dtype=np.float32),
                      Tb=np.eye(4, dtype=np.float32), pab=np.zeros((1200, 3), np.float32), kind="pick",
                      instruction="pick it up", env_id="Toy-v1", episode_id=i, source=f"scale {scale}")

    scales = [0.7, 1.0, 1.5, 2.0]
    policy = match.MatchPolicy([demo(s, i) for i, s in enumerate(scales)])
    registered = []
    real = match.register
    monkeypatch.setattr(match, "register", lambda a, b, **kw: registered.append(a) or real(a, b, **kw))
    observed = np.concatenate([_l_shape(500) * 1.5 + [0.3, 0.1, 0.05], np.full((500, 3), 0.5)], 1)
    best = policy.predict_pick(observed, "pick it up", candidates=4, shortlist=1)
    assert len(registered) == 1 and best.extra["demo"] == "scale 1.5" and best.alternatives == []
    two = policy.predict_pick(observed, "pick it up", candidates=4, shortlist=2)
    assert len(registered) == 2 and len(two.alternatives) == 1  # (the first one's fit was kept)
    every = policy.predict_pick(observed, "pick it up", candidates=4, shortlist=0)
    assert len(registered) == 4 and len(every.alternatives) == 3


def test_eval_match_uses_the_shipped_demos_or_needs_its_own(tmp_path):
    """--policy match registers to the demo set shipped beside the task's models, as the refinement does; a task
    that ships none needs --demos, and a --demos that is not there is refused."""
    from ms_imagine.eval import run as R
    from ms_imagine.policies import loading as L
    from ms_imagine.policies.match import MatchOptions, MatchPolicyRun
    from ms_imagine.usage import UsageError

    resolved = MatchPolicyRun.resolve(MatchOptions(), "PhoneOnBase-v1")
    assert resolved.demos == str(L.CHECKPOINT_DIR / "rlbench" / L.SHIPPED_DEMOS)
    with pytest.raises(UsageError, match="--policy match needs --demos .*PickPart-v1 ships no demo set"):
        R.main(R.make_args(env_id="PickPart-v1", policy="match", num_episodes=1, quiet=True))
    with pytest.raises(UsageError, match="--demos .*no such file"):
        R.main(R.make_args(env_id="PhoneOnBase-v1", policy="match", demos=str(tmp_path / "no.h5"), quiet=True))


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
    assert E.main(E.make_args(data=str(phone_training_set), policy="match", demos=str(phone_training_set), limit=3,
                              json=str(out))) == 0
    data = json.loads(out.read_text())
    assert {r["kind"] for r in data["samples"]} == {"pick", "preplace", "place"}
    for r in data["samples"]:
        assert r["rot_deg"] < 1.0 and r["trans_cm"] < 0.2 and r["chamfer_mm"] < 2.0, r
        assert r["fallbacks"] == 0  # (only a demo-refined imagination registers again)


def _imagination(kind, motion, fit=1.0, pose=None):
    from ms_imagine.policy.policy import Imagination

    z = np.zeros((4, 3))
    return Imagination(kind, motion if pose is None else pose, motion, z, z, z, z, np.eye(4), np.eye(4), 0.0, 0.0, 0,
                       "", extra={"fit": fit})


def _turn(axis: str, deg: float, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_euler(axis, deg, degrees=True).as_matrix(), shift
    return T


def _demo_refined(imagined, demo_candidates, fit_margin=0.15, metric="pose", average=False, near_candidates=None,
                  contact=False, calls=None):
    """A DemoRefinedPolicy over stubs: the imagination returns `imagined`, the demos `demo_candidates` (best fit
    first, as MatchPolicy ranks them), or `near_candidates` where registered near a goal (``near``); `calls`
    collects the ``near`` of each demo query."""
    from types import SimpleNamespace

    import torch

    from ms_imagine.policy.demo_refine import DemoRefinedPolicy

    def ranked(*a, near=None, **k):
        if calls is not None:
            calls.append(near)
        chosen = demo_candidates if near is None or near_candidates is None else near_candidates
        best, *rest = [_imagination(c.kind, c.motion, c.extra["fit"], c.pose) for c in chosen]
        best.alternatives = rest
        return best

    policy = SimpleNamespace(info={}, kinds=("pick", "place"), gripper={"points": _l_shape(300)},
                             tcp_in_gripper=torch.eye(4, dtype=torch.float64),
                             predict_place=lambda *a, **k: imagined, predict_pick=lambda *a, **k: imagined)
    demos = SimpleNamespace(demos=demo_candidates, tcp_in_gripper=np.eye(4), predict_place=ranked, predict_pick=ranked)
    return DemoRefinedPolicy(policy, demos, fit_margin=fit_margin, metric=metric, average=average, contact=contact)


def test_demo_refinement_takes_the_demo_nearest_the_imagination_among_the_well_fitting_ones():
    """A flipped registration that fits slightly better loses to the one the imagination agrees with; one that fits
    far worse is not a candidate, however near; the others follow as alternatives, nearest first."""
    P_b = np.concatenate([_l_shape(400), np.zeros((400, 3))], 1)
    right = _turn("z", 0, (0.10, 0.0, 0.0))
    imagined = _imagination("place", _turn("z", 4, (0.108, 0.0, 0.0)))  # centimetres and degrees off
    imagined.steps = 20  # the flow's Euler steps, which the snapped key-frame reports (a registration has none)
    flipped = _imagination("place", _turn("z", 180, (0.10, 0.0, 0.0)), fit=0.97)
    good = _imagination("place", right, fit=0.90)
    poor = _imagination("place", _turn("z", 4, (0.108, 0.0, 0.0)), fit=0.5)  # the imagination itself, badly fitted
    policy = _demo_refined(imagined, [flipped, good, poor])
    out = policy.predict_place(P_b, P_b, "put it there", np.eye(4), stage="place")
    np.testing.assert_allclose(out.motion, right)
    assert [a.extra["fit"] for a in out.alternatives] == [0.97]
    assert out.extra["imagined"] is imagined and 0 < out.extra["snap_mm"] < 20 and out.steps == 20
    strict = _demo_refined(imagined, [flipped, good, poor], fit_margin=0.0)
    assert strict.predict_place(P_b, P_b, "put it there", np.eye(4)).extra["fit"] == 0.97


def test_a_snap_far_from_the_imagination_gets_alternatives_registered_at_the_imagined_goal():
    """Every demo registered the wrong way round on a near-symmetric placement (the goal half a metre from the
    imagined one): the snap stands (the imagination may be the one that is off), and the demos registered again by
    their contact regions at the imagined goal follow as alternatives, those landing within FLIPPED of it (though
    they fit worse than a flipped one), nearest first. A snap within FLIPPED asks once; with ``contact`` there is one
    query, at the goal."""
    from ms_imagine.policy.demo_refine import FLIPPED

    P_b = np.concatenate([_l_shape(400), np.zeros((400, 3))], 1)
    goal = P_b[:, :3].mean(0) + [0.10, 0.0, 0.0]
    imagined = _imagination("place", _turn("z", 3, (0.104, 0.0, 0.0)))
    flipped = [_imagination("place", _turn("z", 180, (-0.38, 0.0, 0.0)), fit=f) for f in (0.82, 0.81)]
    right = _imagination("place", _turn("z", 0, (0.10, 0.0, 0.0)), fit=0.63)
    off = _imagination("place", _turn("z", 0, (0.13, 0.0, 0.0)), fit=0.60)
    calls: list = []
    out = _demo_refined(imagined, flipped, near_candidates=[flipped[0], off, right], calls=calls).predict_place(
        P_b, P_b, "", np.eye(4))
    np.testing.assert_allclose(out.motion, flipped[0].motion)
    assert [a.extra["fit"] for a in out.alternatives] == [0.81, 0.63, 0.60] and out.extra["fallbacks"] == 2
    assert calls[0] is None and np.linalg.norm(calls[1] - goal) < 0.005  # (the centroid of a subsample)
    out = _demo_refined(imagined, flipped, near_candidates=flipped[::-1]).predict_place(P_b, P_b, "", np.eye(4))
    assert out.extra["fallbacks"] == 0 and len(out.alternatives) == 1  # none lands near: nothing follows
    near = _imagination("place", _turn("z", 0, (0.10 + FLIPPED / 2, 0.0, 0.0)), fit=0.9)
    calls.clear()
    out = _demo_refined(imagined, [near], near_candidates=[right], calls=calls).predict_place(P_b, P_b, "", np.eye(4))
    np.testing.assert_allclose(out.motion, near.motion)
    assert calls == [None] and "fallbacks" not in out.extra and out.alternatives == []
    calls.clear()
    out = _demo_refined(imagined, flipped, near_candidates=[right], contact=True, calls=calls).predict_place(
        P_b, P_b, "", np.eye(4))
    np.testing.assert_allclose(out.motion, right.motion)
    assert len(calls) == 1 and calls[0] is not None and "fallbacks" not in out.extra


def test_demo_refinement_by_chamfer_ignores_a_spin_about_an_axis_of_symmetry():
    """metric "chamfer": on a cylinder a demo spun about its axis is as near as an unspun one (the nearer in
    translation wins), where the pose metric counts the spin."""
    import trimesh

    cyl, _ = trimesh.sample.sample_surface(trimesh.creation.cylinder(0.03, 0.2, sections=64), 600, seed=3)
    P_b = np.concatenate([cyl, np.zeros_like(cyl)], 1)
    imagined = _imagination("place", _turn("z", 0, (0.0, 0.0, 0.05)))
    spun = _imagination("place", _turn("z", 90, (0.0, 0.0, 0.051)), fit=0.95)
    shifted = _imagination("place", _turn("z", 0, (0.0, 0.0, 0.06)), fit=0.95)
    out = _demo_refined(imagined, [shifted, spun], metric="chamfer").predict_place(P_b, P_b, "", np.eye(4))
    np.testing.assert_allclose(out.motion, spun.motion)
    out = _demo_refined(imagined, [shifted, spun]).predict_place(P_b, P_b, "", np.eye(4))
    np.testing.assert_allclose(out.motion, shifted.motion)


def test_demo_refinement_by_pose_sees_a_quarter_turn_of_a_blade_about_its_length():
    """A knife-like blade (20 x 2 x 0.2 cm): a demo that puts it a quarter-turn about its length from the imagined
    pose is millimetres away in chamfer distance and 8 cm on the pose metric, which prefers one 2 cm off."""
    import trimesh

    blade, _ = trimesh.sample.sample_surface(trimesh.creation.box(extents=[0.2, 0.02, 0.002]), 800, seed=4)
    P_b = np.concatenate([blade, np.zeros_like(blade)], 1)
    imagined = _imagination("place", _turn("x", 0, (0.0, 0.0, 0.1)))
    turned = _imagination("place", _turn("x", 90, (0.0, 0.0, 0.1)), fit=0.95)
    off = _imagination("place", _turn("x", 0, (0.0, 0.0, 0.12)), fit=0.95)
    assert _demo_refined(imagined, [off, turned], metric="chamfer").predict_place(
        P_b, P_b, "", np.eye(4)).motion[1, 1] < 0.5  # the chamfer takes the turned blade
    np.testing.assert_allclose(_demo_refined(imagined, [off, turned]).predict_place(P_b, P_b, "", np.eye(4)).motion,
                               off.motion)


def test_demo_refinement_averages_the_demos_that_agree_with_the_snapped_one():
    """average=True: demos 1 deg either side of the truth average to it; a flipped fit, a far one and one outside
    the fit margin are left out; the TCP target follows the averaged motion."""
    P_b = np.concatenate([_l_shape(400), np.zeros((400, 3))], 1)
    truth = _turn("z", 0, (0.10, 0.0, 0.0))
    imagined = _imagination("place", _turn("z", 3, (0.106, 0.0, 0.0)))
    near = [_imagination("place", _turn("z", d, (0.10, 0.0, 0.0)), fit=0.9) for d in (1.0, -1.0)]
    flipped = _imagination("place", _turn("z", 180, (0.10, 0.0, 0.0)), fit=0.95)
    far = _imagination("place", _turn("z", 0, (0.13, 0.0, 0.0)), fit=0.9)
    unfit = _imagination("place", _turn("z", 1.0, (0.10, 0.0, 0.0)), fit=0.5)
    tcp = _turn("x", 180, (0.0, 0.0, 0.3))
    candidates = [flipped, *near, far, unfit]
    out = _demo_refined(imagined, candidates, average=True).predict_place(P_b, P_b, "", tcp, stage="place")
    assert out.extra["averaged"] == 2
    from ms_imagine.geometry import rotation_angle_deg

    assert rotation_angle_deg(out.motion[:3, :3] @ truth[:3, :3].T) < 0.01  # each demo alone: 1 deg
    assert np.abs(out.motion[:3, 3] - truth[:3, 3]).max() < 1e-4
    np.testing.assert_allclose(out.pose, out.motion @ tcp, atol=1e-12)
    single = _demo_refined(imagined, candidates).predict_place(P_b, P_b, "", tcp, stage="place")
    np.testing.assert_allclose(single.motion, near[0].motion)  # without: the nearest one demo, 1 deg off


def test_the_settling_of_a_grasp_turns_with_its_twin():
    """The place's correction for the grasp's settling: the demo's S for the grasp as predicted; for its 180-degree
    twin about the TCP z, the same settling seen from the turned hand (a tilt about +y becomes one about -y)."""
    from eval.agents import settle_in_hand

    grasp = _imagination("pick", np.eye(4), pose=_turn("z", 30, (0.4, 0.1, 0.02)))
    settle = _turn("y", 2.7, (0.0, 0.0, 0.002))
    grasp.extra["settle"] = settle
    np.testing.assert_allclose(settle_in_hand(grasp, grasp.pose), settle, atol=1e-12)
    twin = settle_in_hand(grasp, grasp.pose @ _turn("z", 180))
    np.testing.assert_allclose(twin, _turn("y", -2.7, (0.0, 0.0, 0.002)), atol=1e-12)
    assert settle_in_hand(_imagination("pick", np.eye(4)), np.eye(4)) is None


@pytest.mark.parametrize("truth", [0, 1])
def test_the_agent_tells_which_way_the_grasp_settled_from_one_look(truth):
    """Two demos whose grasps settled opposite ways (+-2.6 deg, +-1.9 mm, as the charger does): after the lift, one
    look at the held object (its first-frame cloud moved by the TCP and the true settling, seen from one side, with
    1 mm of noise) picks the settling that happened; a settling known from one demo only needs no look."""
    from types import SimpleNamespace

    import torch
    from mani_skill.utils.structs.pose import Pose

    from ms_imagine.eval.agents import KeyframeAgent
    from ms_imagine.geometry import matrix_to_quat

    rng = np.random.default_rng(truth)
    first = np.concatenate([_l_shape(3000) + [0.4, 0.0, 0.02], np.zeros((3000, 3))], 1)
    executed = _turn("x", 180, (0.4, 0.0, 0.05))
    now = _turn("x", 180, (0.35, 0.05, 0.30))
    settles = [_turn("x", 2.6, (0.0, 0.0019, 0.0)), _turn("x", -2.6, (0.0, -0.0019, 0.0))]
    grasps = []
    for S in settles:
        g = _imagination("pick", np.eye(4), pose=executed)
        g.extra["settle"] = S
        grasps.append(g)
    moved = transform_points(now @ settles[truth] @ invert_transform(executed), first[:, :3])
    seen = moved[moved[:, 1] < moved[:, 1].mean() + 0.01]  # one side of it
    seen = seen + rng.normal(0, 0.001, seen.shape)
    agent = KeyframeAgent(SimpleNamespace(reobserve=False, grasp_settle=True))
    looks = []
    agent._clouds = lambda env: looks.append(1) or {"b": seen}
    R = torch.as_tensor(now[:3, :3])[None]
    tcp = Pose.create_from_pq(torch.as_tensor(now[:3, 3])[None], matrix_to_quat(R))
    env = SimpleNamespace(unwrapped=SimpleNamespace(agent=SimpleNamespace(tcp=SimpleNamespace(pose=tcp))))
    np.testing.assert_allclose(agent._observed_settle(env, first, grasps, executed), settles[truth])
    assert looks == [1]
    np.testing.assert_allclose(agent._observed_settle(env, first, grasps[:1], executed), settles[0])
    assert looks == [1]


def test_eval_refine_demos_needs_the_demos(tmp_path):
    """The refinement's options belong to --refine demos, and it needs a demo set; eval and eval-poses say so the
    same way (one policy, one set of checks)."""
    from ms_imagine.eval import run as R
    from ms_imagine.policies import loading as L
    from ms_imagine.policies.imagine import ImagineOptions, ImaginePolicy
    from ms_imagine.usage import UsageError

    own = tmp_path / "own"  # a user's models, without their demos beside them
    own.mkdir()
    for kind in ("pick", "place"):
        (own / f"{kind}.pt").symlink_to(L.CHECKPOINT_DIR / "rlbench" / f"{kind}.pt")

    def resolve(**kw):
        return ImaginePolicy.resolve(ImagineOptions(**kw), "PhoneOnBase-v1")

    with pytest.raises(UsageError, match="--refine demos needs --demos"):
        resolve(checkpoint=str(own), refine="demos")
    with pytest.raises(UsageError, match="--demos is for --refine demos; this is --refine none"):
        resolve(refine="none", demos=str(tmp_path / "x.h5"))
    with pytest.raises(UsageError, match="--refine-metric is for --refine demos"):
        resolve(refine="none", refine_metric="chamfer")
    with pytest.raises(UsageError, match="--refine-average is for --refine demos"):
        resolve(checkpoint=str(own), refine="none", refine_average="on")
    with pytest.raises(UsageError, match="--refine-contact is for --refine demos"):
        resolve(refine="none", refine_contact="on")
    # the contact registration is on by default where the task says its placement varies (the mug tree's branches)
    assert resolve().refine_contact == "off" and resolve(refine_contact="on").refine_contact == "on"
    assert ImaginePolicy.resolve(ImagineOptions(), "MugTree-v1").refine_contact == "on"
    assert ImaginePolicy.resolve(ImagineOptions(refine="none"), "MugTree-v1").refine_contact == "off"
    # with --refine auto the refinement's options apply where it refines: so -e all takes them as -e ID does
    assert resolve(refine_average="on").refine_average == "on" and resolve(grasp_settle="on").grasp_settle == "on"
    unrefined = ImaginePolicy.resolve(ImagineOptions(refine_average="on", grasp_settle="on", refine_contact="on"),
                                      "PickPart-v1")
    assert unrefined.refine == "none" and unrefined.refine_average == "off" and unrefined.grasp_settle == "off"
    assert unrefined.refine_contact == "off"
    with pytest.raises(UsageError, match="--grasp-settle is for --refine demos; this is --refine none"):
        resolve(refine="none", grasp_settle="on")
    with pytest.raises(UsageError, match="--grasp-settle is for a place planned from the first observation"):
        resolve(grasp_settle="on", reobserve=True)
    # the settled grasp is on by default where the task's objects turn in the hand and its demos record how (the mug
    # tree and the charger, whose shipped demos have held poses), off elsewhere, with --reobserve and unrefined; the
    # averaged place is on where the place is tight (the charger); the tasks' own defaults stay out of the label, as
    # the contact registration's does, so `-e all` is one evaluation
    from types import SimpleNamespace

    from ms_imagine.policies.loading import demo_policy, task_defaults

    mug = ImaginePolicy.resolve(ImagineOptions(), "MugTree-v1")
    assert (mug.grasp_settle, mug.refine_average, ImaginePolicy.label(mug)) == ("on", "off", "imagine+demos")
    charger = ImaginePolicy.resolve(ImagineOptions(), "PlugChargerInPowerSupply-v1")
    assert (charger.grasp_settle, charger.refine_average, ImaginePolicy.label(charger)) == ("on", "on", "imagine+demos")
    assert ImaginePolicy.resolve(ImagineOptions(reobserve=True), "MugTree-v1").grasp_settle == "off"
    assert (resolve().grasp_settle, resolve().refine_average) == ("off", "off")
    real_robot = demo_policy("--demos", mug.demos)

    def settles(env_id, demos=real_robot, **kw):
        return task_defaults(ImagineOptions(**kw), env_id, demos).get("grasp_settle")

    assert settles("MugTree-v1") == "on" and settles("MugTree-v1", reobserve=True) == "off"
    assert settles("PlugFlower-v1") == "off"  # (the flower does not declare GRASP_SETTLES)
    assert settles("MugTree-v1", demos=SimpleNamespace(knows_settling=lambda env_id: False)) == "off"  # no held poses
    assert settles("MugTree-v1", grasp_settle="off") is None  # (forced: left as given)
    assert ImaginePolicy.resolve(ImagineOptions(refine="none"), "MugTree-v1").grasp_settle == "off"
    with pytest.raises(UsageError, match="--demos .*no such file"):
        R.main(R.make_args(env_id="PhoneOnBase-v1", refine="demos", demos=str(tmp_path / "x.h5"), quiet=True))


def test_the_match_policy_keeps_the_most_recently_used_observed_clouds(monkeypatch):
    """Observed clouds are prepared once and kept while used (an evaluation's runs replay the same episodes); past
    the bound the least recently used one goes, with its fits."""
    from ms_imagine.policy.match import MatchPolicy
    from ms_imagine.point_registration import Fit

    policy = MatchPolicy.__new__(MatchPolicy)
    policy.voxel, policy._observed, policy._fits, policy._parts, policy._shapes = 0.004, {}, {}, {}, {}
    monkeypatch.setattr(MatchPolicy, "_KEEP_OBSERVED", 2)
    clouds = [_l_shape(200) + i for i in range(3)]
    k0, k1 = policy._prepare_observed(clouds[0]), policy._prepare_observed(clouds[1])
    policy._fits = {("demo", k0): Fit(np.eye(4), 1.0, 0.0), ("demo", k1): Fit(np.eye(4), 1.0, 0.0)}
    policy._parts = {(k0, "red"): None, (k1, "red"): None}
    prepared = policy._observed[k0]
    assert policy._prepare_observed(clouds[0]) == k0 and policy._observed[k0] is prepared  # reused, now the newest
    k2 = policy._prepare_observed(clouds[2])
    assert list(policy._observed) == [k0, k2] and list(policy._fits) == [("demo", k0)]
    assert list(policy._parts) == [(k0, "red")]


def test_colour_words_name_shaded_renders_of_their_colours():
    """Each chromatic colour, shaded from 0.5 to 1.3 times its brightness and sRGB-encoded as a render stores it,
    takes its own name; maroon is not a dim red; an instruction names a colour only when it names exactly one."""
    from ms_imagine.policy.colours import COLOURS, colour_mask, named_colour

    for name, rgb in COLOURS.items():
        shades = np.clip(np.outer([0.5, 0.8, 1.0, 1.3], np.asarray(rgb) ** 2.2), 0, 1) ** (1 / 2.2)
        if name not in ("gray", "silver", "white"):  # the greys differ by less than shading does (module docstring)
            assert colour_mask(shades, name).all(), name
    assert not colour_mask([[0.55, 0.0, 0.0]], "red").any() and colour_mask([[0.9, 0.02, 0.0]], "red").all()
    assert named_colour("put the plate between the azure pillars of the dish rack") == "azure"
    assert named_colour("put the green chair on the red one") is None and named_colour("stack the wine") is None
    with pytest.raises(ValueError, match="unknown colour"):
        colour_mask([[0.0, 0.0, 0.0]], "mauve")


def _rack(slot_colours, n=6000, seed=0):
    """A dish-rack-like placement (a frame 16 x 30 cm, three slots of four pillars 10 cm apart along y) as an (n, 6)
    cloud, the frame wood-coloured and each slot's pillars in its colour (sRGB); and the slot centres."""
    import trimesh

    from ms_imagine.policy.colours import COLOURS

    parts, colours = [], []
    for x in (-0.075, 0.075):
        parts.append(trimesh.creation.box(extents=[0.01, 0.30, 0.01]).apply_translation([x, 0, 0.005]))
        colours.append((0.7, 0.6, 0.5))
    for y in (-0.145, 0.145):
        parts.append(trimesh.creation.box(extents=[0.16, 0.01, 0.01]).apply_translation([0, y, 0.005]))
        colours.append((0.7, 0.6, 0.5))
    centres = np.array([[0.0, y, 0.05] for y in (-0.1, 0.0, 0.1)])
    for (_, y, _), name in zip(centres, slot_colours):
        for x in (-0.075, 0.075):
            for dy in (-0.025, 0.025):
                parts.append(trimesh.creation.cylinder(0.005, 0.15).apply_translation([x, y + dy, 0.085]))
                colours.append(np.asarray(COLOURS[name]) ** (1 / 2.2) * 0.9)
    mesh = trimesh.util.concatenate(parts)
    face_colour = np.repeat(np.asarray(colours), [len(p.faces) for p in parts], axis=0)
    pts, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.concatenate([pts, face_colour[faces]], 1), centres


def test_the_match_policy_places_at_the_slot_of_the_colour_the_instruction_names():
    """The demo put the object above its red slot (the first); the observed rack, turned and moved, has its lime
    pillars at the third slot: the place goes there, where the whole rack's registration alone (an instruction with
    no colour) repeats the demo's first slot."""
    from ms_imagine.dataset import Sample
    from ms_imagine.policy.match import MatchPolicy

    demo_rack, centres = _rack(["red", "blue", "teal"])
    obj = np.concatenate([_l_shape(1500) * 0.5, np.full((1500, 3), 0.5)], 1)
    goal = _turn("z", 0, centres[0] + [0.0, 0.0, 0.05])  # the object's motion: from the origin to above slot 0
    pab = np.concatenate([demo_rack[:, :3], transform_points(goal, obj[:, :3])])
    W = _turn("z", 35, (0.3, -0.1, 0.0))
    observed_rack, _ = _rack(["navy", "orange", "lime"], seed=1)
    observed_rack[:, :3] = transform_points(W, observed_rack[:, :3])
    observed_obj = obj.copy()
    observed_obj[:, :3] += [0.0, 0.3, 0.0]
    for demo_text, text, slot in (("put it between the red pillars", "put it between the lime pillars", 2),
                                  ("put it in the rack", "put it in the rack", 0)):
        s = Sample(pa=demo_rack.astype(np.float32), pb=obj.astype(np.float32), Ta=np.eye(4, dtype=np.float32),
                   Tb=goal.astype(np.float32), pab=pab.astype(np.float32), kind="place", instruction=demo_text)
        im = MatchPolicy([s]).predict_place(observed_rack, observed_obj, text, np.eye(4))
        placed = transform_points(im.motion, observed_obj[:, :3]).mean(0)
        want = transform_points(W, (centres[slot] + [0.0, 0.0, 0.05])[None])[0] + obj[:, :3].mean(0)
        assert np.linalg.norm(placed - want) < 0.006, (text, placed, want)  # the slots are 10 cm apart


def test_the_settling_of_a_demo_episode_goes_with_its_grasp_and_a_set_without_it_is_flagged():
    """grasp_settling pairs each pick with its episode's preplace (held(preplace) = S @ held(pick)); the match
    policy's grasp carries it, and an evaluation with --grasp-settle warns where the demo set has none."""
    from types import SimpleNamespace

    from ms_imagine.dataset import Sample, grasp_settling
    from ms_imagine.policies.loading import settling_warnings
    from ms_imagine.policies.match import MatchOptions, MatchPolicyRun
    from ms_imagine.policy.match import MatchPolicy

    obj = np.concatenate([_l_shape(800), np.full((800, 3), 0.5)], 1).astype(np.float32)
    S = _turn("x", 2.5, (0.0, 0.002, 0.0))
    held = _turn("z", 90, (0.0, 0.0, 0.01))

    def episode(i, with_held):
        kw = lambda kind, h, k: dict(pa=obj, pb=obj, Ta=np.eye(4, dtype=np.float32), Tb=np.eye(4, dtype=np.float32),
                                     pab=np.concatenate([obj[:, :3], obj[:, :3]]), kind=kind, instruction="put it",
                                     env_id="E-v1", episode_id=i, keyframe=k,
                                     held=h.astype(np.float32) if with_held else None)
        return [Sample(**kw("pick", held, 0)), Sample(**kw("preplace", S @ held, 1)), Sample(**kw("place", held, 2))]

    samples = episode(1, True) + episode(0, True)
    settles = grasp_settling(samples)
    for s, settle in zip(samples, settles):
        assert (settle is None) == (s.kind != "pick")
        if settle is not None:
            np.testing.assert_allclose(settle, S, atol=1e-6)
    grasp = MatchPolicy(samples).predict_pick(obj, "put it")
    np.testing.assert_allclose(grasp.extra["settle"], S, atol=1e-6)
    assert settling_warnings(MatchPolicy(samples), "E-v1") == []
    assert "records no grasp settling" in settling_warnings(MatchPolicy(episode(0, False)), "E-v1")[0]
    env = SimpleNamespace(unwrapped=SimpleNamespace(spec=SimpleNamespace(id="E-v1")))
    unsettled = MatchPolicy(episode(0, False))
    assert MatchPolicyRun(unsettled, MatchOptions(grasp_settle="on")).warnings(env)  # the policy warns ...
    assert MatchPolicyRun(unsettled, MatchOptions()).warnings(env) == []  # ... only where it would settle


def _tree(branches, n=8000, seed=0):
    """A mug-tree-like placement: a post (d 2.5 x 30 cm) and capsule branches (d 1.2 cm, 9 cm out, 35 deg up) at the
    given (root height m, azimuth deg), as an (n, 3) cloud; and each branch's point at 7.5 cm out along it."""
    import trimesh

    parts = [trimesh.creation.cylinder(0.0125, 0.30).apply_translation([0, 0, 0.15])]
    holds = []
    for z, az in branches:
        d = Rotation.from_euler("ZY", [az, -35], degrees=True).apply([1.0, 0.0, 0.0])
        R = trimesh.geometry.align_vectors([0, 0, 1], d)
        parts.append(trimesh.creation.capsule(0.09, 0.006).apply_translation([0, 0, 0.045]).apply_transform(R)
                     .apply_translation([0, 0, z]))
        holds.append(np.array([0.0, 0.0, z]) + 0.075 * d)
    pts, _ = trimesh.sample.sample_surface(trimesh.util.concatenate(parts), n, seed=seed)
    return np.asarray(pts), holds


def test_a_contact_registration_meets_the_branch_the_imagination_points_at():
    """The demo hung the object on its tree's first branch; the observed tree (turned and moved) has four branches
    at other heights and turns. The whole-tree registration puts the object where the demo's branch was, which no
    branch of this tree is near; started near the imagined goal (1.5 cm off), the contact region's registration
    puts it on the observed branch there."""
    from ms_imagine.dataset import Sample
    from ms_imagine.policy.match import MatchPolicy

    demo_tree, demo_holds = _tree([(0.20, 0), (0.17, 120), (0.23, 240)])
    obj = _l_shape(1500) * 0.5
    obj -= obj.mean(0)  # so that the demo's goal puts its centroid on the hold
    goal = _turn("z", 20, demo_holds[0] - obj.mean(0))
    pab = np.concatenate([demo_tree, transform_points(goal, obj)])
    W = _turn("z", 35, (0.3, -0.1, 0.0))
    observed_tree, holds = _tree([(0.16, 10), (0.24, 100), (0.18, 190), (0.22, 280)], seed=1)
    observed_tree = transform_points(W, observed_tree)
    observed_obj = obj + [0.0, 0.3, 0.0]
    want = transform_points(W, holds[1][None])[0]  # the demo's hold, on the observed tree's second branch
    s = Sample(pa=demo_tree.astype(np.float32), pb=obj.astype(np.float32), Ta=np.eye(4, dtype=np.float32),
               Tb=goal.astype(np.float32), pab=pab.astype(np.float32), kind="place", instruction="hang it")
    policy = MatchPolicy([s])
    whole = policy.predict_place(observed_tree, observed_obj, "hang it", np.eye(4))
    assert min(np.linalg.norm(transform_points(whole.motion, observed_obj).mean(0) - transform_points(W, h[None])[0])
               for h in holds) > 0.02  # the whole tree's fit leaves the object in the air
    near = want + [0.01, -0.01, 0.005]
    im = policy.predict_place(observed_tree, observed_obj, "hang it", np.eye(4), near=near)
    placed = transform_points(im.motion, observed_obj).mean(0)
    assert np.linalg.norm(placed - want) < 0.006, (placed, want)
