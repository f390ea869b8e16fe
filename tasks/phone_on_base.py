"""PhoneOnBase-v1: put the phone handset on its base (RLBench phone_on_base)."""

from __future__ import annotations

import numpy as np
import sapien
import torch

from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from .base import (
    ImagineTaskEnv,
    detected,
    local_to_world,
    pick_and_place,
    points_in_box,
    tcp_pose_from_axes,
    world_points,
    yaw_quat,
)

# Geometry (m). Base frame: centre of the base footprint on the table, z up; the cradle trough runs along x on +y.
_BASE_PARTS = {  # name: (centre, half size, rgb)
    "block": ((0.0, -0.03425, 0.025), (0.125, 0.06725, 0.025), (0.15, 0.15, 0.17)),
    "trough_floor": ((0.0, 0.069, 0.0125), (0.140, 0.036, 0.0125), (0.55, 0.55, 0.6)),
    "lip": ((0.0, 0.1085, 0.025), (0.147, 0.0035, 0.025), (0.15, 0.15, 0.17)),
    "end_wall_pos": ((0.1435, 0.069, 0.025), (0.0035, 0.036, 0.025), (0.15, 0.15, 0.17)),
    "end_wall_neg": ((-0.1435, 0.069, 0.025), (0.0035, 0.036, 0.025), (0.15, 0.15, 0.17)),
}
_TROUGH_FLOOR = (0.0, 0.069, 0.025)  # base frame: centre of the trough floor (goal of the phone's frame)
# Phone frame: centre of the handset's underside, x along its length.
_PHONE_GRIP = ((0.0, 0.0, 0.015), (0.080, 0.0225, 0.015))  # centre, half size: 16 x 4.5 x 3 cm grip bar
_PHONE_CAPS = [((s * 0.10725, 0.0, 0.0275), (0.02725, 0.0325, 0.0275)) for s in (1, -1)]  # 5.45 x 6.5 x 5.5 ends
_PHONE_MASS = 0.27  # kg
_PHONE_START = (0.0, 0.237, 0.0)  # base frame
_GRASP_OFFSET = 0.027  # m, along the phone's x from its centre (RLBench expert grasps 2.7 cm off-centre)
_GRASP_HEIGHT = 0.018  # m, TCP above the phone's underside (grip bar is 3 cm tall)
_SENSOR_HALF_XY = (0.075, 0.030)  # m, 15 x 6 cm (RLBench 15 x 5; see docstring)
_SENSOR_Z = (-0.005, 0.05)  # m, from the trough floor up
_TASK_ORIGIN = (-0.08, 0.0)  # world xy of the base centre
_MAX_REACH = 0.70  # m, from the robot base: yaws putting the phone farther are re-drawn (RLBench retries too)


