"""PutPlateInColoredDishRack-v1: put the plate between the pillars of the named colour (RLBench
put_plate_in_colored_dish_rack)."""

from __future__ import annotations

import numpy as np
import sapien
import torch
import trimesh
from transforms3d.euler import euler2quat

from mani_skill.utils.geometry.rotation_conversions import matrix_to_quaternion
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Actor
from mani_skill.utils.structs.pose import Pose

from ms_imagine.execution.config import ExecConfig

from .base import (
    ImagineTaskEnv,
    detected,
    mesh_file,
    pick_and_place,
    sample_actor_points,
    tcp_pose_from_axes,
    world_points,
    yaw_quat,
)

# RLBench's 20 colours (rlbench/const.py), the variations of this task.
COLOURS: tuple[tuple[str, tuple[float, float, float]], ...] = (
    ("red", (1.0, 0.0, 0.0)),
    ("maroon", (0.5, 0.0, 0.0)),
    ("lime", (0.0, 1.0, 0.0)),
    ("green", (0.0, 0.5, 0.0)),
    ("blue", (0.0, 0.0, 1.0)),
    ("navy", (0.0, 0.0, 0.5)),
    ("yellow", (1.0, 1.0, 0.0)),
    ("cyan", (0.0, 1.0, 1.0)),
    ("magenta", (1.0, 0.0, 1.0)),
    ("silver", (0.75, 0.75, 0.75)),
    ("gray", (0.5, 0.5, 0.5)),
    ("orange", (1.0, 0.5, 0.0)),
    ("olive", (0.5, 0.5, 0.0)),
    ("purple", (0.5, 0.0, 0.5)),
    ("teal", (0.0, 0.5, 0.5)),
    ("azure", (0.0, 0.5, 1.0)),
    ("violet", (0.5, 0.0, 1.0)),
    ("rose", (1.0, 0.0, 0.5)),
    ("black", (0.0, 0.0, 0.0)),
    ("white", (1.0, 1.0, 1.0)),
)

# Geometry (m). Rack frame: centre of the rack footprint on the table, z up; the three slots are side by side along
# y, each between two pairs of pillars; a plate stands in a slot upright, in the rack's x-z plane.
_BAR = 0.005  # half thickness of the 1 cm frame bars
_FRAME_HALF = (0.08, 0.15)  # 16 x 30 cm outer frame
_BARS = (  # (centre, half size): side bars under the pillars, end bars, two rails a plate stands on
    ((0.075, 0.0, _BAR), (_BAR, 0.15, _BAR)),
    ((-0.075, 0.0, _BAR), (_BAR, 0.15, _BAR)),
    ((0.0, 0.145, _BAR), (0.08, _BAR, _BAR)),
    ((0.0, -0.145, _BAR), (0.08, _BAR, _BAR)),
    ((0.03, 0.0, _BAR), (_BAR, 0.15, _BAR)),
    ((-0.03, 0.0, _BAR), (_BAR, 0.15, _BAR)),
)
_RAIL_X, _RAIL_TOP = 0.03, 2 * _BAR
_PILLAR_R, _PILLAR_H, _PILLAR_X = 0.005, 0.15, 0.075  # pillars d 1 x 15 cm on the side bars
_SLOT_Y = (-0.10, 0.0, 0.10)  # slot centres; each slot's pillar pairs stand 2.5 cm to either side (4 cm clear)
_PILLAR_DY = 0.025
# Plate frame: centre of the plate's underside, z along its axis (concave side up).
_PLATE_R, _FLAT_R = 0.1005, 0.065  # d 20.1 cm, flat bottom r 6.5 cm
_WALL_RISE, _WALL_T = 0.020, 0.005  # conical wall: its underside rises 2 cm to the rim; 0.5 cm thick (vertically)
_PLATE_H = _WALL_RISE + _WALL_T  # 2.5 cm tall
_WALL_IN = _FLAT_R - 0.002  # the wall pieces overlap the flat bottom by 2 mm
_WALL_PIECES = 16  # flat faces 22.5 deg wide: 3.5 cm at the grasp, wider than a finger pad (1.75 cm)
_FACE_COS = np.cos(np.pi / _WALL_PIECES)  # radius of a face's centre line / radius of its corners
_WALL_SLOPE = float(np.arctan2(_WALL_RISE, (_PLATE_R - _WALL_IN) * _FACE_COS))  # 28.5 deg along a face's centre
_PLATE_MASS = 0.3  # kg (RLBench 1; see the class docstring)
_STAND_R, _STAND_H = 0.05, 0.07  # plate stand d 10 cm, 7 cm tall (RLBench 5; see the class docstring)
# Grasp: TCP on the mid-surface of a wall face, on its centre line 1 cm inside the rim, fingers pinching the wall.
_GRASP_RHO = 0.09  # m, corner radius of the grasp point (its radius on the face's centre line is * _FACE_COS)
_GRASP_Z = (_GRASP_RHO - _WALL_IN) / (_PLATE_R - _WALL_IN) * _WALL_RISE + _WALL_T / 2
# Goal: the plate upright in the slot, its rim resting on the two rails (the rim circle dips 3.2 mm between them).
_GOAL_AXIS_Z = _RAIL_TOP - (_PLATE_R - np.sqrt(_PLATE_R**2 - (_RAIL_X - _BAR) ** 2)) + _PLATE_R + 0.001
_GOAL_DN = -0.014  # m, plate origin from the slot centre along the plate axis (centres its rim-side bottom edge)
_SENSOR_HALF_XY, _SENSOR_Z = (0.075, 0.015), (_RAIL_TOP, _RAIL_TOP + 0.02)  # 15 x 3 x 2 cm box on top of the frame
# Layout (world xy): a 49.5 x 49.5 cm spawn plane for the plate stand and the rack.
_TASK_ORIGIN = (-0.10, 0.0)
_PLANE_HALF = 0.2475
_ROBOT_XY = (-0.615, 0.0)
_REACH_PLATE = (0.33, 0.70)  # m, horizontal distance of the plate centre from the robot base
_REACH_SLOT = (0.30, 0.68)  # m, same for the target slot
_REST_TCP_XY, _REST_CLEAR = (0.012, 0.0), 0.06  # no pillar within 6 cm (xy) of the resting hand (18 cm up)
_MIN_DIST = 0.01  # m, RLBench SpawnBoundary min_distance between the plate and the rack
_CANDIDATES = 1024  # layouts drawn per reset (~7% are valid); the first valid one is used


