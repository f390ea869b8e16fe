"""ms-imagine: the Imagination Policy for ManiSkill 3.

Importing this package registers every task with gymnasium (the simulator is imported on the first ``gym.make``;
see ms_imagine.registration), so ``import ms_imagine.policy`` stays free of SAPIEN, ManiSkill and mplib.
"""

from ms_imagine.registration import register_lazily as _register_lazily

_register_lazily()
