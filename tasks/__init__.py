"""ms-imagine tasks. Importing this package registers every task with ManiSkill and gymnasium.

A task is one file in this folder, named after its env id, that declares its metadata and execution options as class
attributes (see base.py). This package imports every module in the folder, so adding a task is adding its file;
``ms_imagine.tasks.registry`` lists the tasks and their metadata for the CLI, the benchmarks and the tests.
"""

import importlib as _importlib
import pkgutil as _pkgutil


def _drop_lazy_specs() -> None:
    """Remove the specs ``import ms_imagine`` registered for this package's tasks (ms_imagine.registration: their
    entry point imports this package) before ManiSkill registers the real ones: gymnasium would warn of an
    override. They are told by their entry point's module, so this package does not import that one."""
    import gymnasium as gym

    for env_id, spec in list(gym.registry.items()):
        if getattr(getattr(spec.entry_point, "func", None), "__module__", None) == "ms_imagine.registration":
            gym.registry.pop(env_id)


_drop_lazy_specs()

from .base import ImagineTaskEnv, Keyframe  # noqa: E402, F401


def _quiet_known_notices() -> None:
    """ManiSkill logs that it "is not installed with git" whenever a recorder asks for its commit (a pip install
    never is); nothing to act on, so this package's commands do not show it."""
    import logging

    from mani_skill.utils.logging_utils import logger

    class _Drop(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            return "not installed with git" not in record.getMessage()

    logger.addFilter(_Drop())


_quiet_known_notices()

for _module in _pkgutil.iter_modules(__path__):
    if _module.name != "registry":  # (last: it lists what the others registered)
        _importlib.import_module(f"{__name__}.{_module.name}")

from .registry import ALL_TASKS, RLBENCH_TASKS, TASK_GROUPS, task_class, task_ids  # noqa: E402, F401
