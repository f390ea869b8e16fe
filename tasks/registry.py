"""The tasks of this package and the metadata each task file declares (GROUP, SHORT_NAME, PAPER_ORDER, PAPER).

    task_ids()                    every env id, in the paper's table order
    task_ids("rlbench")           one group's
    task_class("StackWine-v1")    the class (its metadata and EXEC_CONFIG are class attributes)
"""

from __future__ import annotations

from mani_skill.utils.registration import REGISTERED_ENVS

from ms_imagine.registration import METADATA, TASK_GROUPS, declared_tasks, task_ids

from .base import ImagineTaskEnv

__all__ = ["TASK_GROUPS", "task_ids", "task_class", "ALL_TASKS", "RLBENCH_TASKS"]


def _classes() -> dict[str, type]:
    found = {i: s.cls for i, s in REGISTERED_ENVS.items() if isinstance(s.cls, type)
             and issubclass(s.cls, ImagineTaskEnv) and s.cls.__module__.startswith(f"{__package__}.")}
    for env_id, cls in found.items():
        if cls.GROUP not in TASK_GROUPS:
            raise ValueError(f"{env_id}: GROUP must be one of {TASK_GROUPS}; got {cls.GROUP!r}")
    return found


def _check_declared(classes: dict[str, type]) -> None:
    """task_ids() and the commands' checks read the task files without importing them (ms_imagine.registration):
    every class must hold what its file was read to declare, so a metadata value the reader cannot see (not a literal
    in the class body) fails here, not in a command."""
    declared = declared_tasks()
    if set(declared) != set(classes):
        raise ValueError(f"the task files declare {sorted(declared)} but {sorted(classes)} registered")
    for env_id, cls in classes.items():
        for name in METADATA:
            if getattr(declared[env_id], name) != getattr(cls, name):
                raise ValueError(f"{env_id}: {name} is {getattr(cls, name)!r}, but its file was read to declare "
                                 f"{getattr(declared[env_id], name)!r}: assign it a literal in the class body")


_CLASSES = _classes()
_check_declared(_CLASSES)


def task_class(env_id: str) -> type:
    try:
        return _CLASSES[env_id]
    except KeyError:
        raise KeyError(f"{env_id!r} is not an ms-imagine task; ms-imagine tasks: {', '.join(task_ids())}") from None


ALL_TASKS: list[str] = task_ids()
RLBENCH_TASKS: list[str] = task_ids("rlbench")
