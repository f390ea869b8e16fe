"""MugTree-v1: hang the mug on the mug tree by its handle (the paper's real-robot Mug-Tree task).

The setup it shares with PlugFlower-v1 and PourBall-v1 is :class:`ms_imagine.tasks.real_robot.RealRobotTaskEnv`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import sapien
import torch
from transforms3d.euler import euler2quat

from mani_skill.utils.geometry.rotation_conversions import axis_angle_to_matrix, matrix_to_quaternion
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Actor
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SceneConfig, SimConfig

from .base import frame_points, pick_and_place, sample_actor_points, yaw_quat
from .real_robot import RealRobotTaskEnv, object_half_xy
from .shapes import add_parts, mug_parts, parts_volume

__all__ = ["MugTreeEnv"]

# ---------------------------------------------------------------------------------------------------------------
# MugTree-v1

# Tree frame: centre of the base disc on the table, z up.
_DISC_R, _DISC_H = 0.075, 0.015  # m, base disc d 15 x 1.5 cm
_POST_R, _POST_H = 0.0125, 0.30  # m, post d 2.5 x 30 cm standing on the disc
_BRANCH_R = 0.006  # m, branch capsule radius (d 1.2 cm)
_BRANCH_TIP = _POST_R + 0.09  # m, from the post axis to the branch tip along the branch: 9 cm out of the post
_BRANCH_PITCH = math.radians(35.0)  # up from horizontal
_BRANCH_ROOT_Z = (0.15, 0.25)  # m, height of a branch's root (on the post axis)
_BRANCH_COUNT = (3, 6)  # branches per tree, inclusive
_MAX_BRANCHES = 6
_BRANCH_JITTER = math.radians(10.0)  # azimuth jitter about even spacing
_PARK = (4.0, -4.0, 0.0)  # m, where unused branches wait, > 3 m (the cameras' far plane) from the cameras
_PARK_STEP = 0.3
# Mug frame: bottom centre, z up, handle on +x. d 8 x 9.5 cm, 4 mm wall, C handle with a 2.5 x 5 cm opening.
_MUG_R, _MUG_H, _MUG_WALL, _MUG_FLOOR = 0.04, 0.095, 0.004, 0.005
_HOLE_X = (_MUG_R, 0.065)  # m, the handle's opening: from the body's outer surface to the bar's inner face
_HOLE_Z = (0.025, 0.075)  # m, between the stubs' inner faces
_HANDLE = dict(z=_HOLE_Z, x=_HOLE_X[1], t=0.01, w=0.007)  # 1 cm thick bar and stubs, 1.4 cm wide
_HOLE_C = ((_HOLE_X[0] + _HOLE_X[1]) / 2, 0.0, (_HOLE_Z[0] + _HOLE_Z[1]) / 2)  # opening centre, mug frame
_MUG_MASS = 0.15  # kg
_GRASP_DEPTH = 0.022  # m, TCP below the rim for the rim grasp opposite the handle (one finger inside the mug): the
# finger pads overlap the wall over their whole length, so the mug does not tip about the pads while carried
_HANG_VARIANTS = tuple((a, math.radians(t)) for t in (0.0, 30.0, 50.0) for a in (0.07, 0.085))  # candidate place
# key-frames: (m along the branch from the post axis to the handle's opening (the tip is at 10.25 cm), rad the mug is
# turned about the branch from upright toward hanging)
_PREPLACE_ALONG = _BRANCH_TIP + 0.065  # m, preplace: the opening on the branch's line 6.5 cm beyond its tip (the mug
# then clears the tip)
_REACH = (0.38, 0.72)  # m, the TCP from the shoulder at the place and preplace key-frames (nearer, the elbow runs
# out of range on the thread; farther, out of reach)
_SPAWN_MARGIN = 0.07  # m, mug centre inside the object half's edges
_TREE_X = (-0.24, -0.02)  # m, world x range of the tree centre
_TREE_Y = (-0.17, -0.11)  # m, world y range (placement half; branches reach 10.3 cm from the post)
_CLEARANCE = 0.02  # m, a place candidate is usable when the mug and hand keep this from the other branches and post
_SHOULDER = (-0.615, 0.0, 0.333)  # m, the Panda's shoulder (joint 2) in the world
_REST_LIN, _REST_ANG = 0.02, 0.5  # m/s, rad/s: "at rest"
_OFF_TABLE = 0.01  # m, lowest mug point above the table


def _branch_geometry() -> tuple[sapien.Pose, float]:
    """Capsule pose (local x along the branch) and half length in the branch frame (origin on the post axis)."""
    seg_end = _BRANCH_TIP - _BRANCH_R
    return sapien.Pose([seg_end / 2, 0, 0]), seg_end / 2


@register_env("MugTree-v1", max_episode_steps=600)
class MugTreeEnv(RealRobotTaskEnv):
    """
    **Task Description:**
    Pick up the mug standing in the object half of the workspace and hang it by its handle on a branch of the mug
    tree in the placement half (the paper's real-robot Mug-Tree task). The tree is a base disc (d 15 x 1.5 cm), a post
    (d 2.5 x 30 cm) and 3-6 branches (capsules d 1.2 cm, 9 cm out of the post, 35 deg up); the mug is d 8 x 9.5 cm
    with a 4 mm wall and a C handle whose opening is 2.5 x 5 cm, 0.15 kg. The key-frames: a top-down grasp on the rim
    opposite the handle, one finger inside the mug; preplace with the handle's opening on the line of a branch, 6.5 cm
    beyond its tip; place threads the handle onto the branch, 7 or 8.5 cm out from the post, where the gripper opens
    and the mug swings to hang from its handle. At both the mug is upright or turned 30 / 50 deg about the branch
    toward its hanging pose: at reset the task picks, for each episode, the branch, the side the handle points to and
    that pose among those whose mug and hand keep 2 cm from the other branches and the post (the least turned, then
    the branch pointing most toward the robot). Three fixed cameras (front, left, right), the Panda in place of the
    paper's UR5 + Robotiq-85 (see :class:`RealRobotTaskEnv`).

    **Randomizations:**
    - The tree: 3-6 branches (uniform), evenly spaced in azimuth with +-10 deg jitter from a uniform
      [-180, 180] deg start, each rooted at a uniform height in [15, 25] cm; its centre uniform in world
      x [-0.24, -0.02], y [-0.17, -0.11] m (placement half).
    - The mug: upright, uniform yaw in [-180, 180] deg, centre uniform in the object half 7 cm inside its edges
      (13 cm on the far side).
    - One of four instructions.

    **Success Conditions:**
    - Threaded: the axis of a branch passes through the handle's opening (it crosses the handle's mid-plane inside
      the 2.5 x 5 cm opening between the body, the stubs and the bar);
    - the mug is off the table (its lowest collision point > 1 cm up) and at rest (< 2 cm/s, < 0.5 rad/s); and
    - NothingGrasped: the gripper does not hold the mug.
    """

    GROUP = "real-robot"
    SHORT_NAME = "mug-tree"
    PAPER_ORDER = 7
    PAPER = {"imagine": {10: 80.0}, "stages": {"pick": 100.0, "place": 80.0}}  # place: of the picks
    MODELS = "real_robot"
    PLACEMENT_VARIES = True  # 3-6 branches at random heights and turns
    GRASP_SETTLES = True  # the mug turns 3-9 deg in the hand as the fingers close on its handle
    # the released mug swings on the branch: hold, then wait (at most 60 more steps) until it rests; the place
    # threads the handle along the branch its preplace lines up with
    EXEC_CONFIG = dataclasses.replace(RealRobotTaskEnv.EXEC_CONFIG, hold_steps=40, rest_max_steps=60,
                                      rest_speed=(_REST_LIN, _REST_ANG), place_follows_preplace=True)

    INSTRUCTIONS = (
        "hang the mug on the mug tree",
        "put the mug on the mug holder",
        "hang the mug by its handle on a branch of the tree",
        "place the mug on the mug tree",
    )
    KEYFRAMES = pick_and_place(
        "pick up the mug by its rim",
        "move the mug's handle in front of a branch of the mug tree",
        "hang the mug on the branch of the mug tree",
    )

    @property
    def _default_sim_config(self):  # noqa: D102
        # 25 solver position iterations (ManiSkill default 15): the mug held by its rim stays put in the grasp
        return SimConfig(scene_config=SceneConfig(solver_position_iterations=25))

    # --------------------------------------------------------------------------------------------- scene
    def _load_task(self, options: dict):
        wood = [0.55, 0.35, 0.18]
        b = self.scene.create_actor_builder()
        trunk = [
            ("cylinder", sapien.Pose([0, 0, _DISC_H / 2], euler2quat(0, -np.pi / 2, 0)), (_DISC_R, _DISC_H / 2)),
            ("cylinder", sapien.Pose([0, 0, _DISC_H + _POST_H / 2], euler2quat(0, -np.pi / 2, 0)),
             (_POST_R, _POST_H / 2)),
        ]
        add_parts(b, trunk, wood)
        b.initial_pose = sapien.Pose([-0.12, -0.14, 0])
        self.tree = b.build_kinematic(name="mug_tree")
        self.branches: list[Actor] = []
        cap_pose, cap_half = _branch_geometry()
        for i in range(_MAX_BRANCHES):
            b = self.scene.create_actor_builder()
            add_parts(b, [("capsule", cap_pose, (_BRANCH_R, cap_half))], [0.45, 0.28, 0.14])
            b.initial_pose = sapien.Pose([_PARK[0] + _PARK_STEP * i, _PARK[1], _PARK[2]])
            self.branches.append(b.build_kinematic(name=f"mug_tree_branch_{i}"))

        mat = sapien.physx.PhysxMaterial(static_friction=1.0, dynamic_friction=1.0, restitution=0.0)
        parts = mug_parts(_MUG_R, _MUG_H, _MUG_WALL, _MUG_FLOOR, _HANDLE)
        b = self.scene.create_actor_builder()
        add_parts(b, parts, (0.15, 0.55, 0.25), mat, _MUG_MASS / parts_volume(parts), handle_rgb=(0.1, 0.4, 0.18),
                  n_body=len(parts) - 3, patch_radius=0.008, min_patch_radius=0.004)
        b.initial_pose = sapien.Pose([-0.1, 0.12, 0])
        self.mug = b.build(name="mug")
        self.moved_object = self.mug
        self._mug_pts = sample_actor_points(self.mug, 400)

        B = self.num_envs
        self.n_branches = torch.zeros(B, dtype=torch.long, device=self.device)
        self.branch_active = torch.zeros(B, _MAX_BRANCHES, dtype=torch.bool, device=self.device)
        self.hang_branch = torch.zeros(B, dtype=torch.long, device=self.device)
        self.hang_side = torch.ones(B, device=self.device)  # sigma: the handle points along sigma * (z x branch)
        self.grasp_flip = torch.ones(B, device=self.device)  # tau: the rim grasp's closing axis = tau * mug x
        self.hang_along = torch.full((B,), _HANG_VARIANTS[0][0], device=self.device)
        self.hang_tilt = torch.zeros(B, device=self.device)
        self.hang_clearance = torch.zeros(B, device=self.device)
        self.hang_ok = torch.zeros(B, dtype=torch.bool, device=self.device)  # the chosen candidate met the constraints
        self.hang_options = torch.zeros(B, _MAX_BRANCHES, 2, len(_HANG_VARIANTS), dtype=torch.bool,
                                        device=self.device)  # which place candidates met them
        # mug points and a hand proxy (TCP frame) for choosing a clear branch
        self._plan_mug_pts = self._mug_pts[::4].clone()
        g = np.stack(np.meshgrid([-0.03, 0.0, 0.03], np.linspace(-0.1, 0.1, 7), [-0.13, -0.09, -0.05]), -1)
        fingers = np.stack(np.meshgrid([-0.01, 0.01], [-0.045, 0.045], [-0.04, -0.01, 0.01]), -1)
        self._hand_pts = torch.tensor(np.concatenate([g.reshape(-1, 3), fingers.reshape(-1, 3)]), dtype=torch.float32)

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        n = torch.as_tensor(np.asarray(rng.randint(_BRANCH_COUNT[0], _BRANCH_COUNT[1] + 1, size=(1,))).reshape(b))
        phi0 = np.asarray(rng.uniform(-np.pi, np.pi, size=(1,))).reshape(b, 1)
        jitter = np.asarray(rng.uniform(-_BRANCH_JITTER, _BRANCH_JITTER, size=(_MAX_BRANCHES,))).reshape(b, -1)
        heights = np.asarray(rng.uniform(*_BRANCH_ROOT_Z, size=(_MAX_BRANCHES,))).reshape(b, -1)
        u_tree = np.asarray(rng.uniform(0.0, 1.0, size=(2,))).reshape(b, 2)
        u_mug = np.asarray(rng.uniform(0.0, 1.0, size=(2,))).reshape(b, 2)
        mug_yaw = np.asarray(rng.uniform(-np.pi, np.pi, size=(1,))).reshape(b)

        dev = self.device
        idx = np.arange(_MAX_BRANCHES)[None]
        phi = phi0 + 2 * np.pi * idx / n.numpy()[:, None] + jitter  # (b, 6)
        active = torch.as_tensor(idx < n.numpy()[:, None], device=dev)
        self.n_branches[env_idx] = n.to(dev)
        self.branch_active[env_idx] = active

        tree_xy = np.stack([_TREE_X[0] + (_TREE_X[1] - _TREE_X[0]) * u_tree[:, 0],
                            _TREE_Y[0] + (_TREE_Y[1] - _TREE_Y[0]) * u_tree[:, 1]], -1)
        p = torch.zeros(b, 3, device=dev)
        p[:, :2] = torch.as_tensor(tree_xy, dtype=torch.float32, device=dev)
        self.tree.set_pose(Pose.create_from_pq(p, torch.tensor([1.0, 0, 0, 0], device=dev).expand(b, 4)))
        pitch = sapien.Pose(q=euler2quat(0, -_BRANCH_PITCH, 0))
        pitch_q = torch.tensor(pitch.q, dtype=torch.float32, device=dev).expand(b, 4)
        for i, br in enumerate(self.branches):
            yaw = torch.as_tensor(phi[:, i], dtype=torch.float32, device=dev)
            root = p.clone()
            root[:, 2] = torch.as_tensor(heights[:, i], dtype=torch.float32, device=dev)
            pose = Pose.create_from_pq(root, yaw_quat(yaw)) * Pose.create_from_pq(q=pitch_q)
            raw = pose.raw_pose.clone()
            park = torch.tensor([_PARK[0] + _PARK_STEP * i, _PARK[1], _PARK[2], 1, 0, 0, 0], device=dev)
            raw[~active[:, i]] = park
            full = br.pose.raw_pose.clone()
            full[env_idx] = raw
            br.set_pose(Pose.create(full))

        xy = object_half_xy(u_mug, (_SPAWN_MARGIN, _SPAWN_MARGIN + 0.06), (_SPAWN_MARGIN, _SPAWN_MARGIN))
        mp = torch.zeros(b, 3, device=dev)
        mp[:, :2] = torch.as_tensor(xy, dtype=torch.float32, device=dev)
        mp[:, 2] = 5e-4
        self.mug.set_pose(Pose.create_from_pq(mp, yaw_quat(torch.as_tensor(mug_yaw, dtype=torch.float32, device=dev))))
        self.mug.set_linear_velocity(torch.zeros(b, 3, device=dev))
        self.mug.set_angular_velocity(torch.zeros(b, 3, device=dev))
        self._plan_hang(env_idx)

    # --------------------------------------------------------------------------------------------- geometry
    def _branch_frames(self) -> torch.Tensor:
        """(B, 6, 4, 4) world transforms of the branch frames (origin on the post axis at the root, x along the
        branch)."""
        return torch.stack([br.pose.to_transformation_matrix() for br in self.branches], 1)

    def _hang_pose(self, branch: torch.Tensor, side: torch.Tensor, along, tilt=0.0) -> torch.Tensor:
        """(..., 4, 4) world mug poses with the handle's opening centred on the axis of ``branch`` at ``along`` m from
        the post axis: upright with the handle along side * (z x branch direction), then turned by ``tilt`` (rad)
        about the branch's axis so that the body swings down toward where it hangs. ``branch`` and ``side`` are
        (B, ...) tensors; ``along`` and ``tilt`` floats or tensors of the same shape."""
        dev = self.device
        T = self._branch_frames()  # (B, 6, 4, 4)
        bi = branch.reshape(branch.shape[0], -1)
        Tb = torch.gather(T, 1, bi[..., None, None].expand(-1, -1, 4, 4)).reshape(*branch.shape, 4, 4)
        d = Tb[..., :3, 0]
        root = Tb[..., :3, 3]
        ez = torch.zeros_like(d)
        ez[..., 2] = 1.0
        rb = d.clone()
        rb[..., 2] = 0
        rb = rb / rb.norm(dim=-1, keepdim=True)
        t = torch.cross(ez, rb, dim=-1)
        x = side[..., None] * t
        y = torch.cross(ez, x, dim=-1)
        R = torch.stack([x, y, ez], -1)
        tilt = torch.as_tensor(tilt, dtype=torch.float32, device=dev).expand(branch.shape)
        R = axis_angle_to_matrix(d * (side * tilt)[..., None]) @ R  # the body (at -x) swings toward -(d x t)
        along = torch.as_tensor(along, dtype=torch.float32, device=dev).expand(branch.shape)
        c = root + along[..., None] * d
        hole = torch.tensor(_HOLE_C, device=dev)
        out = torch.zeros(*branch.shape, 4, 4, device=dev)
        out[..., :3, :3] = R
        out[..., :3, 3] = c - (R @ hole)
        out[..., 3, 3] = 1.0
        return out

    def _grasp_in_mug(self, flip: torch.Tensor) -> torch.Tensor:
        """(..., 4, 4) TCP pose in the mug frame: top-down on the rim opposite the handle, closing along flip * x."""
        T = torch.zeros(*flip.shape, 4, 4, device=self.device)
        T[..., 0, 1] = flip  # tcp y = flip * x
        T[..., 1, 0] = flip  # tcp x = y x z = flip * y
        T[..., 2, 2] = -1.0  # tcp z = -z
        T[..., 0, 3] = -(_MUG_R - _MUG_WALL / 2)
        T[..., 2, 3] = _MUG_H - _GRASP_DEPTH
        T[..., 3, 3] = 1.0
        return T

    def _candidates(self):
        """(branch, side, along, tilt) index tensors of every place candidate, each (B, 6, 2, V)."""
        dev = self.device
        B, V = self.num_envs, len(_HANG_VARIANTS)
        shape = (B, _MAX_BRANCHES, 2, V)
        br = torch.arange(_MAX_BRANCHES, device=dev)[None, :, None, None].expand(shape)
        sd = torch.tensor([1.0, -1.0], device=dev)[None, None, :, None].expand(shape)
        var = torch.tensor(_HANG_VARIANTS, device=dev)
        return br, sd, var[:, 0].expand(shape), var[:, 1].expand(shape)

    def _hang_clearance(self) -> torch.Tensor:
        """(B, 6, 2, V) clearance (m) of each place candidate (``_candidates``): the least distance from the mug and a
        proxy of the hand (at the place key-frame, half-way along the thread and at preplace) to the other active
        branches and to the post."""
        dev = self.device
        br, sd, along0, tilt = self._candidates()
        T = self._branch_frames()
        seg_a = T[:, :, :3, 3]  # (B, 6, 3) roots on the post axis
        ab = (_BRANCH_TIP - _BRANCH_R) * T[:, :, :3, 0]
        G = self._grasp_in_mug(torch.ones(1, device=dev))[0]  # the hand proxy is symmetric under the twin flip
        P = torch.cat([self._plan_mug_pts.to(dev), self._hand_pts.to(dev) @ G[:3, :3].T + G[:3, 3]], 0)  # mug frame
        other = ~torch.eye(_MAX_BRANCHES, dtype=torch.bool, device=dev)[None, :, None, None, :, None]
        use = other & self.branch_active[:, None, None, None, :, None]
        tree_p = self.tree.pose.p
        clear = torch.ones(br.shape, device=dev)
        for f in (0.0, 0.5, 1.0):
            M = self._hang_pose(br, sd, along0 + f * (_PREPLACE_ALONG - along0), tilt)  # (B, 6, 2, V, 4, 4)
            W = P @ M[..., :3, :3].transpose(-1, -2) + M[..., None, :3, 3]  # (B, 6, 2, V, N, 3)
            rel = W[..., None, :, :] - seg_a[:, None, None, None, :, None]  # (B, 6, 2, V, 6, N, 3)
            abx = ab[:, None, None, None, :, None]
            u = ((rel * abx).sum(-1) / (abx * abx).sum(-1)).clamp(0, 1)
            dist = (rel - u[..., None] * abx).norm(dim=-1) - _BRANCH_R  # (B, 6, 2, V, 6, N)
            dist = torch.where(use, dist, torch.ones_like(dist))
            c = dist.amin(dim=(-1, -2))
            rxy = (W[..., :2] - tree_p[:, None, None, None, None, :2]).norm(dim=-1) - _POST_R
            post = torch.where(W[..., 2] < _DISC_H + _POST_H + 0.01, rxy, torch.ones_like(rxy)).amin(-1)
            low = W[..., 2].amin(-1) - _OFF_TABLE  # nothing near the table
            clear = torch.minimum(clear, torch.minimum(torch.minimum(c, post), low))
        return clear

    def _plan_hang(self, env_idx: torch.Tensor):
        """Choose each episode's place candidate (branch, handle side, hang distance, tilt) and grasp twin: of the
        candidates keeping _CLEARANCE (``_hang_clearance``) and within reach, the least tilted, then the one with the
        branch pointing most toward the robot (else the clearest); the grasp twin that turns the hand's x axis away
        from the robot at the place key-frame."""
        dev = self.device
        B = self.num_envs
        br, sd, along, tilt = self._candidates()
        clear = self._hang_clearance()
        T = self._branch_frames()
        rb = T[:, :, :2, 0] / T[:, :, :2, 0].norm(dim=-1, keepdim=True)
        to_robot = torch.tensor(_SHOULDER[:2], device=dev) - self.tree.pose.p[:, :2]
        to_robot = to_robot / to_robot.norm(dim=-1, keepdim=True)
        toward = (rb * to_robot[:, None]).sum(-1)[..., None, None].expand(br.shape)
        G = self._grasp_in_mug(torch.ones(1, device=dev))[0]
        reach = torch.ones_like(clear, dtype=torch.bool)
        for al in (along, torch.full_like(along, _PREPLACE_ALONG)):
            M = self._hang_pose(br, sd, al, tilt)
            tcp = M[..., :3, :3] @ G[:3, 3] + M[..., :3, 3]
            dist = (tcp - torch.tensor(_SHOULDER, device=dev)).norm(dim=-1)
            reach &= (dist >= _REACH[0]) & (dist <= _REACH[1])
        active = self.branch_active[:, :, None, None].expand_as(clear)
        ok = (clear >= _CLEARANCE) & active & reach
        score = torch.where(ok, 10.0 + toward - 2.0 * tilt, torch.where(active, clear, torch.full_like(clear, -1.0)))
        flat = score.reshape(B, -1).argmax(-1)
        pick = lambda x: x.reshape(B, -1)[torch.arange(B, device=dev), flat]  # noqa: E731
        sel = torch.zeros(B, dtype=torch.bool, device=dev)
        sel[env_idx] = True
        self.hang_branch[sel] = pick(br)[sel]
        self.hang_side[sel] = pick(sd)[sel]
        self.hang_along[sel] = pick(along)[sel]
        self.hang_tilt[sel] = pick(tilt)[sel]
        self.hang_clearance[sel] = pick(clear)[sel]
        self.hang_ok[sel] = pick(ok)[sel]
        self.hang_options[sel] = ok[sel]
        # grasp twin: the hand's x axis at the place key-frame away from the robot
        Mg = self._hang_pose(self.hang_branch, self.hang_side, self.hang_along, self.hang_tilt)
        x_tcp = Mg[:, :3, 1]  # tcp x = flip * mug y, for flip = +1
        pos = Mg[:, :3, :3] @ G[:3, 3] + Mg[:, :3, 3]
        fwd = pos - torch.tensor(_SHOULDER, device=dev)
        flip = torch.where((x_tcp * fwd).sum(-1) >= 0, 1.0, -1.0)
        self.grasp_flip[sel] = flip[sel]

    # --------------------------------------------------------------------------------------------- task API
    def role_entities(self):
        return {"a": [self.tree, *self.branches], "b": [self.mug]}

    def placement_pose(self) -> Pose:
        """The tree's pose (its branches are rigid with it for the episode)."""
        return self.tree.pose

    def grasp_pose(self) -> Pose:
        """Top-down on the rim opposite the handle, one finger inside the mug, fingers closing across the wall; of the
        two twins, the one chosen at reset (the hand's x axis away from the robot when hanging)."""
        T = self.mug.pose.to_transformation_matrix() @ self._grasp_in_mug(self.grasp_flip)
        return Pose.create_from_pq(T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3]))

    def object_goal_pose(self) -> Pose:
        """The chosen place candidate: the handle's opening centred on the branch 7 or 8.5 cm out from the post axis,
        the mug upright or turned about the branch toward hanging."""
        T = self._hang_pose(self.hang_branch, self.hang_side, self.hang_along, self.hang_tilt)
        return Pose.create_from_pq(T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3]))

    def object_preplace_pose(self) -> Pose:
        """As the goal, moved out along the branch's axis until the opening is 6.5 cm beyond the branch tip."""
        T = self._hang_pose(self.hang_branch, self.hang_side, torch.full_like(self.hang_along, _PREPLACE_ALONG),
                            self.hang_tilt)
        return Pose.create_from_pq(T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3]))

    def object_preplace_options(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The preplace of every place candidate that met the constraints (any branch, side and tilt), and the chosen
        one: a policy may hang the mug on any branch."""
        br, sd, _, tilt = self._candidates()
        T = self._hang_pose(br, sd, torch.full_like(tilt, _PREPLACE_ALONG), tilt)
        B = self.num_envs
        chosen = (br == self.hang_branch[:, None, None, None]) & (sd == self.hang_side[:, None, None, None])
        chosen &= tilt == self.hang_tilt[:, None, None, None]
        return T.reshape(B, -1, 4, 4), (self.hang_options | chosen).reshape(B, -1)

    def threaded(self) -> torch.Tensor:
        """(B,) bool: the axis of an active branch crosses the handle's mid-plane (mug y = 0) inside its opening."""
        Tm_inv = self.mug.pose.inv().to_transformation_matrix()  # world -> mug
        T = self._branch_frames()
        a = T[:, :, :3, 3]
        b = a + (_BRANCH_TIP - _BRANCH_R) * T[:, :, :3, 0]
        R, t = Tm_inv[:, None, :3, :3], Tm_inv[:, None, :3, 3]
        a = (R @ a[..., None])[..., 0] + t
        b = (R @ b[..., None])[..., 0] + t
        dy = b[..., 1] - a[..., 1]
        s = -a[..., 1] / torch.where(dy.abs() < 1e-9, torch.full_like(dy, 1e-9), dy)
        q = a + s[..., None] * (b - a)
        inside = (s >= 0) & (s <= 1) & (q[..., 0] >= _HOLE_X[0]) & (q[..., 0] <= _HOLE_X[1])
        inside &= (q[..., 2] >= _HOLE_Z[0]) & (q[..., 2] <= _HOLE_Z[1])
        return (inside & self.branch_active).any(-1)

    def _off_table(self) -> torch.Tensor:
        return frame_points(self.mug.pose, self._mug_pts)[..., 2].amin(-1) >= _OFF_TABLE

    def _goal_detected(self):
        return self.threaded() & self._off_table() & self.mug.is_static(_REST_LIN, _REST_ANG)

    def _extra_metrics(self):
        return {"threaded": self.threaded(), "off_table": self._off_table(),
                "at_rest": self.mug.is_static(_REST_LIN, _REST_ANG), "n_branches": self.n_branches.clone()}

    def off_goal_offsets(self):
        """3 cm up and down, and 3 cm either way along the handle's direction (out of the opening)."""
        x = self.object_goal_pose().to_transformation_matrix()[0, :3, 0].cpu().numpy()
        return [np.array([0, 0, 0.03]), np.array([0, 0, -0.03]), 0.03 * x, -0.03 * x]
