"""Task suite tests, parametrised over every env id the tasks package exposes (ms_imagine.tasks.ALL_TASKS).

A new task is covered by adding its id to that list. Small cameras keep rendering cheap.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import ms_imagine  # noqa: F401  (registers the env ids)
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
    return {a.name: a.pose.raw_pose.clone() for a in base.scene.actors.values()}, base.agent.robot.get_qpos().clone()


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


def test_keyframes_and_roles_declared(env):
    base = env.unwrapped
    env.reset(seed=SEED)
    kfs = base.keyframes(0)
    kinds = [k.kind for k in kfs]
    assert kinds and kinds == [k for k in ("pick", "preplace", "place") if k in kinds]
    assert all(isinstance(k, Keyframe) and k.instruction and "{" not in k.instruction for k in kfs)
    roles = base.role_entities()
    needed = {r for k in kfs for r in k.roles if r != "gripper"}
    assert "b" in roles and needed <= set(roles) and all(roles.values())
    poses = base.keyframe_tcp_poses()
    assert set(poses) == set(kinds)
    assert all(p.raw_pose.shape == (1, 7) and torch.isfinite(p.raw_pose).all() for p in poses.values())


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
    env.reset(seed=SEED)
    goal = base.object_goal_pose()
    obj = base.moved_object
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


def test_expert_solves_fixed_seed(env):
    from ms_imagine.experts import get_expert

    eid = env.unwrapped.spec.id
    res = get_expert(eid)(env, seed=0)
    assert res.failed_stage is None, res.message
    assert res.success, res.info
    steps = [res.keyframe_steps[k.kind] for k in env.unwrapped.keyframes(0)]
    assert all(a < b for a, b in zip(steps, steps[1:])) and steps[-1] <= res.elapsed_steps
