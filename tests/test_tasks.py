"""Task suite tests, parametrised over every env id the tasks package exposes (ms_imagine.tasks.ALL_TASKS).

A new task is covered by adding its id to that list. Small cameras keep rendering cheap.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import ms_imagine  # noqa: F401  (registers the env ids)
from mani_skill.utils.geometry.rotation_conversions import matrix_to_quaternion
from ms_imagine.perception import EmptySegmentationError, observe, segment_roles
from ms_imagine.tasks import ALL_TASKS, RLBENCH_TASKS, ImagineTaskEnv, Keyframe

CAMERA_SIZE = 48
SEED = 3


@pytest.fixture(scope="module", params=ALL_TASKS)
def env(request):
    e = gym.make(request.param, obs_mode="none", control_mode="pd_joint_pos", camera_size=CAMERA_SIZE)
    yield e
    e.close()


def _state(base: ImagineTaskEnv):
    poses = {a.name: a.pose.raw_pose.clone() for a in base.scene.actors.values()}
    for name, art in base.scene.articulations.items():  # articulated task objects (the robot's qpos is below)
        if art is not base.agent.robot:
            poses[name] = torch.cat([art.pose.raw_pose, art.get_qpos()], -1).clone()
    return poses, base.agent.robot.get_qpos().clone()


def test_make_and_seeded_reset_is_reproducible(env):
    base = env.unwrapped
    assert isinstance(base, ImagineTaskEnv)
    env.reset(seed=SEED)
    poses1, q1 = _state(base)
    text1 = list(base.instruction)
    env.reset(seed=SEED + 1)
    poses_other, _ = _state(base)
    env.reset(seed=SEED)
    poses2, q2 = _state(base)
    assert text1 == base.instruction and all(isinstance(t, str) and t for t in text1)
    assert torch.equal(q1, q2)
    for k in poses1:
        assert torch.allclose(poses1[k], poses2[k]), k
    assert any(not torch.allclose(poses1[k], poses_other[k]) for k in poses1), "the seed changes nothing"


def test_cameras(env):
    """RLBench tasks: front, left_shoulder, right_shoulder, wrist; other tasks: the set they declare."""
    base = env.unwrapped
    assert set(base._sensors) == set(base.CAMERA_UIDS)
    if base.spec.id in RLBENCH_TASKS:
        assert set(base._sensors) == {"front", "left_shoulder", "right_shoulder", "wrist"}
    obs = observe(env, "rgb+depth+segmentation")
    for uid in base._sensors:
        assert obs["sensor_data"][uid]["rgb"].shape[1:3] == (CAMERA_SIZE, CAMERA_SIZE)


def _has_place(base) -> bool:
    return any(k.kind == "place" for k in base.KEYFRAMES)


def _is_link(entity) -> bool:
    from mani_skill.utils.structs import Link

    return isinstance(entity, Link)


def test_keyframes_and_roles_declared(env):
    """Every cycle (one for most tasks) runs pick, preplace, place in that order (a subset of them); roles and
    ground-truth poses exist for every cycle, and the key-frame keys are unique."""
    base = env.unwrapped
    env.reset(seed=SEED)
    kfs = base.keyframes(0)
    assert [k.cycle for k in kfs] == sorted(k.cycle for k in kfs)
    assert {k.cycle for k in kfs} == set(range(base.num_cycles))
    assert len({k.key for k in kfs}) == len(kfs)
    assert all(isinstance(k, Keyframe) and k.instruction and "{" not in k.instruction for k in kfs)
    for c in range(base.num_cycles):
        base.set_cycle(c)
        ckfs = base.cycle_keyframes(c)
        kinds = [k.kind for k in ckfs]
        assert kinds and kinds == [k for k in ("pick", "preplace", "place") if k in kinds]
        roles = base.role_entities()
        needed = {r for k in ckfs for r in k.roles if r != "gripper"}
        assert "b" in roles and needed <= set(roles) and all(roles.values())
        poses = base.keyframe_tcp_poses()
        assert set(poses) == set(kinds)
        assert all(p.raw_pose.shape == (1, 7) and torch.isfinite(p.raw_pose).all() for p in poses.values())
    env.reset(seed=SEED)
    assert base.cycle == 0


def test_role_clouds_nonempty_after_reset(env):
    env.reset(seed=SEED)
    clouds = segment_roles(observe(env, "pointcloud"), env, 0)
    for role, pc in clouds.items():
        assert pc.ndim == 2 and pc.shape[1] == 6 and pc.shape[0] > 20, (role, pc.shape)
        assert pc.dtype == np.float32 and 0 <= pc[:, 3:].min() and pc[:, 3:].max() <= 1


def test_empty_role_raises(env):
    base = env.unwrapped
    env.reset(seed=SEED)
    obj = base.moved_object
    if _is_link(obj):
        pytest.skip("role b is a link: it cannot be moved off its articulation")
    p = obj.pose.raw_pose.clone()
    p[:, :3] = torch.tensor([5.0, 5.0, -5.0])
    obj.set_pose(type(obj.pose).create(p))
    with pytest.raises(EmptySegmentationError, match="'b'"):
        segment_roles(observe(env, "pointcloud"), env, 0)
    env.reset(seed=SEED)


def test_not_solved_at_reset(env):
    for seed in (SEED, SEED + 1):
        env.reset(seed=seed)
        assert not bool(env.unwrapped.evaluate()["success"][0])


def test_success_at_goal_pose_and_not_3cm_off(env):
    base = env.unwrapped
    if not _has_place(base):
        pytest.skip("pick-only task: success needs a grasp, not a pose")
    if base.num_cycles > 1:
        pytest.skip("multi-cycle: see test_multi_cycle_success_at_goal_and_not_3cm_off")
    if _is_link(base.moved_object):
        pytest.skip("articulated: success is a joint threshold (see test_open_microwave_threshold)")
    env.reset(seed=SEED)
    # a task whose success is not a pose of the moved object (PourBall-v1: the poured ball) names the actor and pose
    state = getattr(base, "success_goal_state", None)
    obj, goal = state() if state is not None else (base.moved_object, base.object_goal_pose())
    obj.set_pose(goal)
    assert bool(base.evaluate()["success"][0]), "object at its goal pose is not a success"
    offsets = base.off_goal_offsets()
    assert offsets
    for off in offsets:
        assert np.isclose(np.linalg.norm(off), 0.03)
        p = goal.raw_pose.clone()
        p[:, :3] += torch.as_tensor(off, dtype=p.dtype)
        obj.set_pose(type(goal).create(p))
        assert not bool(base.evaluate()["success"][0]), f"3 cm off ({off}) still counts as success"
    env.reset(seed=SEED)


def test_the_preplace_options_hold_the_preplace_pose(env):
    """The preplace poses a task accepts (the execution measures its preplace_error to the nearest) include its own."""
    base = env.unwrapped
    if not _has_place(base):
        pytest.skip("pick-only task")
    env.reset(seed=SEED)
    poses, usable = base.object_preplace_options()
    assert poses.shape[:2] == usable.shape and poses.shape[0] == base.num_envs and bool(usable[0].any())
    own = base.object_preplace_pose().to_transformation_matrix()[0]
    assert min(float((T - own).abs().max()) for T, ok in zip(poses[0], usable[0]) if ok) < 1e-5


def test_a_mug_hung_from_any_of_its_preplace_options_branches_is_threaded():
    """MugTree-v1 accepts the mug on any branch: each usable preplace option's place (threaded along its branch) is a
    hang, and the options reach more than one branch."""
    env = gym.make("MugTree-v1", obs_mode="none", control_mode="pd_joint_pos", camera_size=CAMERA_SIZE)
    base = env.unwrapped
    branches = set()
    for seed in (SEED, SEED + 1):
        env.reset(seed=seed)
        _, usable = base.object_preplace_options()
        br, sd, along, tilt = (x.reshape(-1) for x in base._candidates())
        for i in usable[0].nonzero()[:, 0].tolist():
            T = base._hang_pose(br[i:i + 1], sd[i:i + 1], along[i:i + 1], tilt[i:i + 1])
            base.mug.set_pose(type(base.mug.pose).create_from_pq(T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3])))
            assert bool(base.threaded()[0]), (seed, i)
            branches.add((seed, int(br[i])))
    assert len(branches) > 2
    env.close()


def test_multi_cycle_success_at_goal_and_not_3cm_off(env):
    """Multi-cycle tasks: the moved objects set to their goals in cycle order (a later goal may sit on an earlier
    one) complete the cycles one by one (cycleK_success), success only with all; any one of them 3 cm off fails
    its cycle and the task."""
    base = env.unwrapped
    if base.num_cycles == 1:
        pytest.skip("single-cycle task")
    env.reset(seed=SEED)
    n = base.num_cycles
    goals = []
    for c in range(n):
        base.set_cycle(c)
        goals.append(base.object_goal_pose())
        base.set_moved_pose(goals[-1])
        info = base.evaluate()
        assert [bool(info[f"cycle{j + 1}_success"][0]) for j in range(n)] == [j <= c for j in range(n)], info
        assert bool(info["success"][0]) == (c == n - 1)
    for c in range(n):
        base.set_cycle(c)
        offsets = base.off_goal_offsets()
        assert offsets
        for off in offsets:
            assert np.isclose(np.linalg.norm(off), 0.03)
            p = goals[c].raw_pose.clone()
            p[:, :3] += torch.as_tensor(off, dtype=p.dtype)
            base.set_moved_pose(type(goals[c]).create(p))
            info = base.evaluate()
            assert not bool(info["success"][0]) and not bool(info[f"cycle{c + 1}_success"][0]), (c, off)
        base.set_moved_pose(goals[c])
    env.reset(seed=SEED)


def test_open_microwave_threshold():
    """OpenMicrowave-v1: success at the goal pose (via set_moved_pose) and with the handle 3 cm of arc past the
    60 deg line; not with it 3 cm short, nor closed."""
    from ms_imagine.tasks import open_microwave as om

    e = gym.make("OpenMicrowave-v1", obs_mode="none", control_mode="pd_joint_pos", camera_size=CAMERA_SIZE)
    try:
        base = e.unwrapped
        e.reset(seed=SEED)
        base.set_moved_pose(base.object_goal_pose())
        assert np.isclose(float(base.door_angle()[0]), base.GOAL_ANGLE, atol=1e-4)
        assert bool(base.evaluate()["success"][0])
        d = 0.03 / float(np.hypot(om._HANDLE[0], om._HANDLE[1]))  # 3 cm of the handle's arc, in rad
        for angle, want in ((base.SUCCESS_ANGLE + d, True), (base.SUCCESS_ANGLE - d, False), (0.0, False)):
            base.set_door_angle(angle)
            assert bool(base.evaluate()["success"][0]) == want, (angle, want)
    finally:
        e.close()


def test_the_agent_runs_every_cycle_with_oracle_policy(env):
    """Multi-cycle / screw-place tasks through KeyframeAgent with a policy that answers the ground truth: the agent
    re-observes at the start of each cycle, asks for each cycle's pick and place key-frames with that cycle's
    language, and the episode succeeds."""
    from ms_imagine.eval.agents import KeyframeAgent
    from ms_imagine.geometry import pose_to_matrix
    from ms_imagine.policies import Keyframe, KeyframePolicy

    base = env.unwrapped
    if base.num_cycles == 1 and base.EXEC_CONFIG.place_motion == "transport":
        pytest.skip("single-cycle transport task: covered by tests/test_eval.py")
    asked = []

    class Oracle(KeyframePolicy):
        def predict_pick(self, P_b, instruction):
            asked.append(("pick", instruction))
            return Keyframe("pick", pose_to_matrix(base.keyframe_tcp_poses()["pick"])[0].numpy())

        def predict_place(self, P_a, P_b, instruction, tcp, stage):
            asked.append((stage, instruction))
            return Keyframe(stage, pose_to_matrix(base.keyframe_tcp_poses()[stage])[0].numpy())

    agent = KeyframeAgent(Oracle())
    renders = []
    clouds = agent._clouds
    agent._clouds = lambda e: renders.append(base.cycle) or clouds(e)
    env.reset(seed=0)
    res = agent.run_episode(env)
    assert res.exec.failed_stage is None, res.exec.message
    assert res.exec.success, res.exec.info
    assert renders == list(range(base.num_cycles))
    assert asked == [(k.kind, k.instruction) for k in base.keyframes(0)]
