"""StackThreeChairs-v1: stack the green chair on the red one, then the blue chair on the green one (the paper's
long-horizon task: two pick-place cycles)."""

from __future__ import annotations


import numpy as np
import sapien
import torch

from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from ms_imagine.execution.config import ExecConfig

from .base import ImagineTaskEnv, local_to_world, pick_and_place, tcp_pose_from_axes, yaw_quat

# Chair geometry (m). Chair frame: on the floor under the seat centre, x = the chair's front, z up.
_SEAT_HALF = (0.045, 0.045, 0.006)  # seat 9 x 9 x 1.2 cm
_SEAT_Z = 0.080  # seat centre: top at 8.6 cm
_LEG = 0.003  # half side of the square legs (6 mm)
_LEG_X = 0.042  # legs at the seat's front and back edges ...
_LEG_Y = 0.056  # ... but 8 mm outside its sides, joined to it by short aprons: the legs of the chair above straddle
#                 the seat below with 8 mm to spare on each side
_BACK_TOP = 0.160  # back legs run on up as the backrest posts
_RAIL_HALF = (0.004, _LEG_Y + _LEG, 0.005)  # top rail between the posts (8 mm thick): the grasp
_RAIL_Z = _BACK_TOP - _RAIL_HALF[2]
# Stacking: a chair rests seat on seat, _STACK_DZ (a seat thickness) higher and _STACK_DX forward of the one below.
# The forward step keeps its legs 1.9 cm clear of the lower legs and the finger behind its rail clear of the lower
# rail; two steps keep the combined centre of mass over the red seat.
_STACK_DX = 0.025
_STACK_DZ = 2 * _SEAT_HALF[2]
# Success tolerances, from the geometry: resting on the seat below (z), between its legs (y: 8 mm gaps),
# not jammed against its legs (x: 1.9 cm gaps), upright and aligned (the legs straddle the seat only then).
_TOL = (0.02, 0.012, 0.005)
_TOL_ANGLE = 0.15  # rad
_DENSITY = 400.0  # kg/m^3 (wood): ~50 g per chair
_COLORS = {"red": [0.8, 0.1, 0.1, 1], "green": [0.1, 0.65, 0.15, 1], "blue": [0.1, 0.25, 0.85, 1]}
_ORDER = ("red", "green", "blue")
# Layout: three slots along world y, the colours permuted over them; each chair faces +y within +-30 deg (so the
# top-down grasp on its rail closes near the Panda's rest wrist angle).
_SLOT_Y = (-0.20, 0.0, 0.20)
_SLOT_X = -0.15  # 9 cm or more behind the Panda's rest pose (TCP at (1, 4, 18) cm), which a chair must not touch
_JITTER = 0.015
_YAW0, _YAW_RANGE = np.pi / 2, np.pi / 6


def _chair_parts():
    """(pose, half_size) boxes of one chair, chair frame."""
    parts = [(sapien.Pose([0, 0, _SEAT_Z]), _SEAT_HALF)]
    for sx in (1, -1):
        top = _BACK_TOP if sx < 0 else _SEAT_Z + _SEAT_HALF[2]
        for sy in (1, -1):
            parts.append((sapien.Pose([sx * _LEG_X, sy * _LEG_Y, top / 2]), (_LEG, _LEG, top / 2)))
            gap = _LEG_Y - _LEG - _SEAT_HALF[1]
            apron = sapien.Pose([sx * _LEG_X, sy * (_SEAT_HALF[1] + gap / 2), _SEAT_Z])
            parts.append((apron, (_LEG, gap / 2, _SEAT_HALF[2])))
    parts.append((sapien.Pose([-_LEG_X, 0, _RAIL_Z]), _RAIL_HALF))
    return parts


