"""PutToiletRollOnStand-v1: slide the toilet roll onto the spindle of its stand (RLBench put_toilet_roll_on_stand)."""

from __future__ import annotations

import numpy as np
import sapien
import torch
import trimesh
from transforms3d.euler import euler2quat

from mani_skill.utils.geometry.rotation_conversions import matrix_to_quaternion
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from ms_imagine.execution.config import ExecConfig

from .base import (
    ImagineTaskEnv,
    detected,
    local_to_world,
    mesh_file,
    pick_and_place,
    sample_actor_points,
    tcp_pose_from_axes,
    world_points,
    yaw_quat,
)

# Geometry (m). Stand frame: centre of the base disc on the table, z up; the arm leaves the pole top along +x, the
# spindle runs along +y from the J-bracket to its free tip.
_BASE_R, _BASE_H = 0.04, 0.005  # base disc d 8 x 0.5 cm
_POLE_R, _POLE_H = 0.01, 0.25  # pole d 2 x 25 cm, standing on the base disc
_ARM_Z = _BASE_H + _POLE_H  # 0.255, axis of the horizontal arm (d 2 x 4 cm) at the pole top
_ARM_X = (_POLE_R, 0.05)  # the arm spans the 4 cm from the pole surface to the bracket
_BRACKET_R, _DROP = 0.005, 0.044  # J-bracket d 1 cm, dropping 4.4 cm from the arm to the spindle
_SPINDLE_X, _SPINDLE_Z = 0.05, _ARM_Z - _DROP  # spindle axis 5 cm from the pole, 21.1 cm above the table
_SPINDLE_R, _SPINDLE_LEN = 0.0025, 0.084  # d 0.5 x 8.4 cm, from the bracket face to the free tip
_SPINDLE_Y0 = _BRACKET_R  # stand y of the bracket face; the tip is at _SPINDLE_Y0 + _SPINDLE_LEN
_SPINDLE_END = _SPINDLE_Y0 + _SPINDLE_LEN  # stand y of the free tip
_SENSOR_P = (_SPINDLE_X, _SPINDLE_Y0 + _SPINDLE_LEN / 2, _SPINDLE_Z)  # 2.5 cm cube around the spindle's middle
_SENSOR_HALF = 0.0125  # m
_STAND_FOOT = ((-_BASE_R, -_BASE_R), (_SPINDLE_X + _BRACKET_R, _SPINDLE_END))  # footprint bbox
# Roll frame: centre of the tube, z along its axis.
_ROLL_RO, _ROLL_RI, _ROLL_HALF_LEN = 0.0322, 0.0148, 0.035  # d 6.44 (outside) / 2.96 (inside) x 7 cm
_ROLL_PIECES = 12  # convex ring sectors (RLBench: 6)
_ROLL_MASS = 0.1  # kg
_BORE_FLAT = _ROLL_RI * np.cos(np.pi / _ROLL_PIECES)  # inradius of the polygonal bore
_REST_DROP = _BORE_FLAT - _SPINDLE_R  # roll axis below the spindle axis when the roll hangs on the spindle
_PEDESTAL_HALF = 0.05  # 10 cm cube
_GRASP_UP = 0.01  # m, pick TCP above the roll centre (ends up on the spindle-tip side of it)
_GRASP_PITCH = np.radians(45)  # pick approach below the horizontal; at the place the hand leans so far to the tip
_SLIDE = 0.125  # m, preplace: roll coaxial with the spindle, this far toward the free tip (RLBench 12.5 cm)
# Layout (world xy). Two 40 x 20 cm spawn planes at task y = -12.5 (stand) and +12.5 (roll on its pedestal).
_TASK_ORIGIN = (-0.03, 0.0)
_PLANE_HALF = (0.20, 0.10)
_PLANE_Y = 0.125
_ROBOT_XY = (-0.615, 0.0)
_REACH = (0.33, 0.72)  # m, horizontal distance of the roll from the robot base
_REACH_WRIST = (0.25, 0.72)  # m, same for the wrist (20 cm behind the TCP: 14 cm to the tip side) at place / preplace
_WRIST_OFFSET = 0.2 * np.sin(_GRASP_PITCH)  # m, horizontal offset of the wrist toward the tip (IK limit ~0.77 m)
_PICK_SIDE = (0.50, 0.65, np.pi / 2)  # roll nearer than 0.50 m: approach it from the side (90 deg off the radial
# direction), farther than 0.65 m: from the robot, linear in between (a near, low, forward-pitched hand puts the
# Panda's joint 6 at its limit)
_REST_TCP_XY = (0.012, 0.0)  # where the hand hangs at reset (18 cm up): nothing tall may stand under it
_REST_CLEAR = (0.065, 0.13)  # m, |dx|, |dy| box around it that the stand must leave free
_REST_CLEAR_ROLL = 0.09  # m, roll axis from the resting hand (roll top 17 cm, fingertips ~17.3 cm)
_CANDIDATES = 4096  # layouts drawn per reset (~0.7% are valid); the first valid one is used


