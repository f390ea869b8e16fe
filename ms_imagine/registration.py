"""Registering this package's tasks with gymnasium without importing the simulator.

``import ms_imagine`` must register every task (``gym.make("StackWine-v1")`` then works, and so does
``gym.make("ms_imagine:StackWine-v1")``), while ``import ms_imagine.policy`` or the training-set reader must not pull
in SAPIEN, ManiSkill or mplib. So ``import ms_imagine`` registers a gymnasium spec per task whose entry point imports
``ms_imagine.tasks`` on the first ``gym.make`` (the way gymnasium registers its own envs by entry-point strings);
``ms_imagine.tasks`` then registers every task with ManiSkill's ``register_env``, which replaces these specs with
ManiSkill's own (after dropping these, which it tells by their entry point's module). The env ids and time limits are read from the
``@register_env(...)`` lines of the task files.
"""

from __future__ import annotations

import ast
import importlib.util
from functools import partial
from pathlib import Path

__all__ = ["declared_tasks", "register_lazily"]


def _tasks_dir() -> Path:
    spec = importlib.util.find_spec("ms_imagine.tasks")  # (finds the folder without running its __init__)
    return Path(next(iter(spec.submodule_search_locations)))


def declared_tasks() -> dict[str, int | None]:
    """{env id: max_episode_steps} of every ``@register_env("Id", max_episode_steps=N)`` in the task files."""
    out: dict[str, int | None] = {}
    for path in sorted(_tasks_dir().glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.ClassDef):
                continue
            for deco in node.decorator_list:
                if isinstance(deco, ast.Call) and getattr(deco.func, "id", None) == "register_env" and deco.args:
                    steps = {k.arg: k.value for k in deco.keywords}.get("max_episode_steps")
                    out[ast.literal_eval(deco.args[0])] = None if steps is None else ast.literal_eval(steps)
    return out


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

    for env_id, steps in declared_tasks().items():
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

