"""`--policy match`: the training-free match policy (ms_imagine.policy.match): the observed clouds registered to
the demos of a training set, the best-registered demo's key-frame reused. Default demo set: the one shipped beside
the task's models (demos.h5), as the refinement of `--policy imagine` uses."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np

from ms_imagine.usage import UsageError, at_least

from .base import Keyframe, KeyframePolicy
from .loading import SHORTLIST, task_defaults

__all__ = ["MatchOptions", "MatchPolicyRun"]


@dataclass
class MatchOptions:
    demos: Optional[str] = None
    """the training set (`ms-imagine demos convert`) whose demos it registers to (default: the task's shipped demo
    set, demos.h5 beside its shipped models)"""
    candidates: int = 8
    """matches per key-frame: the best one is executed, the others tried where it cannot be planned"""
    shortlist: int = SHORTLIST
    """register only the K demos (of the key-frame's kind and text) whose clouds' shapes are nearest the observed
    ones (their distributions of point distances), so a decision costs K registrations however many demos there are;
    0: every demo"""
    grasp_settle: Literal["auto", "on", "off"] = "auto"
    """on: plan the place for the object settled in the hand as the grasp's demo's object did when its fingers
    closed (where the candidates' demos settled differently, one render after the lift tells which way); off: for
    the object held rigidly as it lay; auto: on for the tasks whose objects turn in the hand (the task's
    GRASP_SETTLES) where the demo set records how its grasps settled"""


class MatchPolicyRun(KeyframePolicy):
    """The match policy (see the module docstring)."""

    name = "match"
    Options = MatchOptions

    def __init__(self, demos, options: MatchOptions):
        self.demos, self.options = demos, options
        self.grasp_settle = options.grasp_settle == "on"

    @classmethod
    def resolve(cls, options: MatchOptions, env_id: str) -> MatchOptions:
        from .loading import SHIPPED_DEMOS, check_demos_cover, demo_policy, shipped_models

        at_least("--candidates", options.candidates, 1)
        at_least("--shortlist", options.shortlist, 0)
        demos = options.demos
        if demos is None:
            folder = shipped_models(env_id)
            shipped = folder / SHIPPED_DEMOS if folder is not None else None
            if shipped is None or not shipped.is_file():
                raise UsageError(f"--policy match needs --demos (a training set from `ms-imagine demos convert`): "
                                 f"{env_id} ships no demo set")
            demos = str(shipped)
        demo_set = demo_policy("--demos", demos)
        check_demos_cover("--demos", demos, demo_set, [env_id])
        return dataclasses.replace(options, demos=demos, **task_defaults(options, env_id, demo_set))

    @classmethod
    def files(cls, options: MatchOptions) -> list[Path]:
        return [Path(options.demos)]

    @classmethod
    def label(cls, options: MatchOptions) -> str:
        return "match"  # (the settled grasp, a task's own default, is in the JSON's options)

    @classmethod
    def title(cls, options: MatchOptions) -> str:
        return "match policy (ms-imagine)"

    @classmethod
    def create(cls, options: MatchOptions, env_id: str, seed: int) -> "MatchPolicyRun":
        from .loading import demo_policy

        demos = demo_policy("--demos", options.demos)
        # (deterministic: the seed has no use; options not resolved for env_id: its own defaults)
        return cls(demos, dataclasses.replace(options, **task_defaults(options, env_id, demos)))

    def predict_pick(self, P_b, instruction: str) -> Keyframe:
        return self.demos.predict_pick(P_b, instruction, candidates=self.options.candidates,
                                       shortlist=self.options.shortlist)

    def predict_place(self, P_a, P_b, instruction: str, tcp: np.ndarray, stage: str) -> Keyframe:
        return self.demos.predict_place(P_a, P_b, instruction, tcp, stage=stage, candidates=self.options.candidates,
                                        shortlist=self.options.shortlist)

    def warnings(self, env) -> list[str]:
        from .loading import settling_warnings

        return settling_warnings(self.demos, env.unwrapped.spec.id) if self.grasp_settle else []

    def demo_count(self, env_id: str) -> Optional[int]:
        from ms_imagine.dataset import demos_of_task

        return demos_of_task(self.demos.info["pick"].get("data_summary"), env_id)
