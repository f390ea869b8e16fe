"""The tasks of this package and the metadata each task file declares (GROUP, SHORT_NAME, PAPER_ORDER, PAPER).

    task_ids()                    every env id, in the paper's table order
    task_ids("rlbench")           one group's
    task_class("StackWine-v1")    the class (its metadata and EXEC_CONFIG are class attributes)
"""

from __future__ import annotations

from mani_skill.utils.registration import REGISTERED_ENVS

from .base import ImagineTaskEnv

__all__ = ["TASK_GROUPS", "task_ids", "task_class", "ALL_TASKS", "RLBENCH_TASKS"]

TASK_GROUPS = ("rlbench", "real-robot", "long-horizon", "articulated", "ablation")


def _classes() -> dict[str, type]:
    found = {i: s.cls for i, s in REGISTERED_ENVS.items() if isinstance(s.cls, type) and issubclass(s.cls, ImagineTaskEnv)}
    for env_id, cls in found.items():
        if cls.GROUP not in TASK_GROUPS:
            raise ValueError(f"{env_id}: GROUP must be one of {TASK_GROUPS}; got {cls.GROUP!r}")
    return dict(sorted(found.items(), key=lambda kv: (kv[1].PAPER_ORDER, kv[0])))


def task_ids(group: str | None = None) -> list[str]:
    """Env ids of this package's tasks (of one group), in the paper's table order."""
    if group is not None and group not in TASK_GROUPS:
        raise ValueError(f"unknown task group {group!r}; one of {TASK_GROUPS}")
    return [i for i, cls in _classes().items() if group is None or cls.GROUP == group]


def task_class(env_id: str) -> type:
    try:
        return _classes()[env_id]
    except KeyError:
        raise KeyError(f"{env_id!r} is not an ms-imagine task; ms-imagine tasks: {', '.join(task_ids())}") from None


ALL_TASKS: list[str] = task_ids()
RLBENCH_TASKS: list[str] = task_ids("rlbench")
