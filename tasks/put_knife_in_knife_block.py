"""PutKnifeInKnifeBlock-v1: pick the knife up from the chopping board and slide it into the knife block
(RLBench put_knife_in_knife_block)."""

from __future__ import annotations

import numpy as np
import sapien
import torch

from mani_skill.utils.geometry.rotation_conversions import matrix_to_quaternion
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from ms_imagine.execution.config import ExecConfig

from .base import ImagineTaskEnv, detected, local_to_world, pick_and_place, points_in_box, world_points, yaw_quat

# Geometry (m). Knife frame: centre of the handle-blade junction, x toward the blade tip, y across, z through the
# flat (up when it lies on the board).
_HANDLE = ((-0.0425, 0.0, 0.0), (0.0425, 0.014, 0.00775))  # centre, half size: 8.5 x 2.8 x 1.55 cm
_BLADE = ((0.0695, 0.0, 0.0), (0.0695, 0.013, 0.00075))  # 13.9 x 2.6 x 0.15 cm
_TIP_X = 0.139  # blade tip, knife frame
_KNIFE_MASS = 0.5  # kg (RLBench), uniform density
_VOLS = [8 * np.prod(h) for _, h in (_HANDLE, _BLADE)]
_COM_X = float(sum(v * c[0] for v, (c, _) in zip(_VOLS, (_HANDLE, _BLADE))) / sum(_VOLS))  # -2.8 cm, on the handle
_GRASP_TILT = np.deg2rad(35.0)  # approach tilted from vertical toward the blade (see grasp_pose)
_FINGER_TIP, _FINGER_HALF_W = 0.0095, 0.011  # Panda finger: tip 0.95 cm past the TCP, 2.2 cm wide
# TCP height above the knife's mid-plane: the lowest finger corner clears the board by 2 mm
_GRASP_Z = -_HANDLE[1][2] + 0.002 + _FINGER_HALF_W * np.sin(_GRASP_TILT) + _FINGER_TIP * np.cos(_GRASP_TILT)
# Knife block frame: centre of its bottom face, z up along the slots (the block is pitched 5 deg about its y axis).
_BLOCK_HALF = (0.0205, 0.040, 0.0775)  # 4.1 x 8.0 x 15.5 cm
_FLOOR_Z = 0.015  # slots are 14 cm tall: the block is solid below 1.5 cm
_SLOT_HALF_X = 0.0185  # slots 3.7 cm long (along the block's x), 2 mm end walls
_SLOT_Y = (-0.024, -0.008, 0.008, 0.024)  # slot centres, 1.6 cm pitch
_SLOT_W = (0.0025, 0.0025, 0.0045, 0.0037)  # m, slot widths (RLBench)
_TARGET_SLOT = 2  # the expert uses the widest slot (success counts any slot)
_PITCH = np.deg2rad(5.0)
_SENSOR_HALF_XY = (0.015, 0.035)  # m, sensor footprint 3 (block x) x 7 (block y) cm (RLBench)
_SENSOR_Z = (-0.005, 0.025)  # m, from 1.5 cm above the block bottom (the slot floor): tip within 2.5 cm of it
_TIP_LEN = 0.015  # m, the blade's last 1.5 cm are its "tip" detector points
_GOAL_TIP_Z = 0.001  # m, the goal holds the tip 1 mm above the slot floor
# Chopping board frame: centre of the board's bottom face; the handle tab sticks out along +x.
_BOARD = ((0.0, 0.0, 0.0075), (0.130, 0.100, 0.0075))  # 26 x 20 x 1.5 cm
_BOARD_TAB = ((0.155, 0.0, 0.0075), (0.025, 0.078, 0.0075))  # 15.6 (y) x 5 (x) x 1.5 cm
_BOARD_FOOT = ((-0.130, 0.180), (-0.100, 0.100))  # x, y extents of board + tab
_KNIFE_REGION_HALF = (0.09675, 0.0645)  # 19.35 x 12.9 cm region (board frame) for the knife's bbox centre
_KNIFE_BBOX_CX = (_TIP_X - 0.085) / 2  # knife bbox centre, knife frame x
# Layout (world / task frame).
_TASK_ORIGIN = (-0.10, 0.0)  # world xy of the 55 x 55 cm spawn plane's centre
_PLANE_HALF = 0.275
_MIN_DIST = 0.01  # m, RLBench SpawnBoundary min_distance between the block and the board
_BLOCK_REACH = (0.40, 0.70)  # m from the robot base: block candidates outside are re-drawn (see docstring)
_BOARD_REACH = (0.25, 0.60)  # m from the robot base, board centre (so that knife positions within reach exist)
_KNIFE_REACH = (0.30, 0.65)  # m from the robot base, knife centre of mass
_HAND_CLEAR = 0.14  # m, knife centre of mass to block centre: the 20 cm wide hand fits down to the handle
# Footprint of the hand and wrist over the knife at the pre-pick pose (knife frame, from the centre of mass): the
# approach is tilted toward the blade, so the hand leans out over the handle end, 22 cm wide across the handle; it
# clears the 15.5 cm tall block where the block is outside it
_HAND_FOOT_X, _HAND_FOOT_HALF_Y = (-0.17, 0.03), 0.11
_N_CAND = 256  # rejection-sampling candidates per episode


