"""OpenMicrowave-v1: grasp the handle of a microwave's hinged door and swing the door open (the paper's articulated
task: P_a = the frame, P_b = the door with its handle)."""

from __future__ import annotations


import numpy as np
import sapien
import torch
from transforms3d.euler import euler2quat

from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from ms_imagine.execution.config import ExecConfig

from .base import ImagineTaskEnv, pick_and_place, tcp_pose_from_axes, yaw_quat

# Geometry (m). Frame link: origin on the table under the body's centre, x = the front (door side), z up.
# A 28 x 40 x 24 cm shell with 1.5 cm walls; the cavity opens at the front over y -18.5 .. 8.5 cm, the control
# panel fills y 8.5 .. 20 cm.
_WALL = 0.015
_FRAME_BOXES = (  # (centre, half size)
    ((0.0, 0.0, _WALL / 2), (0.14, 0.20, _WALL / 2)),  # bottom
    ((0.0, 0.0, 0.24 - _WALL / 2), (0.14, 0.20, _WALL / 2)),  # top
    ((0.0, -0.20 + _WALL / 2, 0.12), (0.14, _WALL / 2, 0.105)),  # hinge-side wall
    ((0.0, (0.085 + 0.20) / 2, 0.12), (0.14, (0.20 - 0.085) / 2, 0.105)),  # control panel block
    ((-0.14 + _WALL / 2, -0.05, 0.12), (_WALL / 2, 0.135, 0.105)),  # back wall
)
# Door link: origin on the hinge axis at the frame's front corner; at angle 0 its axes are the frame's. The door
# swings out about the frame's -z (its free edge toward the front), 0 .. 110 deg.
_HINGE = (0.141, -0.20, 0.0)  # frame coordinates
_DOOR_T = 0.015
_BAR_X = _DOOR_T + 0.060  # handle bar 6 cm in front of the door: the open gripper's rear finger passes the door
_DOOR_BOXES = (
    ((_DOOR_T / 2, 0.143, 0.12), (_DOOR_T / 2, 0.141, 0.115)),  # 28.2 x 23 x 1.5 cm panel
    ((_BAR_X, 0.255, 0.1475), (0.006, 0.006, 0.0775)),  # handle bar 7 .. 22.5 cm
    (((_DOOR_T + _BAR_X) / 2, 0.255, 0.08), ((_BAR_X - _DOOR_T) / 2, 0.005, 0.005)),  # standoffs
    (((_DOOR_T + _BAR_X) / 2, 0.255, 0.16), ((_BAR_X - _DOOR_T) / 2, 0.005, 0.005)),
)
# Grasp: top-down on the bar's free upper end, fingers closing across it along the door's normal, so the pull that
# swings the door presses on the finger pads (not on their friction); the fingertips stay 4.5 cm above the upper
# standoff and the palm clears the microwave's top.
_HANDLE = (_BAR_X, 0.255, 0.211)
_LIMIT = np.deg2rad(110.0)
_GOAL_ANGLE = np.deg2rad(80.0)  # the place key-frame: 20 deg past the success line
_SUCCESS_ANGLE = np.deg2rad(60.0)
# Layout: the door faces the robot (frame yaw 180 deg) within +-15 deg; the body's centre at (26, 10) cm, jittered by
# +-3 cm in x and +-5 cm in y: the handle clears the Panda's rest pose (TCP at (1, 4, 18) cm) and the hinge is on the
# robot's left, so the opened door swings out of the arm's way.
_CENTER = (0.26, 0.10)
_JITTER = (0.03, 0.05)
_YAW_RANGE = np.deg2rad(15.0)


def _axis_minus_z(theta: torch.Tensor) -> torch.Tensor:
    """(B,) angles -> (B, 4) wxyz rotations by theta about -z."""
    return yaw_quat(-theta)


