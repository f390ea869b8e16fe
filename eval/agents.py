"""Key-frame agents for the ManiSkill evaluation loop.

An agent runs one episode on an env that was just reset: it decides the key-frame TCP poses and executes them with
the shared motion-planned executor (ms_imagine.planning). The evaluation loop only calls `agent.run_episode(env)`.

- `ExpertAgent`: the ground-truth key-frame poses of the task (the paper's "Key-Frame Expert" upper bound).
- `ImagineAgent`: the Imagination Policy. It renders the cameras once at the first frame, segments P_a and P_b
  with the task's roles, asks the pick generator for the grasp and the place generator for preplace and place.
  With `reobserve=True` it renders again after the lift and plans the place from the object as held.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Protocol

import numpy as np

from ms_imagine.geometry import matrix_to_pose, pose_to_matrix
from ms_imagine.planning import ExecConfig, ExecResult, execute_keyframes


@dataclass
class AgentResult:
    exec: ExecResult
    """what the executor did (failed_stage, key-frame steps)"""
    imaginations: list = field(default_factory=list)
    """the policy's predictions (ms_imagine.policy.Imagination), for pictures"""
    error: Optional[str] = None
    """an exception that ended the episode early"""


class KeyframeAgent(Protocol):
    name: str

    def run_episode(self, env) -> AgentResult: ...


def _exec_config(env) -> Optional[ExecConfig]:
    from ms_imagine.experts import EXPERT_CONFIGS

    spec = env.unwrapped.spec
    return EXPERT_CONFIGS.get(spec.id if spec is not None else "", None)


class ExpertAgent:
    """Ground-truth key-frame poses from the simulator state, through the same execution as the policy."""

    name = "expert"

    def run_episode(self, env) -> AgentResult:
        base = env.unwrapped
        pick = base.keyframe_tcp_poses()["pick"]
        res = execute_keyframes(env, pick, lambda: base.keyframe_tcp_poses()["preplace"],
                                lambda: base.keyframe_tcp_poses()["place"], _exec_config(env))
        return AgentResult(res)


class ImagineAgent:
    """The Imagination Policy acting through the key-frame executor."""

    name = "imagine"

    def __init__(self, policy, steps: Optional[int] = None, reobserve: bool = False, cameras=None):
        self.policy = policy
        self.steps = steps
        self.reobserve = reobserve
        self.cameras = cameras

    def _clouds(self, env) -> dict:
        from ms_imagine.perception import observe, segment_roles

        return segment_roles(observe(env, "pointcloud"), env, 0)

    def run_episode(self, env) -> AgentResult:
        base = env.unwrapped
        # per-step language, as in the authors' data: "pick up the wine by the neck", "place the wine on the rack"
        text = {k.kind: k.instruction for k in base.keyframes(0)}
        clouds = self._clouds(env)  # the only render before the grasp
        imaginations = []
        after_lift: dict = {}
        grasp = self.policy.predict_pick(clouds["b"], text["pick"], steps=self.steps)
        imaginations.append(grasp)
        pick_pose = grasp.pose

        predicted: dict = {}

        def place_pose(stage: str):
            def compute():
                # the executor may ask again (a corrective move); without new observations a second generation
                # would only resample the noise, so each stage is generated once
                if stage in predicted:
                    return predicted[stage]
                if self.reobserve:
                    if not after_lift:  # one render serves preplace and place
                        after_lift["clouds"] = self._clouds(env)
                        after_lift["tcp"] = pose_to_matrix(base.agent.tcp.pose)[0].numpy().astype(np.float64)
                    now = after_lift["clouds"]
                    im = self.policy.predict_place(now["a"], now["b"], text[stage], after_lift["tcp"], stage=stage,
                                                   steps=self.steps)
                else:
                    # object observed where it lay: the grasp pose is the TCP that holds it there
                    im = self.policy.predict_place(clouds["a"], clouds["b"], text[stage], pick_pose, stage=stage,
                                                   steps=self.steps)
                imaginations.append(im)
                predicted[stage] = matrix_to_pose(im.pose)
                return predicted[stage]

            return compute

        res = execute_keyframes(env, matrix_to_pose(pick_pose), place_pose("preplace"), place_pose("place"),
                                _exec_config(env))
        return AgentResult(res, imaginations)