def _corners(cx, cy, yaw, ext_x, ext_y):
    """(B, K) centres / yaws and local extents ((x0, x1), (y0, y1)) -> (B, K, 4, 2) world corners of the rectangle."""
    lx = np.array([ext_x[0], ext_x[1], ext_x[1], ext_x[0]])
    ly = np.array([ext_y[0], ext_y[0], ext_y[1], ext_y[1]])
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    return np.stack([cx[..., None] + c * lx - s * ly, cy[..., None] + s * lx + c * ly], -1)


def _separated(a, b, margin):
    """Separating-axis test of two batches of rectangles (..., 4, 2): True where they are more than margin apart
    along some edge normal."""
    out = np.zeros(a.shape[:-2], dtype=bool)
    for poly in (a, b):
        for k in range(2):
            e = poly[..., k + 1, :] - poly[..., k, :]
            n = np.stack([-e[..., 1], e[..., 0]], -1)
            n = n / np.linalg.norm(n, axis=-1, keepdims=True)
            pa = (a * n[..., None, :]).sum(-1)
            pb = (b * n[..., None, :]).sum(-1)
            out |= (pa.min(-1) > pb.max(-1) + margin) | (pb.min(-1) > pa.max(-1) + margin)
    return out


def _first_true(ok):
    """(B, K) bool -> (B,) index of the first True per row (0 where none)."""
    return ok.argmax(1)


