"""Key-frame executor: world TCP poses for pick / preplace / place -> a motion-planned Panda episode (mplib).

Shared by the key-frame expert (ground-truth poses from the task) and by learned agents (predicted poses).

    ex = KeyframeExecutor(env)                  # env: gym.make(..., control_mode="pd_joint_pos"), after reset
    ex.pick(pick_pose)                          # pre-pick, pick, close, lift
    ex.place(preplace_pose, place_pose)         # preplace, place, open, retreat
    result = ex.result()                        # ExecResult: success, keyframe_steps, failed_stage, ...

or in one call ``execute_keyframes(env, pick, preplace, place)``, where any pose may also be a callable evaluated
when the arm is about to go there (so a policy or the expert can use the actual grasp). A stage that cannot be planned
ends the episode with ``failed_stage`` set; nothing raises for planning failures.

Two ways to execute the approach and insertion moves (``ExecConfig.straight_lines``):

- default: the pre-pick / preplace poses are reached by a screw motion or an RRT path to the IK solution nearest the
  current configuration; pick, lift, place and retreat are mplib screw motions.
- ``straight_lines=True`` (tight insertions: a knife into a slot, charger prongs into a socket): the pre-pick and
  preplace poses are reached in an arm configuration chosen from the pick / place pose, from which the straight line
  to it is feasible, and pick, lift, place and retreat are straight TCP lines (chained IK every 4 mm) with load
  compensation. mplib's screw integrates the twist open loop and drifts 3-7 mm over a 10-16 cm move, and the PD arm
  holding a load settles a few mm short of its targets: both are more than a slot's or a socket hole's clearance.

Conventions: poses are sapien.Pose (or a batched ManiSkill Pose, sub-env 0) of the Panda TCP (``panda_hand_tcp``,
z = approach, y = finger closing direction) in the world frame. CPU simulation, one sub-env.

Planning frame: mplib plans in the ROBOT-BASE frame. mplib 0.1.1, given a robot base pose (as ManiSkill's Panda solver
passes it), poses the arm links in the world frame but an attached body in the base frame, so a held object never
meets world-frame obstacles (checked: points at the attached box collide only when given in base coordinates).
``_QuietSolver`` therefore sets mplib's base pose to the identity and converts every goal (``to_base``) and every
obstacle point (``points_to_base``) from the world frame; joint paths are frame-free. Callers pass world poses.

Reproducibility: RRTConnect (OMPL) and mplib's IK restarts (pinocchio's random configurations, libc ``rand()``) are
random, and mplib 0.1.1 seeds neither. ``seed_planning_rngs`` seeds both, and the executor reseeds them before every
sampling call from the episode seed, the env step and a call counter, so a seeded episode in a fresh process plans
the same every run (as long as an RRT search ends before OMPL's wall-time limit, the usual case; earlier episodes in
the same scene can still change its physics by rounding).
"""

from __future__ import annotations

import contextlib
import io
import time
from dataclasses import dataclass, field
from typing import Callable, Optional, Union

import numpy as np
import sapien
import trimesh

from mani_skill.examples.motionplanning.panda.motionplanner import PandaArmMotionPlanningSolver
from mani_skill.utils.structs.pose import Pose, to_sapien_pose

__all__ = ["ExecConfig", "ExecResult", "KeyframeExecutor", "execute_keyframes", "entity_points", "table_points"]

PoseLike = Union[sapien.Pose, Pose]
PoseOrFn = Union[PoseLike, Callable[[], PoseLike]]


@contextlib.contextmanager
def _quiet():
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
    with _quiet():  # OMPL logs that sampling had started: intended, the reseed applies to new samplers
        ompl(seed)
    return True


def _plan_or_failure(plan_fn, *args, **kwargs) -> dict:
    """An mplib plan_* call whose path toppra cannot time-parameterise ("Fail to parameterize path", raised for
    near-degenerate paths) returns a failed status like any other planning failure, so the caller tries again or
    another pose instead of losing the episode."""
    try:
        return plan_fn(*args, **kwargs)
    except RuntimeError as e:
        if "parameterize" not in str(e):
            raise
        return {"status": f"TOPP failed: {e}"}


