"""`ms-imagine tasks`: print every env id this package registers with ManiSkill, one per line."""

from __future__ import annotations

from dataclasses import dataclass

import tyro


@dataclass
class Args:
    verbose: bool = False
    """also print each task's class and max_episode_steps"""


def registered_env_ids() -> list[str]:
    """Env ids whose class lives in ms_imagine (importing ms_imagine registers them)."""
    import ms_imagine  # noqa: F401
    from mani_skill.utils.registration import REGISTERED_ENVS

    return sorted(i for i, spec in REGISTERED_ENVS.items() if spec.cls.__module__.startswith("ms_imagine."))


def main(args: Args) -> None:
    from mani_skill.utils.registration import REGISTERED_ENVS

    for env_id in registered_env_ids():
        if args.verbose:
            spec = REGISTERED_ENVS[env_id]
            print(f"{env_id}\t{spec.cls.__module__}.{spec.cls.__name__}\tmax_episode_steps={spec.max_episode_steps}")
        else:
            print(env_id)


if __name__ == "__main__":
    main(tyro.cli(Args))
