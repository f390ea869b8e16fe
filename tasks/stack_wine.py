"""StackWine-v1: slide the wine bottle into the named slot of the wine rack (RLBench stack_wine)."""

from __future__ import annotations

import numpy as np
import sapien
import torch
from transforms3d.euler import euler2quat

from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SceneConfig, SimConfig

from .base import (
    ImagineTaskEnv,
    detected,
    local_to_world,
    pick_and_place,
    points_in_cylinder,
    tcp_pose_from_axes,
    world_points,
    yaw_quat,
)

# Geometry (m). Rack frame: centre of the rack footprint on the table, z up; slots (grooves between dowels) run
# along y, the bottle slides in along -y from the +y side.
_DOWEL_X = (-0.15, -0.09, -0.03, 0.03, 0.09, 0.15)  # 6 dowels per layer, 6 cm pitch
_DOWEL_R, _DOWEL_HALF_LEN = 0.0064, 0.09  # d 1.28 x 18 cm
_LOWER_Z, _UPPER_Z = 0.0924, 0.1634  # dowel axes, layers 7.1 cm apart; a bottle in a groove has its axis at 11.3 cm
_SLOT_X = {"left": 0.06, "middle": 0.0, "right": -0.06}  # rack x of the slots, as seen facing the slot mouths
_SLOT_NAMES = ("left", "middle", "right")
_SLOT_Z = 0.113  # bottle axis height in a slot
_RACK_HALF_X = 0.1645  # 32.9 cm
_BOARD = ((0.005, 0.10, 0.086),)  # end board half size (1 x 20 x 17.2 cm)
_RAIL_HALF = (0.1595, 0.005, 0.009)  # rails along x, front and back of the lower layer
_RAIL_Y = 0.095
_RAIL_Z = (0.061,)  # rail centres: front/back rails under the lower dowels (top 7 cm, below the bottle's path)
# Bottle frame: centre of its base, z along the bottle.
_BODY_R, _BODY_H = 0.030, 0.180
_NECK_R, _NECK_H = 0.01215, 0.0729
_BOTTLE_MASS = 0.15  # kg (RLBench 0.54; see the class docstring)
_GRASP_Z = 0.24  # m, bottle-frame height of the neck grasp (neck spans 18..25.3 cm)
_SENSOR_R, _SENSOR_LEN = 0.02, 0.20  # slot sensor: cylinder r 2 cm, 20 cm long along -y
_SENSOR_Y = 0.10  # rack y of the sensor mouth
_GOAL_BASE_Y = -0.09  # rack y of the bottle base when stacked (body spans -9..+9 cm)
_PREPLACE_BACK = 0.20  # m along +y out of the rack (RLBench slides 20 cm)
_TASK_ORIGIN = (-0.12, 0.0)
_RACK_OFFSET = (0.0, -0.12)  # task frame
_BOTTLE_OFFSET = (0.0, 0.24)  # task frame
_YAW_RANGE = np.pi / 4


