"""PlugFlower-v1: pick up the flower lying on the table and plug it, stem first, into the mug (the paper's real-robot
Plug-Flower task). The workspace, cameras and robot are those of the real-robot setups (tasks/real_robot.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import sapien
import torch
from transforms3d.euler import euler2quat

from mani_skill.utils.geometry.rotation_conversions import matrix_to_quaternion
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SceneConfig, SimConfig

from .base import detected, frame_points, pick_and_place, sample_actor_points, tcp_pose_from_axes, yaw_quat
from .real_robot import RealRobotTaskEnv, object_half_xy, placement_half_xy
from .shapes import add_parts, mug_parts

__all__ = ["PlugFlowerEnv"]

# Flower frame: origin at the centre of the stem's lower end cap, z along the stem toward the bloom.
_STEM_R, _STEM_LEN = 0.003, 0.275  # m: capsule d 0.6 cm, axis 27.5 cm from end-cap centre to the bloom's centre (28 cm)
_BLOOM_R = 0.035  # m, sphere at the stem's upper end
_LEAF_Z, _LEAF_HALF = 0.12, (0.0015, 0.015, 0.008)  # m: a pair of leaves 12 cm up the stem, 3 x 1.6 cm, 3 mm thick
_STEM_DENSITY, _BLOOM_DENSITY = 700.0, 60.0  # kg/m^3: 5.4 g stem, 10.8 g bloom
_GRASP_Z = 0.19  # m, up the stem from the lower end (4.8 cm below the flower's centre of mass, 5 cm below the bloom)
_TILT = math.asin((_BLOOM_R - _STEM_R) / _STEM_LEN)  # rad, the stem's slope lying on the table (6.7 deg)
_YAW_HALF = math.radians(30.0)  # the stem lies within +-30 deg of world x, bloom either way
# Mug frame: bottom centre, z up, handle on +x. Inner d 7 x 10 cm (wall and floor 5 mm).
_MUG_R, _MUG_WALL, _MUG_FLOOR = 0.04, 0.005, 0.005
_MUG_H = _MUG_FLOOR + 0.10
_MUG_RIN = _MUG_R - _MUG_WALL
_HANDLE = dict(z=(0.03, 0.08), x=0.062, t=0.009, w=0.006)
_INSIDE = 0.03  # m, the lower part of the stem that must be inside the mug
_TAIL_UP = 0.02  # m, the stem's lower end at most this far above the mug's floor (plugged in, resting on the floor)
_TAIL_DOWN = 0.003  # m, the stem's surface may sink this far into the mug's floor / wall (contact offset)
_FLOWER_Y = (0.105, 0.135)  # m, world y range of the flower's middle (so it lies inside the object half)
_FLOWER_X_MARGIN = 0.16  # m, flower middle from the object half's x edges


@register_env("PlugFlower-v1", max_episode_steps=400)
class PlugFlowerEnv(RealRobotTaskEnv):
    """
    **Task Description:**
    Pick up the flower lying in the object half of the workspace by its stem and plug it, stem first, into the mug in
    the placement half (the paper's real-robot Plug-Flower task). The flower is a stem (capsule d 0.6 x 28 cm) with a
    bloom (sphere d 7 cm) and a pair of leaves, 17 g; the mug has an inner d 7 x 10 cm and a C handle. The key-frames:
    a top-down grasp across the stem 19 cm from its lower end; preplace with the flower upright, its lower end 13 cm
    above its resting place (3.3 cm above the rim); place lowers it into the mug to 1 cm above the floor, where the
    gripper opens (the flower then leans against the rim). Three fixed cameras (front, left, right), the Panda in place
    of the paper's UR5 + Robotiq-85 (see tasks/real_robot.py).

    **Randomizations:**
    - The flower lies on the table with its stem within +-30 deg (uniform) of world x, the bloom toward +x or -x
      (uniform), its middle uniform in the object half (x 16 cm inside the edges, y in [0.105, 0.135] m), so that it
      lies in the object half.
    - The mug: uniform yaw in [-180, 180] deg, centre uniform in the placement half 8 cm inside its edges (6 cm on the
      robot's side, 14 cm on the far side).
    - One of four instructions.

    **Success Conditions:**
    - Detected (RLBench-style, on the flower's collision surface): every sampled point of the lower 3 cm of the stem
      is inside the mug's inner cylinder (d 7 cm, from its floor's top to its rim, 3 mm contact tolerance), and the
      stem's lowest point is at most 2 cm above the floor's top (the flower stands or leans in the mug, resting on
      its floor, not held above it); and
    - NothingGrasped: the gripper does not hold the flower.
    """

    GROUP = "real-robot"
    SHORT_NAME = "plug-flower"
    PAPER_ORDER = 8
    PAPER = {"imagine": {10: 93.3}, "stages": {"pick": 100.0, "place": 93.3}}  # place: of the picks
    MODELS = "real_robot"
    # the flower's spin about its stem is free: the place lowering it must keep the spin its preplace has
    EXEC_CONFIG = dataclasses.replace(RealRobotTaskEnv.EXEC_CONFIG, place_follows_preplace=True)

    INSTRUCTIONS = (
        "plug the flower into the mug",
        "put the flower in the mug",
        "place the flower in the mug",
        "stand the flower in the mug",
    )
    KEYFRAMES = pick_and_place(
        "pick up the flower by its stem",
        "hold the flower upright above the mug",
        "plug the flower into the mug",
    )
    PREPLACE_HEIGHT = 0.13
    PLACE_CLEARANCE = 0.01

    @property
    def _default_sim_config(self):  # noqa: D102
        # 25 solver position iterations (ManiSkill default 15): the thin stem stays put between the finger pads
        return SimConfig(scene_config=SceneConfig(solver_position_iterations=25))

    # --------------------------------------------------------------------------------------------- scene
    def _load_task(self, options: dict):
        parts = mug_parts(_MUG_R, _MUG_H, _MUG_WALL, _MUG_FLOOR, _HANDLE)
        b = self.scene.create_actor_builder()
        add_parts(b, parts, (0.92, 0.92, 0.88), handle_rgb=(0.2, 0.35, 0.75), n_body=len(parts) - 3)
        b.initial_pose = sapien.Pose([-0.1, -0.13, 0])
        self.vase = b.build_kinematic(name="mug")

        mat = sapien.physx.PhysxMaterial(static_friction=1.2, dynamic_friction=1.2, restitution=0.0)
        kw = dict(patch_radius=0.006, min_patch_radius=0.003)
        b = self.scene.create_actor_builder()
        up = sapien.Pose([0, 0, _STEM_LEN / 2], euler2quat(0, -np.pi / 2, 0))  # capsule axis (local x) -> z
        add_parts(b, [("capsule", up, (_STEM_R, _STEM_LEN / 2))], (0.2, 0.55, 0.15), mat, _STEM_DENSITY, **kw)
        add_parts(b, [("sphere", sapien.Pose([0, 0, _STEM_LEN]), (_BLOOM_R,))], (0.9, 0.25, 0.45), mat, _BLOOM_DENSITY,
                  **kw)
        leaves = [("box", sapien.Pose([0, s * (_STEM_R + _LEAF_HALF[1]), _LEAF_Z]), _LEAF_HALF) for s in (1, -1)]
        add_parts(b, leaves, (0.25, 0.6, 0.2), mat, _STEM_DENSITY, **kw)
        b.initial_pose = sapien.Pose([-0.1, 0.12, 0.05], euler2quat(0, np.pi / 2, 0))
        self.flower = b.build(name="flower")
        self.moved_object = self.flower
        pts = sample_actor_points(self.flower, 6000)
        self._tail_pts = pts[pts[:, 2] <= _INSIDE]  # the lower 3 cm of the stem's surface (~110 points)

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b = len(env_idx)
        dev = self.device
        rng = self._batched_episode_rng[env_idx]
        yaw = np.asarray(rng.uniform(-_YAW_HALF, _YAW_HALF, size=(1,))).reshape(b)
        yaw = yaw + np.pi * np.asarray(rng.randint(0, 2, size=(1,))).reshape(b)
        u_f = np.asarray(rng.uniform(0.0, 1.0, size=(2,))).reshape(b, 2)
        u_m = np.asarray(rng.uniform(0.0, 1.0, size=(2,))).reshape(b, 2)
        mug_yaw = np.asarray(rng.uniform(-np.pi, np.pi, size=(1,))).reshape(b)

        xy = placement_half_xy(u_m)
        p = torch.zeros(b, 3, device=dev)
        p[:, :2] = torch.as_tensor(xy, dtype=torch.float32, device=dev)
        self.vase.set_pose(Pose.create_from_pq(p, yaw_quat(torch.as_tensor(mug_yaw, dtype=torch.float32, device=dev))))

        mid = object_half_xy(u_f, (_FLOWER_X_MARGIN, _FLOWER_X_MARGIN), (0.0, 0.0))
        mid[:, 1] = _FLOWER_Y[0] + (_FLOWER_Y[1] - _FLOWER_Y[0]) * u_f[:, 1]
        yaw_t = torch.as_tensor(yaw, dtype=torch.float32, device=dev)
        lie = torch.tensor(euler2quat(0, np.pi / 2 - _TILT, 0), dtype=torch.float32, device=dev).expand(b, 4)
        q = (Pose.create_from_pq(q=yaw_quat(yaw_t)) * Pose.create_from_pq(q=lie)).q
        half = _STEM_LEN / 2 * math.cos(_TILT)
        tail = torch.zeros(b, 3, device=dev)
        tail[:, 0] = torch.as_tensor(mid[:, 0], dtype=torch.float32, device=dev) - half * torch.cos(yaw_t)
        tail[:, 1] = torch.as_tensor(mid[:, 1], dtype=torch.float32, device=dev) - half * torch.sin(yaw_t)
        tail[:, 2] = _STEM_R + 5e-4
        self.flower.set_pose(Pose.create_from_pq(tail, q))
        self.flower.set_linear_velocity(torch.zeros(b, 3, device=dev))
        self.flower.set_angular_velocity(torch.zeros(b, 3, device=dev))

    # --------------------------------------------------------------------------------------------- task API
    def role_entities(self):
        return {"a": [self.vase], "b": [self.flower]}

    def grasp_pose(self) -> Pose:
        """Top-down across the stem 19 cm from its lower end, fingers closing horizontally across it; of the two
        twins, the one whose TCP x axis (along the stem) points away from the robot."""
        T = self.flower.pose.to_transformation_matrix()
        ez = T[:, :3, 2]
        center = T[:, :3, 3] + _GRASP_Z * ez
        up = torch.zeros_like(ez)
        up[:, 2] = 1.0
        closing = torch.cross(up, ez, dim=-1)
        closing = closing / closing.norm(dim=-1, keepdim=True)
        fwd = center - torch.tensor([-0.615, 0.0, 0.0], device=self.device)
        x_axis = torch.cross(closing, -up, dim=-1)  # TCP x = y cross z with z = down
        closing = torch.where((x_axis * fwd).sum(-1, keepdim=True) >= 0, closing, -closing)
        return tcp_pose_from_axes(-up, closing, center)

    def object_goal_pose(self) -> Pose:
        """The flower upright in the mug, the stem's lower end resting on the floor at the mug's axis. The flower is
        symmetric enough about its stem that its spin is free: the one where the gripper (current grasp, or the
        planned one) approaches horizontally along world -y if the hand's x axis then points down the stem, along +y
        if it points up (the Panda's wrist reaches those from the side, with joint 7 mid-range; a horizontal approach
        straight away from the robot is out of its reach here)."""
        R_ot = self.object_in_tcp().to_transformation_matrix()[:, :3, :3]  # flower axes in TCP coordinates
        v = R_ot[:, :, 2]  # the stem direction in TCP coordinates
        ez = torch.zeros_like(v)
        ez[:, 2] = 1.0  # the TCP approach axis (TCP coordinates), and world up
        a = ez - (ez * v).sum(-1, keepdim=True) * v
        a = a / a.norm(dim=-1, keepdim=True)
        src = torch.stack([v, a, torch.cross(v, a, dim=-1)], -1)
        h = torch.zeros_like(v)
        h[:, 1] = torch.where(v[:, 0] >= 0, 1.0, -1.0)  # TCP x up the stem: approach +y, else -y
        dst = torch.stack([ez, h, torch.cross(ez, h, dim=-1)], -1)
        R = dst @ src.transpose(1, 2) @ R_ot  # world R of the flower
        p = self.vase.pose.p.clone()
        p[:, 2] = _MUG_FLOOR + _STEM_R + 5e-4
        return Pose.create_from_pq(p, matrix_to_quaternion(R))

    def _goal_detected(self):
        q = frame_points(self.flower.pose, self._tail_pts, self.vase.pose)  # (B, N, 3) in the mug's frame
        inside = (q[..., :2].norm(dim=-1) <= _MUG_RIN + _TAIL_DOWN) & (q[..., 2] >= _MUG_FLOOR - _TAIL_DOWN)
        inside &= q[..., 2] <= _MUG_H
        low = q[..., 2].amin(-1) - _MUG_FLOOR  # the stem's lowest point above the floor's top
        return detected(inside, "all") & (low <= _TAIL_UP)

    def off_goal_offsets(self):
        """3 cm up (held above the floor) and 3 cm down (through it). Sideways, 3 cm still leaves the stem inside
        the 7 cm bore, which is a success."""
        return [np.array([0, 0, 0.03]), np.array([0, 0, -0.03])]
