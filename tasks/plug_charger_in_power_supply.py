"""PlugChargerInPowerSupply-v1: plug the charger into the wall socket (RLBench plug_charger_in_power_supply)."""

from __future__ import annotations

import numpy as np
import sapien
import torch
from transforms3d.euler import euler2quat

from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from ms_imagine.execution.config import ExecConfig

from .base import ImagineTaskEnv, detected, local_to_world, pick_and_place, points_in_box, world_points, yaw_quat

# Geometry (m). Power-supply frame = RLBench's task base (table top, z up); the wall faces -x, the robot side.
_HOLE_Y = (-0.034, -0.009)  # hole axes, 2.5 cm apart
_HOLE_Z = 0.219  # hole axis height
_MOUTH_X = 0.123  # RLBench hole mouth (sensor front face)
_FACE_X = (0.121, 0.139)  # faceplate, 1.8 cm thick (its front face is where the holes open)
_FACE_YZ = ((-0.096, 0.052), (0.143, 0.291))  # 14.8 x 14.8 cm around (-0.022, 0.217)
_WALL_X = (0.139, 0.149)  # 1 cm wall slab behind the faceplate (RLBench: a plane at x = 0.142)
_WALL_YZ = ((-0.20, 0.20), (0.0, 0.40))  # 40 x 40 cm
_INSERT_YZ = ((-0.0465, 0.0035), (0.2065, 0.2315))  # dark socket insert holding both holes
_HOLE_BOTTOM_X = 0.173  # holes 5 cm deep from the faceplate front; a 5 mm cap closes them
_PRONG_HALF = 0.0035  # prongs 7 x 7 mm
_HOLE_CLEARANCE = 0.25e-3  # m, each side: 7.5 mm opening, as RLBench (default of hole_clearance; see the docstring)
# Charger frame: centre of the body, x along the prongs, prongs side by side along y; it lies with z up.
_BODY_HALF = (0.0125, 0.025, 0.025)  # 2.5 x 5 x 5 cm
_NECK = ((0.0225, 0.0, 0.0), (0.010, 0.020, 0.020))  # centre, half size: 2 x 4 x 4 cm
_PRONGS = [((0.0525, s * 0.0125, 0.0), (0.020, _PRONG_HALF, _PRONG_HALF)) for s in (-1, 1)]  # 4 cm long, 2.5 apart
_TIP_X = 0.0725  # prong tips, charger frame
_MASSES = (0.006, 0.0007, 0.00015)  # kg: body, neck, each prong (7 g, RLBench; CoM inside the body footprint)
_DETECTOR_BACK = 0.014  # detector cube centres 1.4 cm behind the prong tips (RLBench)
_DETECTOR_HALF = 0.005  # 1 cm detector cubes
_SENSOR_HALF = 0.005  # 1 cm sensor cubes, from the mouth into each hole
_INSERT_DEPTH = 0.020  # m, prong tips past the mouth at the goal (detected for 0.9 .. 2.9 cm)
_PREPLACE_BACK = 0.076  # m, the preplace key-frame is 7.6 cm short of the goal along the holes (RLBench)
_TASK_ORIGIN = (-0.05, 0.0)  # world xy of the power-supply frame
_BASE_YAW = np.pi / 4  # RLBench base_rotation_bounds: +-45 deg
_SPAWN_CENTER, _SPAWN_HALF = (-0.12, 0.0), (0.117, 0.164)  # 23.4 x 32.8 cm charger spawn plane (task frame)


def _rects_minus_holes(outer, holes):
    """Axis-aligned (y, z) rectangle ``outer`` = ((y0, y1), (z0, z1)) minus disjoint rectangles ``holes``, as a list of
    ((y0, y1), (z0, z1)) boxes (vertical strips cut at the hole edges)."""
    (y0, y1), (z0, z1) = outer
    cuts = sorted({y0, y1, *[v for h in holes for v in h[0]]})
    out = []
    for ya, yb in zip(cuts[:-1], cuts[1:]):
        inside = sorted(h[1] for h in holes if h[0][0] <= ya and yb <= h[0][1])
        z = z0
        for za, zb in inside:
            if za > z:
                out.append(((ya, yb), (z, za)))
            z = zb
        if z < z1:
            out.append(((ya, yb), (z, z1)))
    return out