@register_env("PhoneOnBase-v1", max_episode_steps=400)
class PhoneOnBaseEnv(ImagineTaskEnv):
    """
    **Task Description:**
    Pick up the phone handset lying on the table next to its base and put it into the base's cradle
    (RLBench phone_on_base). The base is a 29.4 x 21.35 x 5 cm block with a cradle trough along its +y side;
    the handset is a 26.9 x 6.5 x 5.5 cm bar (16 x 4.5 x 3 cm grip between two ear/mouth pieces), 0.27 kg.
    The trough is 7.2 cm wide and 28 cm long (RLBench ~6.2 x 25 cm, enlarged so this box-shaped handset fits).

    **Randomizations:**
    - The whole layout (base, and the phone 23.7 cm to its +y side, parallel to it) yaws uniformly in [-180, 180]
      deg about the base centre at world (-0.08, 0); yaws that put the phone more than 0.70 m from the robot base
      are re-drawn (RLBench re-samples unreachable layouts).
    - One of five instructions.

    **Success Conditions:**
    - Detected: every point of the handset's central grip section (12 x 4.5 x 3 cm) is inside the cradle sensor box
      (15 x 6 x 5 cm above the trough floor; RLBench's is 15 x 5 and counts any part of the phone, which a phone
      3 cm off the cradle would still touch), and
    - NothingGrasped: the gripper does not hold the phone.
    """

    GROUP = "rlbench"
    SHORT_NAME = "phone-on-base"
    MODELS = "rlbench"
    PAPER_ORDER = 0
    PAPER = {"imagine": {1: 4.00, 5: 78.67, 10: 90.67}, "rpdiff": {10: 62.67}, "expert": 98.67}

    INSTRUCTIONS = (
        "put the phone on the base",
        "put the phone on the stand",
        "grasp the phone and put it on the base",
        "place the phone on the base",
        "put the phone back on the base",
    )
    KEYFRAMES = pick_and_place(
        "pick up the phone by its handle",
        "move the phone above the base",
        "put the phone on the base",
    )
    PREPLACE_HEIGHT = 0.08

    # --------------------------------------------------------------------------------------------- scene
    def _load_task(self, options: dict):
        b = self.scene.create_actor_builder()
        for name, (c, h, rgb) in _BASE_PARTS.items():
            b.add_box_collision(sapien.Pose(c), h)
            b.add_box_visual(sapien.Pose(c), h, material=sapien.render.RenderMaterial(base_color=[*rgb, 1]))
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0], _TASK_ORIGIN[1], 0])
        self.phone_base = b.build_kinematic(name="phone_base")

        mat = sapien.physx.PhysxMaterial(static_friction=1.0, dynamic_friction=1.0, restitution=0.0)
        b = self.scene.create_actor_builder()
        parts = [_PHONE_GRIP, *_PHONE_CAPS]
        vol = sum(8 * np.prod(h) for _, h in parts)
        for i, (c, h) in enumerate(parts):
            b.add_box_collision(sapien.Pose(c), h, material=mat, density=_PHONE_MASS / vol)
            rgb = [0.85, 0.1, 0.1, 1] if i == 0 else [0.95, 0.55, 0.1, 1]
            b.add_box_visual(sapien.Pose(c), h, material=sapien.render.RenderMaterial(base_color=rgb))
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0], _TASK_ORIGIN[1] + 0.237, 0.0])
        self.phone = b.build(name="phone")
        self.moved_object = self.phone

        # Detector: a 7 x 3 x 3 grid over the central 12 cm of the grip bar (phone frame).
        gx, gy, gz = np.meshgrid(np.linspace(-0.06, 0.06, 7), np.linspace(-0.022, 0.022, 3), np.linspace(0.001, 0.029, 3))
        self._detector_pts = torch.tensor(np.stack([gx, gy, gz], -1).reshape(-1, 3), dtype=torch.float32)

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        cand = rng.uniform(-np.pi, np.pi, size=(64,)).reshape(b, 64)  # (b, 64) candidate yaws
        start = np.asarray(_PHONE_START[:2])
        px = _TASK_ORIGIN[0] + np.cos(cand) * start[0] - np.sin(cand) * start[1]
        py = _TASK_ORIGIN[1] + np.sin(cand) * start[0] + np.cos(cand) * start[1]
        ok = np.hypot(px + 0.615, py) <= _MAX_REACH
        yaw = cand[np.arange(b), ok.argmax(1)]  # first reachable candidate (ok has some True in practice)
        yaw = torch.as_tensor(yaw, dtype=torch.float32)
        q = yaw_quat(yaw)
        p = torch.zeros(b, 3)
        p[:, 0], p[:, 1] = _TASK_ORIGIN[0], _TASK_ORIGIN[1]
        base_pose = Pose.create_from_pq(p, q)
        self.phone_base.set_pose(base_pose)
        self.phone.set_pose(local_to_world(base_pose, _PHONE_START))

    # --------------------------------------------------------------------------------------------- task API
    def role_entities(self):
        return {"a": [self.phone_base], "b": [self.phone]}

    def grasp_pose(self) -> Pose:
        """Top-down at the grip bar, 2.7 cm off-centre on the side nearer the robot, fingers across the handset."""
        T = self.phone.pose.to_transformation_matrix()
        ex, ey = T[:, :3, 0], T[:, :3, 1]
        c = T[:, :3, 3]
        to_robot = torch.tensor([-0.615, 0.0, 0.0], device=self.device) - c
        side = torch.where((to_robot * ex).sum(-1, keepdim=True) >= 0, 1.0, -1.0)
        center = c + side * _GRASP_OFFSET * ex + torch.tensor([0.0, 0.0, _GRASP_HEIGHT], device=self.device)
        approach = torch.tensor([0.0, 0.0, -1.0], device=self.device).expand_as(c)
        # closing = +-ey: take the sign whose TCP x axis (closing x approach) points away from the robot, as at rest.
        fwd = center - torch.tensor([-0.615, 0.0, 0.0], device=self.device)
        x_axis = torch.stack([-ey[:, 1], ey[:, 0], torch.zeros_like(ey[:, 0])], -1)
        closing = torch.where((x_axis * fwd).sum(-1, keepdim=True) >= 0, ey, -ey)
        return tcp_pose_from_axes(approach, closing, center)

    def object_goal_pose(self) -> Pose:
        """The phone in the trough, parallel to the base; of its two symmetric yaws the one nearer its current."""
        goal = local_to_world(self.phone_base.pose, _TROUGH_FLOOR)
        flip = local_to_world(goal, (0, 0, 0), (0.0, 0.0, 0.0, 1.0))  # 180 deg about z
        ex_phone = self.phone.pose.to_transformation_matrix()[:, :3, 0]
        ex_goal = goal.to_transformation_matrix()[:, :3, 0]
        use_flip = (ex_phone * ex_goal).sum(-1) < 0
        return Pose.create(torch.where(use_flip[:, None], flip.raw_pose, goal.raw_pose))

    def _sensor_pose(self) -> Pose:
        return local_to_world(self.phone_base.pose, _TROUGH_FLOOR)

    def _goal_detected(self):
        pts = world_points(self.phone.pose, self._detector_pts)
        return detected(points_in_box(pts, self._sensor_pose(), _SENSOR_HALF_XY, _SENSOR_Z), "all")

    def off_goal_offsets(self):
        """3 cm up, and 3 cm across the cradle (base y) or along it (base x)."""
        T = self.phone_base.pose.to_transformation_matrix()[0].cpu().numpy()
        return [np.array([0, 0, 0.03]), 0.03 * T[:3, 1], -0.03 * T[:3, 1], 0.03 * T[:3, 0]]
