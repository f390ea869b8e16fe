"""The paper's three real-robot setups (MugTree-v1, PlugFlower-v1, PourBall-v1) share :class:`RealRobotTaskEnv`: the
48 x 48 cm workspace with its object and placement halves, three fixed cameras in place of the paper's three RealSense
D455s, a home pose above the workspace, and their execution options.

Robot: the paper used a UR5 with a Robotiq-85 gripper. Neither asset ships with mani_skill and both need a download,
which these offline machines cannot do, so the tasks default to the Panda (``robot_uids="panda"``), like the paper's
simulated experiments (its pick model was trained on the Panda gripper cloud and run on the Robotiq-85).
"""

from __future__ import annotations

import numpy as np
import sapien
import torch

from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils

from ms_imagine.execution.config import ExecConfig

from .base import ImagineTaskEnv

__all__ = ["RealRobotTaskEnv", "WORKSPACE_CENTER", "WORKSPACE_HALF", "object_half_xy", "placement_half_xy"]


WORKSPACE_CENTER = (-0.08, 0.0)  # m, world xy of the 48 x 48 cm workspace's centre (robot base at x = -0.615)
WORKSPACE_HALF = 0.24  # m; the object half is world y in [0, 0.24], the placement half y in [-0.24, 0]
_TAPE_W, _TAPE_H = 0.01, 0.0005  # m, tape marking the workspace outline and the dividing line (visual only)
_CAMERAS = {  # uid: eye (world, m); all three look at the workspace centre, 10 cm above the table
    "front": (0.36, 0.0, 0.56),
    "left": (-0.08, 0.58, 0.48),
    "right": (-0.08, -0.58, 0.48),
}
_CAMERA_TARGET = (WORKSPACE_CENTER[0], WORKSPACE_CENTER[1], 0.10)
_CAMERA_FOV = 1.0  # rad, vertical (the D455's depth FOV is 87 x 58 deg; the images here are square)
# Home pose: the TableSceneBuilder's Panda rest pose (TCP 17 cm above the table) with the shoulder and elbow turned so
# that the hand hangs top-down 48 cm above the table, over the whole setup (the mug tree is 31.5 cm tall).
_HOME_OFFSET = (0.0, -0.3, 0.0, 0.4, 0.0, -0.7, 0.0, 0.0, 0.0)  # rad, added to the rest qpos (its noise kept)


def object_half_xy(u: np.ndarray, margin_x=(0.06, 0.14), margin_y=(0.08, 0.08)) -> np.ndarray:
    """(b, 2) uniform [0, 1) draws -> world xy in the object half (y > 0), ``margin`` (m) inside its edges
    (low, high); x margins default larger on the far side (reach)."""
    x0, x1 = WORKSPACE_CENTER[0] - WORKSPACE_HALF + margin_x[0], WORKSPACE_CENTER[0] + WORKSPACE_HALF - margin_x[1]
    y0, y1 = margin_y[0], WORKSPACE_HALF - margin_y[1]
    return np.stack([x0 + (x1 - x0) * u[:, 0], y0 + (y1 - y0) * u[:, 1]], -1)


def placement_half_xy(u: np.ndarray, margin_x=(0.06, 0.14), margin_y=(0.08, 0.08)) -> np.ndarray:
    """As :func:`object_half_xy`, in the placement half (y < 0); margin_y is (near the divider, near the edge)."""
    xy = object_half_xy(u, margin_x, margin_y)
    xy[:, 1] = -xy[:, 1]
    return xy


class RealRobotTaskEnv(ImagineTaskEnv):
    """Base of the paper's real-robot setups: a 48 x 48 cm workspace on the table (centre at world (-0.08, 0)), split
    by a line of tape into the object half (world y > 0, where the object to move starts) and the placement half
    (y < 0), seen by three fixed cameras (front, left, right; the paper's three RealSense D455s). The arm starts
    in a home pose with the hand 48 cm above the table, clear of tall placements. The paper's UR5 + Robotiq-85 are
    not available offline; the robot is the Panda (``robot_uids``, see the module docstring).
    """

    CAMERA_UIDS = tuple(_CAMERAS)
    # the grasped object's own collision mesh on the hand (its bounding box would fill the handle opening that a
    # branch has to enter); a grasp the wrist cannot reach is tried as its 180-degree twin
    EXEC_CONFIG = ExecConfig(attach="mesh", grasp_twins=True)

    def _camera_configs(self) -> list[CameraConfig]:
        s = self.camera_size
        return [
            CameraConfig(uid, sapien_utils.look_at(list(eye), list(_CAMERA_TARGET)), s, s, _CAMERA_FOV, 0.01, 3.0)
            for uid, eye in _CAMERAS.items()
        ]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([0.40, -0.55, 0.62], [-0.10, -0.02, 0.12])
        return CameraConfig("render_camera", pose, 512, 512, 1.0, 0.01, 10.0)

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        b = self.scene.create_actor_builder()
        mat = sapien.render.RenderMaterial(base_color=[0.95, 0.85, 0.2, 1])
        cx, cy, h = WORKSPACE_CENTER[0], WORKSPACE_CENTER[1], WORKSPACE_HALF
        strips = [((cx, cy + s * h, _TAPE_H), (h + _TAPE_W / 2, _TAPE_W / 2, _TAPE_H)) for s in (1, -1)]
        strips += [((cx + s * h, cy, _TAPE_H), (_TAPE_W / 2, h + _TAPE_W / 2, _TAPE_H)) for s in (1, -1)]
        strips.append(((cx, cy, _TAPE_H), (h, _TAPE_W / 2, _TAPE_H)))  # the line between the two halves
        for c, half in strips:
            b.add_box_visual(sapien.Pose(c), half, material=mat)
        b.initial_pose = sapien.Pose()
        self.workspace = b.build_static(name="workspace_tape")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        with torch.device(self.device):
            qpos = self.agent.robot.get_qpos()[env_idx] + torch.tensor(_HOME_OFFSET, device=self.device)
            self.agent.reset(qpos)