@register_env("OpenMicrowave-v1", max_episode_steps=600)
class OpenMicrowaveEnv(ImagineTaskEnv):
    """
    **Task Description:**
    Grasp the handle of the microwave's door and open the door (the paper's Open-Microwave). The microwave is a
    procedural articulation: a fixed frame (a 28 x 40 x 24 cm box shell with a cavity and a control panel) and a door
    (28 x 23 x 1.5 cm, with a 15.5 cm vertical handle bar 6 cm in front of it at its free edge) on a vertical
    revolute hinge (0 - 110 deg, damped). P_b is the door link (with its handle), P_a the frame. The pick key-frame
    grasps the upper end of the handle bar top-down, fingers closing along the door's normal; the place key-frame
    is the door's pose relative to the frame, opened to 80 deg, reached along the hinge arc (EXEC_CONFIG.place_motion "screw").

    **Randomizations:**
    - The microwave faces the robot within +-15 deg of yaw, its centre at (26, 10) cm jittered by +-3 cm (x) and
      +-5 cm (y).
    - One of four instructions.

    **Success Conditions:**
    - The door's hinge angle exceeds 60 deg (released or not).
    """

    GROUP = "articulated"
    SHORT_NAME = "open-microwave"
    PAPER_ORDER = 11
    PAPER = {"imagine": {10: 69.33}, "expert": 90.66}
    MODELS = "chairs_microwave"
    # no lift: the handle is held on its hinge; the place follows the hinge arc; the door is not attached to the hand
    EXEC_CONFIG = ExecConfig(lift_height=0.0, attach="none", place_motion="screw")

    INSTRUCTIONS = (
        "open the microwave",
        "open the microwave door",
        "pull the microwave door open",
        "swing the door of the microwave open",
    )
    KEYFRAMES = pick_and_place("grasp the handle of the microwave door", None, "open the microwave door")
    REQUIRE_RELEASE = False
    SUCCESS_ANGLE = float(_SUCCESS_ANGLE)
    GOAL_ANGLE = float(_GOAL_ANGLE)

    # --------------------------------------------------------------------------------------------- scene
    def _load_task(self, options: dict):
        body = sapien.render.RenderMaterial(base_color=[0.75, 0.75, 0.78, 1])
        panel = sapien.render.RenderMaterial(base_color=[0.15, 0.15, 0.18, 1])
        door = sapien.render.RenderMaterial(base_color=[0.2, 0.2, 0.25, 1])
        handle = sapien.render.RenderMaterial(base_color=[0.85, 0.55, 0.1, 1])
        mat = sapien.physx.PhysxMaterial(static_friction=1.0, dynamic_friction=1.0, restitution=0.0)

        ab = self.scene.create_articulation_builder()
        fb = ab.create_link_builder()
        fb.set_name("frame")
        for c, h in _FRAME_BOXES:
            fb.add_box_collision(sapien.Pose(c), h, material=mat)
            fb.add_box_visual(sapien.Pose(c), h, material=body)
        fb.add_box_visual(sapien.Pose([0.141, 0.1425, 0.12]), [0.001, 0.045, 0.08], material=panel)  # display/keys
        db = ab.create_link_builder(fb)
        db.set_name("door")
        for i, (c, h) in enumerate(_DOOR_BOXES):
            db.add_box_collision(sapien.Pose(c), h, material=mat, density=300.0)
            db.add_box_visual(sapien.Pose(c), h, material=door if i == 0 else handle)
        x_to_minus_z = euler2quat(0, np.pi / 2, 0)  # revolute joints turn about their frame's x
        db.set_joint_name("door_hinge")
        db.set_joint_properties(
            "revolute",
            limits=[[0.0, _LIMIT]],
            pose_in_parent=sapien.Pose(_HINGE, x_to_minus_z),
            pose_in_child=sapien.Pose([0, 0, 0], x_to_minus_z),
            friction=0.05,
            damping=1.0,
        )
        ab.initial_pose = sapien.Pose([_CENTER[0], _CENTER[1], 0], euler2quat(0, 0, np.pi))
        self.microwave = ab.build(name="microwave", fix_root_link=True)
        self.frame_link = self.microwave.links_map["frame"]
        self.door = self.microwave.links_map["door"]
        self.moved_object = self.door

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        u = torch.as_tensor(rng.uniform(-1.0, 1.0, size=(3,)).reshape(b, 3), dtype=torch.float32)
        p = torch.zeros(b, 3)
        p[:, 0] = _CENTER[0] + _JITTER[0] * u[:, 0]
        p[:, 1] = _CENTER[1] + _JITTER[1] * u[:, 1]
        self.microwave.set_pose(Pose.create_from_pq(p, yaw_quat(np.pi + _YAW_RANGE * u[:, 2])))
        self.microwave.set_qpos(torch.zeros(b, 1))
        self.microwave.set_qvel(torch.zeros(b, 1))

    # --------------------------------------------------------------------------------------------- articulation
    def _hinge_frame(self) -> Pose:
        """Batched world pose of the door at angle 0 (on the hinge axis)."""
        h = torch.tensor(_HINGE, dtype=torch.float32, device=self.device).expand(self.num_envs, 3)
        return self.frame_link.pose * Pose.create_from_pq(h)

    def door_pose_at(self, angle: torch.Tensor) -> Pose:
        """Batched world pose of the door link at hinge angle ``angle`` (B,)."""
        zero = torch.zeros(len(angle), 3, device=self.device)
        return self._hinge_frame() * Pose.create_from_pq(zero, _axis_minus_z(angle))

    def door_angle(self) -> torch.Tensor:
        return self.microwave.get_qpos()[:, 0]

    def set_door_angle(self, angle) -> None:
        a = torch.as_tensor(angle, dtype=torch.float32, device=self.device).reshape(-1, 1).expand(self.num_envs, 1)
        self.microwave.set_qpos(a.clamp(0.0, _LIMIT))
        self.microwave.set_qvel(torch.zeros_like(a))

    def set_moved_pose(self, pose: Pose) -> None:
        """The door can only turn: set the hinge angle of ``pose``'s rotation about the hinge (its position is
        ignored), clamped to the joint limits."""
        R = (self._hinge_frame().inv() * pose).to_transformation_matrix()[:, :3, :3]
        self.set_door_angle(-torch.atan2(R[:, 1, 0], R[:, 0, 0]))

    # --------------------------------------------------------------------------------------------- task API
    def role_entities(self):
        return {"a": [self.frame_link], "b": [self.door]}

    def grasp_pose(self) -> Pose:
        """Top-down on the handle bar's upper end, fingers closing along the door's normal; of the two such grasps,
        the one whose closing direction half-way round the arc is nearest the Panda's rest one (world -y), so the
        wrist turns through the arc from near the middle of its range."""
        T = self.door.pose.to_transformation_matrix()
        center = T[:, :3, 3] + T[:, :3, :3] @ torch.tensor(_HANDLE, device=self.device)
        closing = T[:, :3, 0]
        half = -0.5 * _GOAL_ANGLE  # rotation about -z by half the goal angle
        mid_y = np.sin(half) * closing[:, 0] + np.cos(half) * closing[:, 1]
        closing = torch.where((mid_y > 0)[:, None], -closing, closing)
        down = torch.tensor([0.0, 0.0, -1.0], device=self.device).expand_as(center)
        return tcp_pose_from_axes(down, closing, center)

    def object_goal_pose(self) -> Pose:
        return self.door_pose_at(torch.full((self.num_envs,), _GOAL_ANGLE, device=self.device))

    def keyframe_tcp_poses(self) -> dict[str, Pose]:
        """pick (the handle grasp) and place (the grasp carried round the hinge to the goal angle)."""
        poses = super().keyframe_tcp_poses()
        return {"pick": poses["pick"], "place": poses["place"]}

    def _goal_detected(self):
        return self.door_angle() > _SUCCESS_ANGLE

    def _extra_metrics(self):
        return {"door_angle": self.door_angle().clone()}