def _resolve(p: PoseOrFn) -> PoseLike:
    return p() if callable(p) else p


@dataclass
class ExecConfig:
    pre_pick_dist: float = 0.08
    """m, pre-pick pose = pick pose backed off along the gripper approach (TCP -z)"""
    lift_height: float = 0.10
    """m, world +z lift after closing"""
    retreat_dist: float = 0.08
    """m, retreat along TCP -z after opening"""
    gripper_steps: int = 10
    """env steps to close / open the gripper"""
    settle_steps: int = 8
    """env steps held at the end of each arm motion"""
    joint_vel_limits: float = 0.9
    joint_acc_limits: float = 0.9
    pose_tol: tuple[float, float] = (0.003, 0.02)
    """(m, rad) end-pose tolerance of a motion; screw plans that end farther off are replaced / corrected"""
    rrt_time: float = 1.5
    """wall s of OMPL planning time of the first RRTConnect attempt; attempt k (from 0) gets min(k + 1, 3) times it"""
    rrt_cpu_budget: float = 9.0
    """CPU seconds (process time) of RRTConnect attempts per plan. OMPL stops a search by wall time, so on a loaded
    machine each attempt searches less; attempts go on until this much CPU time is spent, which makes the search,
    and so the outcome, independent of the load"""
    rrt_max_attempts: int = 30
    """hard cap on attempts per plan (a wall-time guard for a machine with almost no CPU to give)"""
    ik_samples: int = 40
    """random restarts of mplib's IK when choosing an RRT goal configuration"""
    collision_roles: tuple[str, ...] = ("a",)
    """roles whose (sampled collision-shape) points the planner avoids; the table top and the task's
    ``obstacle_entities()`` are always added"""
    obstacle_radius: float = 0.004
    """m, radius of each obstacle point: the clearance the planner keeps"""
    carry_height: Optional[float] = None
    """m, world TCP height for the transport to preplace: when set, the hand goes straight up to it, turns in place to
    the preplace orientation, moves level above the preplace pose and descends: a predictable transport that keeps a
    large held object (a plate, a roll) well above the placement, where the PD arm's lag behind a fast RRT path would
    eat the planner's clearance"""
    attach_object: bool = True
    """model the grasped object (its oriented bounding box) as attached to the hand while transporting"""
    attach_margin: Optional[float] = None
    """m added on every side of the attached bounding box; None: the box grown by 2 %.  The PD arm lags about a
    centimetre off a fast RRT path at the end of a long held object (a 22 cm knife)"""
    straight_lines: bool = False
    """straight-line execution for tight insertions (see the module docstring): approach configurations chosen from
    the pick / place pose, pick / lift / place / retreat as load-compensated straight TCP lines"""
    place_slow: float = 1.0
    """with straight_lines: the place line runs this many times its time-optimal duration (the arm lags less)"""
    place_linear: bool = True
    """preplace -> place as a straight screw motion without collision checks (contact is intended); with
    straight_lines the place move is always a straight line without collision checks"""
    release: bool = True
    """open the gripper at the place key-frame and retreat; False keeps holding the object there (e.g. pouring)"""
    hold_steps: int = 0
    """env steps to stay still at the end (after the retreat, or at the place pose without release), so that the scene
    comes to rest before success is read"""


@dataclass
class ExecResult:
    success: bool = False
    """the env's info["success"] after the last step"""
    failed_stage: Optional[str] = None
    """first stage that could not be planned (None when all were executed)"""
    keyframe_steps: dict = field(default_factory=dict)
    """env step index (elapsed_steps) at which each key-frame pose was reached: pick, preplace, place"""
    elapsed_steps: int = 0
    info: dict = field(default_factory=dict)
    message: str = ""


def _sp(pose: PoseLike) -> sapien.Pose:
    return to_sapien_pose(pose) if isinstance(pose, Pose) else pose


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


