"""Registering this package's tasks with gymnasium without importing the simulator.

``import ms_imagine`` must register every task (``gym.make("StackWine-v1")`` then works, and so does
``gym.make("ms_imagine:StackWine-v1")``), while ``import ms_imagine.policy`` or the training-set reader must not pull
in SAPIEN, ManiSkill or mplib. So ``import ms_imagine`` registers a gymnasium spec per task whose entry point imports
``ms_imagine.tasks`` on the first ``gym.make`` (the way gymnasium registers its own envs by entry-point strings);
``ms_imagine.tasks`` then registers every task with ManiSkill's ``register_env``, which replaces these specs with
ManiSkill's own (after dropping these, which it tells by their entry point's module). The env ids and time limits are
read from the ``@register_env(...)`` lines of the task files.

The same reading gives each task's literal metadata (``GROUP``, ``SHORT_NAME``, ``PAPER_ORDER``, ``MODELS``,
``PAPER``), so the commands check ``-e``, find a task's shipped models and report the paper's figures in a second,
not after the simulator's import; ms_imagine.tasks.registry checks on import that every class holds what its file
was read to declare.
"""

from __future__ import annotations

import ast
import importlib.util
from dataclasses import dataclass, field
from functools import lru_cache, partial
from pathlib import Path
from typing import Optional

__all__ = ["DeclaredTask", "METADATA", "TASK_GROUPS", "declared_tasks", "register_lazily", "task_ids"]

TASK_GROUPS = ("rlbench", "real-robot", "long-horizon", "articulated", "ablation")


@dataclass(frozen=True)
class DeclaredTask:
    """What a task file declares, read without importing it (the defaults are ImagineTaskEnv's)."""

    env_id: str
    max_episode_steps: Optional[int] = None
    GROUP: str = ""
    SHORT_NAME: str = ""
    PAPER_ORDER: int = 99
    MODELS: Optional[str] = None
    PAPER: dict = field(default_factory=dict)


METADATA = ("GROUP", "SHORT_NAME", "PAPER_ORDER", "MODELS", "PAPER")


def _tasks_dir() -> Path:
    spec = importlib.util.find_spec("ms_imagine.tasks")  # (finds the folder without running its __init__)
    return Path(next(iter(spec.submodule_search_locations)))


def _class_literals(node: ast.ClassDef) -> dict:
    """The metadata names the class body assigns a literal to."""
    out = {}
    for stmt in node.body:
        if isinstance(stmt, ast.Assign) and len(stmt.targets) == 1:
            target = stmt.targets[0]
        elif isinstance(stmt, ast.AnnAssign):
            target = stmt.target
        else:
            continue
        if isinstance(target, ast.Name) and target.id in METADATA and stmt.value is not None:
            try:
                out[target.id] = ast.literal_eval(stmt.value)
            except ValueError:  # not a literal: the registry's check on import names it
                pass
    return out


@lru_cache(maxsize=1)
def declared_tasks() -> dict[str, DeclaredTask]:
    """{env id: DeclaredTask} of every ``@register_env("Id", max_episode_steps=N)`` class in the task files, in the
    paper's table order (PAPER_ORDER, then the id)."""
    out: dict[str, DeclaredTask] = {}
    for path in sorted(_tasks_dir().glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.ClassDef):
                continue
            for deco in node.decorator_list:
                if isinstance(deco, ast.Call) and getattr(deco.func, "id", None) == "register_env" and deco.args:
                    steps = {k.arg: k.value for k in deco.keywords}.get("max_episode_steps")
                    env_id = ast.literal_eval(deco.args[0])
                    out[env_id] = DeclaredTask(env_id, None if steps is None else ast.literal_eval(steps),
                                               **_class_literals(node))
    return dict(sorted(out.items(), key=lambda kv: (kv[1].PAPER_ORDER, kv[0])))


def task_ids(group: str | None = None) -> list[str]:
    """Env ids of this package's tasks (of one group), in the paper's table order; imports no task."""
    if group is not None and group not in TASK_GROUPS:
        raise ValueError(f"unknown task group {group!r}; one of {TASK_GROUPS}")
    return [i for i, t in declared_tasks().items() if group is None or t.GROUP == group]


def _make(env_id: str, **kwargs):
    import ms_imagine.tasks  # noqa: F401 - registers every task with ManiSkill (and replaces the lazy specs)
    from mani_skill.utils.registration import make

    return make(env_id, **kwargs)


def _make_vec(env_id: str, **kwargs):
    import ms_imagine.tasks  # noqa: F401
    from mani_skill.utils.registration import make_vec

    return make_vec(env_id, **kwargs)


def register_lazily() -> None:
    """Register every declared task with gymnasium, as ManiSkill's ``register_env`` would, importing nothing heavy."""
    import gymnasium as gym
    from gymnasium.envs.registration import WrapperSpec

    for env_id, task in declared_tasks().items():
        steps = task.max_episode_steps
        if env_id in gym.registry:
            continue
        gym.register(
            env_id,
            entry_point=partial(_make, env_id=env_id),
            vector_entry_point=partial(_make_vec, env_id=env_id),
            max_episode_steps=steps,
            disable_env_checker=True,
            additional_wrappers=(WrapperSpec("MSTimeLimit", "mani_skill.utils.registration:TimeLimitWrapper",
                                             dict(max_episode_steps=steps)),),
        )