@register_env("StackThreeChairs-v1", max_episode_steps=1200)
class StackThreeChairsEnv(ImagineTaskEnv):
    """
    **Task Description:**
    Stack the chairs in RGB order: pick the green chair and put it on the red (base) chair, then pick the blue chair
    and put it on the green one (the paper's Stack-Three-Chairs; two pick-place cycles, P_a = the stack so far,
    P_b = the moved chair). Each chair is built from boxes: a 9 x 9 x 1.2 cm seat at 8 cm, four 6 mm legs standing
    8 mm outside the seat's sides (joined to it by aprons), the back legs running on up to 16 cm as posts with a top
    rail between them. A chair stacks seat on seat on the one below, 1.2 cm higher and 2.5 cm forward, its legs
    straddling the lower seat. The gripper takes a chair top-down by the middle of its top rail.

    **Randomizations:**
    - The red, green and blue chairs are permuted over three slots 20 cm apart along y (at x = -15 cm), each
      jittered by up to 1.5 cm in x and y and turned to face +y within +-30 deg.
    - One of four instructions.

    **Success Conditions:**
    - Cycle k (``cycle1_success``: green on red, ``cycle2_success``: blue on green): in the frame of the chair below,
      the chair above is within (2, 1.2, 0.5) cm (x, y, z) of its stacked pose and within 0.15 rad of its orientation,
      and not grasped. ``success``: both.
    """

    GROUP = "long-horizon"
    SHORT_NAME = "stack-three-chairs"
    PAPER_ORDER = 10
    PAPER = {"imagine": {10: 48.05}, "expert": 88.0,
             "stages": {"cycle1_success": 70.66, "cycle2_success": 68.00}}  # the second: of the first's successes
    MODELS = "chairs_microwave"
    # the hanging chair is carried 20 cm above the stack's top (mplib 0.1.1's attached box does not collide)
    EXEC_CONFIG = ExecConfig(carry_height=0.40, obstacle_radius=0.006)

    INSTRUCTIONS = (
        "stack the chairs in red, green, blue order",
        "stack the green chair on the red chair, then the blue chair on the green chair",
        "put the green chair on the red one and the blue chair on top",
        "build a stack of three chairs: red at the bottom, then green, then blue",
    )
    CYCLES = (
        pick_and_place(
            "pick up the green chair",
            "move the green chair above the red chair",
            "stack the green chair on the red chair",
        ),
        pick_and_place(
            "pick up the blue chair",
            "move the blue chair above the green chair",
            "stack the blue chair on the green chair",
        ),
    )
    PLACE_CLEARANCE = 0.008  # released 8 mm above the seat below

    # --------------------------------------------------------------------------------------------- scene
    def _load_task(self, options: dict):
        mat = sapien.physx.PhysxMaterial(static_friction=1.0, dynamic_friction=1.0, restitution=0.0)
        self.chairs = []
        for k, name in enumerate(_ORDER):
            b = self.scene.create_actor_builder()
            look = sapien.render.RenderMaterial(base_color=_COLORS[name])
            for pose, half in _chair_parts():
                b.add_box_collision(pose, half, material=mat, density=_DENSITY)
                b.add_box_visual(pose, half, material=look)
            b.initial_pose = sapien.Pose([_SLOT_X, _SLOT_Y[k], 0])
            self.chairs.append(b.build(name=f"{name}_chair"))
        self.red, self.green, self.blue = self.chairs

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        perm = np.argsort(rng.uniform(size=(3,)).reshape(b, 3), axis=1)  # slot of each chair
        jitter = rng.uniform(-_JITTER, _JITTER, size=(3, 2)).reshape(b, 3, 2)
        yaw = rng.uniform(-_YAW_RANGE, _YAW_RANGE, size=(3,)).reshape(b, 3) + _YAW0
        for k, chair in enumerate(self.chairs):
            slot = torch.as_tensor(perm[:, k], dtype=torch.long)
            p = torch.zeros(b, 3)
            p[:, 0] = _SLOT_X + torch.as_tensor(jitter[:, k, 0], dtype=torch.float32)
            p[:, 1] = torch.tensor(_SLOT_Y)[slot] + torch.as_tensor(jitter[:, k, 1], dtype=torch.float32)
            chair.set_pose(Pose.create_from_pq(p, yaw_quat(torch.as_tensor(yaw[:, k], dtype=torch.float32))))

    # --------------------------------------------------------------------------------------------- cycles
    def cycle_moved_object(self, k: int):
        return self.chairs[k + 1]

    def cycle_role_entities(self, k: int):
        return {"a": list(self.chairs[: k + 1]), "b": [self.chairs[k + 1]]}

    def obstacle_entities(self):
        """The chairs still to be moved, besides the current one."""
        return list(self.chairs[self.cycle + 2:])

    def _on(self, upper, lower) -> torch.Tensor:
        """(B,) bool: ``upper`` rests in its stacked pose on ``lower`` (see Success Conditions)."""
        rel = lower.pose.inv() * upper.pose
        d = (rel.p - torch.tensor([_STACK_DX, 0.0, _STACK_DZ], device=self.device)).abs()
        tol = torch.tensor(_TOL, device=self.device)
        angle = 2 * torch.arccos(rel.q[:, 0].abs().clamp(max=1.0))
        return (d <= tol).all(-1) & (angle <= _TOL_ANGLE)

    def _cycle_success(self, k: int) -> torch.Tensor:
        upper, lower = self.chairs[k + 1], self.chairs[k]
        return self._on(upper, lower) & ~self.agent.is_grasping(upper)

    # --------------------------------------------------------------------------------------------- task API
    def grasp_pose(self) -> Pose:
        """Top-down on the middle of the top rail, fingers closing across it (along the chair's x: the rail's
        normal, so the hanging chair's weight is taken by the pads' faces, not their torsional friction). The
        closing axis points to the chair's back (world -y within 30 deg, as at the Panda's rest pose), which keeps
        joint 7 mid-range; the 180-deg twin would put it near its limit."""
        T = self.moved_object.pose.to_transformation_matrix()
        center = T[:, :3, 3] + T[:, :3, :3] @ torch.tensor([-_LEG_X, 0.0, _RAIL_Z], device=self.device)
        down = torch.tensor([0.0, 0.0, -1.0], device=self.device).expand_as(center)
        return tcp_pose_from_axes(down, -T[:, :3, 0], center)

    def object_goal_pose(self) -> Pose:
        """Seat on the seat of the chair below, _STACK_DZ up and _STACK_DX forward, aligned with it."""
        lower = self.chairs[self.cycle]
        off = torch.tensor([_STACK_DX, 0.0, _STACK_DZ], device=self.device)
        return local_to_world(lower.pose, off)

    def _goal_detected(self):
        return self._on(self.moved_object, self.chairs[self.cycle])

    def off_goal_offsets(self):
        """3 cm up, and 3 cm along the chair below's x (onto its legs) and y (onto its seat edge)."""
        R = self.chairs[self.cycle].pose.to_transformation_matrix()[0, :3, :3].cpu().numpy()
        return [np.array([0, 0, 0.03]), 0.03 * R[:, 0], -0.03 * R[:, 0], 0.03 * R[:, 1]]
