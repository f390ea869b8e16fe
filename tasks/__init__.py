"""ms-imagine tasks. Importing this package registers every env id with ManiSkill / gymnasium.

Add a new task by importing its module here and appending its id to RLBENCH_TASKS (or another list); the tests in
tests/test_tasks.py run over ALL_TASKS.
"""

from .base import ImagineTaskEnv, Keyframe  # noqa: F401
from .phone_on_base import PhoneOnBaseEnv  # noqa: F401
from .stack_wine import StackWineEnv  # noqa: F401
from .plug_charger_in_power_supply import PlugChargerInPowerSupplyEnv  # noqa: F401
from .put_knife_in_knife_block import PutKnifeInKnifeBlockEnv  # noqa: F401
from .put_plate_in_colored_dish_rack import PutPlateInColoredDishRackEnv  # noqa: F401
from .put_toilet_roll_on_stand import PutToiletRollOnStandEnv  # noqa: F401
from .pick_part import PickPartEnv  # noqa: F401
from .mug_tree import MugTreeEnv  # noqa: F401
from .plug_flower import PlugFlowerEnv  # noqa: F401
from .pour_ball import PourBallEnv  # noqa: F401
from .stack_three_chairs import StackThreeChairsEnv  # noqa: F401
from .open_microwave import OpenMicrowaveEnv  # noqa: F401

RLBENCH_TASKS: list[str] = [
    "PhoneOnBase-v1",
    "StackWine-v1",
    "PlugChargerInPowerSupply-v1",
    "PutKnifeInKnifeBlock-v1",
    "PutPlateInColoredDishRack-v1",
    "PutToiletRollOnStand-v1",
]

# The paper's tasks beyond RLBench
OTHER_TASKS: list[str] = [
    "PickPart-v1",
    "MugTree-v1",
    "PlugFlower-v1",
    "PourBall-v1",
    "StackThreeChairs-v1",
    "OpenMicrowave-v1",
]

ALL_TASKS: list[str] = [*RLBENCH_TASKS, *OTHER_TASKS]