def _wall_sector(a0: float, a1: float) -> trimesh.Trimesh:
    """Convex hull of the plate wall between angles a0 and a1 (a flat face; it overlaps the flat bottom by 2 mm)."""
    pts = []
    for a in (a0, a1):
        c, s = np.cos(a), np.sin(a)
        for r, z in ((_WALL_IN, 0.0), (_PLATE_R, _WALL_RISE)):
            pts += [(r * c, r * s, z), (r * c, r * s, z + _WALL_T)]
    return trimesh.convex.convex_hull(np.asarray(pts))


def _plate_visual() -> trimesh.Trimesh:
    """Smooth dish: the plate's cross-section revolved about z."""
    prof = [(0.0, 0.0), (_FLAT_R, 0.0), (_PLATE_R, _WALL_RISE), (_PLATE_R, _PLATE_H), (_WALL_IN, _WALL_T), (0.0, _WALL_T)]
    return trimesh.creation.revolve(np.asarray(prof), sections=64)


@register_env("PutPlateInColoredDishRack-v1", max_episode_steps=800)
class PutPlateInColoredDishRackEnv(ImagineTaskEnv):
    """
    **Task Description:**
    Pick up the plate lying on its stand and put it upright into the section of the dish rack whose pillars have the
    colour named in the instruction (RLBench put_plate_in_colored_dish_rack). The plate is a dish d 20.1 cm, 2.5 cm
    tall, with a flat bottom r 6.5 cm and a conical wall (16 flat convex pieces) rising 29 deg to the rim; it lies on
    a stand d 10 cm, overhanging it by 5 cm. The rack: a 1 cm bar frame 16 x 30 cm with two rails the plate stands
    on, and six pillar pairs (d 1 x 15 cm, at x = +-7.5 cm) forming three slots 4 cm wide. Changes from RLBench, for
    the simulator and the Panda:
    - the plate weighs 0.3 kg, not 1 kg: held by a pinch on its 4.4 mm wall, a 1 kg plate pivots out of the Panda's
      grip in PhysX (the gripper closes with ~12 N); at 0.3 kg it stays within ~5 deg;
    - the stand is 7 cm tall, not 5: pinching the wall with the fingers across it (closing axis tilted 29 deg from
      vertical) puts the 20 cm-wide hand 6.6 cm below the TCP, which a 5 cm stand would drive into the table.
    The grasp pinches the wall 1 cm inside the rim, on the plate's left or right as seen from the robot (the side
    away from the rack); upright in the slot, the grasp is at the plate's top and the hand pitched 29 deg (RLBench's
    expert: tilted 30 deg at the rim, pitched 29 deg above the slot).

    **Randomizations:**
    - Variation: the target colour, one of RLBench's 20 (uniform, or ``reset(options=dict(variation=k))``). The three
      slots are shuffled: the target colour goes to a uniformly drawn slot, the two other slots get two distinct
      colours drawn from the remaining 19; both pillar pairs of a slot share its colour.
    - The plate stand (plate centred on it, spun at random) and the rack (yaw uniform in [-180, 180] deg) are placed
      uniformly in a 49.5 x 49.5 cm plane centred at world (-0.10, 0), with the footprints inside it and the plate
      at least 1 cm from the rack (as RLBench's SpawnBoundary). Layouts the arm cannot serve are re-drawn (RLBench
      retries unreachable ones): plate centre or target slot beyond 0.70 / 0.68 m from the robot base, nearer than
      0.33 / 0.30 m, or pillars under the resting hand.
    - One of three instructions, naming the target colour.

    **Success Conditions:**
    - Detected: a point of the plate's collision geometry (512 sampled) is inside the target slot's sensor, a box
      15 x 3 x 2 cm directly on top of the frame between the slot's pillars (RLBench: 1.5 cm above the frame; here it
      starts at the rails' top, 1 cm above the table, so a plate held 3 cm above its resting place is not counted), and
    - NothingGrasped: the gripper does not hold the plate (RLBench orders the two; both must hold at the end).
    """

    GROUP = "rlbench"
    SHORT_NAME = "put-plate"
    MODELS = "rlbench"
    PAPER_ORDER = 2
    PAPER = {"imagine": {1: 1.33, 5: 0.0, 10: 34.67}, "rpdiff": {10: 5.33}, "expert": 74.6}
    # RLBench's lift; the held plate is carried over the rack (ExecConfig.carry_height), with 8 mm of obstacle
    # clearance for the arm's tracking lag at speed
    EXEC_CONFIG = ExecConfig(lift_height=0.15, carry_height=0.42, obstacle_radius=0.008)

    INSTRUCTIONS = (
        "put the plate between the {colour} pillars of the dish rack",
        "place the plate in the {colour} section of the drying rack",
        "pick up the plate and leave it between the {colour} spokes on the dish rack",
    )
    KEYFRAMES = pick_and_place(
        "pick up the plate by its rim",
        "hold the plate upright above the {colour} section of the dish rack",
        "put the plate between the {colour} pillars of the dish rack",
    )
    PREPLACE_HEIGHT = 0.20  # m: the plate's lower edge clears the 16 cm pillar tops before it is lowered in
    PLACE_CLEARANCE = 0.005  # m, released 5 mm above its resting height

    # --------------------------------------------------------------------------------------------- scene
    def _load_task(self, options: dict):
        metal = sapien.render.RenderMaterial(base_color=[0.55, 0.42, 0.3, 1], roughness=0.6)
        b = self.scene.create_actor_builder()
        for c, h in _BARS:
            b.add_box_collision(sapien.Pose(c), h)
            b.add_box_visual(sapien.Pose(c), h, material=metal)
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0], _TASK_ORIGIN[1] + 0.12, 0])
        self.rack = b.build_kinematic(name="dish_rack")

        # Pillars: one actor per slot and sub-scene, each with its own material, so colours vary per episode and env.
        up = euler2quat(0, -np.pi / 2, 0)  # cylinder axis (local x) -> z
        self.pillars: list[Actor] = []
        self._pillar_materials: list[list[sapien.render.RenderMaterial]] = []
        for k, y in enumerate(_SLOT_Y):
            parts, mats = [], []
            for i in range(self.num_envs):
                mat = sapien.render.RenderMaterial(base_color=[*COLOURS[k][1], 1])
                b = self.scene.create_actor_builder()
                for sx in (1, -1):
                    for sy in (1, -1):
                        pose = sapien.Pose([sx * _PILLAR_X, y + sy * _PILLAR_DY, _RAIL_TOP + _PILLAR_H / 2], up)
                        b.add_cylinder_collision(pose, _PILLAR_R, _PILLAR_H / 2)
                        b.add_cylinder_visual(pose, _PILLAR_R, _PILLAR_H / 2, material=mat)
                b.set_scene_idxs([i])
                b.initial_pose = sapien.Pose([_TASK_ORIGIN[0], _TASK_ORIGIN[1] + 0.12, 0])
                parts.append(b.build_kinematic(name=f"dish_rack_pillars_{k}_{i}"))
                mats.append(mat)
            self.pillars.append(Actor.merge(parts, name=f"dish_rack_pillars_{k}"))
            self._pillar_materials.append(mats)

        b = self.scene.create_actor_builder()
        wood = sapien.render.RenderMaterial(base_color=[0.35, 0.22, 0.12, 1])
        pose = sapien.Pose([0, 0, _STAND_H / 2], up)
        b.add_cylinder_collision(pose, _STAND_R, _STAND_H / 2)
        b.add_cylinder_visual(pose, _STAND_R, _STAND_H / 2, material=wood)
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0], _TASK_ORIGIN[1] - 0.12, 0])
        self.plate_stand = b.build_kinematic(name="plate_stand")

        mat = sapien.physx.PhysxMaterial(static_friction=1.0, dynamic_friction=1.0, restitution=0.0)
        b = self.scene.create_actor_builder()
        da = 2 * np.pi / _WALL_PIECES
        pieces = [_wall_sector(k * da, (k + 1) * da) for k in range(_WALL_PIECES)]
        vol = sum(p.volume for p in pieces) + np.pi * _FLAT_R**2 * _WALL_T
        density = _PLATE_MASS / vol
        for k, piece in enumerate(pieces):
            b.add_convex_collision_from_file(mesh_file(piece, f"plate_wall{k}"), material=mat, density=density)
        b.add_cylinder_collision(sapien.Pose([0, 0, _WALL_T / 2], up), _FLAT_R, _WALL_T / 2, material=mat, density=density)
        china = sapien.render.RenderMaterial(base_color=[0.93, 0.9, 0.82, 1], roughness=0.3)
        b.add_visual_from_file(mesh_file(_plate_visual(), "plate_visual"), material=china)
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0], _TASK_ORIGIN[1] - 0.12, _STAND_H])
        self.plate = b.build(name="plate")
        self.moved_object = self.plate

        self._detector_pts = sample_actor_points(self.plate, 512)
        self.variation = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        self.slot_colours = torch.zeros(self.num_envs, 3, dtype=torch.long, device=self.device)
        self.slot_idx = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        # Variation and colours.
        target = rng.randint(0, len(COLOURS), size=(1,)).reshape(b)
        if options.get("variation") is not None:
            v = int(options["variation"])
            if not 0 <= v < len(COLOURS):
                raise ValueError(f"variation must be in [0, {len(COLOURS)}); got {v}")
            target = np.full(b, v)
        others = rng.permutation(len(COLOURS) - 1)[:, :2]  # (b, 2) of the other 19
        others = others + (others >= target[:, None])
        slot = rng.randint(0, 3, size=(1,)).reshape(b)
        colours = np.zeros((b, 3), dtype=np.int64)
        for j in range(b):
            rest = [k for k in range(3) if k != slot[j]]
            colours[j, slot[j]] = target[j]
            colours[j, rest] = others[j]
        # Layout.
        u = rng.uniform(0.0, 1.0, size=(6, _CANDIDATES))  # (b, 6, K): stand x y, plate spin, rack x y yaw
        ox, oy = _TASK_ORIGIN
        h = _PLANE_HALF
        px = ox + (2 * u[:, 0] - 1) * (h - _PLATE_R)
        py = oy + (2 * u[:, 1] - 1) * (h - _PLATE_R)
        spin = (2 * u[:, 2] - 1) * np.pi
        ryaw = (2 * u[:, 5] - 1) * np.pi
        ext = _FRAME_HALF[0] * np.abs(np.cos(ryaw)) + _FRAME_HALF[1] * np.abs(np.sin(ryaw)), _FRAME_HALF[0] * np.abs(
            np.sin(ryaw)
        ) + _FRAME_HALF[1] * np.abs(np.cos(ryaw))  # rotated bbox half extents
        rx = ox + (2 * u[:, 3] - 1) * (h - ext[0])
        ry = oy + (2 * u[:, 4] - 1) * (h - ext[1])
        c, s = np.cos(ryaw), np.sin(ryaw)
        lx, ly = c * (px - rx) + s * (py - ry), -s * (px - rx) + c * (py - ry)  # plate centre in the rack frame
        gap = np.hypot(np.clip(np.abs(lx) - _FRAME_HALF[0], 0, None), np.clip(np.abs(ly) - _FRAME_HALF[1], 0, None))
        ok = gap >= _PLATE_R + _MIN_DIST
        dist = lambda x, y: np.hypot(x - _ROBOT_XY[0], y - _ROBOT_XY[1])  # noqa: E731
        ok &= (dist(px, py) >= _REACH_PLATE[0]) & (dist(px, py) <= _REACH_PLATE[1])
        sy = np.asarray(_SLOT_Y)[slot][:, None]
        d_slot = dist(rx - s * sy, ry + c * sy)
        ok &= (d_slot >= _REACH_SLOT[0]) & (d_slot <= _REACH_SLOT[1])
        for py_ in (_SLOT_Y[0] - _PILLAR_DY, _SLOT_Y[-1] + _PILLAR_DY):
            for px_ in (-_PILLAR_X, _PILLAR_X):
                wx, wy = rx + c * px_ - s * py_, ry + s * px_ + c * py_  # corner pillars, clear of the resting hand
                ok &= np.hypot(wx - _REST_TCP_XY[0], wy - _REST_TCP_XY[1]) > _REST_CLEAR
        k = ok.argmax(1)  # first valid candidate (some is valid in practice; else candidate 0)
        pick = lambda a: torch.as_tensor(a[np.arange(b), k], dtype=torch.float32)  # noqa: E731
        px, py, spin, rx, ry, ryaw = map(pick, (px, py, spin, rx, ry, ryaw))

        self.variation[env_idx] = torch.as_tensor(target, dtype=torch.long, device=self.device)
        self.slot_idx[env_idx] = torch.as_tensor(slot, dtype=torch.long, device=self.device)
        self.slot_colours[env_idx] = torch.as_tensor(colours, device=self.device)
        for j, i in enumerate(env_idx.tolist()):
            for slot_k in range(3):
                self._pillar_materials[slot_k][i].base_color = [*COLOURS[colours[j, slot_k]][1], 1.0]

        zeros = torch.zeros(b)
        rack_pose = Pose.create_from_pq(torch.stack([rx, ry, zeros], -1), yaw_quat(ryaw))
        self.rack.set_pose(rack_pose)
        for p in self.pillars:
            p.set_pose(rack_pose)
        self.plate_stand.set_pose(Pose.create_from_pq(torch.stack([px, py, zeros], -1)))
        self.plate.set_pose(Pose.create_from_pq(torch.stack([px, py, zeros + _STAND_H], -1), yaw_quat(spin)))

    def instruction_fields(self, i: int) -> dict:
        return {"colour": COLOURS[int(self.variation[i])][0]}

    # --------------------------------------------------------------------------------------------- task API
    def role_entities(self):
        return {"a": [self.rack, *self.pillars], "b": [self.plate]}

    def obstacle_entities(self):
        return [self.plate_stand]

    def _slot_pose(self) -> Pose:
        """Batched rack-aligned frame at the target slot's centre on the table."""
        y = torch.tensor(_SLOT_Y, device=self.device)[self.slot_idx]
        p = torch.stack([torch.zeros_like(y), y, torch.zeros_like(y)], -1)
        q = torch.tensor([1.0, 0, 0, 0], device=self.device).expand(len(y), 4)
        return self.rack.pose * Pose.create_from_pq(p, q)

    def grasp_pose(self) -> Pose:
        """Pinch the wall 1 cm inside the rim, the fingers closing across it (29 deg from vertical), approaching
        along the wall from outside and below the horizontal by its slope, on the centre line of a wall face (a pad on
        one flat face, not across the crease between two, keeps the plate from pivoting in the grasp). The rim point
        is on the plate's left or right as seen from the robot, on the side away from the rack: a Panda hand this low
        reaches a plate from its side with an easy wrist, but not pitched down straight away from the robot base."""
        T = self.plate.pose.to_transformation_matrix()
        c, ex, ey, ez = T[:, :3, 3], T[:, :3, 0], T[:, :3, 1], T[:, :3, 2]
        radial = c - torch.tensor([*_ROBOT_XY, 0.0], device=self.device)
        left = torch.stack([-radial[:, 1], radial[:, 0], torch.zeros_like(radial[:, 0])], -1)  # radial turned +90 deg
        side = torch.where(((self.rack.pose.p - c) * left).sum(-1, keepdim=True) > 0, -1.0, 1.0)  # away from the rack
        rim = side * left
        da = 2 * np.pi / _WALL_PIECES
        phi = torch.atan2((rim * ey).sum(-1), (rim * ex).sum(-1))  # in the plate frame
        phi = (torch.floor(phi / da) + 0.5) * da  # centre of that face
        u = torch.cos(phi)[:, None] * ex + torch.sin(phi)[:, None] * ey  # rim point direction (world)
        ca, sa = np.cos(_WALL_SLOPE), np.sin(_WALL_SLOPE)
        center = c + _GRASP_RHO * _FACE_COS * u + _GRASP_Z * ez
        # closing up-ish on the left side, down-ish on the right: the wrist configuration mirrors
        return tcp_pose_from_axes(-ca * u - sa * ez, side * (-sa * u + ca * ez), center)

    def _goal_candidates(self) -> tuple[Pose, Pose]:
        """The two upright goal poses (plate axis along +-rack y) with the grasp (current, or the planned one) at the
        top of the plate."""
        R_ot = self.object_in_tcp().to_transformation_matrix()
        p_t = -(R_ot[:, :3, :3].transpose(1, 2) @ R_ot[:, :3, 3:4])[..., 0]  # TCP origin in plate coordinates
        u = p_t.clone()
        u[:, 2] = 0
        small = u.norm(dim=-1, keepdim=True) < 1e-3
        u = torch.where(small, torch.tensor([1.0, 0.0, 0.0], device=self.device).expand_as(u), u)
        u = u / u.norm(dim=-1, keepdim=True)
        ez = torch.tensor([0.0, 0.0, 1.0], device=self.device).expand_as(u)
        src = torch.stack([u, torch.cross(ez, u, dim=-1), ez], -1)  # plate-frame columns
        slot = self._slot_pose()
        ry = slot.to_transformation_matrix()[:, :3, 1]
        out = []
        for sign in (1.0, -1.0):
            n = sign * ry
            dst = torch.stack([ez, torch.cross(n, ez, dim=-1), n], -1)  # their world images: rim point up, axis n
            R = dst @ src.transpose(1, 2)
            p = slot.p + _GOAL_AXIS_Z * ez + _GOAL_DN * n
            out.append(Pose.create_from_pq(p, matrix_to_quaternion(R)))
        return out[0], out[1]

    def object_goal_pose(self) -> Pose:
        """The plate upright in the target slot resting on the rails, the grasp point at its top. Of its two facings,
        the one whose TCP x axis points away from the robot (the Panda's rest-like wrist; the other needs joint 7
        near its limit, where the straight descent into the slot runs out of range)."""
        g0, g1 = self._goal_candidates()
        tcp_in_obj = self.object_in_tcp().inv()
        away = g0.p[:, :2] - torch.tensor(_ROBOT_XY, device=self.device)
        x0 = (g0 * tcp_in_obj).to_transformation_matrix()[:, :2, 0]
        use0 = (x0 * away).sum(-1) >= 0
        return Pose.create(torch.where(use0[:, None], g0.raw_pose, g1.raw_pose))

    def _goal_detected(self):
        sensor = self._slot_pose()
        q = (sensor.inv() * self.plate.pose).p  # plate origin in the slot frame
        near = (q[:, 0].abs() < 0.15) & (q[:, 1].abs() < 0.08) & (q[:, 2] < 0.2)
        if not bool(near.any()):  # the point test is the costly part; skip it while the plate is elsewhere
            return near
        pts = world_points(sensor.inv() * self.plate.pose, self._detector_pts)  # plate points in the slot frame
        (hx, hy), (z0, z1) = _SENSOR_HALF_XY, _SENSOR_Z
        inside = (pts[..., 0].abs() <= hx) & (pts[..., 1].abs() <= hy) & (pts[..., 2] >= z0) & (pts[..., 2] <= z1)
        return near & detected(inside, "any")

    def _extra_metrics(self):
        return {"variation": self.variation.clone(), "slot": self.slot_idx.clone()}

    def off_goal_offsets(self):
        """3 cm up, and 3 cm across the slot (toward either neighbouring pillar pair)."""
        ey = self.rack.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
        return [np.array([0, 0, 0.03]), 0.03 * ey, -0.03 * ey]