@register_env("PutKnifeInKnifeBlock-v1", max_episode_steps=500)
class PutKnifeInKnifeBlockEnv(ImagineTaskEnv):
    """
    **Task Description:**
    Pick up the kitchen knife lying flat on the chopping board and slide it, blade down, into a slot of the knife
    block (RLBench put_knife_in_knife_block). The knife (0.5 kg) has an 8.5 x 2.8 x 1.55 cm handle and a
    13.9 x 2.6 x 0.15 cm blade. The knife block is 4.1 x 8.0 x 15.5 cm, pitched 5 deg (about its 8 cm axis, in the
    plane of the slots), with four slots 3.7 cm long, 14 cm deep and 2.5, 2.5, 4.5 and 3.7 mm wide (RLBench's sizes,
    not enlarged). The chopping board (26 x 20 x 1.5 cm plus a 15.6 x 5 cm handle tab) is a static distractor.

    **Randomizations:**
    - The knife block, then the chopping board, are placed uniformly in a 55 x 55 cm plane centred at world
      (-0.10, 0) with yaw uniform in [-180, 180] deg, their rotated footprints inside the plane and at least 1 cm
      apart (RLBench SpawnBoundary). Block positions farther than 0.70 m or nearer than 0.40 m to the robot base,
      and board centres farther than 0.60 m or nearer than 0.25 m, are re-drawn (RLBench re-samples layouts the arm
      cannot reach).
    - The knife lies flat on the board: its bounding-box centre uniform in a 19.35 x 12.9 cm region at the board's
      centre, yaw uniform in [-180, 180] deg relative to the board, re-drawn until the whole handle rests on the
      board, the knife is at least 1 cm clear of the block, its centre of mass is 0.30 - 0.65 m from the robot
      base and at least 14 cm from the block's centre, and the block is at least 1 cm clear of the footprint of
      the hand over the knife at the pre-pick pose (20 x 22 cm, over the handle end; so that the hand fits down to
      the handle).
    - One of four instructions.

    **Success Conditions:**
    - Detected: a point of the blade's last 1.5 cm lies inside the block's sensor (footprint 3 x 7 cm over the
      slots) within 2.5 cm above the slot floor. RLBench's sensor is 10 cm tall from the floor and counts any part
      of the knife, which a knife 3 cm short of the floor would still touch. And then
    - NothingGrasped: the gripper has let go of the knife (RLBench's ordered ConditionSet; here both are checked
      at the same step, which is equivalent for a knife resting in a slot).
    """

    GROUP = "rlbench"
    SHORT_NAME = "insert-knife"
    MODELS = "rlbench"
    PAPER_ORDER = 5
    PAPER = {"imagine": {1: 0.0, 5: 38.67, 10: 42.67}, "rpdiff": {10: 2.67}, "expert": 90.6}
    # an insertion into a slot: straight-line execution, the attached box grown 1 cm for the arm's lag at the end of
    # the 22 cm knife, the place line at half speed
    EXEC_CONFIG = ExecConfig(lift_height=0.15, straight_lines=True, attach_margin=0.01, place_slow=2.0)

    INSTRUCTIONS = (
        "put the knife in the knife block",
        "slide the knife into its slot in the knife block",
        "place the knife in the knife block",
        "pick up the knife and leave it in its holder",
    )
    KEYFRAMES = pick_and_place(
        "pick up the knife by its handle",
        "hold the knife blade-down above a slot of the knife block",
        "slide the knife into the slot of the knife block",
    )
    PREPLACE_HEIGHT = 0.18  # m along the slot axis: the tip 4 cm above the block top
    PLACE_CLEARANCE = 0.005  # m, let go with the tip 6 mm above the slot floor

    # --------------------------------------------------------------------------------------------- scene
    def _load_task(self, options: dict):
        wood = sapien.render.RenderMaterial(base_color=[0.35, 0.2, 0.1, 1])
        b = self.scene.create_actor_builder()
        hx, hy, hz = _BLOCK_HALF
        boxes = [((0, 0, _FLOOR_Z / 2), (hx, hy, _FLOOR_Z / 2))]  # floor
        wz = (2 * hz - _FLOOR_Z) / 2  # half height of the slotted part
        zc = _FLOOR_Z + wz
        end_half = (hx - _SLOT_HALF_X) / 2
        for sx in (1, -1):  # end walls closing the slots along x
            boxes.append(((sx * (_SLOT_HALF_X + end_half), 0, zc), (end_half, hy, wz)))
        edges = [-hy] + [v for y, w in zip(_SLOT_Y, _SLOT_W) for v in (y - w / 2, y + w / 2)] + [hy]
        for y0, y1 in zip(edges[0::2], edges[1::2]):  # solid between the slots
            boxes.append(((0, (y0 + y1) / 2, zc), (_SLOT_HALF_X, (y1 - y0) / 2, wz)))
        for c, h in boxes:
            b.add_box_collision(sapien.Pose(c), h)
            b.add_box_visual(sapien.Pose(c), h, material=wood)
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0] + 0.15, 0.0, 0.0])
        self.knife_block = b.build_kinematic(name="knife_block")

        b = self.scene.create_actor_builder()
        board = sapien.render.RenderMaterial(base_color=[0.85, 0.7, 0.45, 1])
        for c, h in (_BOARD, _BOARD_TAB):
            b.add_box_collision(sapien.Pose(c), h)
            b.add_box_visual(sapien.Pose(c), h, material=board)
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0] - 0.1, 0.0, 0.0])
        self.chopping_board = b.build_kinematic(name="chopping_board")

        mat = sapien.physx.PhysxMaterial(static_friction=1.0, dynamic_friction=1.0, restitution=0.0)
        b = self.scene.create_actor_builder()
        density = _KNIFE_MASS / sum(_VOLS)
        for (c, h), rgb in ((_HANDLE, (0.08, 0.08, 0.1)), (_BLADE, (0.8, 0.82, 0.86))):
            b.add_box_collision(sapien.Pose(c), h, material=mat, density=density)
            b.add_box_visual(sapien.Pose(c), h, material=sapien.render.RenderMaterial(base_color=[*rgb, 1]))
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0] - 0.1, 0.0, 2 * _BOARD[1][2] + _HANDLE[1][2]])
        self.knife = b.build(name="knife")
        self.moved_object = self.knife

        gx, gy, gz = np.meshgrid(
            np.linspace(_TIP_X - _TIP_LEN, _TIP_X, 4),
            np.linspace(-_BLADE[1][1], _BLADE[1][1], 5),
            [-_BLADE[1][2], _BLADE[1][2]],
        )
        self._tip_pts = torch.tensor(np.stack([gx, gy, gz], -1).reshape(-1, 3), dtype=torch.float32)

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b, k = len(env_idx), _N_CAND
        rng = self._batched_episode_rng[env_idx]
        rows = np.arange(b)
        robot = np.array([-0.615, 0.0])
        h = _PLANE_HALF
        # knife block: tiny footprint; inset by its bounding radius
        r_blk = np.hypot(_BLOCK_HALF[0], _BLOCK_HALF[1])
        bxy = rng.uniform(-h + r_blk, h - r_blk, size=(k, 2)).reshape(b, k, 2) + _TASK_ORIGIN
        byaw = rng.uniform(-np.pi, np.pi, size=(k,)).reshape(b, k)
        dist = np.linalg.norm(bxy - robot, axis=-1)
        ib = _first_true((dist >= _BLOCK_REACH[0]) & (dist <= _BLOCK_REACH[1]))
        bxy, byaw = bxy[rows, ib], byaw[rows, ib]  # (b, 2), (b,)
        # chopping board: its rotated footprint inside the plane and clear of the block
        cyaw = rng.uniform(-np.pi, np.pi, size=(k,)).reshape(b, k)
        off = _corners(np.zeros_like(cyaw), np.zeros_like(cyaw), cyaw, *_BOARD_FOOT)  # (b, k, 4, 2) about the centre
        lo, hi = -h - off.min(-2), h - off.max(-2)  # the plane inset by the rotated footprint (SpawnBoundary)
        cxy = lo + rng.uniform(0.0, 1.0, size=(k, 2)).reshape(b, k, 2) * (hi - lo) + _TASK_ORIGIN
        board = off + cxy[..., None, :]
        dist = np.linalg.norm(cxy - robot, axis=-1)
        in_plane = (dist >= _BOARD_REACH[0]) & (dist <= _BOARD_REACH[1])
        hx, hy = _BLOCK_HALF[:2]
        blk = _corners(bxy[:, None, 0], bxy[:, None, 1], byaw[:, None], (-hx, hx), (-hy, hy))  # (b, 1, 4, 2)
        ic = _first_true(in_plane & _separated(board, np.broadcast_to(blk, board.shape), _MIN_DIST))
        cxy, cyaw = cxy[rows, ic], cyaw[rows, ic]
        # knife on the board (board frame): bbox centre in the region, handle on the board, CoM within reach
        kc = rng.uniform(-1.0, 1.0, size=(k, 2)).reshape(b, k, 2) * _KNIFE_REGION_HALF
        kyaw = rng.uniform(-np.pi, np.pi, size=(k,)).reshape(b, k)
        c, s = np.cos(kyaw), np.sin(kyaw)
        ox, oy = kc[..., 0] - c * _KNIFE_BBOX_CX, kc[..., 1] - s * _KNIFE_BBOX_CX  # knife origin, board frame
        handle = _corners(ox, oy, kyaw, (-2 * _HANDLE[1][0], 0.0), (-_HANDLE[1][1], _HANDLE[1][1]))
        on_board = (np.abs(handle) <= np.asarray(_BOARD[1][:2])).all(axis=(-1, -2))
        cb, sb = np.cos(cyaw)[:, None], np.sin(cyaw)[:, None]

        def to_world(x, y):
            return cxy[:, None, 0] + cb * x - sb * y, cxy[:, None, 1] + sb * x + cb * y

        com_w = np.stack(to_world(ox + c * _COM_X, oy + s * _COM_X), -1)
        dist = np.linalg.norm(com_w - robot, axis=-1)
        hand_fits = np.linalg.norm(com_w - bxy[:, None], axis=-1) >= _HAND_CLEAR
        hx0, hx1 = _COM_X + _HAND_FOOT_X[0], _COM_X + _HAND_FOOT_X[1]
        kx, ky = to_world(ox, oy)  # knife origin, world
        hand = _corners(kx, ky, kyaw + cyaw[:, None], (hx0, hx1), (-_HAND_FOOT_HALF_Y, _HAND_FOOT_HALF_Y))
        hand_fits &= _separated(hand, np.broadcast_to(blk, hand.shape), _MIN_DIST)
        # the whole knife (its blade may overhang the board) clear of the block
        knife = _corners(kx, ky, kyaw + cyaw[:, None], (-2 * _HANDLE[1][0], _TIP_X), (-_HANDLE[1][1], _HANDLE[1][1]))
        clear = _separated(knife, np.broadcast_to(blk, knife.shape), _MIN_DIST)
        ik = _first_true(on_board & clear & hand_fits & (dist >= _KNIFE_REACH[0]) & (dist <= _KNIFE_REACH[1]))
        # (with 256 candidates every stage found a valid one in 300 of 300 seeds checked; else candidate 0 is used)
        ox, oy, kyaw = ox[rows, ik], oy[rows, ik], kyaw[rows, ik]

        def pose(xy, yaw, z=0.0):
            p = torch.zeros(b, 3)
            p[:, :2] = torch.as_tensor(xy, dtype=torch.float32)
            p[:, 2] = z
            return Pose.create_from_pq(p, yaw_quat(torch.as_tensor(yaw, dtype=torch.float32, device=self.device)))

        lift = _BLOCK_HALF[0] * np.sin(_PITCH)  # the pitched block rests on its lower bottom edge
        pitch = torch.tensor([np.cos(_PITCH / 2), 0.0, np.sin(_PITCH / 2), 0.0], dtype=torch.float32)
        self.knife_block.set_pose(local_to_world(pose(bxy, byaw, lift), (0.0, 0.0, 0.0), pitch))
        board_pose = pose(cxy, cyaw)
        self.chopping_board.set_pose(board_pose)
        z = 2 * _BOARD[1][2] + _HANDLE[1][2]
        self.knife.set_pose(board_pose * pose(np.stack([ox, oy], -1), kyaw, z))

    # --------------------------------------------------------------------------------------------- task API
    def role_entities(self):
        return {"a": [self.knife_block], "b": [self.knife]}

    def obstacle_entities(self):
        """The chopping board is in neither role; a path that sweeps the held knife through it knocks it askew."""
        return [self.chopping_board]

    def grasp_pose(self) -> Pose:
        """On the handle at the knife's centre of mass, fingers across the handle, approach tilted _GRASP_TILT from
        vertical toward the blade; TCP x toward the handle end. With the blade pointing down, the hand then comes
        from above the block at _GRASP_TILT below horizontal (a horizontal approach is out of the Panda's wrist
        range where it points away from the robot base)."""
        th = np.pi - _GRASP_TILT  # rotation about the knife's y axis: 180 deg (top-down) less the tilt
        return local_to_world(self.knife.pose, (_COM_X, 0.0, _GRASP_Z), (np.cos(th / 2), 0.0, np.sin(th / 2), 0.0))

    def object_goal_pose(self) -> Pose:
        """Blade down in the target slot, tip _GOAL_TIP_Z above the slot floor; of the two symmetric knife
        orientations the one whose grasp approaches the block from the robot's side."""
        blk = self.knife_block.pose
        sigma = self._approach_sign()
        B = len(sigma)
        Rk = torch.zeros(B, 3, 3, device=self.device)  # knife axes (columns) in the block frame
        Rk[:, 2, 0] = -1.0  # knife x = -block z
        Rk[:, 0, 1] = sigma  # knife y = sigma * block x
        Rk[:, 1, 2] = -sigma  # knife z = -sigma * block y
        p = torch.tensor([0.0, _SLOT_Y[_TARGET_SLOT], _FLOOR_Z + _GOAL_TIP_Z + _TIP_X], device=self.device).expand(B, 3)
        return blk * Pose.create_from_pq(p, matrix_to_quaternion(Rk))

    def _approach_sign(self) -> torch.Tensor:
        """(B,) +-1: the place grasp approaches along sigma * block y, from the robot's side of the block."""
        blk = self.knife_block.pose
        to_blk = blk.p - self.agent.robot.pose.p
        return torch.where((blk.to_transformation_matrix()[:, :3, 1] * to_blk).sum(-1) >= 0, 1.0, -1.0)

    def object_preplace_pose(self) -> Pose:
        """The goal raised PREPLACE_HEIGHT along the (pitched) slot axis."""
        g = self.object_goal_pose()
        up = self.knife_block.pose.to_transformation_matrix()[:, :3, 2]
        return Pose.create_from_pq(g.p + self.PREPLACE_HEIGHT * up, g.q)

    def _sensor_pose(self) -> Pose:
        return local_to_world(self.knife_block.pose, (0.0, 0.0, _FLOOR_Z))

    def _goal_detected(self):
        pts = world_points(self.knife.pose, self._tip_pts)
        return detected(points_in_box(pts, self._sensor_pose(), _SENSOR_HALF_XY, _SENSOR_Z), "any")

    def off_goal_offsets(self):
        """3 cm up, 3 cm either way along the slots (block x, horizontal) and 3 cm across them toward the block's
        +y end (the other way the tip would be over a neighbouring slot)."""
        T = self.knife_block.pose.to_transformation_matrix()[0].cpu().numpy()
        ex = T[:3, 0].copy()
        ex[2] = 0
        ex /= np.linalg.norm(ex)
        ey = T[:3, 1].copy()
        ey[2] = 0
        ey /= np.linalg.norm(ey)
        return [np.array([0, 0, 0.03]), 0.03 * ex, -0.03 * ex, 0.03 * ey]
