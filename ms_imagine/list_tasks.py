"""`ms-imagine tasks`: print every env id this package registers with ManiSkill, one per line."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Optional

from ms_imagine.usage import choice, run


@dataclass
class Args:
    group: Optional[str] = None
    """only this group's tasks: rlbench, real-robot, long-horizon, articulated or ablation"""
    verbose: bool = False
    """also print each task's group, the paper's name, its class and max_episode_steps"""


def registered_env_ids(group: Optional[str] = None) -> list[str]:
    """Env ids of this package's tasks (of one group), in the paper's table order, read from the task files without
    importing them (importing ms_imagine.tasks registers them, and checks that they are these)."""
    from ms_imagine.registration import task_ids

    return task_ids(group)


def main(args: Args) -> int:
    from ms_imagine.registration import TASK_GROUPS

    if args.group is not None:
        choice("--group", args.group, TASK_GROUPS, "task group")
    from mani_skill.utils.registration import REGISTERED_ENVS

    from ms_imagine.tasks.registry import task_class

    for env_id in registered_env_ids(args.group):
        if args.verbose:
            cls = task_class(env_id)
            print(f"{env_id}\t{cls.GROUP}\t{cls.SHORT_NAME}\t{cls.__module__}.{cls.__name__}\t"
                  f"max_episode_steps={REGISTERED_ENVS[env_id].max_episode_steps}")
        else:
            print(env_id)
    return 0


if __name__ == "__main__":
    sys.exit(run(Args, main))
