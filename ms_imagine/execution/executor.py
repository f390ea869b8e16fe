"""The key-frame executor: world TCP poses for pick / preplace / place -> a motion-planned Panda episode (mplib).

    ex = KeyframeExecutor(env)                  # env: gym.make(..., control_mode="pd_joint_pos"), after reset
    ex.pick(pick_pose)                          # pre-pick, pick, close, lift
    ex.place(preplace_pose, place_pose)         # preplace, place, open, retreat  (or ex.place_screw(place_pose))
    ex.wait_for_rest()                          # ExecConfig.rest_max_steps: wait for the moved object to rest
    result = ex.result()                        # ExecResult

A stage that cannot be planned raises :class:`StageFailed` (its ``stage``: "pre_pick", "pick", "lift", "preplace",
"place", "retreat"); ms_imagine.execution.runner turns that into the episode's result. Either place pose may be a
callable, evaluated when the arm is about to go there (so a policy or the expert can use the actual grasp).

Two ways to execute the approach and insertion moves (``ExecConfig.straight_lines``):

- default: the pre-pick / preplace poses are reached by a screw motion or an RRT path to the IK solution nearest the
  current configuration; pick, lift, place and retreat are mplib screw motions.
- ``straight_lines=True`` (tight insertions: a knife into a slot, charger prongs into a socket): the pre-pick and
  preplace poses are reached in an arm configuration chosen from the pick / place pose, from which the straight line
  to it is feasible, and pick, lift, place and retreat are straight TCP lines (chained IK every 4 mm) with load
  compensation. mplib's screw integrates the twist open loop and drifts 3-7 mm over a 10-16 cm move, and the PD arm
  holding a load stops a few mm short of its targets: both are more than a slot's or a socket hole's clearance.

Conventions: poses are sapien.Pose (or a batched ManiSkill Pose, sub-env 0) of the Panda TCP (``panda_hand_tcp``,
z = approach, y = finger closing direction) in the world frame. CPU simulation, one sub-env. The planner's seed is the
episode seed and the env step (see ms_imagine.execution.backend).
"""

from __future__ import annotations

from typing import Callable, Optional, Union

import numpy as np
import sapien

from mani_skill.utils.structs.pose import Pose, to_sapien_pose

from ms_imagine.geometry import matrix_to_pose, quat_angle
from ms_imagine.sim import collision_mesh, entity_points, mesh_file

from .backend import PandaPlanner, quiet
from .config import ExecConfig, ExecResult

__all__ = ["KeyframeExecutor", "StageFailed", "screw_interpolation", "table_points", "to_sapien"]

PoseLike = Union[sapien.Pose, Pose]
PoseOrFn = Union[PoseLike, Callable[[], PoseLike]]


class StageFailed(Exception):
    """A stage of the episode could not be planned; nothing of it was executed."""

    def __init__(self, stage: str):
        super().__init__(f"could not plan stage {stage!r}")
        self.stage = stage


def to_sapien(pose: PoseLike) -> sapien.Pose:
    return to_sapien_pose(pose) if isinstance(pose, Pose) else pose


def pose_gap(a: sapien.Pose, b: sapien.Pose) -> tuple[float, float]:
    """(mm, deg): the translation and the rotation angle of a^-1 b, how far pose b is from pose a."""
    gap = a.inv() * b
    return 1000 * float(np.linalg.norm(gap.p)), float(np.degrees(quat_angle(gap.q, [1.0, 0.0, 0.0, 0.0])))


def _resolve(p: PoseOrFn) -> sapien.Pose:
    return to_sapien(p() if callable(p) else p)


def table_points(center_xy=(-0.05, 0.0), half=(0.40, 0.55), spacing: float = 0.02, z: float = -0.004) -> np.ndarray:
    """A grid of points just under the table top, so RRT paths do not sweep the hand through it."""
    xs = np.arange(center_xy[0] - half[0], center_xy[0] + half[0] + 1e-9, spacing)
    ys = np.arange(center_xy[1] - half[1], center_xy[1] + half[1] + 1e-9, spacing)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1)


