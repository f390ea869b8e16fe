"""`--policy expert`: the key-frame expert, the ground-truth key-frame poses read from the simulator (the paper's
"Key-Frame Expert" upper bound), executed as the demos were recorded (ms_imagine.execution.runner)."""

from __future__ import annotations

from .base import EpisodePolicy, EpisodeResult

__all__ = ["ExpertPolicy"]


class ExpertPolicy(EpisodePolicy):
    """The key-frame expert (see the module docstring); no options."""

    name = "expert"
    paper_row = "expert"

    @classmethod
    def title(cls, options) -> str:
        return "key-frame expert (ms-imagine)"

    def run_episode(self, env) -> EpisodeResult:
        from ms_imagine.execution.runner import expert_episode

        return EpisodeResult(expert_episode(env))
