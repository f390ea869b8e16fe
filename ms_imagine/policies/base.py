"""The policy interface: what `ms-imagine eval` runs, for this package's policies and for other projects' alike.

A policy is a class with a ``name``, its own ``Options`` (a dataclass: eval's flags for it, and nothing else), and
a way to be built for one task and one run. It is one of two kinds:

- a :class:`KeyframePolicy` sees the scene as segmented point clouds and answers with key-frames: the grasp
  (``predict_pick``) and, for the object as held, the preplace and place poses (``predict_place``). Eval's agent
  (``ms_imagine.eval.agents.KeyframeAgent``) observes, calls it, and hands the poses to the one executor that also
  runs the expert: it plans each key-frame with mplib, and where a pose cannot be planned it tries the
  prediction's ``alternatives`` in order (a grasp first also with its 180-degree twin about the approach axis).
- an :class:`EpisodePolicy` runs a whole episode itself (the key-frame expert reads the simulator's state).

    class MyPolicy(KeyframePolicy):
        name = "mine"

        def predict_pick(self, P_b, instruction):
            return Keyframe("pick", pose=grasp_tcp_pose)                        # (4, 4) world TCP pose
        def predict_place(self, P_a, P_b, instruction, tcp, stage):
            return Keyframe(stage, pose=motion @ tcp, motion=motion)           # the held object's world motion

    ms-imagine eval -e PhoneOnBase-v1 --policy path/to/mine.py:MyPolicy -n 5

Clouds are (n, 6) world xyz + rgb in [0, 1] float arrays: P_b the object to pick, P_a the placement. A policy is
built for one task and run (``create(options, env_id, seed)``, the run's policy seed) and may serve many of its
episodes, in any order and in any process. So before each episode eval calls ``reset(seed)`` with a seed of that
episode alone (``episode_policy_seed``): a policy whose randomness is drawn from it plays an episode the same wherever
and whenever it runs, which parallel and resumed evaluations rely on.
"""

from __future__ import annotations

import dataclasses
import os
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Optional

import numpy as np

__all__ = ["Keyframe", "NoOptions", "EvalPolicy", "KeyframePolicy", "EpisodePolicy", "EpisodeResult", "options_record",
           "recorded_path", "episode_policy_seed"]


def episode_policy_seed(run_seed: int, env_seed: int) -> int:
    """The seed a policy is reset with for the episode of env seed ``env_seed`` in the run of policy seed
    ``run_seed``: a function of the two alone (numpy's SeedSequence mixes them), in [0, 2**32)."""
    return int(np.random.SeedSequence([int(run_seed), int(env_seed)]).generate_state(1)[0])


def _identity() -> np.ndarray:
    return np.eye(4)


@dataclass
class Keyframe:
    """One key-frame decision.

    kind: "pick", "preplace" or "place". pose: (4, 4) world TCP pose to go to. motion: (4, 4) world rigid motion of
    the held object that ``pose`` makes (place stages; the identity for a pick). alternatives: the next-best
    decisions, best first, which the executor tries where this one cannot be planned. extra: anything else; a pick
    may carry ``extra["settle"]``, (4, 4) in the TCP frame: how the object settles in the hand as the fingers close
    (the agent's ``grasp_settle`` applies it to the place); a place or preplace ``extra["fallbacks"]``, n: its last n
    alternatives are fallbacks, which the agent does not count when it ranks the grasps by whether their preplace can
    be reached.
    """

    kind: str
    pose: np.ndarray
    motion: np.ndarray = field(default_factory=_identity)
    alternatives: list["Keyframe"] = field(default_factory=list, kw_only=True)
    seconds: float = field(default=0.0, kw_only=True)
    """wall time of the decision"""
    extra: dict = field(default_factory=dict, kw_only=True)


@dataclass
class NoOptions:
    """A policy without options."""


@dataclass
class EpisodeResult:
    """What an episode did: the executor's record, and the policy's predictions (pictures are drawn from those that
    carry an imagined cloud)."""

    exec: Any
    """ms_imagine.execution.config.ExecResult"""
    predictions: list = field(default_factory=list)


