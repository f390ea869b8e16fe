"""ManiSkill's own trajectory replay, with this package's tasks registered.

`python -m ms_imagine.demos.replay <flags of mani_skill.trajectory.replay_trajectory>`, e.g.
    python -m ms_imagine.demos.replay --traj-path demos/StackWine-v1/motionplanning/trajectory.h5 \
        -o pointcloud -c pd_ee_delta_pose --save-traj

ManiSkill's CLI only imports mani_skill.envs, so third-party env ids are unknown to it; importing ms_imagine first
registers ours, then its parser and main run unchanged.
"""

from __future__ import annotations

import sys

import ms_imagine  # noqa: F401  (registers the tasks)
from mani_skill.trajectory import replay_trajectory


def main(argv: list[str] | None = None) -> None:
    replay_trajectory.main(replay_trajectory.parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
