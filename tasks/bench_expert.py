"""Benchmark the key-frame experts: success rate and wall time per episode over a range of seeds.

    python -m ms_imagine.tasks.bench_expert -e PhoneOnBase-v1 StackWine-v1 -n 50
"""

from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Annotated, Optional

import tyro


@dataclass
class Args:
    env_ids: Annotated[list[str], tyro.conf.arg(aliases=["-e"])] = field(default_factory=list)
    """env ids to benchmark (default: every id in ms_imagine.tasks.ALL_TASKS)"""
    num_seeds: Annotated[int, tyro.conf.arg(aliases=["-n"])] = 50
    """episodes per task, seeds seed_start .. seed_start + num_seeds - 1"""
    seed_start: int = 0
    """first seed"""
    output: Optional[str] = None
    """write the summary (and per-episode results) as JSON here"""
    verbose: bool = False
    """print every episode"""


def bench(env_id: str, seeds: list[int], verbose: bool = False) -> dict:
    import gymnasium as gym

    from ms_imagine.experts import get_expert

    env = gym.make(env_id, obs_mode="none", control_mode="pd_joint_pos")
    solve = get_expert(env_id)
    episodes = []
    for seed in seeds:
        t0 = time.perf_counter()
        res = solve(env, seed=seed)
        dt = time.perf_counter() - t0
        episodes.append(dict(seed=seed, success=res.success, failed_stage=res.failed_stage, steps=res.elapsed_steps,
                             time_s=dt, keyframe_steps=res.keyframe_steps))
        if verbose:
            progress = {k: v for k, v in res.info.items() if k not in ("elapsed_steps", "success")}
            print(f"{env_id} seed {seed}: success={res.success} failed_stage={res.failed_stage} "
                  f"steps={res.elapsed_steps} {dt:.2f}s {progress}", flush=True)
    env.close()
    n = len(episodes)
    fails = Counter(e["failed_stage"] or ("executed" if not e["success"] else "ok") for e in episodes)
    return dict(
        env_id=env_id,
        num_episodes=n,
        success_rate=sum(e["success"] for e in episodes) / n,
        mean_time_s=sum(e["time_s"] for e in episodes) / n,
        mean_steps=sum(e["steps"] for e in episodes) / n,
        outcomes=dict(fails),
        failed_seeds=[e["seed"] for e in episodes if not e["success"]],
        episodes=episodes,
    )


def main(args: Args) -> int:
    import ms_imagine  # noqa: F401
    from ms_imagine.tasks import ALL_TASKS

    env_ids = args.env_ids or list(ALL_TASKS)
    seeds = list(range(args.seed_start, args.seed_start + args.num_seeds))
    results = []
    for eid in env_ids:
        r = bench(eid, seeds, args.verbose)
        results.append(r)
        print(f"{eid}: success {r['success_rate']:.4f} ({round(r['success_rate'] * r['num_episodes'])}/"
              f"{r['num_episodes']}), mean episode {r['mean_time_s']:.2f} s, {r['mean_steps']:.0f} steps, "
              f"outcomes {r['outcomes']}, failed seeds {r['failed_seeds']}", flush=True)
    if args.output:
        with open(args.output, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(Args)))