class EvalPolicy(ABC):
    """What every policy has (see the module docstring); subclass KeyframePolicy or EpisodePolicy."""

    name: ClassVar[str] = ""
    """the registry's name (``--policy NAME``); a policy loaded as MODULE:CLASS may leave it empty"""
    Options: ClassVar[type] = NoOptions
    """a dataclass of the policy's options; each field is an eval flag (``--field-name``), its docstring the help"""
    paper_row: ClassVar[Optional[str]] = None
    """the row of the paper's tables this policy is compared with (ms_imagine.eval.paper), if any"""

    @classmethod
    def resolve(cls, options, env_id: str):
        """``options`` with every per-task default decided (no "auto" left), for ``env_id``; a user mistake is a
        ms_imagine.usage.UsageError, raised before any work. Called once per task, before anything is built."""
        return options

    @classmethod
    def files(cls, options) -> list[Path]:
        """The files a policy with these (resolved) options reads: eval refuses to write over them and records
        their sha256."""
        return []

    @classmethod
    def label(cls, options) -> str:
        """A short label of the policy with these options: report's row key ("imagine+demos")."""
        return cls.name or cls.__name__

    @classmethod
    def title(cls, options) -> str:
        """What the report's tables call the policy with these options (default: its label)."""
        return cls.label(options)

    @classmethod
    def create(cls, options, env_id: str, seed: int) -> "EvalPolicy":
        """The policy for one task and one run (``seed``: the run's policy seed)."""
        return cls()

    def reset(self, seed: int) -> None:
        """Called before each episode with that episode's seed (see the module docstring); reseed any random draws
        here. The default does nothing (a deterministic policy)."""

    def warnings(self, env) -> list[str]:
        """Warnings about running on this task (env just reset), e.g. a model not trained on it."""
        return []

    def demo_count(self, env_id: str) -> Optional[int]:
        """How many demos of ``env_id`` this policy learned from or registers to; None where that does not apply."""
        return None


class KeyframePolicy(EvalPolicy):
    """Segmented clouds in, key-frames out (see the module docstring)."""

    kinds: tuple[str, ...] = ("pick", "place")
    """the key-frames it decides ("pick", "place": place covers preplace)"""
    reobserve: bool = False
    """render again after the lift and predict the place from the object as held"""
    grasp_settle: bool = False
    """plan the place for the object settled in the hand as the pick's extra["settle"] says"""

    @abstractmethod
    def predict_pick(self, P_b: np.ndarray, instruction: str) -> Keyframe:
        """The grasp of the object P_b (n, 6): a world TCP pose."""

    @abstractmethod
    def predict_place(self, P_a: np.ndarray, P_b: np.ndarray, instruction: str, tcp: np.ndarray,
                      stage: str) -> Keyframe:
        """The TCP pose (stage "preplace", then "place") that moves the held object P_b to its goal by the placement
        P_a; tcp: (4, 4) world TCP pose holding the object as P_b shows it."""


class EpisodePolicy(EvalPolicy):
    """A policy that runs the episode itself (on an env just reset by the evaluation loop)."""

    @abstractmethod
    def run_episode(self, env) -> EpisodeResult:
        ...


_PACKAGE_DIR = Path(__file__).resolve().parent.parent  # the ms_imagine folder: its checkpoints ship the models


def recorded_path(path: str | os.PathLike) -> str:
    """A path as a result JSON records it: a file or folder of this package (its shipped models and demos) from the
    package's folder on ("ms_imagine/checkpoints/rlbench"), so that a JSON names no machine's folders and two
    machines' JSONs of the shipped models agree; any other path as given."""
    if os.path.isabs(path):
        try:
            return str(Path(_PACKAGE_DIR.name) / Path(path).resolve().relative_to(_PACKAGE_DIR))
        except ValueError:
            pass
    return str(path)


def options_record(options) -> dict:
    """The options as JSON values (paths as strings: recorded_path for absolute ones)."""
    out = {}
    for f in dataclasses.fields(options):
        v = getattr(options, f.name)
        if isinstance(v, (str, Path)) and os.path.isabs(v):
            v = recorded_path(v)
        out[f.name] = str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v
    return out
