"""`--policy pose`: the direct relative-pose baseline (RPDiff-style; ms_imagine.policy.pose), the Imagination
Policy's encoders and budget with a flow on the object's pose instead of on points. Trained by `ms-imagine train
--predicts pose`; default: each task's shipped pose models (ms_imagine/checkpoints/MODELS_pose)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from .imagine import ModelPolicy, model_files

__all__ = ["PoseOptions", "PosePolicy"]


@dataclass
class PoseOptions:
    checkpoint: Optional[str] = None
    """folder holding the pick and place pose models (pick.pt / place.pt, or training folders pick/ and place/);
    default: each task's shipped pose models"""
    flow_steps: Optional[int] = None
    """Euler steps per generation (default: the checkpoints' config)"""
    candidates: int = 8
    """generations per key-frame (one batch): the consensus one is executed, the others tried where it cannot be
    planned"""
    reobserve: bool = False
    """render again after the grasp and plan the place from the object as held"""


class PosePolicy(ModelPolicy):
    """The direct relative-pose baseline (see the module docstring)."""

    name = "pose"
    Options = PoseOptions
    paper_row = "rpdiff"

    @classmethod
    def resolve(cls, options: PoseOptions, env_id: str) -> PoseOptions:
        folder, steps = cls.resolve_models(options, env_id)
        return dataclasses.replace(options, checkpoint=folder, flow_steps=steps)

    @classmethod
    def files(cls, options: PoseOptions) -> list[Path]:
        return model_files(options.checkpoint)

    @classmethod
    def label(cls, options: PoseOptions) -> str:
        return "pose+reobserve" if options.reobserve else "pose"

    @classmethod
    def title(cls, options: PoseOptions) -> str:
        return "direct relative pose" + (", re-observed" if options.reobserve else "") + " (ms-imagine)"

    @classmethod
    def create(cls, options: PoseOptions, env_id: str, seed: int) -> "PosePolicy":
        from .loading import load_policy

        return cls(load_policy(options.checkpoint, seed, options.flow_steps, "none", "pose", required=False), options)
