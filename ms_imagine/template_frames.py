"""Frames registered to a template (ImagineConfig.frame_source "template"): a cloud's canonical frame is the rotation
that registers its task's template cloud onto it, so every episode's placement (or object) arrives in nearly the
same canonical pose, where a PCA frame of a partial view swings and flips between episodes.

    templates = FrameTemplates.from_samples(samples, parts=("pa", "pb"))   # the first cloud of each task and part
    frame = templates.frame(xyz - xyz.mean(0), "pa", instruction)         # (3, 3): canonical coords = centred @ frame
    ckpt["templates"] = templates.to_dict()                                # tensors and strings: weights_only-safe

The template of a task is the first training sample's cloud of that part, centred and voxelised; which task a cloud
belongs to is read from the instruction (the task whose training instructions share the most words with it). The
frame follows the cloud: registering the template onto g X gives g times the rotation for X, up to the registration's
accuracy (millimetres on these clouds), so the canonical coordinates are invariant like a PCA frame's. Where a
symmetric template fits in several ways (a disc at any spin, a slab on either face), the way nearest the template's
own pose is taken: the frame then keeps the world's directions, which a symmetric object's demos chose their grasps
in. Where the registration fits less than MIN_FIT of the points (another object, a bad view), the PCA frame is used
instead.
"""

from __future__ import annotations

import functools
import hashlib
from typing import Sequence

import numpy as np
import torch

from ms_imagine.frames import pca_frame

__all__ = ["FrameTemplates", "TEMPLATE_VOXEL", "MIN_FIT", "TIE_FIT", "TEMPLATE_POINTS", "word_overlap"]

TEMPLATE_VOXEL = 0.008  # m: a frame needs degrees, not millimetres; 8 mm voxels make a registration ~0.1-1 s
MIN_FIT = 0.5
TIE_FIT = 0.02  # fits this close are a symmetry's alternatives, not a better and a worse registration
TEMPLATE_POINTS = 2048  # at most this many template points are stored (an evenly strided subset)
RECENT = 8  # registrations kept, by cloud


def word_overlap(a: str, b: str) -> float:
    """Jaccard overlap of the two texts' word sets (1: the same words)."""
    wa, wb = set(a.lower().split()), set(b.lower().split())
    return len(wa & wb) / max(len(wa | wb), 1)