@register_env("StackWine-v1", max_episode_steps=500)
class StackWineEnv(ImagineTaskEnv):
    """
    **Task Description:**
    Pick up the upright wine bottle by its neck, turn it horizontal and slide it, base first, into the slot of the
    wine rack named in the instruction (left / middle / right as seen facing the rack's front, where the slot mouths are;
    at yaw 0 the front faces +y and "left" is the slot farthest from the robot)
    (RLBench stack_wine; the paper's "at one of three specified locations"). The rack has two layers of six dowels
    (d 1.28 x 18 cm, 6 cm pitch, 7.1 cm apart) between end boards; the bottle (body d 6 x 18, neck d 2.43 x 7.29 cm)
    lies in the groove between two lower dowels with its axis 11.3 cm above the table. The rack is 20 cm
    deep (RLBench 24.2) so the gripper holding the neck clears its end boards. The bottle weighs 0.15 kg, not
    RLBench's 0.54: PhysX's torsional friction at the Panda's finger pads cannot hold a 0.54 kg bottle horizontal by
    its neck (it swings 45-75 deg in the grasp); at 0.15 kg, with 40 solver iterations, it stays within ~2 deg.

    **Randomizations:**
    - The layout (rack, and the bottle standing 36 cm in front of its centre) yaws uniformly in [-45, 45] deg about the task origin
      at world (-0.12, 0) (RLBench base_rotation_bounds).
    - The target slot is uniform over left / middle / right (3 variations), named in one of four instructions.

    **Success Conditions:**
    - Detected: at least half of the points on the bottle body's axis are inside the target slot's sensor
      (cylinder r 2 cm, 20 cm long along the slot, axis 11.3 cm above the table). RLBench counts any part of the
      bottle, which a bottle 3 cm beside the slot would still touch. No NothingGrasped (as in RLBench).
    """

    GROUP = "rlbench"
    SHORT_NAME = "stack-wine"
    MODELS = "rlbench"
    PAPER_ORDER = 1
    PAPER = {"imagine": {1: 2.67, 5: 97.33, 10: 97.33}, "rpdiff": {10: 32.0}, "expert": 100.0}

    INSTRUCTIONS = (
        "stack the wine bottle at the {slot} slot",
        "slide the bottle onto the wine rack at the {slot} slot",
        "put the wine away in the {slot} slot",
        "place the wine bottle on the wine rack at the {slot} slot",
    )
    KEYFRAMES = pick_and_place(
        "pick up the wine by the neck",
        "preplace the wine in front of the {slot} slot of the rack",
        "place the wine on the rack at the {slot} slot",
    )
    REQUIRE_RELEASE = False
    PLACE_CLEARANCE = 0.015  # slide in 1.5 cm above the resting height (mid-way between the layers), then release

    @property
    def _default_sim_config(self):  # noqa: D102
        # 40 solver position iterations (ManiSkill default 15): with 15 the bottle held by its neck swings 5-35 deg
        # in the grasp while it is turned horizontal; with 40 it stays within ~1.5 deg.
        return SimConfig(scene_config=SceneConfig(solver_position_iterations=40))

    # --------------------------------------------------------------------------------------------- scene
    def _load_task(self, options: dict):
        wood = sapien.render.RenderMaterial(base_color=[0.55, 0.33, 0.15, 1])
        dowel = sapien.render.RenderMaterial(base_color=[0.85, 0.7, 0.45, 1])
        b = self.scene.create_actor_builder()
        along_y = euler2quat(0, 0, np.pi / 2)  # cylinder axis (local x) -> y
        for z in (_LOWER_Z, _UPPER_Z):
            for x in _DOWEL_X:
                pose = sapien.Pose([x, 0, z], along_y)
                b.add_cylinder_collision(pose, _DOWEL_R, _DOWEL_HALF_LEN)
                b.add_cylinder_visual(pose, _DOWEL_R, _DOWEL_HALF_LEN, material=dowel)
        for sx in (1, -1):
            pose = sapien.Pose([sx * (_RACK_HALF_X - _BOARD[0][0]), 0, _BOARD[0][2]])
            b.add_box_collision(pose, _BOARD[0])
            b.add_box_visual(pose, _BOARD[0], material=wood)
        for z in _RAIL_Z:
            for sy in (1, -1):
                pose = sapien.Pose([0, sy * _RAIL_Y, z])
                b.add_box_collision(pose, _RAIL_HALF)
                b.add_box_visual(pose, _RAIL_HALF, material=wood)
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0] + _RACK_OFFSET[0], _TASK_ORIGIN[1] + _RACK_OFFSET[1], 0])
        self.rack = b.build_kinematic(name="wine_rack")

        mat = sapien.physx.PhysxMaterial(static_friction=1.5, dynamic_friction=1.5, restitution=0.0)
        glass = sapien.render.RenderMaterial(base_color=[0.05, 0.4, 0.12, 1])
        b = self.scene.create_actor_builder()
        up = euler2quat(0, -np.pi / 2, 0)  # cylinder axis (local x) -> z
        vol = np.pi * (_BODY_R**2 * _BODY_H + _NECK_R**2 * _NECK_H)
        for r, h, z0 in ((_BODY_R, _BODY_H, 0.0), (_NECK_R, _NECK_H, _BODY_H)):
            pose = sapien.Pose([0, 0, z0 + h / 2], up)
            b.add_cylinder_collision(pose, r, h / 2, material=mat, density=_BOTTLE_MASS / vol)
            b.add_cylinder_visual(pose, r, h / 2, material=glass)
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0] + _BOTTLE_OFFSET[0], _TASK_ORIGIN[1] + _BOTTLE_OFFSET[1], 0])
        self.bottle = b.build(name="wine_bottle")
        self.moved_object = self.bottle

        self._detector_pts = torch.zeros(19, 3)
        self._detector_pts[:, 2] = torch.linspace(0.0, _BODY_H, 19)  # body axis
        self.slot_idx = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        yaw = torch.as_tensor(rng.uniform(-_YAW_RANGE, _YAW_RANGE, size=(1,)).reshape(b), dtype=torch.float32)
        slot = torch.as_tensor(rng.randint(0, 3, size=(1,)).reshape(b), dtype=torch.long)
        self.slot_idx[env_idx] = slot.to(self.slot_idx.device)
        p = torch.zeros(b, 3)
        p[:, 0], p[:, 1] = _TASK_ORIGIN[0], _TASK_ORIGIN[1]
        task = Pose.create_from_pq(p, yaw_quat(yaw))
        self.rack.set_pose(local_to_world(task, (*_RACK_OFFSET, 0.0)))
        self.bottle.set_pose(local_to_world(task, (*_BOTTLE_OFFSET, 0.0)))

    def instruction_fields(self, i: int) -> dict:
        return {"slot": _SLOT_NAMES[int(self.slot_idx[i])]}

    # --------------------------------------------------------------------------------------------- task API
    def role_entities(self):
        return {"a": [self.rack], "b": [self.bottle]}

    def _slot_frame(self) -> Pose:
        """Batched rack-aligned frame at the mouth of the target slot (on the slot axis, at the rack's +y side)."""
        xs = torch.tensor([_SLOT_X[n] for n in _SLOT_NAMES], device=self.device)[self.slot_idx]
        p = torch.stack([xs, torch.full_like(xs, _SENSOR_Y), torch.full_like(xs, _SLOT_Z)], -1)
        return self.rack.pose * Pose.create_from_pq(p, torch.tensor([1.0, 0, 0, 0], device=self.device).expand(len(xs), 4))

    def grasp_pose(self) -> Pose:
        """Horizontal side grasp on the upright neck, approaching along the rack's +y (from the rack's side), fingers
        closing along the rack's x: a 90 deg pitch of the hand then lays the bottle base-first toward the slot."""
        R_rack = self.rack.pose.to_transformation_matrix()[:, :3, :3]
        T = self.bottle.pose.to_transformation_matrix()
        center = T[:, :3, 3] + _GRASP_Z * T[:, :3, 2]
        return tcp_pose_from_axes(R_rack[:, :, 1], R_rack[:, :, 0], center)

    def object_goal_pose(self) -> Pose:
        """Bottle lying in the target slot, base at the back (bottle z = rack +y). The bottle is symmetric about its
        axis; its spin is the one that makes the gripper (current grasp, or the planned one) approach top-down."""
        slot = self._slot_frame()
        Rr = slot.to_transformation_matrix()[:, :3, :3]
        xr, yr = Rr[:, :, 0], Rr[:, :, 1]
        R_ot = self.object_in_tcp().to_transformation_matrix()[:, :3, :3]  # object -> tcp coordinates
        a = R_ot[:, 2, :].clone()  # tcp approach axis in the object frame
        a[:, 2] = 0
        small = a.norm(dim=-1, keepdim=True) < 1e-3
        a = torch.where(small, torch.tensor([0.0, 1.0, 0.0], device=self.device).expand_as(a), a)
        u = a / a.norm(dim=-1, keepdim=True)
        ez = torch.tensor([0.0, 0.0, 1.0], device=self.device).expand_as(u)
        v = torch.cross(ez, u, dim=-1)
        src = torch.stack([u, v, ez], -1)  # object-frame columns
        down = -ez
        dst = torch.stack([down, -xr, yr], -1)  # their world images at the goal
        R = dst @ src.transpose(1, 2)
        from mani_skill.utils.geometry.rotation_conversions import matrix_to_quaternion

        p = slot.p + (_GOAL_BASE_Y - _SENSOR_Y) * yr
        return Pose.create_from_pq(p, matrix_to_quaternion(R))

    def object_preplace_pose(self) -> Pose:
        g = self.object_goal_pose()
        back = self.rack.pose.to_transformation_matrix()[:, :3, 1] * _PREPLACE_BACK
        back[:, 2] += self.PLACE_CLEARANCE  # slide in level with the place key-frame
        return Pose.create_from_pq(g.p + back, g.q)

    def _sensor_pose(self) -> Pose:
        """Sensor frame: origin at the slot mouth, z along -y of the rack (into the slot)."""
        q = torch.tensor(euler2quat(np.pi / 2, 0, 0), dtype=torch.float32, device=self.device)  # z -> -y
        return local_to_world(self._slot_frame(), (0.0, 0.0, 0.0), q)

    def _goal_detected(self):
        pts = world_points(self.bottle.pose, self._detector_pts)
        return detected(points_in_cylinder(pts, self._sensor_pose(), _SENSOR_R, (0.0, _SENSOR_LEN)), 0.5)

    def _extra_metrics(self):
        return {"slot": self.slot_idx.clone()}

    def off_goal_offsets(self):
        """3 cm up, and 3 cm sideways (toward the neighbouring groove) either way."""
        ex = self.rack.pose.to_transformation_matrix()[0, :3, 0].cpu().numpy()
        return [np.array([0, 0, 0.03]), 0.03 * ex, -0.03 * ex]