def entity_points(entity, n: int = 1500, seed: int = 0) -> np.ndarray:
    """(n, 3) world points on the collision surface of a ManiSkill Actor or Link (sub-env 0)."""
    from ms_imagine.tasks.base import collision_mesh

    mesh = collision_mesh(entity, world=True)
    if mesh is None:
        return np.zeros((0, 3))
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts)


def table_points(center_xy=(-0.05, 0.0), half=(0.40, 0.55), spacing: float = 0.02, z: float = -0.004) -> np.ndarray:
    """A grid of points just under the table top, so RRT paths do not sweep the hand through it."""
    xs = np.arange(center_xy[0] - half[0], center_xy[0] + half[0] + 1e-9, spacing)
    ys = np.arange(center_xy[1] - half[1], center_xy[1] + half[1] + 1e-9, spacing)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1)


class _QuietSolver(PandaArmMotionPlanningSolver):
    """ManiSkill's Panda solver without prints; plan_* return None on failure."""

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
        goal = self.to_base(pose)
        with _quiet():
            for _ in range(2):
                r = _plan_or_failure(
                    self.planner.plan_screw, goal, self._qpos(), time_step=self.base_env.control_timestep,
                    use_point_cloud=collide, use_attach=attach,
                )
                if r["status"] == "Success":
                    return r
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
        dq = abs(float(np.dot(got[3:], want[3:])))
        return float(np.linalg.norm(got[:3] - want[:3])), 2 * float(np.arccos(min(1.0, dq)))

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

    def plan_rrt(self, pose: sapien.Pose, collide: bool, attach: bool):
        with _quiet():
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
            r = _plan_or_failure(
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
        ang = 2 * float(np.arccos(min(1.0, abs(float(np.dot(start[3:], goal[3:]))))))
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


class KeyframeExecutor:
    """Runs pick and place key-frames on a reset env (see the module docstring)."""

    def __init__(self, env, cfg: Optional[ExecConfig] = None, obstacle_points: Optional[np.ndarray] = None,
                 seed: Optional[int] = None):
        """``seed`` seeds the planner's sampling; None: the env's episode seed and its step count (so the executors of
        one episode's successive cycles differ, and the same seeded episode plans the same)."""
        self.env = env
        self.base = env.unwrapped
        if self.base.control_mode != "pd_joint_pos":
            raise ValueError(f"KeyframeExecutor needs control_mode='pd_joint_pos'; got {self.base.control_mode!r}")
        if self.base.num_envs != 1:
            raise ValueError("KeyframeExecutor runs one sub-env (num_envs=1, CPU simulation)")
        self.cfg = cfg or ExecConfig()
        if seed is None:
            episode_seed = getattr(self.base, "_episode_seed", None)
            seed = (0 if episode_seed is None else int(episode_seed[0])) * 100003 + self.steps
        self.solver = _QuietSolver(env, self.cfg, seed)
        self.keyframe_steps: dict[str, int] = {}
        self.failed_stage: Optional[str] = None
        # straight_lines: joint offset by which the PD arm holding its load settles short of its targets
        self._load_offset = np.zeros(len(self.solver.planner.move_group_joint_indices))
        if obstacle_points is None:
            obstacle_points = self._scene_obstacles()
        self.obstacles = obstacle_points
        self._set_obstacles(include_moved=True)

    # ----------------------------------------------------------------------------------------- collision world
    def _scene_obstacles(self) -> np.ndarray:
        pts = [table_points()]
        roles = self.base.role_entities()
        for role in self.cfg.collision_roles:
            for e in roles.get(role, []):
                pts.append(entity_points(e))
        extra = getattr(self.base, "obstacle_entities", None)
        for e in (extra() if extra is not None else []):
            pts.append(entity_points(e, 800))
        return np.concatenate(pts)

    def _set_obstacles(self, include_moved: bool):
        """Load the world-frame obstacle points (plus the moved object's) into mplib, in its robot-base planning
        frame (see the module docstring)."""
        pts = self.obstacles
        if include_moved:
            pts = np.concatenate([pts, entity_points(self.base.moved_object, 600)])
        self.solver.planner.update_point_cloud(self.solver.points_to_base(pts), radius=self.cfg.obstacle_radius)

    def _attach_moved_object(self):
        """Attach the moved object's oriented bounding box (in the TCP frame, grown by cfg.attach_margin on every
        side, or by 2 %) to the hand for planning."""
        from ms_imagine.tasks.base import collision_mesh

        obj = self.base.moved_object
        mesh = collision_mesh(obj)
        obb = mesh.bounding_box_oriented
        T_obj_box = np.asarray(obb.primitive.transform)
        T_tcp_obj = (self.base.agent.tcp.pose.sp.inv() * obj.pose.sp).to_transformation_matrix()
        T = T_tcp_obj @ T_obj_box
        box = sapien.Pose(T)
        ext = np.asarray(obb.primitive.extents)
        ext = ext * 1.02 if self.cfg.attach_margin is None else ext + 2 * self.cfg.attach_margin
        self.solver.planner.update_attached_box(ext, np.concatenate([box.p, box.q]))

    # ----------------------------------------------------------------------------------------- motions
    @property
    def steps(self) -> int:
        return int(self.base.elapsed_steps[0])

    def _move(self, stage: str, pose: sapien.Pose, collide: bool, attach: bool = False, linear_only: bool = False) -> bool:
        """Screw motion if it ends on the target (mplib's screw integration drifts on long, rotating moves), else
        RRTConnect to an IK goal; linear_only moves (approach, slide) stay straight: a screw, else a chained-IK line
        (``plan_line``), then corrective screws."""
        tol_p, tol_r = self.cfg.pose_tol
        plan = self.solver.plan_screw(pose, collide, attach)
        if plan is not None and not linear_only:
            ep, er = self.solver.end_error(plan, pose)
            if ep > tol_p or er > tol_r:
                plan = self.solver.plan_rrt(pose, collide, attach) or plan
        elif plan is None and not linear_only:
            plan = self.solver.plan_rrt(pose, collide, attach)
        if plan is None and collide and linear_only:
            plan = self.solver.plan_screw(pose, False, False)
        if plan is None and linear_only:  # mplib's screw integration failed: the same straight line by chained IK
            line = self.solver.plan_line(pose)
            plan = None if line is None else line[0]
        if plan is not None and self._unreachable(plan, pose):
            plan = None
        if plan is None:
            self.failed_stage = stage
            return False
        self.solver.run(plan, refine=self.cfg.settle_steps)
        for _ in range(2):  # corrective screws for the remaining drift
            ep, er = self.solver.end_error({"position": self.solver._qpos()[None, :7]}, pose)
            if ep <= tol_p and er <= tol_r:
                break
            fix = self.solver.plan_screw(pose, False, False)
            if fix is None:
                break
            self.solver.run(fix, refine=self.cfg.settle_steps)
        return True

    def _unreachable(self, plan, pose: sapien.Pose) -> bool:
        """A plan that ends far from its target (10x the pose tolerance): mplib's screw planner "succeeds" toward an
        unreachable pose by integrating a drifting path (one 2 m out of reach ran 129k env steps), and corrective
        screws cannot fix that; failing the stage lets a caller try another pose."""
        ep, er = self.solver.end_error(plan, pose)
        return ep > 10 * self.cfg.pose_tol[0] or er > 10 * self.cfg.pose_tol[1]

    def _line(self, stage: str, pose: sapien.Pose, slow: float = 1.0, fixes: int = 2) -> bool:
        """Straight TCP line to ``pose`` (``_QuietSolver.plan_line``) at ``slow`` times its time-optimal duration,
        load-compensated: the commanded path is shifted by the joint offset at which the arm settled at the end of
        the previous lines, and the end is re-commanded (``fixes`` times at most) until the arm sits on it. Falls back
        to a screw move where the line has no IK solution."""
        plan = self.solver.plan_line(pose)
        dof = len(self._load_offset)
        if plan is None:
            ep, er = self.solver.end_error({"position": self.solver._qpos()[None, :dof]}, pose)
            if ep < 1e-3 and er < 1e-2:  # (nearly) there
                return True
            return self._move(stage, pose, collide=False, linear_only=True)
        pos = plan[0]["position"]
        if slow > 1.0 and len(pos) > 1:
            t = np.linspace(0, len(pos) - 1, int(np.ceil((len(pos) - 1) * slow)) + 1)
            pos = np.stack([np.interp(t, np.arange(len(pos)), pos[:, j]) for j in range(pos.shape[1])], 1)
        self.solver.run(dict(position=pos + self._load_offset), refine=self.cfg.settle_steps)
        for _ in range(fixes):
            err = pos[-1] - self.solver._qpos()[:dof]
            if np.abs(err).max() < 2e-4:
                break
            self._load_offset += err
            self.solver.run(dict(position=(pos[-1] + self._load_offset)[None]), refine=self.cfg.settle_steps)
        return True

    def _approach_for_line(self, stage: str, target: sapien.Pose, above: sapien.Pose, attach: bool,
                           then: sapien.Pose) -> bool:
        """Go to ``above`` in an arm configuration from which the straight line to ``target`` is feasible: of the IK
        solutions at ``target`` (nearest the current configuration first), the first from which straight lines lead
        to ``above`` and to ``then`` (the move after the target: lift, retreat) and whose end at ``above`` is
        collision-free, reached by an RRT path checked densely (``path_collides``). The nearest IK solution at
        ``above`` (``_move``) often runs into a joint limit along the line on long reaches; ``_move`` is the
        fallback when no such configuration is found."""
        solver, pl = self.solver, self.solver.planner
        q0 = solver._qpos()
        idx = pl.move_group_joint_indices
        with _quiet():
            pl.planning_world.set_use_point_cloud(False)  # the fingers or the object touch things at the target
            pl.planning_world.set_use_attach(False)
            goal = solver.to_base(target)
            solver.reseed()
            status, sols = pl.IK(goal, q0.copy(), n_init_qpos=self.cfg.ik_samples)
            for q in sorted(sols, key=solver.ik_cost(q0)) if status == "Success" and sols else []:
                up = solver.plan_line(above, q_start=q)
                if up is None or solver.plan_line(then, q_start=q) is None:
                    continue
                q_above = up[1][idx]
                pl.planning_world.set_use_point_cloud(True)
                pl.planning_world.set_use_attach(attach)
                pl.planning_world.set_qpos_all(q_above)
                if pl.planning_world.collide_full():
                    continue
                r = solver.rrt(q_above, q0, True, attach,
                               accept=lambda r: not solver.path_collides(np.vstack([q0[idx], r["position"]]), attach))
                if r is not None:
                    solver.run(r, refine=self.cfg.settle_steps)  # (run skips an empty path: already there)
                    return True
        return self._move(stage, above, collide=True, attach=attach)

    def pick(self, pick_pose: PoseLike) -> bool:
        """pre-pick, pick, close, lift. Returns False (and sets failed_stage) if a motion cannot be planned."""
        if self.failed_stage:
            return False
        pick = _sp(pick_pose)
        pre = pick * sapien.Pose([0, 0, -self.cfg.pre_pick_dist])
        if self.cfg.straight_lines:
            return self._pick_straight(pick, pre)
        self._set_obstacles(include_moved=True)
        if not self._move("pre_pick", pre, collide=True):
            return False
        self._set_obstacles(include_moved=False)
        if not self._move("pick", pick, collide=False, linear_only=True):
            return False
        self.keyframe_steps["pick"] = self.steps
        self.solver.hold_gripper(self.solver.CLOSED, self.cfg.gripper_steps)
        lift = sapien.Pose([0, 0, self.cfg.lift_height]) * self.base.agent.tcp.pose.sp
        # straight up where the screw can (joint limits permitting), else an RRT path around the placement
        plan = self.solver.plan_screw(lift, False, False)
        if plan is None:
            plan = self.solver.plan_rrt(lift, True, False)
        if plan is None:
            self.failed_stage = "lift"
            return False
        self.solver.run(plan, refine=self.cfg.settle_steps)
        return True

    def _pick_straight(self, pick: sapien.Pose, pre: sapien.Pose) -> bool:
        """pick() with cfg.straight_lines: pre-pick in a configuration chosen from the pick pose, then lines."""
        lift_of = sapien.Pose([0, 0, self.cfg.lift_height])
        self._set_obstacles(include_moved=True)
        if not self._approach_for_line("pre_pick", pick, pre, False, lift_of * pick):
            return False
        self._set_obstacles(include_moved=False)
        if not self._line("pick", pick):
            return False
        self.keyframe_steps["pick"] = self.steps
        self.solver.hold_gripper(self.solver.CLOSED, self.cfg.gripper_steps)
        lift = lift_of * self.base.agent.tcp.pose.sp
        if not self._line("lift", lift) and not self._move("lift", lift, collide=True):
            return False
        self.failed_stage = None  # (a line that fell back to a failed screw before the RRT lift succeeded)
        return True

    def place(self, preplace_pose: PoseOrFn, place_pose: PoseOrFn) -> bool:
        """preplace, place, open, retreat. Either pose may be a callable, evaluated when the arm gets to it (so a
        ground-truth place pose can follow how the object actually sits in the hand at the preplace pose)."""
        if self.failed_stage:
            return False
        attach = self.cfg.attach_object and bool(self.base.agent.is_grasping(self.base.moved_object)[0])
        if attach:
            self._attach_moved_object()
        self._set_obstacles(include_moved=False)
        if self.cfg.straight_lines:
            return self._place_straight(preplace_pose, place_pose, attach)
        pre = _sp(_resolve(preplace_pose))
        if self.cfg.carry_height is not None:
            self._carry_over(pre, attach)
        if not self._move("preplace", pre, collide=True, attach=attach):
            return False
        if callable(preplace_pose):  # the object may have shifted in the hand on the way: servo once more
            pre2 = _sp(preplace_pose())
            dp = np.linalg.norm(pre2.p - pre.p)
            dr = 2 * np.arccos(min(1.0, abs(float(np.dot(pre2.q, pre.q)))))
            if dp > self.cfg.pose_tol[0] or dr > self.cfg.pose_tol[1]:
                self._move("preplace", pre2, collide=False, linear_only=True)
        self.keyframe_steps["preplace"] = self.steps
        place = _sp(_resolve(place_pose))
        if self.cfg.place_linear:
            ok = self._move("place", place, collide=False, linear_only=True)
        else:
            ok = self._move("place", place, collide=True, attach=attach)
        if not ok:
            return False
        self.keyframe_steps["place"] = self.steps
        return self.release_and_retreat()

    def release_and_retreat(self) -> bool:
        """After the place key-frame: open, back off along the TCP -z (else straight up) and hold still; with
        cfg.release False only hold.  False when no retreat could be planned."""
        if not self.cfg.release:
            self._hold()
            return True
        self.solver.hold_gripper(self.solver.OPEN, self.cfg.gripper_steps)
        retreat = self.base.agent.tcp.pose.sp * sapien.Pose([0, 0, -self.cfg.retreat_dist])
        if not self._move("retreat", retreat, collide=False, linear_only=True):
            up = sapien.Pose([0, 0, self.cfg.retreat_dist]) * self.base.agent.tcp.pose.sp
            self.failed_stage = None
            if not self._move("retreat", up, collide=False, linear_only=True):
                return False
        self._hold()
        return True

    def _place_straight(self, preplace_pose: PoseOrFn, place_pose: PoseOrFn, attach: bool) -> bool:
        """place() with cfg.straight_lines: the place pose is resolved first, the preplace pose is reached in a
        configuration from which the straight line to it is feasible, then preplace (again, from the grasp as it is
        there), place (cfg.place_slow), open and retreat are straight lines."""
        back = sapien.Pose([0, 0, -self.cfg.retreat_dist])
        place = _sp(_resolve(place_pose))
        pre = _sp(_resolve(preplace_pose))
        if self.cfg.carry_height is not None:
            self._carry_over(pre, attach)
        if not self._approach_for_line("preplace", place, pre, attach, place * back):
            return False
        if not self._line("preplace", _sp(_resolve(preplace_pose))):  # load-compensated; from the grasp as it is now
            # the object shifted in the hand on the way, so far that the line cannot reach the new preplace pose from
            # this configuration: choose one for the new place pose (once)
            self.failed_stage = None
            place = _sp(_resolve(place_pose))
            if self._approach_for_line("preplace", place, _sp(_resolve(preplace_pose)), attach, place * back):
                self._line("preplace", _sp(_resolve(preplace_pose)))
            self.failed_stage = None  # a correction only: go on from where the arm is
        self.keyframe_steps["preplace"] = self.steps
        if not self._line("place", _sp(_resolve(place_pose)), slow=self.cfg.place_slow):
            return False
        self.keyframe_steps["place"] = self.steps
        if not self.cfg.release:
            self._hold()
            return True
        self.solver.hold_gripper(self.solver.OPEN, self.cfg.gripper_steps)
        self._load_offset[:] = 0  # nothing held any more
        tcp = self.base.agent.tcp.pose.sp
        if not self._line("retreat", tcp * back, fixes=0):
            self.failed_stage = None
            if not self._line("retreat", sapien.Pose([0, 0, self.cfg.retreat_dist]) * tcp, fixes=0):
                return False
        self._hold()
        return True

    def _carry_over(self, pre: sapien.Pose, attach: bool):
        """Straight up to cfg.carry_height, turn in place, level to above ``pre`` (see ExecConfig.carry_height).  A via
        that cannot be planned is skipped: the preplace motion then starts from where the arm is."""
        now = self.base.agent.tcp.pose.sp
        z = max(self.cfg.carry_height, float(now.p[2]), float(pre.p[2]))
        for via in (sapien.Pose([now.p[0], now.p[1], z], now.q), sapien.Pose([now.p[0], now.p[1], z], pre.q),
                    sapien.Pose([pre.p[0], pre.p[1], z], pre.q)):
            if not self._move("carry", via, collide=True, attach=attach):
                self.failed_stage = None

    def _hold(self):
        """Stay still for cfg.hold_steps env steps (gripper as it is)."""
        if self.cfg.hold_steps > 0:
            self.solver.hold_gripper(self.solver.gripper_state, self.cfg.hold_steps)

    def result(self) -> ExecResult:
        info = self.solver.last_info or self.base.get_info()
        info = {k: (v.cpu().numpy()[0] if hasattr(v, "cpu") else v) for k, v in info.items()}
        return ExecResult(
            success=bool(info.get("success", False)),
            failed_stage=self.failed_stage,
            keyframe_steps=dict(self.keyframe_steps),
            elapsed_steps=self.steps,
            info=info,
            message="" if self.failed_stage is None else f"could not plan stage {self.failed_stage!r}",
        )


def execute_keyframes(env, pick: PoseOrFn, preplace: PoseOrFn, place: PoseOrFn, cfg: Optional[ExecConfig] = None) -> ExecResult:
    """Run pre-pick, pick, close, lift, preplace, place, open, retreat on a reset env. Each pose may be a callable,
    evaluated when the arm is about to go there (preplace after the lift, place at the preplace pose).
    Planning failures (and errors inside mplib) end the episode with ``failed_stage`` set; nothing raises."""
    ex = KeyframeExecutor(env, cfg)
    try:
        if ex.pick(_resolve(pick)):
            ex.place(preplace, place)
    except Exception as e:  # noqa: BLE001 - a broken plan or IK must not kill a benchmark / evaluation run
        ex.failed_stage = ex.failed_stage or f"error: {type(e).__name__}: {e}"
    return ex.result()