class FrameTemplates:
    """Per-task template clouds and the frames they give (see the module docstring)."""

    def __init__(self, clouds: dict[str, dict[str, np.ndarray]], texts: dict[str, list[str]]) -> None:
        """clouds[part][env_id]: (m, 3) centred template points; texts[env_id]: that task's training instructions."""
        for part, by_env in clouds.items():
            missing = sorted(set(by_env) - set(texts))
            if missing:
                raise ValueError(f"templates of {part!r} for tasks without instructions: {missing}")
        self.clouds = {part: {env: np.asarray(p, dtype=np.float64) for env, p in by_env.items()}
                       for part, by_env in clouds.items()}
        self.texts = {env: list(t) for env, t in texts.items()}
        self._prepared: dict[tuple[str, str], object] = {}
        # the last registrations, by cloud: a policy frames the same observed cloud at the preplace and the place
        self._recent: dict[tuple, tuple[torch.Tensor | None, float]] = {}

    @classmethod
    def from_samples(cls, samples: Sequence, parts: Sequence[str]) -> "FrameTemplates":
        """The first sample of each task (in the given order) gives that task's template of each part ("pa", "pb")."""
        from ms_imagine.geometry import voxel_downsample

        clouds: dict[str, dict[str, np.ndarray]] = {part: {} for part in parts}
        texts: dict[str, list[str]] = {}
        for s in samples:
            texts.setdefault(s.env_id, [])
            if s.instruction not in texts[s.env_id]:
                texts[s.env_id].append(s.instruction)
            for part in parts:
                if s.env_id not in clouds[part]:
                    xyz = torch.from_numpy(np.asarray(getattr(s, part)[:, :3], dtype=np.float64))
                    xyz = voxel_downsample(xyz - xyz.mean(0), TEMPLATE_VOXEL).numpy()
                    stride = max(1, int(np.ceil(len(xyz) / TEMPLATE_POINTS)))
                    clouds[part][s.env_id] = xyz[::stride] - xyz[::stride].mean(0)
        return cls(clouds, texts)

    # --- (de)serialisation ----------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"clouds": {part: {env: torch.from_numpy(p.astype(np.float32)) for env, p in by_env.items()}
                           for part, by_env in self.clouds.items()},
                "texts": self.texts}

    @classmethod
    def from_dict(cls, d: dict) -> "FrameTemplates":
        return cls({part: {env: torch.as_tensor(p).double().numpy() for env, p in by_env.items()}
                    for part, by_env in d["clouds"].items()}, d["texts"])

    # --- frames ---------------------------------------------------------------------------------------------------
    def task_of(self, instruction: str) -> str:
        """The task whose training instructions share the most words with ``instruction`` (the first on a tie)."""
        return max(self.texts, key=lambda env: max(word_overlap(instruction, t) for t in self.texts[env]))

    def _template(self, part: str, env: str):
        from ms_imagine.point_registration import prepare

        if (part, env) not in self._prepared:
            self._prepared[part, env] = prepare(self.clouds[part][env], TEMPLATE_VOXEL)
        return self._prepared[part, env]

    def registered(self, xyz, part: str, instruction: str) -> tuple[torch.Tensor | None, float]:
        """(rotation (3, 3) float64 with rotation @ template ~ xyz, fit); (None, fit) where it fits under MIN_FIT.
        xyz: (n, 3) centred points."""
        if part not in self.clouds:
            raise ValueError(f"no templates of part {part!r}; these have {sorted(self.clouds)}")
        points = np.ascontiguousarray(np.asarray(xyz, dtype=np.float64)[:, :3])
        if len(points) < 10:
            return None, 0.0
        env = self.task_of(instruction)
        key = (part, env, hashlib.sha1(points.tobytes()).hexdigest())
        if key not in self._recent:
            if len(self._recent) >= RECENT:
                self._recent.pop(next(iter(self._recent)))
            self._recent[key] = self._register(points, part, env)
        rotation, fit = self._recent[key]
        return (None if rotation is None else rotation.clone()), fit

    def _register(self, points: np.ndarray, part: str, env: str) -> tuple[torch.Tensor | None, float]:
        from ms_imagine.point_registration import prepare, register

        template, cloud = self._template(part, env), prepare(points, TEMPLATE_VOXEL)
        kw = dict(inlier_dist=1.25 * TEMPLATE_VOXEL, coarse_radius=0.04)
        fit = register(template, cloud, **kw)
        if fit.fit < MIN_FIT:
            return None, fit.fit
        # a symmetric template (a plate's disc, a slab's two faces) fits several turns as well: then the one nearest
        # the template's own pose, so that the frame keeps the world's directions, in which the demos chose grasps
        start = np.eye(4)
        start[:3, 3] = cloud.centroid - template.centroid
        standing = register(template, cloud, starts=[start], refine=1, **kw)
        if standing.fit >= fit.fit - TIE_FIT:
            fit = standing
        return torch.from_numpy(fit.T[:3, :3].copy()), fit.fit

    def frame_of(self, part: str, instruction: str):
        """The frame function preprocess_cloud takes (frame_of=) for clouds of ``part`` under ``instruction``; None
        for a part these templates do not frame (a pick model's canonical gripper)."""
        if part not in self.clouds:
            return None
        return functools.partial(self.frame, part=part, instruction=instruction)

    def frame(self, xyz, part: str, instruction: str) -> torch.Tensor:
        """(3, 3) float32 frame of the centred (n, 3) points xyz: the template's registration, else the PCA frame."""
        rotation, _ = self.registered(xyz, part, instruction)
        if rotation is None:
            rotation = pca_frame(torch.as_tensor(np.asarray(xyz, dtype=np.float64))[None, :, :3])[1][0]
        return rotation.float()
