"""ms_imagine.execution: the planner's collision world is consistent (arm links, attached object, obstacle points)."""

import gymnasium as gym
import numpy as np
import pytest
import sapien

import ms_imagine.tasks  # noqa: F401 - registers the envs
from ms_imagine.execution.config import ExecConfig
from ms_imagine.execution.executor import KeyframeExecutor


@pytest.fixture(scope="module")
def executor():
    env = gym.make("PutKnifeInKnifeBlock-v1", obs_mode="none", control_mode="pd_joint_pos")
    env.reset(seed=0)
    yield KeyframeExecutor(env, ExecConfig())
    env.close()


def _collisions(ex: KeyframeExecutor, world_points: np.ndarray, attach: bool) -> set:
    ex.obstacles = world_points
    ex.set_obstacles(include_moved=False)
    pl = ex.solver.planner
    hits = pl.check_for_env_collision(qpos=ex.solver._qpos(), with_point_cloud=True, use_attach=attach)
    return {c.link_name1 for c in hits} | {c.link_name2 for c in hits}


def test_attached_box_and_links_meet_world_points(executor):
    """World-frame points at a box attached 15 cm ahead of the TCP collide with it (and only with attach on), points
    at the hand collide with the hand, and points 30 cm away collide with nothing: the robot base is not at the world
    origin, so a frame mix-up (mplib 0.1.1 poses attached bodies in the base frame) fails here."""
    ex = executor
    base = ex.base
    assert np.linalg.norm(base.agent.robot.pose.sp.p) > 0.1  # the check is meaningless with the base at the origin
    tcp = base.agent.tcp.pose.sp
    local = sapien.Pose([0, 0, 0.15])
    ex.solver.planner.update_attached_box([0.05, 0.05, 0.05], np.concatenate([local.p, local.q]))
    grid = np.stack(np.meshgrid(*[np.linspace(-0.02, 0.02, 5)] * 3), -1).reshape(-1, 3)
    at_box = grid + (tcp * local).p
    assert "attached_tool" in _collisions(ex, at_box, attach=True)
    assert not _collisions(ex, at_box, attach=False)
    hand = next(link for link in base.agent.robot.get_links() if link.name == "panda_hand").pose.sp
    assert "panda_hand" in _collisions(ex, grid + hand.p, attach=True)
    assert not _collisions(ex, at_box + [0.0, 0.3, 0.0], attach=True)


def test_goals_are_world_poses(executor):
    """end_error of the current configuration against the current world TCP pose is zero; a screw 4 cm up ends there."""
    ex = executor
    tcp = ex.base.agent.tcp.pose.sp
    here = {"position": ex.solver._qpos()[None, :7]}
    ep, er = ex.solver.end_error(here, tcp)
    assert ep < 1e-4 and er < 1e-3
    up = sapien.Pose([0, 0, 0.04]) * tcp
    plan = ex.solver.plan_screw(up, False, False)
    assert plan is not None
    ep, er = ex.solver.end_error(plan, up)
    assert ep < 0.003 and er < 0.02
    ep0, _ = ex.solver.end_error(here, up)
    assert ep0 > 0.035


def test_a_path_toppra_cannot_time_is_a_planning_failure_not_an_error():
    """mplib raises RuntimeError("Fail to parameterize path") when toppra fails on a near-degenerate path; the
    executor sees a failed plan (and tries again or another pose); any other error still raises."""
    from ms_imagine.execution.backend import plan_or_failure

    def untimable(*a, **k):
        raise RuntimeError("Fail to parameterize path")

    def broken(*a, **k):
        raise RuntimeError("something else")

    assert plan_or_failure(untimable)["status"] != "Success"
    assert plan_or_failure(lambda x: {"status": "Success", "x": x}, 3) == {"status": "Success", "x": 3}
    with pytest.raises(RuntimeError, match="something else"):
        plan_or_failure(broken)


def test_toppra_warnings_of_handled_failures_stay_silent_however_many_plans(capfd):
    """mplib 0.1.1 adds a console handler to toppra's logger on every plan call, so a long run printed each of toppra's
    "cannot parametrize" warnings (a failure the executor handles) once per earlier call."""
    import logging

    import toppra.utils
    from ms_imagine.execution.backend import plan_or_failure

    def warns(*a, **k):  # what mplib's plan_* do: set toppra's logging up, then time the path
        toppra.utils.setup_logging("WARNING")
        logging.getLogger("toppra.algorithm.algorithm").warning("Fail to parametrize path")
        logging.getLogger("toppra.algorithm.algorithm").error("a real toppra error")
        return {"status": "Success"}

    for _ in range(5):
        assert plan_or_failure(warns)["status"] == "Success"
    err = capfd.readouterr().err
    assert "Fail to parametrize" not in err and err.count("a real toppra error") == 5, err
    assert len(logging.getLogger("toppra").handlers) <= 1


def test_seeded_planning_repeats_and_seeds_differ(executor):
    """Around a wall of obstacle points, RRTConnect to an IK goal (random restarts) gives the same path for the same
    solver seed and other paths for other seeds: the planner's randomness is there, and seeding controls it (mplib
    0.1.1 exposes no seed; see ms_imagine.execution.backend.seed_planning_rngs)."""
    ex = executor
    tcp = ex.base.agent.tcp.pose.sp
    goal = sapien.Pose([0, -0.3, 0]) * tcp
    gx, gz = np.meshgrid(np.linspace(tcp.p[0] - 0.3, tcp.p[0] + 0.3, 40), np.linspace(0.0, tcp.p[2] + 0.15, 30))
    ex.obstacles = np.stack([gx.ravel(), np.full(gx.size, tcp.p[1] - 0.15), gz.ravel()], 1)
    ex.set_obstacles(include_moved=False)

    def path(seed):
        ex.solver._seed, ex.solver._draws = seed, 0
        plan = ex.solver.plan_rrt(goal, True, False)
        assert plan is not None
        return plan["position"]

    first = path(1)
    np.testing.assert_array_equal(path(1), first)
    others = [path(s) for s in (2, 3)]
    assert any(p.shape != first.shape or not np.allclose(p, first) for p in others)


def test_a_straight_move_falls_back_to_a_chained_ik_line(monkeypatch):
    """Where mplib's screw integration fails, a linear_only move (pick approach, place, retreat) takes the same straight
    line by chained IK (plan_line) and ends on the target, instead of failing the stage."""
    env = gym.make("PutKnifeInKnifeBlock-v1", obs_mode="none", control_mode="pd_joint_pos")
    try:
        env.reset(seed=0)
        ex = KeyframeExecutor(env, ExecConfig())
        up = sapien.Pose([0.02, 0, 0.04]) * ex.base.agent.tcp.pose.sp
        monkeypatch.setattr(ex.solver, "plan_screw", lambda *a, **k: None)
        assert ex._move(up, collide=False, linear_only=True)
        ep, _ = ex.solver.end_error({"position": ex.solver._qpos()[None, :7]}, up)
        assert ep < 0.005
        monkeypatch.setattr(ex.solver, "plan_line", lambda *a, **k: None)
        assert not ex._move(up, collide=False, linear_only=True)
    finally:
        env.close()
