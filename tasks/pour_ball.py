"""PourBall-v1: pick up the small cup with a ball in it and pour the ball into the big cup (the paper's real-robot
Pour-Ball task). The workspace, cameras and robot are those of the real-robot setups (tasks/real_robot.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import sapien
import torch

from mani_skill.utils.geometry.rotation_conversions import axis_angle_to_matrix, matrix_to_quaternion
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SceneConfig, SimConfig

from .base import detected, frame_points, pick_and_place, sample_actor_points, tcp_pose_from_axes, yaw_quat
from .real_robot import RealRobotTaskEnv, object_half_xy, placement_half_xy
from .shapes import add_parts, mug_parts, parts_volume

__all__ = ["PourBallEnv"]

# Cup frames: bottom centre, z up.
_SMALL_R, _SMALL_H, _SMALL_WALL, _SMALL_FLOOR = 0.03, 0.07, 0.004, 0.005  # d 6 x 7 cm
_SMALL_MASS = 0.06  # kg
_BIG_R, _BIG_H, _BIG_WALL, _BIG_FLOOR = 0.055, 0.10, 0.004, 0.006  # d 11 x 10 cm
_BIG_RIN = _BIG_R - _BIG_WALL
_BALL_R, _BALL_MASS = 0.015, 0.01  # d 3 cm, 10 g
_BALL_DAMPING = (0.3, 1.0)  # linear, angular: the ball comes to rest on the big cup's floor instead of rolling on
_GRASP_Z = 0.045  # m, side grasp across the small cup 4.5 cm above its bottom
_POUR_ANGLE = math.radians(125.0)  # the small cup's tilt at the place key-frame (the notes: ~120-135 deg)
_POUR_UP = 0.085  # m, the small cup's mouth centre above the big cup's rim while it pours (its bottom 1.5 cm above
# the rim at preplace; every point of the small cup stays within 7.6 cm of its mouth centre, so it clears the rim)
_REST_LIN = 0.02  # m/s, the ball "at rest"
_CONTACT_TOL = 0.002  # m, the ball's surface may sink this far into the big cup's floor / wall (contact offset)
_SMALL_MARGIN = (0.06, 0.20)  # m, small cup centre from the object half's x edges (robot side, far side: reach)
_BIG_MARGIN = (0.08, 0.14)  # m, big cup centre from the placement half's x edges
_APPROACH = (0.0, -1.0, 0.0)  # the side grasp's approach (world), at the pick and while pouring


@register_env("PourBall-v1", max_episode_steps=400)
class PourBallEnv(RealRobotTaskEnv):
    """
    **Task Description:**
    Pick up the small blue cup standing in the object half of the workspace, with a ball in it, and pour the ball into
    the big green cup in the placement half (the paper's real-robot Pour-Ball task). The small cup is d 6 x 7 cm
    (4 mm wall, 60 g), the ball d 3 cm (10 g), the big cup d 11 x 10 cm. The key-frames: a horizontal side grasp
    across the small cup, approaching along world -y from the object half's outer edge (the Panda cannot reach a
    horizontal grasp this low along its line of sight); preplace with the small cup upright, its bottom 1.5 cm above the
    big cup's rim and its mouth over the big cup's centre; place tilts it 125 deg about the gripper's approach axis
    through its mouth, so the ball rolls out over the lip and falls into the big cup (physics, no teleporting). The
    gripper keeps holding the small cup (``ExecConfig(release=False)``). Three fixed cameras (front, left, right),
    the Panda in place of the paper's UR5 + Robotiq-85 (see tasks/real_robot.py).

    Roles: P_a is the big cup, P_b the small cup. The ball, mostly hidden inside the small cup, is in neither role
    (it has its own segmentation id): it is what the task moves by pouring, not by a rigid placement.

    **Randomizations:**
    - The small cup (with the ball resting on its floor): uniform yaw, centre uniform in the object half (6 cm inside
      its edge on the robot's side, 20 cm on the far side (the side grasp's reach), 8 cm from the dividing line and
      from the outer edge).
    - The big cup: uniform yaw, centre uniform in the placement half (8 cm inside its edges, 14 cm on the far side).
    - One of four instructions.

    **Success Conditions:**
    - Detected (RLBench-style, on the ball's collision surface): every sampled point of the ball is inside the big
      cup's inner cylinder (d 10.2 cm, from its floor's top to its rim, 2 mm contact tolerance); and
    - the ball is at rest (< 2 cm/s). Holding the small cup is allowed (pouring does not release it).
    Success is where the poured ball rests, not a pose of the small cup: setting the small cup at
    ``object_goal_pose()`` pours nothing, so ``success_goal_state()`` names the ball and its resting pose for the
    tests.
    """

    GROUP = "real-robot"
    SHORT_NAME = "pour-ball"
    PAPER_ORDER = 9
    PAPER = {"imagine": {10: 93.3}, "stages": {"pick": 93.3, "place": 100.0}}  # place: of the picks
    MODELS = "real_robot"
    # pour: keep holding the cup at the place key-frame, and let the ball come to rest
    EXEC_CONFIG = dataclasses.replace(RealRobotTaskEnv.EXEC_CONFIG, release=False, hold_steps=30)

    INSTRUCTIONS = (
        "pour the ball into the big cup",
        "pour the ball from the small cup into the big cup",
        "pick up the small cup and pour the ball into the green cup",
        "empty the blue cup into the green cup",
    )
    KEYFRAMES = pick_and_place(
        "pick up the small cup",
        "hold the small cup above the big cup",
        "pour the ball into the big cup",
    )
    REQUIRE_RELEASE = False

    @property
    def _default_sim_config(self):  # noqa: D102
        return SimConfig(scene_config=SceneConfig(solver_position_iterations=25))

    # --------------------------------------------------------------------------------------------- scene
    def _load_task(self, options: dict):
        parts = mug_parts(_BIG_R, _BIG_H, _BIG_WALL, _BIG_FLOOR, None, n=24)
        b = self.scene.create_actor_builder()
        add_parts(b, parts, (0.15, 0.6, 0.25))
        b.initial_pose = sapien.Pose([-0.1, -0.13, 0])
        self.big_cup = b.build_kinematic(name="big_cup")

        mat = sapien.physx.PhysxMaterial(static_friction=1.0, dynamic_friction=1.0, restitution=0.0)
        parts = mug_parts(_SMALL_R, _SMALL_H, _SMALL_WALL, _SMALL_FLOOR, None, n=16)
        b = self.scene.create_actor_builder()
        add_parts(b, parts, (0.15, 0.3, 0.85), mat, _SMALL_MASS / parts_volume(parts), patch_radius=0.008,
                  min_patch_radius=0.004)
        b.initial_pose = sapien.Pose([-0.1, 0.12, 0])
        self.small_cup = b.build(name="small_cup")
        self.moved_object = self.small_cup

        ball_mat = sapien.physx.PhysxMaterial(static_friction=0.6, dynamic_friction=0.6, restitution=0.1)
        b = self.scene.create_actor_builder()
        add_parts(b, [("sphere", sapien.Pose(), (_BALL_R,))], (0.95, 0.45, 0.05), ball_mat,
                  _BALL_MASS / (4 / 3 * math.pi * _BALL_R**3))
        b.initial_pose = sapien.Pose([-0.1, 0.12, _SMALL_FLOOR + _BALL_R])
        self.ball = b.build(name="ball")
        self._ball_pts = sample_actor_points(self.ball, 256)
        for obj in self.ball._objs:
            body = obj.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
            body.set_linear_damping(_BALL_DAMPING[0])
            body.set_angular_damping(_BALL_DAMPING[1])

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b = len(env_idx)
        dev = self.device
        rng = self._batched_episode_rng[env_idx]
        u_s = np.asarray(rng.uniform(0.0, 1.0, size=(2,))).reshape(b, 2)
        u_b = np.asarray(rng.uniform(0.0, 1.0, size=(2,))).reshape(b, 2)
        yaws = torch.as_tensor(np.asarray(rng.uniform(-np.pi, np.pi, size=(2,))).reshape(b, 2), dtype=torch.float32,
                               device=dev)
        zero = torch.zeros(b, 3, device=dev)
        p = torch.zeros(b, 3, device=dev)
        p[:, :2] = torch.as_tensor(placement_half_xy(u_b, _BIG_MARGIN), dtype=torch.float32, device=dev)
        self.big_cup.set_pose(Pose.create_from_pq(p, yaw_quat(yaws[:, 0])))
        p = torch.zeros(b, 3, device=dev)
        p[:, :2] = torch.as_tensor(object_half_xy(u_s, _SMALL_MARGIN), dtype=torch.float32, device=dev)
        p[:, 2] = 5e-4
        self.small_cup.set_pose(Pose.create_from_pq(p, yaw_quat(yaws[:, 1])))
        p = p.clone()
        p[:, 2] = _SMALL_FLOOR + _BALL_R + 1e-3
        self.ball.set_pose(Pose.create_from_pq(p, torch.tensor([1.0, 0, 0, 0], device=dev).expand(b, 4)))
        for a in (self.small_cup, self.ball):
            a.set_linear_velocity(zero)
            a.set_angular_velocity(zero)

    # --------------------------------------------------------------------------------------------- task API
    def role_entities(self):
        return {"a": [self.big_cup], "b": [self.small_cup]}

    def grasp_pose(self) -> Pose:
        """Horizontal side grasp across the small cup 4.5 cm above its bottom, approaching along world -y (from the
        outer edge of the object half), fingers closing along world x, the hand's x axis down (the twin whose wrist
        keeps the range to turn the cup over at the place key-frame). The Panda reaches a cup on the table from the
        side, not from the robot's side: a horizontal approach along the robot's line of sight cannot reach that low
        without its wrist flipped."""
        c = self.small_cup.pose.p.clone()
        c[:, 2] += _GRASP_Z
        approach = torch.tensor(_APPROACH, device=self.device).expand_as(c)
        ez = torch.tensor([0.0, 0.0, 1.0], device=self.device).expand_as(c)
        return tcp_pose_from_axes(approach, torch.cross(ez, approach, dim=-1), c)  # x = y cross z = down

    def _pour_frame(self):
        """(mouth point (B, 3), tilt rotation (B, 3, 3), upright cup rotation (B, 3, 3)).

        The small cup pours with its mouth centre _POUR_UP above the big cup's centre. Upright (preplace), it spins so
        that the gripper (current grasp, or the planned one) approaches horizontally along world -y, as at the pick;
        it tilts by _POUR_ANGLE about that axis through the mouth, away from the robot with the hand's x axis down
        (joint 7 then turns from ~0 to ~-2.2 rad), toward it with the x axis up (the twin grasp: from ~2.8 rad)."""
        dev = self.device
        mouth = self.big_cup.pose.p.clone()
        mouth[:, 2] = _BIG_H + _POUR_UP
        h = torch.tensor(_APPROACH, device=dev).expand_as(mouth)
        ez = torch.tensor([0.0, 0.0, 1.0], device=dev).expand_as(mouth)
        R_ot = self.object_in_tcp().to_transformation_matrix()[:, :3, :3]  # cup axes in TCP coordinates
        a = R_ot[:, 2, :].clone()  # the TCP approach axis in cup coordinates
        x_up = R_ot[:, 0, 2] >= 0  # the TCP x axis along the cup's axis (up while the cup is upright)
        a[:, 2] = 0
        small = a.norm(dim=-1, keepdim=True) < 1e-3
        a = torch.where(small, torch.tensor([1.0, 0.0, 0.0], device=dev).expand_as(a), a)
        u = a / a.norm(dim=-1, keepdim=True)
        src = torch.stack([u, torch.cross(ez, u, dim=-1), ez], -1)
        dst = torch.stack([h, torch.cross(ez, h, dim=-1), ez], -1)
        R_up = dst @ src.transpose(1, 2)
        sense = torch.where(x_up, 1.0, -1.0)
        R_tilt = axis_angle_to_matrix(h * (sense * _POUR_ANGLE)[:, None])
        return mouth, R_tilt, R_up

    def object_preplace_pose(self) -> Pose:
        """The small cup upright, its mouth centre _POUR_UP above the big cup's centre (bottom 1.5 cm above the rim)."""
        mouth, _, R_up = self._pour_frame()
        p = mouth - _SMALL_H * R_up[:, :, 2]
        return Pose.create_from_pq(p, matrix_to_quaternion(R_up))

    def object_goal_pose(self) -> Pose:
        """The place key-frame: the preplace pose tilted by 125 deg about the approach axis through the cup's mouth."""
        mouth, R_tilt, R_up = self._pour_frame()
        R = R_tilt @ R_up
        p = mouth - _SMALL_H * R[:, :, 2]
        return Pose.create_from_pq(p, matrix_to_quaternion(R))

    def ball_goal_pose(self) -> Pose:
        """The ball resting on the big cup's floor at its centre (where success is checked: ``ball_in_big_cup``)."""
        p = self.big_cup.pose.p.clone()
        p[:, 2] += _BIG_FLOOR + _BALL_R
        return Pose.create_from_pq(p, torch.tensor([1.0, 0, 0, 0], device=self.device).expand(p.shape[0], 4))

    def success_goal_state(self):
        """(actor, batched Pose) at which success holds by construction: the ball resting at ``ball_goal_pose()``
        (the tests set it there, and 3 cm off, in place of the moved object at its goal)."""
        return self.ball, self.ball_goal_pose()

    def ball_in_big_cup(self) -> torch.Tensor:
        """(B,) bool: all of the ball's collision-surface points inside the big cup's inner cylinder."""
        q = frame_points(self.ball.pose, self._ball_pts, self.big_cup.pose)  # (B, N, 3) in the big cup's frame
        inside = (q[..., :2].norm(dim=-1) <= _BIG_RIN + _CONTACT_TOL) & (q[..., 2] >= _BIG_FLOOR - _CONTACT_TOL)
        return detected(inside & (q[..., 2] <= _BIG_H), "all")

    def _goal_detected(self):
        return self.ball_in_big_cup() & (self.ball.linear_velocity.norm(dim=-1) <= _REST_LIN)

    def off_goal_offsets(self):
        """Offsets of the ball's resting pose: 3 cm down (through the floor). The big cup's bore is 10.2 cm wide and
        10 cm deep, so the ball 3 cm up or sideways is still inside it (a success)."""
        return [np.array([0.0, 0.0, -0.03])]

    def _extra_metrics(self):
        rel = (self.small_cup.pose.inv() * self.ball.pose).p  # the ball in the small cup's frame
        in_small = (rel[:, :2].norm(dim=-1) <= _SMALL_R) & (rel[:, 2] >= 0) & (rel[:, 2] <= _SMALL_H)
        return {"ball_in_big_cup": self.ball_in_big_cup(), "ball_in_small_cup": in_small}
