"""Primitive-shape objects: parts [(kind, pose, size[, rgb])] built into SAPIEN actors (collision + visual), their
volume (densities from masses), and a mug. kind "box" (size = half extents), "cylinder" / "capsule" (size = (radius,
half length), along local x, as PhysX lays them) or "sphere" (size = (radius,))."""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
import sapien
from transforms3d.euler import euler2quat

__all__ = ["mug_parts", "add_parts", "parts_volume"]


def mug_parts(radius: float, height: float, wall: float, floor: float, handle: Optional[dict] = None, n: int = 16):
    """Primitives of a mug (frame: bottom centre, z up, handle on +x): [(kind, pose, size)], kind "box" (size = half
    extents) or "cylinder" (size = (radius, half length), local x), n wall boxes around a floor disc, and a C handle of
    two stubs and an outer bar from ``handle`` = dict(z=(lower, upper) inner faces of the stubs, x=inner face of the
    bar, t=bar / stub thickness, w=half width along y)."""
    parts = [("cylinder", sapien.Pose([0, 0, floor / 2], euler2quat(0, -np.pi / 2, 0)), (radius, floor / 2))]
    r = radius - wall / 2
    seg = 2 * math.pi * r / n * 1.08
    zc, hz = (floor + height) / 2, (height - floor) / 2
    for i in range(n):
        a = 2 * math.pi * (i + 0.5) / n
        parts.append(("box", sapien.Pose([r * math.cos(a), r * math.sin(a), zc], euler2quat(0, 0, a)),
                      (wall / 2, seg / 2, hz)))
    if handle is not None:
        (z0, z1), xb, t, w = handle["z"], handle["x"], handle["t"], handle["w"]
        x0, x1 = radius - wall / 2, xb + t
        for z in (z0 - t / 2, z1 + t / 2):
            parts.append(("box", sapien.Pose([(x0 + x1) / 2, 0, z]), ((x1 - x0) / 2, w, t / 2)))
        parts.append(("box", sapien.Pose([xb + t / 2, 0, (z0 + z1) / 2]), (t / 2, w, (z1 - z0) / 2)))
    return parts


def add_parts(builder, parts, rgb, physx_material=None, density: float = 1000.0, handle_rgb=None, n_body: int = 0,
              **shape_kw):
    """Add parts [(kind, pose, size[, rgb])] to an ActorBuilder, collision + visual. A part's colour is its own rgb,
    else ``handle_rgb`` from index n_body on, else ``rgb``. ``shape_kw`` (e.g. patch_radius) goes to every collision
    shape."""
    for i, (kind, pose, size, *own) in enumerate(parts):
        col = own[0] if own else handle_rgb if (handle_rgb is not None and n_body and i >= n_body) else rgb
        vis = sapien.render.RenderMaterial(base_color=[*col, 1.0])
        if kind == "box":
            builder.add_box_collision(pose, size, material=physx_material, density=density, **shape_kw)
            builder.add_box_visual(pose, size, material=vis)
        elif kind == "cylinder":
            builder.add_cylinder_collision(pose, size[0], size[1], material=physx_material, density=density, **shape_kw)
            builder.add_cylinder_visual(pose, size[0], size[1], material=vis)
        elif kind == "capsule":
            builder.add_capsule_collision(pose, size[0], size[1], material=physx_material, density=density, **shape_kw)
            builder.add_capsule_visual(pose, size[0], size[1], material=vis)
        elif kind == "sphere":
            builder.add_sphere_collision(pose, size[0], material=physx_material, density=density, **shape_kw)
            builder.add_sphere_visual(pose, size[0], material=vis)
        else:
            raise ValueError(f"unknown primitive {kind!r}")


def parts_volume(parts) -> float:
    """Total volume (m^3) of parts (overlaps counted twice), for densities from masses."""
    v = 0.0
    for kind, _, size, *_ in parts:
        if kind == "box":
            v += 8 * float(np.prod(size))
        elif kind == "cylinder":
            v += math.pi * size[0] ** 2 * 2 * size[1]
        elif kind == "capsule":
            v += math.pi * size[0] ** 2 * 2 * size[1] + 4 / 3 * math.pi * size[0] ** 3
        elif kind == "sphere":
            v += 4 / 3 * math.pi * size[0] ** 3
    return v