def _ring_sector(r_in: float, r_out: float, half_len: float, a0: float, a1: float) -> trimesh.Trimesh:
    """Convex hull of an annular sector [a0, a1] of a tube along z."""
    pts = [(r * np.cos(a), r * np.sin(a), z) for r in (r_in, r_out) for a in (a0, a1) for z in (-half_len, half_len)]
    return trimesh.convex.convex_hull(np.asarray(pts))


@register_env("PutToiletRollOnStand-v1", max_episode_steps=800)
class PutToiletRollOnStandEnv(ImagineTaskEnv):
    """
    **Task Description:**
    Pick up the toilet roll standing upright on its pedestal and slide it onto the free spindle of the toilet-roll
    stand (RLBench put_toilet_roll_on_stand). The roll is a tube d 6.44 cm outside, 2.96 cm inside, 7 cm long,
    0.1 kg, made of 12 convex ring sectors (RLBench 6; 12 keep the bore and the outside round enough for a side grasp),
    standing on a dynamic 10 cm cube. The stand: base disc d 8 x 0.5, pole d 2 x 25, a horizontal arm d 2 x 4 cm at
    the pole top, a J-bracket dropping 4.4 cm and a horizontal spindle d 0.5 x 8.4 cm, 21.1 cm above the table and
    5 cm from the pole, with a free tip.

    **Randomizations:**
    - The stand is placed uniformly in a 40 x 20 cm plane 12.5 cm to the -y side of the task origin at world
      (-0.03, 0), the pedestal with the roll in the mirrored plane on the +y side (both footprints inside their
      planes, as RLBench's SpawnBoundary); each yaws uniformly in [-180, 180] deg.
    - Layouts the arm cannot serve are re-drawn (RLBench retries unreachable ones): the roll farther than 0.72 m or
      nearer than 0.33 m from the robot base (horizontally), the wrist (20 cm behind the TCP) at the place or
      preplace pose farther than 0.72 m or nearer than 0.25 m, or the stand or the roll under the resting hand.
    - One of three instructions.

    The grasp goes across the roll 1 cm above its centre, pitched 45 deg down (RLBench: a level side grasp, which at
    this height needs contorted Panda configurations); on the spindle the hand then leans 45 deg toward the free tip,
    clear of the bracket and the arm above it.

    **Success Conditions:**
    - Detected: a point of the roll's collision geometry (512 sampled) is inside the 2.5 cm cube around the
      spindle's middle (RLBench's sensor), and the spindle's middle is inside the roll's bore (within its inner
      radius of the roll's axis, between its ends). The cube alone also counts a roll 3 cm above, below or beside
      its resting place (its 1.7 cm wall would then reach into the cube, the spindle piercing it); a roll slid 3 cm
      along the spindle stays a success, as it is still threaded on it.
    - NothingGrasped: the gripper does not hold the roll.
    """

    GROUP = "rlbench"
    SHORT_NAME = "put-roll"
    MODELS = "rlbench"
    PAPER_ORDER = 3
    PAPER = {"imagine": {1: 2.78, 5: 1.39, 10: 23.61}, "rpdiff": {10: 0.0}, "expert": 56.0}
    # RLBench's lift; the held roll is carried over the stand, with 8 mm of obstacle clearance (as put-plate)
    EXEC_CONFIG = ExecConfig(lift_height=0.075, carry_height=0.40, obstacle_radius=0.008)

    INSTRUCTIONS = (
        "put toilet roll on stand",
        "place the toilet roll on the stand",
        "slide the roll onto its holder",
    )
    KEYFRAMES = pick_and_place(
        "pick up the toilet roll from the side",
        "line the toilet roll up with the end of the stand's spindle",
        "slide the toilet roll onto the stand's spindle",
    )
    PLACE_CLEARANCE = float(_REST_DROP)  # the place key-frame holds the roll coaxial with the spindle, then lets go

    # --------------------------------------------------------------------------------------------- scene
    def _load_task(self, options: dict):
        chrome = sapien.render.RenderMaterial(base_color=[0.62, 0.64, 0.68, 1], metallic=0.8, roughness=0.3)
        b = self.scene.create_actor_builder()
        up = euler2quat(0, -np.pi / 2, 0)  # cylinder axis (local x) -> z
        along_y = euler2quat(0, 0, np.pi / 2)  # cylinder axis (local x) -> y
        cylinders = [  # (centre, orientation, radius, half length)
            ((0, 0, _BASE_H / 2), up, _BASE_R, _BASE_H / 2),
            ((0, 0, _BASE_H + _POLE_H / 2), up, _POLE_R, _POLE_H / 2),
            ((sum(_ARM_X) / 2, 0, _ARM_Z), (1, 0, 0, 0), _POLE_R, (_ARM_X[1] - _ARM_X[0]) / 2),
            ((_SPINDLE_X, 0, _SPINDLE_Z + _DROP / 2), up, _BRACKET_R, _DROP / 2 + _POLE_R / 2),
            ((_SPINDLE_X, _SPINDLE_END / 2, _SPINDLE_Z), along_y, _SPINDLE_R, _SPINDLE_END / 2),  # from the J's axis
        ]
        for c, q, r, h in cylinders:
            b.add_cylinder_collision(sapien.Pose(c, q), r, h)
            b.add_cylinder_visual(sapien.Pose(c, q), r, h, material=chrome)
        b.add_sphere_collision(sapien.Pose([_SPINDLE_X, 0, _SPINDLE_Z]), _BRACKET_R)  # bottom of the J
        b.add_sphere_visual(sapien.Pose([_SPINDLE_X, 0, _SPINDLE_Z]), _BRACKET_R, material=chrome)
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0], _TASK_ORIGIN[1] - _PLANE_Y, 0])
        self.stand = b.build_kinematic(name="toilet_roll_stand")

        b = self.scene.create_actor_builder()
        paint = sapien.render.RenderMaterial(base_color=[0.2, 0.42, 0.75, 1])
        b.add_box_collision(half_size=[_PEDESTAL_HALF] * 3)
        b.add_box_visual(half_size=[_PEDESTAL_HALF] * 3, material=paint)
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0], _TASK_ORIGIN[1] + _PLANE_Y, _PEDESTAL_HALF])
        self.pedestal = b.build(name="roll_pedestal")

        mat = sapien.physx.PhysxMaterial(static_friction=1.0, dynamic_friction=1.0, restitution=0.0)
        b = self.scene.create_actor_builder()
        da = 2 * np.pi / _ROLL_PIECES
        pieces = [_ring_sector(_ROLL_RI, _ROLL_RO, _ROLL_HALF_LEN, k * da, (k + 1) * da) for k in range(_ROLL_PIECES)]
        density = _ROLL_MASS / sum(p.volume for p in pieces)
        for k, piece in enumerate(pieces):
            b.add_convex_collision_from_file(mesh_file(piece, f"toilet_roll_piece{k}"), material=mat, density=density)
        tube = trimesh.creation.annulus(_ROLL_RI, _ROLL_RO, 2 * _ROLL_HALF_LEN, sections=48)
        paper = sapien.render.RenderMaterial(base_color=[0.96, 0.95, 0.9, 1], roughness=0.9)
        b.add_visual_from_file(mesh_file(tube, "toilet_roll_visual"), material=paper)
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0], _TASK_ORIGIN[1] + _PLANE_Y, 2 * _PEDESTAL_HALF + _ROLL_HALF_LEN])
        self.roll = b.build(name="toilet_roll")
        self.moved_object = self.roll

        self._detector_pts = sample_actor_points(self.roll, 512)

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        u = rng.uniform(0.0, 1.0, size=(7, _CANDIDATES))  # (b, 7, K) stand x y yaw, roll x y yaw, roll spin
        ox, oy = _TASK_ORIGIN
        sx = ox + (2 * u[:, 0] - 1) * _PLANE_HALF[0]
        sy = oy - _PLANE_Y + (2 * u[:, 1] - 1) * _PLANE_HALF[1]
        syaw = (2 * u[:, 2] - 1) * np.pi
        rx = ox + (2 * u[:, 3] - 1) * _PLANE_HALF[0]
        ry = oy + _PLANE_Y + (2 * u[:, 4] - 1) * _PLANE_HALF[1]
        ryaw = (2 * u[:, 5] - 1) * np.pi
        spin = (2 * u[:, 6] - 1) * np.pi

        def to_world(x, y, yaw, lx, ly):
            c, s = np.cos(yaw), np.sin(yaw)
            return x + c * lx - s * ly, y + s * lx + c * ly

        def in_plane(px, py, cy):
            return (np.abs(px - ox) <= _PLANE_HALF[0]) & (np.abs(py - (oy + cy)) <= _PLANE_HALF[1])

        (x0, y0), (x1, y1) = _STAND_FOOT
        ok = np.ones_like(sx, dtype=bool)
        for lx, ly in ((x0, y0), (x0, y1), (x1, y0), (x1, y1)):  # stand footprint inside its plane
            ok &= in_plane(*to_world(sx, sy, syaw, lx, ly), -_PLANE_Y)
        h = _PEDESTAL_HALF
        for lx, ly in ((-h, -h), (-h, h), (h, -h), (h, h)):  # pedestal footprint inside its plane
            ok &= in_plane(*to_world(rx, ry, ryaw, lx, ly), _PLANE_Y)
        for lx, ly in ((0, 0), (_SPINDLE_X, 0), (_SPINDLE_X, _SENSOR_P[1]), (_SPINDLE_X, _SPINDLE_END)):
            px, py = to_world(sx, sy, syaw, lx, ly)  # stand parts clear of the resting hand
            ok &= (np.abs(px - _REST_TCP_XY[0]) > _REST_CLEAR[0]) | (np.abs(py - _REST_TCP_XY[1]) > _REST_CLEAR[1])
        ok &= np.hypot(rx - _REST_TCP_XY[0], ry - _REST_TCP_XY[1]) > _REST_CLEAR_ROLL
        dist = lambda px, py: np.hypot(px - _ROBOT_XY[0], py - _ROBOT_XY[1])  # noqa: E731
        ok &= (dist(rx, ry) >= _REACH[0]) & (dist(rx, ry) <= _REACH[1])
        for dy in (0.0, _SLIDE):  # the wrist at the place and preplace poses
            wrist = dist(*to_world(sx, sy, syaw, _SPINDLE_X, _SENSOR_P[1] + _GRASP_UP + _WRIST_OFFSET + dy))
            ok &= (wrist >= _REACH_WRIST[0]) & (wrist <= _REACH_WRIST[1])
        k = ok.argmax(1)  # first valid candidate (some is valid in practice; else candidate 0)
        pick = lambda a: torch.as_tensor(a[np.arange(b), k], dtype=torch.float32)  # noqa: E731
        sx, sy, syaw, rx, ry, ryaw, spin = map(pick, (sx, sy, syaw, rx, ry, ryaw, spin))

        zeros = torch.zeros(b)
        self.stand.set_pose(Pose.create_from_pq(torch.stack([sx, sy, zeros], -1), yaw_quat(syaw)))
        self.pedestal.set_pose(Pose.create_from_pq(torch.stack([rx, ry, zeros + _PEDESTAL_HALF], -1), yaw_quat(ryaw)))
        z = zeros + 2 * _PEDESTAL_HALF + _ROLL_HALF_LEN
        self.roll.set_pose(Pose.create_from_pq(torch.stack([rx, ry, z], -1), yaw_quat(spin)))

    # --------------------------------------------------------------------------------------------- task API
    def role_entities(self):
        return {"a": [self.stand], "b": [self.roll]}

    def obstacle_entities(self):
        return [self.pedestal]

    def _tip_dir(self) -> torch.Tensor:
        """(B, 3) world direction of the spindle, bracket -> free tip."""
        return self.stand.pose.to_transformation_matrix()[:, :3, 1]

    def grasp_pose(self) -> Pose:
        """Grasp across the upright roll, 1 cm above its centre, fingers closing horizontally, the TCP x axis
        up-forward as the Panda's wrist holds it; the approach is pitched 45 deg down (a horizontal one at this height
        needs contorted Panda configurations) and comes from the robot, or for a near roll from its side, pointing
        toward the stand (so that the hand stays clear of it)."""
        c = self.roll.pose.p
        ez = torch.tensor([0.0, 0.0, 1.0], device=self.device).expand_as(c)
        radial = c[:, :2] - torch.tensor(_ROBOT_XY, device=self.device)
        d = radial.norm(dim=-1)
        near, far, turn = _PICK_SIDE
        to_stand = self.stand.pose.p[:, :2] - c[:, :2]
        side = torch.where(radial[:, 0] * to_stand[:, 1] - radial[:, 1] * to_stand[:, 0] >= 0, 1.0, -1.0)
        ang = torch.atan2(radial[:, 1], radial[:, 0]) + side * turn * ((far - d) / (far - near)).clamp(0.0, 1.0)
        h = torch.stack([torch.cos(ang), torch.sin(ang), torch.zeros_like(ang)], -1)
        approach = np.cos(_GRASP_PITCH) * h - np.sin(_GRASP_PITCH) * ez
        closing = torch.cross(h, ez, dim=-1)
        return tcp_pose_from_axes(approach, closing, c + _GRASP_UP * ez)

    def object_goal_pose(self) -> Pose:
        """The roll hanging on the spindle, centred on its middle, axis along it. The roll is symmetric about its axis
        and end for end; of those poses, the one where the gripper (current grasp, or the planned one) comes from
        above, leaning toward the spindle's tip (away from the bracket and the arm above it)."""
        tip = self._tip_dir()
        R_ot = self.object_in_tcp().to_transformation_matrix()  # roll pose in the TCP frame
        a = R_ot[:, 2, :3].clone()  # TCP approach axis in roll coordinates
        sigma = torch.where(a[:, 2:3] <= 0, 1.0, -1.0)  # the hand (behind the TCP, -approach) on the tip side
        a[:, 2] = 0
        small = a.norm(dim=-1, keepdim=True) < 1e-3
        a = torch.where(small, torch.tensor([1.0, 0.0, 0.0], device=self.device).expand_as(a), a)
        u = a / a.norm(dim=-1, keepdim=True)
        ez = torch.tensor([0.0, 0.0, 1.0], device=self.device).expand_as(u)
        src = torch.stack([u, torch.cross(ez, u, dim=-1), ez], -1)  # roll-frame columns
        axis = sigma * tip
        down = -ez
        dst = torch.stack([down, torch.cross(axis, down, dim=-1), axis], -1)  # their world images at the goal
        R = dst @ src.transpose(1, 2)
        p = self._sensor_pose().p - _REST_DROP * ez
        return Pose.create_from_pq(p, matrix_to_quaternion(R))

    def object_preplace_pose(self) -> Pose:
        """Coaxial with the spindle (the place key-frame's height), 12.5 cm toward its free tip."""
        g = self.object_goal_pose()
        off = _SLIDE * self._tip_dir()
        off[:, 2] += self.PLACE_CLEARANCE
        return Pose.create_from_pq(g.p + off, g.q)

    def _sensor_pose(self) -> Pose:
        return local_to_world(self.stand.pose, _SENSOR_P)

    def _goal_detected(self):
        sensor = self._sensor_pose()
        q = (self.roll.pose.inv() * sensor).p  # spindle middle in roll coordinates
        threaded = (q[:, :2].norm(dim=-1) <= _ROLL_RI) & (q[:, 2].abs() <= _ROLL_HALF_LEN)
        if not bool(threaded.any()):  # the point test is the costly part; skip it while the roll is elsewhere
            return threaded
        pts = world_points(sensor.inv() * self.roll.pose, self._detector_pts)  # roll points in the sensor frame
        h = _SENSOR_HALF
        in_cube = detected((pts.abs() <= h).all(dim=-1), "any")  # the cube [-h, h]^3 around the sensor origin
        return in_cube & threaded

    def off_goal_offsets(self):
        """3 cm up, down, and sideways (across the spindle) either way."""
        ex = self.stand.pose.to_transformation_matrix()[0, :3, 0].cpu().numpy()
        return [np.array([0, 0, 0.03]), np.array([0, 0, -0.03]), 0.03 * ex, -0.03 * ex]
