"""A pass-through env wrapper that logs what the key-frame machinery needs after reset and after every step."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class StepLog(gym.Wrapper):
    """Keeps, per step since the last reset (index 0 = after reset), the world TCP pose (x y z qw qx qy qz) and
    the task's success flag (sub-env 0). The motion planner steps this wrapper like any env."""

    def __init__(self, env):
        super().__init__(env)
        self.tcp_poses: list[np.ndarray] = []
        self.successes: list[bool] = []

    def _log(self, info):
        base = self.env.unwrapped
        self.tcp_poses.append(base.agent.tcp.pose.raw_pose[0].cpu().numpy().astype(float))
        s = info.get("success") if isinstance(info, dict) else None
        self.successes.append(bool(s.reshape(-1)[0]) if s is not None else False)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.tcp_poses, self.successes = [], []
        self._log(info)
        return obs, info

    def step(self, action):
        out = self.env.step(action)
        self._log(out[-1])
        return out

    @property
    def steps(self) -> int:
        return len(self.tcp_poses) - 1
