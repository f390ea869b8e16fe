"""`ms-imagine quickstart` (what `make quickstart` runs): the shipped Imagination Policy on held-out StackWine-v1
episodes, with a video and an imagination picture.

It calls `ms-imagine eval` with the task's shipped models (ms_imagine/checkpoints/rlbench), refined by the demos
they were trained on (eval's default, `--refine auto`), prints success_once, and says where the video, the
imagination PNGs and the JSON are.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Annotated

import tyro

from ms_imagine.eval import run
from ms_imagine.usage import output_dir


@dataclass
class Args:
    env_id: Annotated[str, tyro.conf.arg(aliases=["-e"])] = "StackWine-v1"
    """the task (the embedded default: StackWine-v1)"""
    num_episodes: Annotated[int, tyro.conf.arg(aliases=["-n"])] = 3
    """held-out episodes (seeds from 10000, disjoint from the demos the checkpoint was trained on)"""
    out: str = "runs/quickstart"
    """folder for results.json, videos/ and images/"""


def main(args: Args) -> int:
    out = output_dir("--out", args.out)
    eval_args = run.make_args(env_id=args.env_id, policy="imagine", num_episodes=args.num_episodes,
                              json=str(out / "results.json"), video_dir=str(out / "videos"),
                              image_dir=str(out / "images"))
    return run.main(eval_args)  # (it says where the results, the videos and the pictures went)


if __name__ == "__main__":
    from ms_imagine.usage import run as run_cli

    sys.exit(run_cli(Args, main))
