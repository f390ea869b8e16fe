"""`ms-imagine report`: evaluation JSONs (`ms-imagine eval --json`) -> markdown tables, the paper's figures beside ours.

    ms-imagine report runs/bench/experts.json [more.json ...] [--demos 10]

One table per file: each task's successes out of its episodes, success_once with its standard error, success_at_end,
the mean episode length and wall time, how the failures ended (the stage that could not be planned, or "executed"
for an episode that ran to the end and missed), and the paper's figure for the same policy (the expert row for
`--policy expert`, RPDiff's for `--policy pose`, the Imagination Policy's with ``--demos`` demos otherwise).
BENCHMARKS.md's evaluation tables are this command's output.
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from ms_imagine.usage import UsageError, input_file, run

__all__ = ["Args", "main", "markdown_table"]


@dataclass
class Args:
    results: Annotated[list[str], tyro.conf.Positional]
    """JSON files written by `ms-imagine eval --json`"""
    demos: int = 10
    """the paper's column for learned policies: its figure with this many demos"""


def _failures(episodes: list[dict]) -> str:
    ends = Counter((e.get("failed_stage") or ("error" if e.get("error") else "executed")).split(":")[0]
                   for e in episodes if not e["success_once"])
    return ", ".join(f"{k} {v}" for k, v in sorted(ends.items())) or "-"


PAPER_ROWS = {"expert": "expert", "pose": "rpdiff"}  # --policy -> the paper's row to compare with (else "imagine")


def markdown_table(data: dict, demos: int = 10) -> str:
    from ms_imagine.eval.paper import paper_success, short_name

    tasks = data["tasks"] if "tasks" in data else [data]
    policy = data.get("policy") or tasks[0].get("policy")
    paper_row = PAPER_ROWS.get(policy, "imagine")
    paper_col = "paper, expert" if paper_row == "expert" else f"paper, {paper_row} ({demos} demos)"
    lines = [f"| task | successes | success_once | success_at_end | episode_len | wall s / episode | failures | "
             f"{paper_col} |", "|---|---|---|---|---|---|---|---|"]
    means = []
    for t in tasks:
        eps = t["episodes"]
        k = sum(e["success_once"] for e in eps)
        wall = sum(e.get("wall_s", 0.0) for e in eps) / max(len(eps), 1)
        paper = paper_success(t["env_id"], paper_row, demos)
        means.append(t["success_once"])
        lines.append(f"| {short_name(t['env_id'])} | {k}/{len(eps)} | {100 * t['success_once']:.1f} +- "
                     f"{100 * t['std_err']:.1f} | {100 * t['success_at_end']:.1f} | {t['episode_len']:.0f} | "
                     f"{wall:.1f} | {_failures(eps)} | {'-' if paper is None else f'{paper:.2f}'} |")
    if len(tasks) > 1:
        lines.append(f"| mean | | {100 * sum(means) / len(means):.1f} | | | | | |")
    return "\n".join(lines)


def main(args: Args) -> int:
    for path in args.results:
        try:
            data = json.loads(Path(input_file("results", path)).read_text())
        except json.JSONDecodeError as e:
            raise UsageError(f"{path}: not an evaluation JSON ({e})") from None
        if "tasks" not in data and "episodes" not in data:
            raise UsageError(f"{path}: not an evaluation JSON (no tasks or episodes)")
        print(f"{path} (policy {data.get('policy')}):\n")
        print(markdown_table(data, args.demos) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(run(Args, main))
