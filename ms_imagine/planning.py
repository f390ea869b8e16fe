"""Key-frame executor: world TCP poses for pick / preplace / place -> a motion-planned Panda episode (mplib).

Shared by the key-frame expert (ground-truth poses from the task) and by learned agents (predicted poses).

    ex = KeyframeExecutor(env)                  # env: gym.make(..., control_mode="pd_joint_pos"), after reset
    ex.pick(pick_pose)                          # pre-pick, pick, close, lift
    ex.place(preplace_pose, place_pose)         # preplace, place, open, retreat
    result = ex.result()                        # ExecResult: success, keyframe_steps, failed_stage, ...

or in one call ``execute_keyframes(env, pick, preplace, place)``, where any pose may also be a callable evaluated
when the arm is about to go there (so a policy or the expert can use the actual grasp). A stage that cannot be planned
ends the episode with ``failed_stage`` set; nothing raises for planning failures.

Conventions: poses are sapien.Pose (or a batched ManiSkill Pose, sub-env 0) of the Panda TCP (``panda_hand_tcp``,
z = approach, y = finger closing direction) in the world frame. CPU simulation, one sub-env.
"""

from __future__ import annotations

import contextlib
import io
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
    """s of RRTConnect planning time per attempt"""
    rrt_attempts: int = 3
    ik_samples: int = 40
    """random restarts of mplib's IK when choosing an RRT goal configuration"""
    collision_roles: tuple[str, ...] = ("a",)
    """roles whose (sampled collision-shape) points the planner avoids; the table top is always added"""
    attach_object: bool = True
    """model the grasped object (its oriented bounding box) as attached to the hand while transporting"""
    place_linear: bool = True
    """preplace -> place as a straight screw motion without collision checks (contact is intended)"""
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

    def __init__(self, env, cfg: ExecConfig):
        base = env.unwrapped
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

    def _qpos(self):
        return self.robot.get_qpos().cpu().numpy()[0]

    def plan_screw(self, pose: sapien.Pose, collide: bool, attach: bool):
        goal = np.concatenate([pose.p, pose.q])
        with _quiet():
            for _ in range(2):
                r = self.planner.plan_screw(
                    goal, self._qpos(), time_step=self.base_env.control_timestep, use_point_cloud=collide, use_attach=attach
                )
                if r["status"] == "Success":
                    return r
        return None

    def end_error(self, plan, pose: sapien.Pose) -> tuple[float, float]:
        """(position m, angle rad) error between a plan's final TCP pose (forward kinematics) and ``pose``."""
        pl = self.planner
        q = self._qpos().copy()
        q[pl.move_group_joint_indices] = plan["position"][-1]
        pl.pinocchio_model.compute_forward_kinematics(q)
        got = pl.pinocchio_model.get_link_pose(pl.link_name_2_idx[pl.move_group])
        want = pl.transform_goal_to_wrt_base(np.concatenate([pose.p, pose.q]))
        dq = abs(float(np.dot(got[3:], want[3:])))
        return float(np.linalg.norm(got[:3] - want[:3])), 2 * float(np.arccos(min(1.0, dq)))

    def best_ik(self, pose: sapien.Pose, collide: bool, attach: bool):
        """The collision-free IK solution nearest the current configuration, penalising joints near their limits
        (so later straight-line motions such as the lift keep room to move). None when IK fails."""
        pl = self.planner
        pl.planning_world.set_use_point_cloud(collide)
        pl.planning_world.set_use_attach(attach)
        goal = pl.transform_goal_to_wrt_base(np.concatenate([pose.p, pose.q]))
        q0 = self._qpos()
        status, sols = pl.IK(goal, q0.copy(), n_init_qpos=self.cfg.ik_samples)
        if status != "Success" or not sols:
            return None
        idx = pl.move_group_joint_indices
        lim = np.asarray(pl.joint_limits)[: len(idx)]

        def cost(q):
            qq = np.asarray(q)[idx]
            margin = np.minimum(qq - lim[:, 0], lim[:, 1] - qq)
            return np.abs(qq - q0[idx]).sum() + 5.0 * np.clip(0.35 - margin, 0, None).sum()

        return min(sols, key=cost)

    def plan_rrt(self, pose: sapien.Pose, collide: bool, attach: bool):
        with _quiet():
            goal_q = self.best_ik(pose, collide, attach)
            if goal_q is None:
                return None
            for _ in range(self.cfg.rrt_attempts):
                r = self.planner.plan_qpos_to_qpos(
                    [goal_q],
                    self._qpos(),
                    time_step=self.base_env.control_timestep,
                    use_point_cloud=collide,
                    use_attach=attach,
                    planning_time=self.cfg.rrt_time,
                )
                if r["status"] == "Success":
                    return r
        return None

    def run(self, plan, refine: int = 0):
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

    def __init__(self, env, cfg: Optional[ExecConfig] = None, obstacle_points: Optional[np.ndarray] = None):
        self.env = env
        self.base = env.unwrapped
        if self.base.control_mode != "pd_joint_pos":
            raise ValueError(f"KeyframeExecutor needs control_mode='pd_joint_pos'; got {self.base.control_mode!r}")
        if self.base.num_envs != 1:
            raise ValueError("KeyframeExecutor runs one sub-env (num_envs=1, CPU simulation)")
        self.cfg = cfg or ExecConfig()
        self.solver = _QuietSolver(env, self.cfg)
        self.keyframe_steps: dict[str, int] = {}
        self.failed_stage: Optional[str] = None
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
        return np.concatenate(pts)

    def _set_obstacles(self, include_moved: bool):
        """Load the world-frame obstacle points (plus the moved object's) into mplib, which wants them in the
        robot-base frame."""
        pts = self.obstacles
        if include_moved:
            pts = np.concatenate([pts, entity_points(self.base.moved_object, 600)])
        T = self.base.agent.robot.pose.sp.inv().to_transformation_matrix()
        self.solver.planner.update_point_cloud(pts @ T[:3, :3].T + T[:3, 3], radius=0.004)

    def _attach_moved_object(self):
        """Attach the moved object's oriented bounding box (in the TCP frame) to the hand for planning."""
        from ms_imagine.tasks.base import collision_mesh

        obj = self.base.moved_object
        mesh = collision_mesh(obj)
        obb = mesh.bounding_box_oriented
        T_obj_box = np.asarray(obb.primitive.transform)
        T_tcp_obj = (self.base.agent.tcp.pose.sp.inv() * obj.pose.sp).to_transformation_matrix()
        T = T_tcp_obj @ T_obj_box
        box = sapien.Pose(T)
        self.solver.planner.update_attached_box(np.asarray(obb.primitive.extents) * 1.02, np.concatenate([box.p, box.q]))

    # ----------------------------------------------------------------------------------------- motions
    @property
    def steps(self) -> int:
        return int(self.base.elapsed_steps[0])

    def _move(self, stage: str, pose: sapien.Pose, collide: bool, attach: bool = False, linear_only: bool = False) -> bool:
        """Screw motion if it ends on the target (mplib's screw integration drifts on long, rotating moves), else
        RRTConnect to an IK goal; linear_only moves (approach, slide) stay screws and get corrective screws."""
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

    def pick(self, pick_pose: PoseLike) -> bool:
        """pre-pick, pick, close, lift. Returns False (and sets failed_stage) if a motion cannot be planned."""
        if self.failed_stage:
            return False
        pick = _sp(pick_pose)
        pre = pick * sapien.Pose([0, 0, -self.cfg.pre_pick_dist])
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

    def place(self, preplace_pose: PoseOrFn, place_pose: PoseOrFn) -> bool:
        """preplace, place, open, retreat. Either pose may be a callable, evaluated when the arm gets to it (so a
        ground-truth place pose can follow how the object actually sits in the hand at the preplace pose)."""
        if self.failed_stage:
            return False
        attach = self.cfg.attach_object and bool(self.base.agent.is_grasping(self.base.moved_object)[0])
        if attach:
            self._attach_moved_object()
        self._set_obstacles(include_moved=False)
        pre = _sp(_resolve(preplace_pose))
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
