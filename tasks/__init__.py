"""ms-imagine tasks. Importing this package registers every env id with ManiSkill / gymnasium.

Add a new task by importing its module here and appending its id to RLBENCH_TASKS (or another list); the tests in
tests/test_tasks.py run over ALL_TASKS.
"""

from .base import ImagineTaskEnv, Keyframe  # noqa: F401
from .phone_on_base import PhoneOnBaseEnv  # noqa: F401
from .stack_wine import StackWineEnv  # noqa: F401
from .pick_part import PickPartEnv  # noqa: F401

RLBENCH_TASKS: list[str] = [
    "PhoneOnBase-v1",
    "StackWine-v1",
]

# The paper's tasks beyond RLBench
OTHER_TASKS: list[str] = [
    "PickPart-v1",
]

ALL_TASKS: list[str] = [*RLBENCH_TASKS, *OTHER_TASKS]
