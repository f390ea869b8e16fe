"""Simulation helpers below both the tasks and the planner: collision meshes of SAPIEN entities, a content-addressed
mesh cache, points sampled on collision surfaces, and RLBench-style proximity sensors (batched, torch).

Tasks build their success checks from these; the execution layer builds its collision world from them.
"""

from __future__ import annotations

from typing import Sequence, Union

import numpy as np
import torch

__all__ = [
    "collision_mesh",
    "mesh_file",
    "entity_points",
    "sample_actor_points",
    "world_points",
    "frame_points",
    "points_in_box",
    "points_in_cylinder",
    "detected",
]


def collision_mesh(entity, world: bool = False):
    """trimesh of the collision shapes of an Actor / Link (sub-scene 0), in its own frame (or the world frame).

    Unlike mani_skill's get_component_meshes, cylinders and capsules are laid along their local x axis, as PhysX
    defines them (trimesh builds them along z). Returns None for an entity without shapes.
    """
    import sapien.physx as physx
    import trimesh

    obj = entity._objs[0]
    comp = obj.find_component_by_type(physx.PhysxRigidBaseComponent) if hasattr(obj, "find_component_by_type") else obj
    z_to_x = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])
    meshes = []
    for g in comp.get_collision_shapes():
        if isinstance(g, physx.PhysxCollisionShapeBox):
            m = trimesh.creation.box(extents=2 * np.asarray(g.half_size))
        elif isinstance(g, physx.PhysxCollisionShapeCylinder):
            m = trimesh.creation.cylinder(radius=g.radius, height=2 * g.half_length, sections=24)
            m.apply_transform(z_to_x)
        elif isinstance(g, physx.PhysxCollisionShapeCapsule):
            m = trimesh.creation.capsule(height=2 * g.half_length, radius=g.radius)
            m.apply_transform(z_to_x)
        elif isinstance(g, physx.PhysxCollisionShapeSphere):
            m = trimesh.creation.icosphere(radius=g.radius)
        elif isinstance(g, (physx.PhysxCollisionShapeConvexMesh, physx.PhysxCollisionShapeTriangleMesh)):
            m = trimesh.Trimesh(vertices=np.asarray(g.vertices) * np.asarray(g.scale), faces=g.get_triangles())
        else:  # planes
            continue
        m.apply_transform(g.get_local_pose().to_transformation_matrix())
        meshes.append(m)
    if not meshes:
        return None
    mesh = trimesh.util.concatenate(meshes)
    if world:
        mesh.apply_transform(entity.pose.sp.to_transformation_matrix())
    return mesh


def mesh_file(mesh, stem: str) -> str:
    """Write ``mesh`` once to a content-addressed cache file (atomic, safe with parallel processes); its path."""
    import hashlib
    import os
    import tempfile
    from pathlib import Path

    data = mesh.export(file_type="obj")
    digest = hashlib.sha1(data.encode()).hexdigest()[:12]
    folder = Path(tempfile.gettempdir()) / "ms_imagine_meshes"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{stem}_{digest}.obj"
    if not path.exists():
        tmp = folder / f".{stem}_{digest}.{os.getpid()}.tmp"
        tmp.write_text(data)
        os.replace(tmp, path)
    return str(path)


def _surface_points(entity, n: int, seed: int, world: bool) -> np.ndarray:
    import trimesh

    mesh = collision_mesh(entity, world=world)
    if mesh is None:
        return np.zeros((0, 3))
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts)


def entity_points(entity, n: int = 1500, seed: int = 0) -> np.ndarray:
    """(n, 3) world points on the collision surface of a ManiSkill Actor or Link (sub-env 0); (0, 3) without shapes."""
    return _surface_points(entity, n, seed, world=True)


def sample_actor_points(actor, n: int = 512, seed: int = 0) -> torch.Tensor:
    """(n, 3) float32 points sampled uniformly on the collision surface of ``actor`` (sub-scene 0), actor frame.

    Call once at load; the points are rigid with the actor, so ``world_points`` moves them with its pose.
    """
    pts = _surface_points(actor, n, seed, world=False)
    if len(pts) == 0:
        raise ValueError(f"actor {actor.name!r} has no collision shapes to sample")
    return torch.as_tensor(pts, dtype=torch.float32)


def world_points(pose, local_points: torch.Tensor) -> torch.Tensor:
    """Batched pose (B) x (N, 3) object-frame points -> (B, N, 3) world points."""
    T = pose.to_transformation_matrix()  # (B, 4, 4)
    pts = local_points.to(T.device, T.dtype)
    return pts @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]


def frame_points(pose, local_points: torch.Tensor, frame=None) -> torch.Tensor:
    """Batched pose (B) x (N, 3) points in that pose's frame -> (B, N, 3) coordinates in ``frame`` (default: world),
    as world_points but element-wise: evaluate() runs every step, and a (N, 3) x (3, 3) matmul starts torch's
    thread pool, which costs milliseconds a call on a loaded CPU."""
    rel = pose if frame is None else frame.inv() * pose
    T = rel.to_transformation_matrix()
    pts = local_points.to(T.device, T.dtype)
    return (pts[None, :, None, :] * T[:, None, :3, :3]).sum(-1) + T[:, None, :3, 3]


def _to_sensor(points: torch.Tensor, sensor) -> torch.Tensor:
    T = sensor.to_transformation_matrix()
    R, t = T[:, :3, :3], T[:, :3, 3]
    return (points - t[:, None]) @ R  # R^T (p - t), row-vector form


def points_in_box(points: torch.Tensor, sensor, half_xy: Sequence[float], z_range: Sequence[float]):
    """(B, N, 3) world points -> (B, N) bool: inside the box |x| <= hx, |y| <= hy, z0 <= z <= z1 of the sensor frame
    (RLBench proximity sensor: z measured from the sensor origin along its z axis)."""
    q = _to_sensor(points, sensor)
    return (q[..., 0].abs() <= half_xy[0]) & (q[..., 1].abs() <= half_xy[1]) & (q[..., 2] >= z_range[0]) & (
        q[..., 2] <= z_range[1]
    )


def points_in_cylinder(points: torch.Tensor, sensor, radius: float, z_range: Sequence[float]):
    """(B, N, 3) world points -> (B, N) bool: inside the cylinder of ``radius`` around the sensor z axis,
    z0 <= z <= z1."""
    q = _to_sensor(points, sensor)
    return (q[..., :2].norm(dim=-1) <= radius) & (q[..., 2] >= z_range[0]) & (q[..., 2] <= z_range[1])


def detected(inside: torch.Tensor, mode: Union[str, float] = "any") -> torch.Tensor:
    """(B, N) inside-mask -> (B,) bool. mode "any" (RLBench DetectedCondition), "all", or a fraction in (0, 1]."""
    if mode == "any":
        return inside.any(dim=-1)
    if mode == "all":
        return inside.all(dim=-1)
    return inside.float().mean(dim=-1) >= float(mode)
