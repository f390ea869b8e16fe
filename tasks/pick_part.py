"""PickPart-v1: grasp an object by the part named in the instruction and lift it (the paper's multimodal pick-part set).

Four procedural objects (banana, mug, spoon, fork), each with two grasp modes named in the language, give the 8
(object, part) variations. Every sub-scene holds all four objects; the episode's object rests on the table and the
others are parked on the floor far out of every camera's view, so construction, reset, step and evaluation stay
batched without reconfiguring. ``moved_object`` (role "b") is a merged view of each sub-scene's active object.

The task is pick-only: its one key-frame is the grasp, conditioned on ("gripper", "b") like every pick (P_a is the
canonical gripper cloud, ms_imagine.gripper). There is no placement, so there is no role "a".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import sapien
import torch
from transforms3d.euler import euler2quat

from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Actor
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SceneConfig, SimConfig

from ms_imagine.execution.config import ExecConfig

from .base import ImagineTaskEnv, Keyframe, collision_mesh, yaw_quat
from .shapes import add_parts, parts_volume

__all__ = ["PickPartEnv", "OBJECTS", "VARIATIONS", "PART_PHRASES"]

# ---------------------------------------------------------------------------------------------------------------
# Geometry (m). Every object frame has x along the object's length and, in resting orientation 0, z up.


@dataclass(frozen=True)
class _Prim:
    """One collision + visual primitive: kind box (size = half extents), capsule / cylinder (size = (radius,
    half length), axis local x) or sphere (size = (radius,)); pose p + rpy (rad) in the object frame."""

    kind: str
    p: tuple
    size: tuple
    rgb: tuple
    rpy: tuple = (0.0, 0.0, 0.0)


def _banana() -> list[_Prim]:
    """An arc of 6 capsules (d 3.4 cm, centreline radius 13 cm over 57 deg) in the z = 0 plane, bulging to +y; at the
    +x end the crown stem (d 1.6 x 4.8 cm) continues the tangent and ends in the cut crown (d 2.4 x 1.2 cm), at the
    -x end a dark root tip; 21 cm long."""
    yellow, brown, dark = (0.93, 0.80, 0.18), (0.45, 0.33, 0.12), (0.2, 0.15, 0.08)
    out = []
    th = np.linspace(-_BANANA_HALF_ANGLE, _BANANA_HALF_ANGLE, 7)
    pts = [_banana_centreline(t) for t in th]
    for i in range(6):
        a, b = pts[i], pts[i + 1]
        mid, d = (a + b) / 2, b - a
        out.append(_Prim("capsule", tuple(mid), (_BANANA_TUBE, np.linalg.norm(d) / 2), yellow,
                         (0.0, 0.0, math.atan2(d[1], d[0]))))
    c, t = _banana_crown()
    yaw = math.atan2(t[1], t[0])
    out.append(_Prim("capsule", tuple(c), (0.008, 0.016), brown, (0.0, 0.0, yaw)))
    out.append(_Prim("cylinder", tuple(c + 0.026 * t), (0.012, 0.006), dark, (0.0, 0.0, yaw)))  # the cut crown
    tip = pts[0] - 0.012 * _banana_tangent(-_BANANA_HALF_ANGLE)
    out.append(_Prim("sphere", tuple(tip), (0.0075,), dark))
    return out


_BANANA_R = 0.13  # m, centreline radius of curvature
_BANANA_HALF_ANGLE = 0.50  # rad
_BANANA_TUBE = 0.017  # m, radius (constant, so it lies flat on its whole length)
_BANANA_Y0 = _BANANA_R * math.sin(_BANANA_HALF_ANGLE) / _BANANA_HALF_ANGLE  # centre the arc's mass at y ~ 0


def _banana_centreline(t: float) -> np.ndarray:
    return np.array([_BANANA_R * math.sin(t), _BANANA_R * math.cos(t) - _BANANA_Y0, 0.0])


def _banana_tangent(t: float) -> np.ndarray:
    return np.array([math.cos(t), -math.sin(t), 0.0])


def _banana_crown() -> tuple[np.ndarray, np.ndarray]:
    """(centre, unit tangent) of the crown stem."""
    t = _banana_tangent(_BANANA_HALF_ANGLE)
    return _banana_centreline(_BANANA_HALF_ANGLE) + 0.034 * t, t


_MUG_R, _MUG_H = 0.063, 0.108  # outer radius / height: d 12.6 x 10.8, 15.7 long with the handle
_MUG_WALL, _MUG_FLOOR = 0.005, 0.006
_MUG_BAR_X, _MUG_BAR_Z = 0.088, (0.018, 0.092)  # handle's outer bar: centre x, z span (1.2 x 1.4 cm section)
_MUG_STUB_Z = (0.024, 0.086)  # handle stubs joining the bar to the body


def _mug() -> list[_Prim]:
    """A d 12.6 x 10.8 cm cup (16 wall boxes 5 mm thick, 6 mm floor) with a C handle on +x (two stubs and an
    outer bar 1.9 cm from the wall), 15.7 x 12.6 x 10.8 cm overall."""
    white, blue = (0.92, 0.92, 0.88), (0.2, 0.35, 0.75)
    out = [_Prim("cylinder", (0.0, 0.0, _MUG_FLOOR / 2), (_MUG_R, _MUG_FLOOR / 2), white, (0.0, -math.pi / 2, 0.0))]
    n = 16
    seg = 2 * math.pi * (_MUG_R - _MUG_WALL / 2) / n * 1.08
    zc, hz = (_MUG_FLOOR + _MUG_H) / 2, (_MUG_H - _MUG_FLOOR) / 2
    for i in range(n):
        a = 2 * math.pi * (i + 0.5) / n
        r = _MUG_R - _MUG_WALL / 2
        out.append(_Prim("box", (r * math.cos(a), r * math.sin(a), zc), (_MUG_WALL / 2, seg / 2, hz), white,
                         (0.0, 0.0, a)))
    for z in _MUG_STUB_Z:
        x0, x1 = _MUG_R - 0.004, _MUG_BAR_X
        out.append(_Prim("box", ((x0 + x1) / 2, 0.0, z), ((x1 - x0) / 2, 0.007, 0.006), blue))
    z0, z1 = _MUG_BAR_Z
    out.append(_Prim("box", (_MUG_BAR_X, 0.0, (z0 + z1) / 2), (0.006, 0.007, (z1 - z0) / 2), blue))
    return out


_FLAT_H = 0.020  # m, height of the spoon's and fork's handles (chunky, so a Panda can pinch them off the table)


def _spoon() -> list[_Prim]:
    """20 cm along x: a rounded tail (-10..-6.5 cm, 2.6 cm wide), the handle (1.4 cm), a narrow neck (1 cm) and an
    oval bowl (6.5 x 4.4 cm: 6 mm floor, 4 mm rim up to 2 cm) at +x; 2 cm tall, flat on its back in orientation 0."""
    steel, dark = (0.72, 0.74, 0.78), (0.35, 0.36, 0.40)
    h = _FLAT_H / 2
    out = [
        _Prim("box", (-0.0825, 0.0, h), (0.0175, 0.013, h), dark),  # tail
        _Prim("cylinder", (-0.087, 0.0, h), (0.013, h), dark, (0.0, -math.pi / 2, 0.0)),
        _Prim("box", (-0.025, 0.0, h), (0.040, 0.007, h), steel),  # handle -6.5 .. 1.5
        _Prim("box", (0.025, 0.0, h), (0.010, 0.005, h), steel),  # neck 1.5 .. 3.5
    ]
    # bowl: a stadium (two circles r 2.2 cm at x = 5.8 and 7.8 cm joined by a box), floor + rim
    c1, c2, r = 0.058, 0.078, 0.022
    out += [
        _Prim("cylinder", (c1, 0.0, 0.003), (r, 0.003), steel, (0.0, -math.pi / 2, 0.0)),
        _Prim("cylinder", (c2, 0.0, 0.003), (r, 0.003), steel, (0.0, -math.pi / 2, 0.0)),
        _Prim("box", ((c1 + c2) / 2, 0.0, 0.003), ((c2 - c1) / 2, r, 0.003), steel),
    ]
    rim_h, rim_z = (_FLAT_H - 0.006) / 2, (_FLAT_H + 0.006) / 2
    for s in (1, -1):
        out.append(_Prim("box", ((c1 + c2) / 2, s * (r - 0.002), rim_z), ((c2 - c1) / 2, 0.002, rim_h), steel))
    for cx, a0 in ((c2, -math.pi / 2), (c1, math.pi / 2)):  # semicircle ends, 5 segments each
        for i in range(5):
            a = a0 + math.pi * (i + 0.5) / 5
            seg = math.pi * (r - 0.002) / 5 * 1.1
            out.append(_Prim("box", (cx + (r - 0.002) * math.cos(a), (r - 0.002) * math.sin(a), rim_z),
                             (0.002, seg / 2, rim_h), steel, (0.0, 0.0, a)))
    return out


def _fork() -> list[_Prim]:
    """20 cm along x: a square tail (-10..-7.5 cm, 2.2 cm wide), the handle (1.4 cm), a neck (1 cm), the head
    (2.5 x 2.8 cm, 2 cm tall) and four tines (4 x 0.45 cm, 1.2 cm tall) at +x."""
    steel, dark = (0.72, 0.74, 0.78), (0.25, 0.25, 0.28)
    h = _FLAT_H / 2
    out = [
        _Prim("box", (-0.0875, 0.0, h), (0.0125, 0.011, h), dark),  # tail -10 .. -7.5
        _Prim("box", (-0.030, 0.0, h), (0.045, 0.007, h), steel),  # handle -7.5 .. 1.5
        _Prim("box", (0.025, 0.0, h), (0.010, 0.005, h), steel),  # neck 1.5 .. 3.5
        _Prim("box", (0.0475, 0.0, h), (0.0125, 0.014, h), steel),  # head 3.5 .. 6
    ]
    for y in (-0.01125, -0.00375, 0.00375, 0.01125):
        out.append(_Prim("box", (0.080, y, 0.006), (0.020, 0.00225, 0.006), steel))  # tines 6 .. 10
    return out


@dataclass(frozen=True)
class _ObjectSpec:
    prims: tuple
    mass: float  # kg
    rests: tuple  # resting orientations: rpy (rad) of the object frame in the (yaw-free) world frame


_FLIP = (math.pi, 0.0, 0.0)  # upside down: 180 deg about the object's x axis
OBJECTS: dict[str, _ObjectSpec] = {
    "banana": _ObjectSpec(tuple(_banana()), 0.12, ((0.0, 0.0, 0.0), _FLIP)),  # lying on either side
    "mug": _ObjectSpec(tuple(_mug()), 0.20, ((0.0, 0.0, 0.0), _FLIP)),  # upright / upside down
    "spoon": _ObjectSpec(tuple(_spoon()), 0.06, ((0.0, 0.0, 0.0), _FLIP)),  # on its back / face down
    "fork": _ObjectSpec(tuple(_fork()), 0.06, ((0.0, 0.0, 0.0), _FLIP)),
}
OBJECT_NAMES = tuple(OBJECTS)

# (object, part) -> the instruction's phrase
PART_PHRASES: dict[tuple[str, str], str] = {
    ("banana", "crown_root"): "the crown root",
    ("banana", "body"): "its body",
    ("mug", "handle"): "the handle",
    ("mug", "body"): "its body",
    ("spoon", "neck_handle"): "the neck of the handle",
    ("spoon", "tail"): "its tail",
    ("fork", "handle"): "the handle",
    ("fork", "head"): "its head",
}
VARIATIONS: tuple[tuple[str, str], ...] = tuple(PART_PHRASES)


# ---------------------------------------------------------------------------------------------------------------
# Ground-truth grasps (TCP pose in the object frame, per resting orientation) and part regions (object frame)


def _tcp(p, approach, x_ref) -> np.ndarray:
    """4x4 TCP pose in the object frame: z = approach, x = x_ref orthogonalised, y = z x x (the closing axis)."""
    z = np.asarray(approach, float)
    z = z / np.linalg.norm(z)
    x = np.asarray(x_ref, float)
    x = x - x.dot(z) * z
    x = x / np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = p
    return T


_DEPTH = 0.0065  # m, TCP below the top of a flat part for top-down pinches (fingertips reach ~1 cm below the TCP)
_HANDLE_DEPTH = 0.009  # m, TCP below the top of the mug handle


def _topdown(x, y, z_top0, z_bottom0, x_ref=(1.0, 0.0, 0.0)) -> dict[int, np.ndarray]:
    """Top-down pinches at object-frame (x, y) of a part spanning z_bottom0..z_top0: orientation 0 (z up) from
    above, orientation 1 (flipped) from the object's -z side; TCP _DEPTH below the part's upper face."""
    return {0: _tcp((x, y, z_top0 - _DEPTH), (0, 0, -1), x_ref), 1: _tcp((x, y, z_bottom0 + _DEPTH), (0, 0, 1), x_ref)}


def _banana_grasps():
    c, t = _banana_crown()
    body = _banana_centreline(0.0)
    return {
        "crown_root": {0: _tcp(c + 0.006 * t, (0, 0, -1), t), 1: _tcp(c + 0.006 * t, (0, 0, 1), t)},
        "body": {0: _tcp(body, (0, 0, -1), (1, 0, 0)), 1: _tcp(body, (0, 0, 1), (1, 0, 0))},
    }


def _mug_grasps():
    rim = (-(_MUG_R - _MUG_WALL / 2), 0.0, _MUG_H - 0.012)
    z_top, z_bottom = _MUG_BAR_Z[1], _MUG_BAR_Z[0]
    return {
        # top-down on the handle's outer corner (the top of its bar), fingers closing across the handle (object y)
        "handle": {0: _tcp((_MUG_BAR_X, 0.0, z_top - _HANDLE_DEPTH), (0, 0, -1), (1, 0, 0)),
                   1: _tcp((_MUG_BAR_X, 0.0, z_bottom + _HANDLE_DEPTH), (0, 0, 1), (1, 0, 0))},
        # top-down on the rim opposite the handle, one finger inside the cup: upright only
        "body": {0: _tcp(rim, (0, 0, -1), (0, 1, 0))},
    }


GRASPS: dict[tuple[str, str], dict[int, np.ndarray]] = {
    **{("banana", k): v for k, v in _banana_grasps().items()},
    **{("mug", k): v for k, v in _mug_grasps().items()},
    ("spoon", "neck_handle"): _topdown(0.0, 0.0, _FLAT_H, 0.0),
    ("spoon", "tail"): _topdown(-0.083, 0.0, _FLAT_H, 0.0),
    ("fork", "handle"): _topdown(-0.030, 0.0, _FLAT_H, 0.0),
    ("fork", "head"): _topdown(0.048, 0.0, _FLAT_H, 0.0),
}


def _region(center, half, yaw=0.0):
    return (tuple(center), tuple(half), float(yaw))


def _regions():
    c, t = _banana_crown()
    return {
        ("banana", "crown_root"): _region(c, (0.030, 0.012, 0.012), math.atan2(t[1], t[0])),
        ("banana", "body"): _region(_banana_centreline(0.0), (0.055, 0.03, 0.022)),
        ("mug", "handle"): _region((_MUG_BAR_X - 0.005, 0.0, 0.055), (0.013, 0.012, 0.045)),
        ("mug", "body"): _region((0.0, 0.0, _MUG_H / 2), (_MUG_R + 0.005, _MUG_R + 0.005, _MUG_H / 2 + 0.005)),
        ("spoon", "neck_handle"): _region((0.005, 0.0, _FLAT_H / 2), (0.035, 0.012, _FLAT_H / 2 + 0.004)),
        ("spoon", "tail"): _region((-0.0825, 0.0, _FLAT_H / 2), (0.0175, 0.016, _FLAT_H / 2 + 0.004)),
        ("fork", "handle"): _region((-0.030, 0.0, _FLAT_H / 2), (0.045, 0.012, _FLAT_H / 2 + 0.004)),
        ("fork", "head"): _region((0.0675, 0.0, _FLAT_H / 2), (0.0325, 0.018, _FLAT_H / 2 + 0.004)),
    }


REGIONS = _regions()

# Layout and physics
_SPAWN_X = (-0.19, -0.03)  # m, world x range of the object centre (robot base at x = -0.615)
_SPAWN_Y = (-0.14, 0.14)  # m
_LIFT = 0.10  # m, the object must rise this far above its resting height, grasped
_PARK = (4.0, 4.0)  # m, world xy where unused objects lie on the floor, > 3 m (the cameras' far plane) away
_PARK_STEP = 0.6  # m, between parked objects
_FLOOR_Z = -0.9196429  # the TableSceneBuilder's floor
_FRICTION = 1.2
_PATCH_RADIUS = 0.010  # m, torsional friction patch: an object held by one end does not swing about the finger axis


@register_env("PickPart-v1", max_episode_steps=200)
class PickPartEnv(ImagineTaskEnv):
    """
    **Task Description:**
    Grasp the object on the table by the part named in the instruction and lift it (the paper's multimodal
    pick-part set). Objects, built from primitives, ~20 cm long: a banana (arc of capsules, d 3.4 cm, crown stem at
    one end), a mug (d 12.6 x 10.8 cm cup with a C handle, 15.7 x 12.6 x 10.8 cm), a spoon and a fork (2 cm tall
    handles so that a Panda can pinch them off the table). Each has two grasp modes: banana "the crown root" /
    "its body", mug "the handle" / "its body", spoon "the neck of the handle" / "its tail", fork "the handle" /
    "its head", e.g. "grasp the mug by the handle". Pick-only: one key-frame, the grasp.

    **Randomizations:**
    - The (object, part) variation is uniform over the 8 (object, part) pairs.
    - The object's resting orientation is uniform over those of its stable resting orientations the part can be
      grasped in: banana lying on either side, spoon / fork on the back or face down (180 deg about the object's
      long axis), mug upright or upside down (its body is grasped at the rim, so "its body" episodes are upright).
      Then a uniform yaw in [-180, 180] deg, and the centre uniform in x [-0.19, -0.03], y [-0.14, 0.14] m.
    - One of three instruction templates.

    **Success Conditions:**
    - The object is grasped (both fingers in contact), its origin at least 10 cm above its resting height, and the
      TCP lies inside the named part's region (an object-frame box around that part, disjoint from the other
      part's).
    """

    GROUP = "ablation"
    SHORT_NAME = "pick-part"
    MODELS = "pickpart"
    PAPER_ORDER = 6
    PAPER = {}
    # a 10 cm lift is the success threshold; a grasp the wrist cannot reach is tried as its 180-degree twin
    EXEC_CONFIG = ExecConfig(lift_height=0.15, grasp_twins=True)

    INSTRUCTIONS = (
        "grasp the {object} by {part}",
        "pick up the {object} by {part}",
        "lift the {object}, holding it by {part}",
    )
    KEYFRAMES = (Keyframe("pick", ("gripper", "b"), "grasp the {object} by {part}"),)
    REQUIRE_RELEASE = False

    @property
    def _default_sim_config(self):  # noqa: D102
        return SimConfig(scene_config=SceneConfig(solver_position_iterations=25))

    # --------------------------------------------------------------------------------------------- scene
    def _load_task(self, options: dict):
        mat = sapien.physx.PhysxMaterial(static_friction=_FRICTION, dynamic_friction=_FRICTION, restitution=0.0)
        self.objects: list[Actor] = []
        for k, (name, spec) in enumerate(OBJECTS.items()):
            b = self.scene.create_actor_builder()
            parts = [(p.kind, sapien.Pose(p=list(p.p), q=euler2quat(*p.rpy)), p.size, p.rgb) for p in spec.prims]
            add_parts(b, parts, None, mat, spec.mass / parts_volume(parts), patch_radius=_PATCH_RADIUS,
                      min_patch_radius=_PATCH_RADIUS / 2)
            b.initial_pose = sapien.Pose([_PARK[0] + _PARK_STEP * k, _PARK[1], 1.0])
            self.objects.append(b.build(name=name))
        # resting heights (origin above the table) per object and orientation, from the collision shapes
        rest_q, rest_z = [], []
        for obj, spec in zip(self.objects, OBJECTS.values()):
            verts = np.asarray(collision_mesh(obj).vertices)
            qs, zs = [], []
            for rpy in spec.rests:
                q = euler2quat(*rpy)
                R = sapien.Pose(q=q).to_transformation_matrix()[:3, :3]
                qs.append(q)
                zs.append(-(verts @ R.T)[:, 2].min() + 5e-4)
            rest_q.append(qs)
            rest_z.append(zs)
        self._rest_q = torch.tensor(np.array(rest_q), dtype=torch.float32, device=self.device)  # (K, R, 4)
        self._rest_z = torch.tensor(np.array(rest_z), dtype=torch.float32, device=self.device)  # (K, R)
        # per variation: object index, allowed orientations, grasp TCP poses (object frame), part region
        n_rest = self._rest_q.shape[1]
        V = len(VARIATIONS)
        self._var_obj = torch.tensor([OBJECT_NAMES.index(o) for o, _ in VARIATIONS], device=self.device)
        grasp = np.tile(np.eye(4), (V, n_rest, 1, 1))
        allowed = np.zeros((V, n_rest), bool)
        region_inv = np.tile(np.eye(4), (V, 1, 1))
        region_half = np.zeros((V, 3))
        for v, key in enumerate(VARIATIONS):
            for r, T in GRASPS[key].items():
                grasp[v, r], allowed[v, r] = T, True
            c, half, yaw = REGIONS[key]
            T = np.eye(4)
            T[:3, :3] = sapien.Pose(q=euler2quat(0, 0, yaw)).to_transformation_matrix()[:3, :3]
            T[:3, 3] = c
            region_inv[v], region_half[v] = np.linalg.inv(T), half
        self._grasp_in_obj = torch.tensor(grasp, dtype=torch.float32, device=self.device)
        self._allowed = allowed
        self._region_inv = torch.tensor(region_inv, dtype=torch.float32, device=self.device)
        self._region_half = torch.tensor(region_half, dtype=torch.float32, device=self.device)

        B = self.num_envs
        self.variation = torch.zeros(B, dtype=torch.long, device=self.device)
        self.rest_idx = torch.zeros(B, dtype=torch.long, device=self.device)
        self.rest_height = torch.zeros(B, device=self.device)
        self._views: dict[tuple, Actor] = {}
        self._set_active(torch.zeros(B, dtype=torch.long))

    def _set_active(self, obj_idx: torch.Tensor):
        """Point moved_object at each sub-scene's active object (a merged view, cached per combination)."""
        key = tuple(int(k) for k in obj_idx.tolist())
        if key not in self._views:
            ents = [self.objects[k]._objs[i] for i, k in enumerate(key)]
            self._views[key] = Actor.create_from_entities(ents, self.scene, torch.arange(len(key)),
                                                          shared_name="pick_part_object")
        self.moved_object = self._views[key]

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        var = np.asarray(rng.randint(0, len(VARIATIONS), size=(1,))).reshape(b)
        u_rest = np.asarray(rng.uniform(0.0, 1.0, size=(1,))).reshape(b)
        yaw = torch.as_tensor(np.asarray(rng.uniform(-np.pi, np.pi, size=(1,))).reshape(b), dtype=torch.float32)
        xy = np.asarray(rng.uniform(0.0, 1.0, size=(2,))).reshape(b, 2)
        choices = [np.flatnonzero(self._allowed[v]) for v in var]
        rest = np.array([c[min(int(u * len(c)), len(c) - 1)] for c, u in zip(choices, u_rest)])
        var_t = torch.as_tensor(var, dtype=torch.long, device=self.device)
        rest_t = torch.as_tensor(rest, dtype=torch.long, device=self.device)
        self.variation[env_idx] = var_t
        self.rest_idx[env_idx] = rest_t

        obj_idx = self._var_obj[self.variation]  # (B,) full batch
        self._set_active(obj_idx.cpu())
        k = self._var_obj[var_t]
        z = self._rest_z[k, rest_t]
        self.rest_height[env_idx] = z
        p = torch.zeros(b, 3, device=self.device)
        p[:, 0] = torch.as_tensor(_SPAWN_X[0] + (_SPAWN_X[1] - _SPAWN_X[0]) * xy[:, 0], dtype=torch.float32)
        p[:, 1] = torch.as_tensor(_SPAWN_Y[0] + (_SPAWN_Y[1] - _SPAWN_Y[0]) * xy[:, 1], dtype=torch.float32)
        p[:, 2] = z
        q = (Pose.create_from_pq(q=yaw_quat(yaw).to(self.device)) * Pose.create_from_pq(q=self._rest_q[k, rest_t])).q
        active_pose = Pose.create_from_pq(p, q)
        # park every object, then place the active one (per sub-scene)
        sel = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        sel[env_idx] = True
        for j, obj in enumerate(self.objects):
            park = torch.tensor([_PARK[0] + _PARK_STEP * j, _PARK[1], _FLOOR_Z + float(self._rest_z[j, 0])],
                                device=self.device)
            raw = obj.pose.raw_pose.clone()
            mine = sel & (obj_idx.to(self.device) != j)
            raw[mine, :3] = park
            raw[mine, 3:] = self._rest_q[j, 0]
            is_active = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
            is_active[env_idx] = k == j
            raw[is_active] = active_pose.raw_pose[(k == j)]
            obj.set_pose(Pose.create(raw))
            obj.set_linear_velocity(torch.zeros(self.num_envs, 3, device=self.device))
            obj.set_angular_velocity(torch.zeros(self.num_envs, 3, device=self.device))

    def instruction_fields(self, i: int) -> dict:
        obj, part = VARIATIONS[int(self.variation[i])]
        return {"object": obj, "part": PART_PHRASES[(obj, part)]}

    # --------------------------------------------------------------------------------------------- task API
    def role_entities(self):
        """Only the object: a pick is conditioned on the canonical gripper cloud and P_b (no placement role)."""
        return {"b": [self.moved_object]}

    def placement_pose(self) -> Pose:
        """No placement: the world frame (what the demo converter records as the placement's pose)."""
        dev = self.device
        return Pose.create_from_pq(torch.zeros(self.num_envs, 3, device=dev),
                                   torch.tensor([1.0, 0, 0, 0], device=dev).expand(self.num_envs, 4))

    def grasp_pose(self) -> Pose:
        """The variation's ground-truth TCP pose for the current resting orientation, moved with the object."""
        T = self.moved_object.pose.to_transformation_matrix() @ self._grasp_in_obj[self.variation, self.rest_idx]
        from mani_skill.utils.geometry.rotation_conversions import matrix_to_quaternion

        return Pose.create_from_pq(T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3]))

    def object_goal_pose(self) -> Pose:
        """The object raised _LIFT above its resting height, at its current xy and orientation."""
        pose = self.moved_object.pose
        p = pose.p.clone()
        p[:, 2] = self.rest_height + _LIFT
        return Pose.create_from_pq(p, pose.q)

    def keyframe_tcp_poses(self) -> dict[str, Pose]:
        """Only the pick key-frame: {"pick": grasp_pose()}."""
        return {"pick": self.grasp_pose()}

    def tcp_in_part(self) -> torch.Tensor:
        """(B,) bool: the TCP is inside the named part's region (object frame box)."""
        T_obj = self.moved_object.pose.to_transformation_matrix()
        tcp = self.agent.tcp.pose.p
        local = (torch.linalg.inv(T_obj) @ torch.cat([tcp, torch.ones_like(tcp[:, :1])], -1)[..., None])[..., :3, 0]
        inv = self._region_inv[self.variation]
        q = (inv[:, :3, :3] @ local[..., None])[..., 0] + inv[:, :3, 3]
        return (q.abs() <= self._region_half[self.variation]).all(-1)

    def _goal_detected(self):
        return (self.moved_object.pose.p[:, 2] - self.rest_height >= _LIFT) & self.tcp_in_part()

    def evaluate(self) -> dict:
        grasped = self.agent.is_grasping(self.moved_object)
        lifted = self.moved_object.pose.p[:, 2] - self.rest_height >= _LIFT
        in_part = self.tcp_in_part()
        return dict(success=grasped & lifted & in_part, grasped=grasped, lifted=lifted, tcp_in_part=in_part,
                    variation=self.variation.clone())
