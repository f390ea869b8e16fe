"""The mplib backend of the execution layer: ManiSkill's Panda motion-planning solver, seeded, silenced, and planning
in the robot-base frame.

Planning frame: mplib plans in the ROBOT-BASE frame. mplib 0.1.1, given a robot base pose (as ManiSkill's Panda solver
passes it), poses the arm links in the world frame but an attached body in the base frame, so a held object never
meets world-frame obstacles (checked: points at the attached box collide only when given in base coordinates).
``PandaPlanner`` therefore sets mplib's base pose to the identity and converts every goal (``to_base``) and every
obstacle point (``points_to_base``) from the world frame; joint paths are frame-free. Callers pass world poses.

Reproducibility: RRTConnect (OMPL) and mplib's IK restarts (pinocchio's random configurations, libc ``rand()``) are
random, and mplib 0.1.1 seeds neither. ``seed_planning_rngs`` seeds both, and the planner reseeds them before every
sampling call from its seed and a call counter, so a seeded episode in a fresh process plans the same every run (as
long as an RRT search ends before OMPL's wall-time limit, the usual case; earlier episodes in the same scene can still
change its physics by rounding).
"""

from __future__ import annotations

import contextlib
import io
import logging
import time
from typing import Callable, Optional

import numpy as np
import sapien

from mani_skill.examples.motionplanning.panda.motionplanner import PandaArmMotionPlanningSolver

from ms_imagine.geometry import quat_angle

from .config import ExecConfig

__all__ = ["PandaPlanner", "quiet", "seed_planning_rngs", "plan_or_failure"]


@contextlib.contextmanager
def quiet():
    """Silence stdout / stderr at the file-descriptor level (OMPL and mplib print from C++), falling back to
    Python-level redirection where the streams are not real files."""
    import os
    import sys

    try:
        fds = [sys.stdout.fileno(), sys.stderr.fileno()]
    except (AttributeError, OSError, ValueError):
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            yield
        return
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(fd) for fd in fds]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            os.dup2(null, fd)
        yield
    finally:
        for fd, sv in zip(fds, saved):
            os.dup2(sv, fd)
            os.close(sv)
        os.close(null)


_SEEDERS = None  # (libc srand, ompl::RNG::setSeed or None), found on first use


def seed_planning_rngs(seed: int) -> bool:
    """Seed OMPL's RNG seed generator (every sampler created after this draws from it) and libc's ``rand()`` (pinocchio's
    random configurations). Returns False where OMPL's library is not found (planning then stays unseeded)."""
    import ctypes
    import glob
    import os

    global _SEEDERS
    if _SEEDERS is None:
        import mplib

        libs = glob.glob(os.path.join(os.path.dirname(mplib.__file__), os.pardir, "mplib.libs", "libompl*.so*"))
        try:
            ompl = getattr(ctypes.CDLL(libs[0]), "_ZN4ompl3RNG7setSeedEm")  # ompl::RNG::setSeed(unsigned long)
            ompl.argtypes, ompl.restype = [ctypes.c_ulong], None
        except (IndexError, OSError, AttributeError):
            ompl = None
        _SEEDERS = (ctypes.CDLL(None).srand, ompl)
    srand, ompl = _SEEDERS
    seed = int(seed) % (2**31 - 1) + 1  # OMPL ignores 0
    srand(seed)
    if ompl is None:
        return False
    with quiet():  # OMPL logs that sampling had started: intended, the reseed applies to new samplers
        ompl(seed)
    return True


def plan_or_failure(plan_fn, *args, **kwargs) -> dict:
    """An mplib plan_* call whose path toppra cannot time-parameterise ("Fail to parameterize path", raised for
    near-degenerate paths) returns a failed status like any other planning failure, so the caller tries again or
    another pose instead of losing the episode."""
    try:
        return plan_fn(*args, **kwargs)
    except RuntimeError as e:
        if "parameterize" not in str(e):
            raise
        return {"status": f"TOPP failed: {e}"}
    finally:
        del logging.getLogger("toppra").handlers[1:]  # mplib 0.1.1 adds a console handler on every plan call


# toppra warns of each path it cannot time ("Fail to parametrize"), a failure the caller handles: only its errors show
logging.getLogger("toppra.algorithm").setLevel(logging.ERROR)


def _slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    """Spherical interpolation of wxyz unit quaternions."""
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - t) * th) * q0 + np.sin(t * th) * q1) / np.sin(th)