def _add_boxes(builder, x_range, rects, rgb):
    mat = sapien.render.RenderMaterial(base_color=[*rgb, 1])
    for (ya, yb), (za, zb) in rects:
        c = [(x_range[0] + x_range[1]) / 2, (ya + yb) / 2, (za + zb) / 2]
        h = [(x_range[1] - x_range[0]) / 2, (yb - ya) / 2, (zb - za) / 2]
        builder.add_box_collision(sapien.Pose(c), h)
        builder.add_box_visual(sapien.Pose(c), h, material=mat)


@register_env("PlugChargerInPowerSupply-v1", max_episode_steps=500)
class PlugChargerInPowerSupplyEnv(ImagineTaskEnv):
    """
    **Task Description:**
    Pick up the charger lying on the table and plug its two prongs into the holes of the wall socket
    (RLBench plug_charger_in_power_supply). The power supply is a 40 x 40 cm wall facing the robot with a
    14.8 x 14.8 x 1.8 cm faceplate; two square holes 2.5 cm apart, 5 cm deep, open in a dark insert 21.9 cm above
    the table. The charger (7 g) is a 2.5 x 5 x 5 cm body, a 2 x 4 x 4 cm neck and two 7 x 7 mm prongs 4 cm long,
    2.5 cm apart. The holes are 7.5 mm square, 0.25 mm clearance each side, as in RLBench, not enlarged: the shared
    key-frame executor with straight-line insertion (ms_imagine.execution, ``ExecConfig.straight_lines``, the
    task's EXEC_CONFIG, which the expert and the learned agents run) plugs it in 50 of 50 seeds at 0.25 mm (seeds
    0-49). ``hole_clearance`` (m, each side) widens the holes for executions with less precise motions: mplib's
    screw-motion push (``straight_lines=False``) drifts a few mm and succeeded in 4 of 10 seeds at 0.25 mm, 27 of 30
    at 1.25 mm. Holes are cut in a solid insert instead of RLBench's 0.5 mm-walled tubes.

    **Randomizations:**
    - The power supply and the charger's spawn plane yaw together uniformly in [-45, 45] deg about the task origin
      at world (-0.05, 0) (RLBench base_rotation_bounds).
    - The charger lies on its side (prongs horizontal, side by side) with yaw uniform in [-180, 180] deg; its
      footprint is uniform inside a 23.4 x 32.8 cm plane in front of the wall (RLBench SpawnBoundary: the plane is
      inset by the rotated footprint).
    - One of four instructions.

    **Success Conditions:**
    - Detected(detector_i, sensor_i) for both prongs: a point of detector i (a 1 cm cube 1.4 cm behind the tip of
      prong i) is inside sensor i (a 1 cm cube from the mouth of hole i into the hole), i.e. each prong is pushed
      0.9 - 2.9 cm into its own hole, and
    - NothingGrasped: the gripper does not hold the charger (as in RLBench).
    """

    GROUP = "rlbench"
    SHORT_NAME = "plug-charger"
    MODELS = "rlbench"
    PAPER_ORDER = 4
    PAPER = {"imagine": {1: 0.0, 5: 24.00, 10: 26.67}, "rpdiff": {10: 0.0}, "expert": 72.0}
    # an insertion into a socket: straight-line execution, the attached box grown 1 cm, the place line at half speed
    EXEC_CONFIG = ExecConfig(straight_lines=True, attach_margin=0.01, place_slow=2.0)
    TIGHT_PLACE = True  # 0.25 mm a side around the prongs
    GRASP_SETTLES = True  # the charger tilts 2.6 deg one way or the other in the hand as the fingers close

    INSTRUCTIONS = (
        "plug charger in power supply",
        "pick up the charger and plug in it",
        "plug the charger into the mains",
        "plug the charger into the wall",
    )
    KEYFRAMES = pick_and_place(
        "pick up the charger",
        "line the charger's prongs up with the holes of the power supply",
        "plug the charger into the power supply",
    )

    def __init__(self, *args, hole_clearance: float = _HOLE_CLEARANCE, **kwargs):
        if not 0 < hole_clearance < 0.01:
            raise ValueError(f"hole_clearance must be in (0, 0.01) m; got {hole_clearance}")
        self.hole_clearance = float(hole_clearance)
        super().__init__(*args, **kwargs)

    # --------------------------------------------------------------------------------------------- scene
    def _load_task(self, options: dict):
        hh = _PRONG_HALF + self.hole_clearance
        holes = [((y - hh, y + hh), (_HOLE_Z - hh, _HOLE_Z + hh)) for y in _HOLE_Y]
        b = self.scene.create_actor_builder()
        _add_boxes(b, _WALL_X, _rects_minus_holes(_WALL_YZ, [_INSERT_YZ]), (0.82, 0.78, 0.70))
        _add_boxes(b, _FACE_X, _rects_minus_holes(_FACE_YZ, [_INSERT_YZ]), (0.95, 0.95, 0.95))
        _add_boxes(b, (_FACE_X[0], _HOLE_BOTTOM_X), _rects_minus_holes(_INSERT_YZ, holes), (0.12, 0.12, 0.14))
        _add_boxes(b, (_HOLE_BOTTOM_X, _HOLE_BOTTOM_X + 0.005), [_INSERT_YZ], (0.12, 0.12, 0.14))
        b.initial_pose = sapien.Pose([*_TASK_ORIGIN, 0])
        self.power_supply = b.build_kinematic(name="power_supply")

        mat = sapien.physx.PhysxMaterial(static_friction=1.0, dynamic_friction=1.0, restitution=0.0)
        b = self.scene.create_actor_builder()
        parts = [((0, 0, 0), _BODY_HALF, _MASSES[0], (0.92, 0.92, 0.92)), (*_NECK, _MASSES[1], (0.25, 0.45, 0.85))]
        parts += [(c, h, _MASSES[2], (0.85, 0.65, 0.2)) for c, h in _PRONGS]
        for c, h, m, rgb in parts:
            b.add_box_collision(sapien.Pose(c), h, material=mat, density=m / (8 * np.prod(h)))
            b.add_box_visual(sapien.Pose(c), h, material=sapien.render.RenderMaterial(base_color=[*rgb, 1]))
        b.initial_pose = sapien.Pose([_TASK_ORIGIN[0] - 0.12, 0.0, _BODY_HALF[2]])
        self.charger = b.build(name="charger")
        self.moved_object = self.charger

        g = np.linspace(-_DETECTOR_HALF, _DETECTOR_HALF, 3)
        cube = np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3)
        # detector i: 27 points (corners, edge and face centres, centre) of the cube of prong i (charger y -1.25 / +1.25
        # cm), which belongs in hole i
        self._detector_pts = torch.tensor(
            np.concatenate([cube + [_TIP_X - _DETECTOR_BACK, c[1], c[2]] for c, _ in _PRONGS]), dtype=torch.float32
        )

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        base_yaw = rng.uniform(-_BASE_YAW, _BASE_YAW, size=(1,)).reshape(b)
        yaw = rng.uniform(-np.pi, np.pi, size=(1,)).reshape(b)  # charger yaw in the task frame
        u = rng.uniform(-1.0, 1.0, size=(2,)).reshape(b, 2)
        # SpawnBoundary: the charger's rotated footprint (x -1.25 .. 7.25 cm, y +-2.5 cm) stays inside the plane.
        cx = np.array([-_BODY_HALF[0], _TIP_X, _TIP_X, -_BODY_HALF[0]])
        cy = np.array([-_BODY_HALF[1], -_BODY_HALF[1], _BODY_HALF[1], _BODY_HALF[1]])
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        fx, fy = c * cx - s * cy, s * cx + c * cy  # (b, 4) footprint corners about the charger origin
        lo_x, hi_x = _SPAWN_CENTER[0] - _SPAWN_HALF[0] - fx.min(1), _SPAWN_CENTER[0] + _SPAWN_HALF[0] - fx.max(1)
        lo_y, hi_y = _SPAWN_CENTER[1] - _SPAWN_HALF[1] - fy.min(1), _SPAWN_CENTER[1] + _SPAWN_HALF[1] - fy.max(1)
        lx = lo_x + (u[:, 0] + 1) / 2 * (hi_x - lo_x)
        ly = lo_y + (u[:, 1] + 1) / 2 * (hi_y - lo_y)

        p = torch.zeros(b, 3)
        p[:, 0], p[:, 1] = _TASK_ORIGIN[0], _TASK_ORIGIN[1]
        task = Pose.create_from_pq(p, yaw_quat(torch.as_tensor(base_yaw, dtype=torch.float32, device=self.device)))
        self.power_supply.set_pose(task)
        local = torch.zeros(b, 3)
        local[:, 0], local[:, 1], local[:, 2] = torch.as_tensor(lx), torch.as_tensor(ly), _BODY_HALF[2]
        rel = Pose.create_from_pq(local, yaw_quat(torch.as_tensor(yaw, dtype=torch.float32, device=self.device)))
        self.charger.set_pose(task * rel)

    # --------------------------------------------------------------------------------------------- task API
    def role_entities(self):
        return {"a": [self.power_supply], "b": [self.charger]}

    def grasp_pose(self) -> Pose:
        """Top-down at the body centre, fingers across the body's 5 cm width; TCP x along the prongs, so that with the
        prongs pointing into the wall the hand has its rest orientation (x away from the robot)."""
        return local_to_world(self.charger.pose, (0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0))  # 180 deg about the prongs

    def object_goal_pose(self) -> Pose:
        """Prongs in the holes, tips _INSERT_DEPTH past the mouths, charger level and aligned with the wall normal."""
        x = _MOUTH_X + _INSERT_DEPTH - _TIP_X
        return local_to_world(self.power_supply.pose, (x, sum(_HOLE_Y) / 2, _HOLE_Z))

    def object_preplace_pose(self) -> Pose:
        """The goal backed off _PREPLACE_BACK out of the holes (along the wall normal, -x of the power supply)."""
        return local_to_world(self.object_goal_pose(), (-_PREPLACE_BACK, 0.0, 0.0))

    def _sensor_poses(self) -> list[Pose]:
        """Sensor frames at the mouths, z into the holes (+x of the power supply)."""
        q = euler2quat(0, np.pi / 2, 0)  # z -> x
        return [local_to_world(self.power_supply.pose, (_MOUTH_X, y, _HOLE_Z), q) for y in _HOLE_Y]

    def _goal_detected(self):
        pts = world_points(self.charger.pose, self._detector_pts)  # (B, 2 * 27, 3), detector 1 then detector 2
        n = self._detector_pts.shape[0] // 2
        ok = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        for i, sensor in enumerate(self._sensor_poses()):
            inside = points_in_box(pts[:, i * n : (i + 1) * n], sensor, (_SENSOR_HALF,) * 2, (0.0, 2 * _SENSOR_HALF))
            ok = ok & detected(inside, "any")
        return ok

    def off_goal_offsets(self):
        """3 cm up, 3 cm pulled out of the holes, and 3 cm sideways either way."""
        T = self.power_supply.pose.to_transformation_matrix()[0].cpu().numpy()
        return [np.array([0, 0, 0.03]), -0.03 * T[:3, 0], 0.03 * T[:3, 1], -0.03 * T[:3, 1]]