def screw_interpolation(T0: np.ndarray, T1: np.ndarray, max_angle: float, max_dist: float) -> list[np.ndarray]:
    """Poses along the screw motion (world frame) from T0 to T1 (4x4), ending at T1, in steps of at most max_angle
    rad and max_dist m: T(s) = rotation by s * angle about the screw axis, plus s * the translation along it."""
    from scipy.spatial.transform import Rotation

    Trel = T1 @ np.linalg.inv(T0)
    R, t = Trel[:3, :3], Trel[:3, 3]
    rv = Rotation.from_matrix(R).as_rotvec()
    angle = float(np.linalg.norm(rv))
    dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    n = max(1, int(np.ceil(max(angle / max_angle, dist / max_dist))))
    out = []
    if angle < 1e-6:  # pure translation
        for i in range(1, n + 1):
            T = T0.copy()
            T[:3, 3] += t * i / n
            out.append(T)
        return out
    w = rv / angle
    along = float(t @ w)
    c = np.linalg.lstsq(np.eye(3) - R, t - along * w, rcond=None)[0]  # a point on the screw axis
    for i in range(1, n + 1):
        s = i / n
        Rs = Rotation.from_rotvec(s * angle * w).as_matrix()
        Ts = np.eye(4)
        Ts[:3, :3] = Rs
        Ts[:3, 3] = c - Rs @ c + s * along * w
        out.append(Ts @ T0)
    out[-1] = T1.copy()
    return out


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
        self.solver = PandaPlanner(env, self.cfg, seed)
        self.keyframe_steps: dict[str, int] = {}
        self.grasp_shift: Optional[tuple[float, float]] = None  # see pick()
        self.preplace_error: Optional[tuple[float, float]] = None  # see _reached_preplace()
        # straight_lines: joint offset by which the PD arm holding its load stops short of its targets
        self._load_offset = np.zeros(len(self.solver.planner.move_group_joint_indices))
        self.obstacles = self._scene_obstacles() if obstacle_points is None else obstacle_points
        self.set_obstacles(include_moved=True)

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

    def set_obstacles(self, include_moved: bool):
        """Load the world-frame obstacle points (plus the moved object's) into mplib, in its robot-base planning
        frame (see ms_imagine.execution.backend)."""
        pts = self.obstacles
        if include_moved:
            pts = np.concatenate([pts, entity_points(self.base.moved_object, 600)])
        self.solver.planner.update_point_cloud(self.solver.points_to_base(pts), radius=self.cfg.obstacle_radius)

    def _object_in_tcp(self) -> sapien.Pose:
        """The moved object's pose in the TCP frame, as the simulator has it now."""
        return self.base.agent.tcp.pose.sp.inv() * self.base.moved_object.pose.sp

    def attach_moved_object(self):
        """Model the grasped object on the hand for planning, as ``cfg.attach`` says: its collision mesh, or its
        oriented bounding box (in the TCP frame, grown by cfg.attach_margin on every side, or by 2 %)."""
        obj = self.base.moved_object
        mesh = collision_mesh(obj)
        T_tcp_obj = self._object_in_tcp()
        if self.cfg.attach == "mesh":
            pose = np.concatenate([T_tcp_obj.p, T_tcp_obj.q])
            self.solver.planner.update_attached_mesh(mesh_file(mesh, "attached"), pose)
            return
        obb = mesh.bounding_box_oriented
        box = sapien.Pose(T_tcp_obj.to_transformation_matrix() @ np.asarray(obb.primitive.transform))
        ext = np.asarray(obb.primitive.extents)
        ext = ext * 1.02 if self.cfg.attach_margin is None else ext + 2 * self.cfg.attach_margin
        self.solver.planner.update_attached_box(ext, np.concatenate([box.p, box.q]))

    # ----------------------------------------------------------------------------------------- motions
    @property
    def steps(self) -> int:
        return int(self.base.elapsed_steps[0])

    def _at(self, pose: sapien.Pose, tol_p: float, tol_r: float) -> bool:
        ep, er = self.solver.end_error({"position": self.solver._qpos()[None, : len(self._load_offset)]}, pose)
        return ep <= tol_p and er <= tol_r

    def _move(self, pose: sapien.Pose, collide: bool, attach: bool = False, linear_only: bool = False) -> bool:
        """Screw motion if it ends on the target (mplib's screw integration drifts on long, rotating moves), else
        RRTConnect to an IK goal; linear_only moves (approach, slide) stay straight: a screw, else a chained-IK line
        (``plan_line``), then corrective screws. False (nothing executed) when no motion is found."""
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
        if plan is None or self._unreachable(plan, pose):
            return False
        self.solver.run(plan, refine=self.cfg.motion_hold_steps)
        for _ in range(2):  # corrective screws for the remaining drift
            if self._at(pose, tol_p, tol_r):
                break
            fix = self.solver.plan_screw(pose, False, False)
            if fix is None:
                break
            self.solver.run(fix, refine=self.cfg.motion_hold_steps)
        return True

    def _unreachable(self, plan, pose: sapien.Pose) -> bool:
        """A plan that ends far from its target (10x the pose tolerance): mplib's screw planner "succeeds" toward an
        unreachable pose by integrating a drifting path (one 2 m out of reach ran 129k env steps), and corrective
        screws cannot fix that; failing the stage lets a caller try another pose."""
        ep, er = self.solver.end_error(plan, pose)
        return ep > 10 * self.cfg.pose_tol[0] or er > 10 * self.cfg.pose_tol[1]

    def _line(self, pose: sapien.Pose, slow: float = 1.0, fixes: int = 2) -> bool:
        """Straight TCP line to ``pose`` (``PandaPlanner.plan_line``) at ``slow`` times its time-optimal duration,
        load-compensated: the commanded path is shifted by the joint offset at which the arm came to rest at the end of
        the previous lines, and the end is re-commanded (``fixes`` times at most) until the arm sits on it. Falls back
        to a straight screw move where the line has no IK solution."""
        plan = self.solver.plan_line(pose)
        dof = len(self._load_offset)
        if plan is None:
            return self._at(pose, 1e-3, 1e-2) or self._move(pose, collide=False, linear_only=True)
        pos = plan[0]["position"]
        if slow > 1.0 and len(pos) > 1:
            t = np.linspace(0, len(pos) - 1, int(np.ceil((len(pos) - 1) * slow)) + 1)
            pos = np.stack([np.interp(t, np.arange(len(pos)), pos[:, j]) for j in range(pos.shape[1])], 1)
        self.solver.run(dict(position=pos + self._load_offset), refine=self.cfg.motion_hold_steps)
        for _ in range(fixes):
            err = pos[-1] - self.solver._qpos()[:dof]
            if np.abs(err).max() < 2e-4:
                break
            self._load_offset += err
            self.solver.run(dict(position=(pos[-1] + self._load_offset)[None]), refine=self.cfg.motion_hold_steps)
        return True

    def _approach_for_line(self, target: sapien.Pose, above: sapien.Pose, attach: bool, then: sapien.Pose) -> bool:
        """Go to ``above`` in an arm configuration from which the straight line to ``target`` is feasible: of the IK
        solutions at ``target`` (nearest the current configuration first), the first from which straight lines lead
        to ``above`` and to ``then`` (the move after the target: lift, retreat) and whose end at ``above`` is
        collision-free, reached by an RRT path checked densely (``path_collides``). The nearest IK solution at
        ``above`` (``_move``) often runs into a joint limit along the line on long reaches; ``_move`` is the
        fallback when no such configuration is found."""
        solver, pl = self.solver, self.solver.planner
        q0 = solver._qpos()
        idx = pl.move_group_joint_indices
        with quiet():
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
                    solver.run(r, refine=self.cfg.motion_hold_steps)  # (run skips an empty path: already there)
                    return True
        return self._move(above, collide=True, attach=attach)

    def reachable(self, pose: PoseLike) -> bool:
        """Whether IK finds an arm configuration at the TCP ``pose`` clear of the collision world as loaded now: a check
        before committing to a motion, not a plan."""
        return self.solver.reachable(to_sapien(pose))

    def _hold(self, steps: int):
        """Stay still for ``steps`` env steps (gripper as it is)."""
        if steps > 0:
            self.solver.hold_gripper(self.solver.gripper_state, steps)

    # ----------------------------------------------------------------------------------------- stages
    def pick(self, pick_pose: PoseLike) -> None:
        """pre-pick, pick, close, lift. Raises StageFailed (nothing grasped) where a motion cannot be planned.
        ``grasp_shift`` is then (mm, deg): how far closing the fingers and lifting moved the object in the hand (the
        ground truth that a policy planning its place from the object as it lay does not see)."""
        pick = to_sapien(pick_pose)
        pre = pick * sapien.Pose([0, 0, -self.cfg.pre_pick_dist])
        lift_of = sapien.Pose([0, 0, self.cfg.lift_height])
        self.set_obstacles(include_moved=True)
        if self.cfg.straight_lines:
            reached = self._approach_for_line(pick, pre, False, lift_of * pick)
        else:
            reached = self._move(pre, collide=True)
        if not reached:
            raise StageFailed("pre_pick")
        self.set_obstacles(include_moved=False)
        if not (self._line(pick) if self.cfg.straight_lines else self._move(pick, collide=False, linear_only=True)):
            raise StageFailed("pick")
        self.keyframe_steps["pick"] = self.steps
        before = self._object_in_tcp()
        self.solver.hold_gripper(self.solver.CLOSED, self.cfg.gripper_steps)
        lift = lift_of * self.base.agent.tcp.pose.sp
        if self.cfg.straight_lines:
            if not self._line(lift) and not self._move(lift, collide=True):
                raise StageFailed("lift")
        else:
            # straight up where the screw can (joint limits permitting), else an RRT path around the placement
            plan = self.solver.plan_screw(lift, False, False) or self.solver.plan_rrt(lift, True, False)
            if plan is None:
                raise StageFailed("lift")
            self.solver.run(plan, refine=self.cfg.motion_hold_steps)
        self.grasp_shift = pose_gap(before, self._object_in_tcp())

    def _prepare_transport(self) -> bool:
        """Attach the grasped object (cfg.attach) and load the collision world without it; whether it is attached."""
        attach = self.cfg.attach != "none" and bool(self.base.agent.is_grasping(self.base.moved_object)[0])
        if attach:
            self.attach_moved_object()
        self.set_obstacles(include_moved=False)
        return attach

    def place(self, preplace_pose: PoseOrFn, place_pose: PoseOrFn) -> None:
        """preplace, place, open, retreat. Either pose may be a callable, evaluated when the arm gets to it (so a
        ground-truth place pose can follow how the object actually sits in the hand at the preplace pose)."""
        attach = self._prepare_transport()
        if self.cfg.straight_lines:
            return self._place_straight(preplace_pose, place_pose, attach)
        pre = _resolve(preplace_pose)
        if self.cfg.carry_height is not None:
            self._carry_over(pre, attach)
        if not self._move(pre, collide=True, attach=attach):
            raise StageFailed("preplace")
        if callable(preplace_pose):  # the object may have shifted in the hand on the way: servo once more
            pre2 = _resolve(preplace_pose)
            dp = np.linalg.norm(pre2.p - pre.p)
            dr = quat_angle(pre2.q, pre.q)
            if dp > self.cfg.pose_tol[0] or dr > self.cfg.pose_tol[1]:
                self._move(pre2, collide=False, linear_only=True)  # a correction only: go on from where the arm is
        self._reached_preplace()
        place = _resolve(place_pose)
        if self.cfg.place_linear:
            ok = self._move(place, collide=False, linear_only=True)
        else:
            ok = self._move(place, collide=True, attach=attach)
        if not ok:
            raise StageFailed("place")
        self.keyframe_steps["place"] = self.steps
        self.release_and_retreat()

    def _reached_preplace(self) -> None:
        """Record the preplace key-frame's step and ``preplace_error``: (mm, deg) between the moved object and the
        nearest of the task's preplace poses for it (object_preplace_options; nearest in translation), before any
        contact (the place's precision, as ground truth for diagnosis; the angle counts a spin about an axis of
        symmetry too)."""
        self.keyframe_steps["preplace"] = self.steps
        poses, usable = self.base.object_preplace_options()
        held = self.base.moved_object.pose.sp
        gaps = [pose_gap(P, held) for P, ok in zip(matrix_to_pose(poses[0]), usable[0].tolist()) if ok]
        self.preplace_error = min(gaps)

    def place_screw(self, place_pose: PoseOrFn) -> None:
        """The place stage along the screw from the TCP pose after the pick to the place pose (cfg.place_motion
        "screw"), each step a straight screw move without collision checks; then open and retreat."""
        self._prepare_transport()
        goal = _resolve(place_pose)
        T0 = self.base.agent.tcp.pose.sp.to_transformation_matrix()
        path = screw_interpolation(T0, goal.to_transformation_matrix(), self.cfg.screw_max_angle,
                                   self.cfg.screw_max_dist)
        for T in path:
            if not self._move(sapien.Pose(T), collide=False, linear_only=True):
                raise StageFailed("place")
        self.keyframe_steps["place"] = self.steps
        self.release_and_retreat()

    def release_and_retreat(self) -> None:
        """After the place key-frame: open, back off along the TCP -z (else straight up) and hold still; with
        cfg.release False only hold."""
        if not self.cfg.release:
            self._hold(self.cfg.hold_steps)
            return
        self.solver.hold_gripper(self.solver.OPEN, self.cfg.gripper_steps)
        self._load_offset[:] = 0  # nothing held any more
        tcp = self.base.agent.tcp.pose.sp
        back, up = tcp * sapien.Pose([0, 0, -self.cfg.retreat_dist]), sapien.Pose([0, 0, self.cfg.retreat_dist]) * tcp
        if self.cfg.straight_lines:
            ok = self._line(back, fixes=0) or self._line(up, fixes=0)
        else:
            ok = self._move(back, collide=False, linear_only=True) or self._move(up, collide=False, linear_only=True)
        if not ok:
            raise StageFailed("retreat")
        self._hold(self.cfg.hold_steps)

    def _place_straight(self, preplace_pose: PoseOrFn, place_pose: PoseOrFn, attach: bool) -> None:
        """place() with cfg.straight_lines: the place pose is resolved first, the preplace pose is reached in a
        configuration from which the straight line to it is feasible, then preplace (again, from the grasp as it is
        there), place (cfg.place_slow), open and retreat are straight lines."""
        back = sapien.Pose([0, 0, -self.cfg.retreat_dist])
        place = _resolve(place_pose)
        pre = _resolve(preplace_pose)
        if self.cfg.carry_height is not None:
            self._carry_over(pre, attach)
        if not self._approach_for_line(place, pre, attach, place * back):
            raise StageFailed("preplace")
        if not self._line(_resolve(preplace_pose)):  # load-compensated; from the grasp as it is now
            # the object shifted in the hand on the way, so far that the line cannot reach the new preplace pose from
            # this configuration: choose one for the new place pose (once); a correction only, so go on either way
            place = _resolve(place_pose)
            if self._approach_for_line(place, _resolve(preplace_pose), attach, place * back):
                self._line(_resolve(preplace_pose))
        self._reached_preplace()
        if not self._line(_resolve(place_pose), slow=self.cfg.place_slow):
            raise StageFailed("place")
        self.keyframe_steps["place"] = self.steps
        self.release_and_retreat()

    def _carry_over(self, pre: sapien.Pose, attach: bool):
        """Straight up to cfg.carry_height, turn in place, level to above ``pre`` (see ExecConfig.carry_height).  A via
        that cannot be planned is skipped: the preplace motion then starts from where the arm is."""
        now = self.base.agent.tcp.pose.sp
        z = max(self.cfg.carry_height, float(now.p[2]), float(pre.p[2]))
        for via in (sapien.Pose([now.p[0], now.p[1], z], now.q), sapien.Pose([now.p[0], now.p[1], z], pre.q),
                    sapien.Pose([pre.p[0], pre.p[1], z], pre.q)):
            self._move(via, collide=True, attach=attach)

    def wait_for_rest(self) -> None:
        """Stay still until the moved object is at rest (cfg.rest_speed), at most cfg.rest_max_steps env steps."""
        lin, ang = self.cfg.rest_speed
        for _ in range(self.cfg.rest_max_steps):
            if bool(self.base.moved_object.is_static(lin, ang)[0]):
                break
            self._hold(1)

    def result(self, failed_stage: Optional[str] = None) -> ExecResult:
        info = self.solver.last_info or self.base.get_info()
        info = {k: (v.cpu().numpy()[0] if hasattr(v, "cpu") else v) for k, v in info.items()}
        return ExecResult(
            success=bool(info.get("success", False)),
            failed_stage=failed_stage,
            keyframe_steps=dict(self.keyframe_steps),
            grasp_shift={} if self.grasp_shift is None else {"pick": self.grasp_shift},
            preplace_error={} if self.preplace_error is None else {"preplace": self.preplace_error},
            elapsed_steps=self.steps,
            info=info,
            message="" if failed_stage is None else f"could not plan stage {failed_stage!r}",
        )