class PandaPlanner(PandaArmMotionPlanningSolver):
    """ManiSkill's Panda solver, seeded, without prints, planning in the robot-base frame; plan_* return None on
    failure."""

    def __init__(self, env, cfg: ExecConfig, seed: int = 0):
        base = env.unwrapped
        self._seed, self._draws = int(seed), 0
        self.reseed()  # (mplib builds its OMPL planner here)
        super().__init__(
            env,
            debug=False,
            vis=False,
            base_pose=base.agent.robot.pose,
            visualize_target_grasp_pose=False,
            print_env_info=False,
            joint_vel_limits=cfg.joint_vel_limits,
            joint_acc_limits=cfg.joint_acc_limits,
        )
        self.cfg = cfg
        self.last_info: dict = {}
        # plan in the robot-base frame (see the module docstring: mplib's attached body ignores its base pose)
        self.world_to_base = self.base_pose.inv()
        self.planner.set_base_pose(np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))

    def reseed(self):
        """Seed the planning RNGs from this solver's seed and the number of draws so far (see the module docstring)."""
        seed_planning_rngs(self._seed * 7919 + self._draws)
        self._draws += 1

    def to_base(self, pose: sapien.Pose) -> np.ndarray:
        """A world pose as mplib's 7-vector goal [p, wxyz] in the robot-base (planning) frame."""
        b = self.world_to_base * pose
        return np.concatenate([b.p, b.q])

    def points_to_base(self, pts: np.ndarray) -> np.ndarray:
        """(N, 3) world points in the robot-base (planning) frame."""
        T = self.world_to_base.to_transformation_matrix()
        return np.asarray(pts) @ T[:3, :3].T + T[:3, 3]

    def _qpos(self):
        return self.robot.get_qpos().cpu().numpy()[0]

    def plan_screw(self, pose: sapien.Pose, collide: bool, attach: bool):
        """A screw motion to ``pose``. Where mplib finds none but the arm is already there (1 mm, 0.01 rad; mplib fails
        to time a near zero-length path), a plan that holds the current configuration."""
        goal = self.to_base(pose)
        with quiet():
            for _ in range(2):
                r = plan_or_failure(
                    self.planner.plan_screw, goal, self._qpos(), time_step=self.base_env.control_timestep,
                    use_point_cloud=collide, use_attach=attach,
                )
                if r["status"] == "Success":
                    return r
        here = self._qpos()[None, : len(self.planner.move_group_joint_indices)]
        ep, er = self.end_error({"position": here}, pose)
        if ep <= 1e-3 and er <= 1e-2:
            return {"status": "Success", "position": here}
        return None

    def end_error(self, plan, pose: sapien.Pose) -> tuple[float, float]:
        """(position m, angle rad) error between a plan's final TCP pose (forward kinematics) and ``pose``."""
        pl = self.planner
        q = self._qpos().copy()
        if len(plan["position"]):
            q[pl.move_group_joint_indices] = plan["position"][-1]
        pl.pinocchio_model.compute_forward_kinematics(q)
        got = pl.pinocchio_model.get_link_pose(pl.link_name_2_idx[pl.move_group])
        want = self.to_base(pose)
        return float(np.linalg.norm(got[:3] - want[:3])), quat_angle(got[3:], want[3:])

    def best_ik(self, pose: sapien.Pose, collide: bool, attach: bool):
        """The collision-free IK solution nearest the current configuration, penalising joints near their limits
        (so later straight-line motions such as the lift keep room to move). None when IK fails."""
        pl = self.planner
        pl.planning_world.set_use_point_cloud(collide)
        pl.planning_world.set_use_attach(attach)
        goal = self.to_base(pose)
        q0 = self._qpos()
        self.reseed()
        status, sols = pl.IK(goal, q0.copy(), n_init_qpos=self.cfg.ik_samples)
        if status != "Success" or not sols:
            return None
        return min(sols, key=self.ik_cost(q0))

    def reachable(self, pose: sapien.Pose) -> bool:
        """Whether best_ik finds a configuration at ``pose`` clear of the point-cloud world (nothing attached), leaving
        the planning random stream as it was: a check must not change the plans that follow it."""
        draws = self._draws
        try:
            with quiet():
                return self.best_ik(pose, collide=True, attach=False) is not None
        finally:
            self._draws = draws

    def plan_rrt(self, pose: sapien.Pose, collide: bool, attach: bool):
        with quiet():
            goal_q = self.best_ik(pose, collide, attach)
            if goal_q is None:
                return None
            return self.rrt(goal_q, self._qpos(), collide, attach)

    def rrt(self, goal_q: np.ndarray, q_start: np.ndarray, collide: bool, attach: bool,
            accept: Optional[Callable[[dict], bool]] = None):
        """RRTConnect from ``q_start`` to the joint goal ``goal_q``, attempted until a plan succeeds (and passes
        ``accept``) or ``cfg.rrt_cpu_budget`` CPU seconds are spent. None when no attempt succeeds."""
        spent = 0.0
        for k in range(self.cfg.rrt_max_attempts):
            if spent >= self.cfg.rrt_cpu_budget:
                break
            t0 = time.process_time()
            self.reseed()
            r = plan_or_failure(
                self.planner.plan_qpos_to_qpos,
                [goal_q],
                q_start,
                time_step=self.base_env.control_timestep,
                use_point_cloud=collide,
                use_attach=attach,
                planning_time=self.cfg.rrt_time * min(k + 1, 3),
            )
            spent += time.process_time() - t0
            if r["status"] == "Success" and (accept is None or accept(r)):
                return r
        return None

    def ik_cost(self, q0: np.ndarray):
        """Cost of an IK solution: distance from ``q0``, penalising joints within 0.35 rad of their limits."""
        pl = self.planner
        idx = pl.move_group_joint_indices
        lim = np.asarray(pl.joint_limits)[: len(idx)]

        def cost(q):
            qq = np.asarray(q)[idx]
            margin = np.minimum(qq - lim[:, 0], lim[:, 1] - qq)
            return np.abs(qq - q0[idx]).sum() + 5.0 * np.clip(0.35 - margin, 0, None).sum()

        return cost

    def plan_line(self, pose: sapien.Pose, q_start=None, step: float = 0.004):
        """A joint path along which the TCP moves on a straight line (slerped rotation) from its pose at ``q_start``
        (default: the current configuration) to the world pose ``pose``: IK chained waypoint by waypoint every
        ``step`` m / 0.02 rad, then time-parameterised. No collision checks (contact is intended).
        Returns (plan dict with a non-empty "position", final full qpos), or None when a waypoint has no IK
        solution, leaves the joint limits or jumps."""
        pl = self.planner
        idx = pl.move_group_joint_indices
        ee = pl.link_name_2_idx[pl.move_group]
        q = np.asarray(self._qpos() if q_start is None else q_start, dtype=np.float64).copy()
        pl.pinocchio_model.compute_forward_kinematics(q)
        start = np.asarray(pl.pinocchio_model.get_link_pose(ee))
        goal = self.to_base(pose)
        dist = float(np.linalg.norm(goal[:3] - start[:3]))
        ang = quat_angle(start[3:], goal[3:])
        n = int(max(2, np.ceil(dist / step), np.ceil(ang / 0.02)))
        lim = np.asarray(pl.joint_limits)[: len(idx)]
        path = [q[idx].copy()]
        for i in range(1, n + 1):
            t = i / n
            target = np.concatenate([start[:3] + t * (goal[:3] - start[:3]), _slerp(start[3:], goal[3:], t)])
            q_new, ok, _ = pl.pinocchio_model.compute_IK_CLIK(ee, target, q.copy())
            q_new = np.asarray(q_new)
            qi = q_new[idx]
            off_limits = (qi < lim[:, 0] - 1e-3).any() or (qi > lim[:, 1] + 1e-3).any()
            if not ok or off_limits or np.abs(qi - path[-1]).max() > 0.2:  # (a jump: IK switched branches)
                return None
            q = q_new
            path.append(qi.copy())
        path = np.vstack(path)
        keep = np.r_[True, np.abs(np.diff(path, axis=0)).max(1) > 1e-6]
        if keep.sum() < 2:  # already there
            return dict(status="Success", position=path[-1:]), q
        try:
            times, pos, vel, acc, duration = pl.TOPP(path[keep], self.base_env.control_timestep)
        except RuntimeError:  # toppra cannot parameterise (near-degenerate path)
            return None
        if len(pos) == 0:  # shorter than one control step: TOPP returns an empty path
            return dict(status="Success", position=path[-1:]), q
        return dict(status="Success", time=times, position=pos, velocity=vel, acceleration=acc, duration=duration), q

    def path_collides(self, positions: np.ndarray, attach: bool, max_step: float = 0.01) -> bool:
        """Whether a joint path (N, dof) hits the obstacle points (or, with ``attach``, the held object does)
        anywhere, checked every ``max_step`` rad; RRTConnect validates its edges more coarsely, which lets a held
        22 cm knife sweep through a 4 cm knife block."""
        pl = self.planner
        pl.planning_world.set_use_point_cloud(True)
        pl.planning_world.set_use_attach(attach)
        for a, b in zip(positions[:-1], positions[1:]):
            n = int(np.ceil(np.abs(b - a).max() / max_step))
            for t in np.arange(1, n + 1) / max(n, 1):
                pl.planning_world.set_qpos_all(a + t * (b - a))
                if pl.planning_world.collide():
                    return True
        return False

    def run(self, plan, refine: int = 0):
        if len(plan["position"]) == 0:  # mplib returns an empty path when the goal is where the arm already is
            return self.last_info
        obs, rew, term, trunc, info = self.follow_path(plan, refine_steps=refine)
        self.last_info = info
        return info

    def hold_gripper(self, state: int, steps: int):
        fn = self.close_gripper if state == self.CLOSED else self.open_gripper
        *_, info = fn(t=steps)
        self.last_info = info
        return info
