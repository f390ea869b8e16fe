"""Observation -> per-role world-frame point clouds (xyz + rgb), from ManiSkill's ground-truth segmentation.

Roles are declared by each task (``env.unwrapped.role_entities()``: "a" = placement, "b" = moved object).

- ``segment_roles(obs, env, env_idx)`` takes an obs of obs_mode "pointcloud";
- ``segment_roles_rgbd(obs, env, env_idx)`` takes obs_mode "rgb+depth+segmentation" (back-projects every camera).
Both return ``{role: (N, 6) float32 array [x, y, z, r, g, b]}`` with rgb in [0, 1], and raise
``EmptySegmentationError`` for a role without any point. ``observe(env, obs_mode)`` renders the current state in an
obs_mode other than the env's own (e.g. a "none" env used for fast planning that renders only at key-frames).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["EmptySegmentationError", "observe", "segment_roles", "segment_roles_rgbd"]


class EmptySegmentationError(RuntimeError):
    """A role has no points in the observation (occluded, out of view, or the wrong obs_mode)."""

    def __init__(self, env_id: str, role: str, env_idx: int = 0, detail: str = ""):
        self.env_id, self.role, self.env_idx = env_id, role, env_idx
        msg = f"{env_id}: role {role!r} has no points in sub-env {env_idx}"
        super().__init__(msg + (f" ({detail})" if detail else ""))


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _env_id(base) -> str:
    spec = getattr(base, "spec", None)
    return spec.id if spec is not None else type(base).__name__


def _split(xyz: np.ndarray, rgb: np.ndarray, seg: np.ndarray, base, env_idx: int, roles) -> dict[str, np.ndarray]:
    ids = base.role_segmentation_ids()
    out = {}
    for role in roles if roles is not None else ids.keys():
        if role not in ids:
            raise KeyError(f"{_env_id(base)} has no role {role!r}; roles: {sorted(ids)}")
        mask = np.isin(seg, _np(ids[role][env_idx]))
        if not mask.any():
            raise EmptySegmentationError(_env_id(base), role, env_idx)
        out[role] = np.concatenate([xyz[mask], rgb[mask]], axis=1).astype(np.float32)
    return out


def segment_roles(obs: dict, env, env_idx: int = 0, roles=None) -> dict[str, np.ndarray]:
    """Per-role world clouds from an obs_mode "pointcloud" observation.

    obs: the env's observation dict (batched, as returned by env.reset/step); env: the (wrapped) env;
    env_idx: which sub-env; roles: subset of role names (default all). Returns {role: (N, 6) float32}.
    """
    base = env.unwrapped
    if "pointcloud" not in obs:
        raise ValueError(
            f"{_env_id(base)}: segment_roles needs obs_mode='pointcloud' (got keys {sorted(obs)}); "
            "use segment_roles_rgbd for 'rgb+depth+segmentation'"
        )
    pc = obs["pointcloud"]
    xyzw = _np(pc["xyzw"][env_idx])
    valid = xyzw[:, 3] > 0
    xyz = xyzw[valid, :3]
    rgb = _np(pc["rgb"][env_idx])[valid].astype(np.float32) / 255.0
    seg = _np(pc["segmentation"][env_idx])[valid, 0]
    return _split(xyz, rgb, seg, base, env_idx, roles)


def segment_roles_rgbd(obs: dict, env, env_idx: int = 0, roles=None, cameras=None) -> dict[str, np.ndarray]:
    """Per-role world clouds from an obs_mode "rgb+depth+segmentation" observation (all cameras, or ``cameras``)."""
    base = env.unwrapped
    if "sensor_data" not in obs or "sensor_param" not in obs:
        raise ValueError(f"{_env_id(base)}: segment_roles_rgbd needs sensor_data and sensor_param in the obs")
    xyzs, rgbs, segs = [], [], []
    for uid in cameras if cameras is not None else obs["sensor_data"].keys():
        data, param = obs["sensor_data"][uid], obs["sensor_param"][uid]
        depth = _np(data["depth"][env_idx])[..., 0].astype(np.float32) / 1000.0  # mm -> m
        K = _np(param["intrinsic_cv"][env_idx]).astype(np.float64)
        cam2world = np.linalg.inv(
            np.vstack([_np(param["extrinsic_cv"][env_idx]).astype(np.float64), [0, 0, 0, 1]])
        )
        h, w = depth.shape
        v, u = np.mgrid[0:h, 0:w]
        valid = depth > 0
        z = depth[valid]
        x = (u[valid] + 0.5 - K[0, 2]) * z / K[0, 0]
        y = (v[valid] + 0.5 - K[1, 2]) * z / K[1, 1]
        pc = np.stack([x, y, z], 1) @ cam2world[:3, :3].T + cam2world[:3, 3]
        xyzs.append(pc)
        rgbs.append(_np(data["rgb"][env_idx])[valid].astype(np.float32) / 255.0)
        segs.append(_np(data["segmentation"][env_idx])[..., 0][valid])
    return _split(np.concatenate(xyzs), np.concatenate(rgbs), np.concatenate(segs), base, env_idx, roles)


def observe(env, obs_mode: str = "pointcloud") -> dict:
    """Render the task's cameras now and return an observation of `obs_mode`, whatever obs_mode the env steps with.

    Agents that act through a motion planner step the env with obs_mode "none" (no rendering per step) and call
    this only at decision points. ManiSkill builds the cameras whenever the scene can render, so only the
    observation mode is switched for the duration of the call.
    """
    from mani_skill.envs.utils.observations import parse_obs_mode_to_struct

    base = env.unwrapped
    if base._obs_mode == obs_mode:
        return base.get_obs()
    saved = base._obs_mode, base.obs_mode_struct
    base._obs_mode, base.obs_mode_struct = obs_mode, parse_obs_mode_to_struct(obs_mode)
    try:
        return base.get_obs()
    finally:
        base._obs_mode, base.obs_mode_struct = saved
