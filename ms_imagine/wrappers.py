"""Env wrappers: a pass-through log of what the key-frame machinery needs after every step, and a video recorder
that renders only every k-th step."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from mani_skill.utils.wrappers import RecordEpisode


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


class SparseVideoRecorder(RecordEpisode):
    """ManiSkill's RecordEpisode (videos only, same file names and flushing) rendering every ``every``-th step.

    On lavapipe a 512 px render costs ~10x a control step, so a video of every step dominates an evaluation
    episode. Frames between renders are placeholders dropped at flush, and the fps is divided by ``every``, so the
    video keeps real time."""

    def __init__(self, env, output_dir: str, every: int = 2, video_fps: int = 30, **kwargs):
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        super().__init__(env, output_dir, save_trajectory=False, save_video=True, info_on_video=False,
                         video_fps=max(1, round(video_fps / every)), **kwargs)
        self.every = every
        self._name = self._next_name = None

    def name_next_episode(self, name: str) -> None:
        """The file name (without .mp4) of the episode the next reset starts (default: ManiSkill's counter)."""
        self._next_name = name

    def reset(self, *args, **kwargs):
        out = super().reset(*args, **kwargs)  # (this flushes the episode before, under its own name)
        self._name, self._next_name = self._next_name, None
        return out

    def capture_image(self, infos=None):
        if len(self.render_images) % self.every == 0:
            return super().capture_image(infos)
        return self.render_images[-1]  # placeholder: dropped in flush_video

    def flush_video(self, name=None, *args, **kwargs):
        self.render_images = self.render_images[:: self.every]
        return super().flush_video(name if name is not None else self._name, *args, **kwargs)
