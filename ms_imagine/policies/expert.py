"""`--policy expert`: the key-frame expert, the ground-truth key-frame poses read from the simulator (the paper's
"Key-Frame Expert" upper bound), executed as the demos were recorded (ms_imagine.execution.runner).

With ``--aim-error-mm`` / ``--aim-error-deg`` it aims its preplace and place that far off, in a direction drawn from
the episode's seed: how precise a policy must be on a task."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ms_imagine.usage import UsageError, at_least

from .base import EpisodePolicy, EpisodeResult

__all__ = ["ExpertOptions", "ExpertPolicy"]


@dataclass
class ExpertOptions:
    aim_error_mm: float = 0.0
    """move the preplace and place goals of the held object this far (mm), in a random direction per episode"""
    aim_error_deg: float = 0.0
    """turn them this far (deg) about the object's origin, about a random axis per episode"""


class ExpertPolicy(EpisodePolicy):
    """The key-frame expert (see the module docstring)."""

    name = "expert"
    paper_row = "expert"
    Options = ExpertOptions

    def __init__(self, options: ExpertOptions):
        self.options = options
        self.rng = np.random.default_rng(0)

    @classmethod
    def resolve(cls, options: ExpertOptions, env_id: str) -> ExpertOptions:
        for flag, value, top in (("--aim-error-mm", options.aim_error_mm, 1000.0),
                                 ("--aim-error-deg", options.aim_error_deg, 180.0)):
            at_least(flag, value, 0)
            if value > top:
                raise UsageError(f"{flag} must be <= {top:g}; got {value}")
        return options

    @staticmethod
    def _aimed(options: ExpertOptions) -> bool:
        return bool(options.aim_error_mm or options.aim_error_deg)

    @classmethod
    def label(cls, options) -> str:
        return f"expert+aim{options.aim_error_mm:g}mm{options.aim_error_deg:g}deg" if cls._aimed(options) else "expert"

    @classmethod
    def title(cls, options) -> str:
        if cls._aimed(options):
            return (f"key-frame expert, aimed {options.aim_error_mm:g} mm / {options.aim_error_deg:g} deg off "
                    "(ms-imagine)")
        return "key-frame expert (ms-imagine)"

    @classmethod
    def create(cls, options: ExpertOptions, env_id: str, seed: int) -> "ExpertPolicy":
        return cls(options)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def aim(self):
        """The episode's aim error: a sapien.Pose in the object's frame (None without one)."""
        import sapien
        from transforms3d.quaternions import axangle2quat

        if not self._aimed(self.options):
            return None
        shift, axis = self.rng.normal(size=3), self.rng.normal(size=3)
        shift *= self.options.aim_error_mm * 1e-3 / np.linalg.norm(shift)
        return sapien.Pose(shift, axangle2quat(axis / np.linalg.norm(axis), np.deg2rad(self.options.aim_error_deg)))

    def run_episode(self, env) -> EpisodeResult:
        from ms_imagine.execution.runner import expert_episode

        return EpisodeResult(expert_episode(env, aim=self.aim()))
