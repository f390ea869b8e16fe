"""`ms-imagine report`: evaluation JSONs (`ms-imagine eval --json`) -> markdown tables, the paper's figures beside ours.

    ms-imagine report runs/bench/experts.json [more.json or a folder of them ...] [--demos 10] [--merge]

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
from typing import Annotated, Optional

import tyro

from ms_imagine.usage import UsageError, input_file, output_file, run

__all__ = ["Args", "main", "markdown_table"]


@dataclass
class Args:
    results: Annotated[list[str], tyro.conf.Positional]
    """JSON files written by `ms-imagine eval --json`, or folders of them"""
    demos: int = 10
    """the paper's column for learned policies: its figure with this many demos"""
    merge: bool = False
    """the tasks of all the files together (an evaluation split over several processes), one table per task group
    (the paper's tables: rlbench, real-robot, long-horizon, articulated); the files must share a policy"""
    chart: Optional[str] = None
    """also write a bar chart (PNG) of every task's success beside the paper's figure"""


def _failures(episodes: list[dict]) -> str:
    ends = Counter((e.get("failed_stage") or ("error" if e.get("error") else "executed")).split(":")[0]
                   for e in episodes if not e["success_once"])
    return ", ".join(f"{k} {v}" for k, v in sorted(ends.items())) or "-"


def _stages(ours: dict, paper: dict) -> str:
    def fmt(k):
        return f"{k} {100 * ours[k]:.1f}" + (f" ({paper[k]:.2f})" if k in paper else "")

    return ", ".join(fmt(k) for k in ours) or "-"


def markdown_table(data: dict, demos: int = 10) -> str:
    from ms_imagine.eval.paper import paper_row as row_of, paper_stages, paper_success, short_name

    tasks = data["tasks"] if "tasks" in data else [data]
    policy = data.get("policy") or tasks[0].get("policy")
    paper_row = row_of(policy)
    paper_col = "paper, expert" if paper_row == "expert" else f"paper, {paper_row} ({demos} demos)"
    staged = any(t.get("stages") for t in tasks)
    lines = [f"| task | successes | success_once | success_at_end | episode_len | wall s / episode | failures | "
             f"{paper_col} |" + (" stages (paper, imagine) |" if staged else ""), "|---|---|---|---|---|---|---|---|" +
             ("---|" if staged else "")]
    means = []
    for t in tasks:
        eps = t["episodes"]
        k = sum(e["success_once"] for e in eps)
        wall = sum(e.get("wall_s", 0.0) for e in eps) / max(len(eps), 1)
        paper = paper_success(t["env_id"], paper_row, demos)
        means.append(t["success_once"])
        lines.append(f"| {short_name(t['env_id'])} | {k}/{len(eps)} | {100 * t['success_once']:.1f} +- "
                     f"{100 * t['std_err']:.1f} | {100 * t['success_at_end']:.1f} | {t['episode_len']:.0f} | "
                     f"{wall:.1f} | {_failures(eps)} | {'-' if paper is None else f'{paper:.2f}'} |" +
                     (f" {_stages(t.get('stages') or {}, paper_stages(t['env_id']))} |" if staged else ""))
    if len(tasks) > 1:
        lines.append(f"| mean | | {100 * sum(means) / len(means):.1f} | | | | | |" + (" |" if staged else ""))
    return "\n".join(lines)


def _read(path: Path) -> dict:
    try:
        data = json.loads(Path(input_file("results", path)).read_text())
    except json.JSONDecodeError as e:
        raise UsageError(f"{path}: not an evaluation JSON ({e})") from None
    if not isinstance(data, dict) or ("tasks" not in data and "episodes" not in data):
        raise UsageError(f"{path}: not an evaluation JSON (no tasks or episodes)")
    return data


def main(args: Args) -> int:
    paths: list[Path] = []
    for given in map(Path, args.results):
        found = sorted(given.glob("*.json")) if given.is_dir() else [given]
        if given.is_dir() and not found:
            raise UsageError(f"results: {given} holds no .json files")
        paths += found
    if args.chart is not None:
        output_file("--chart", args.chart)
    loaded = [(str(p), _read(p)) for p in paths]
    every = [t for _, d in loaded for t in (d["tasks"] if "tasks" in d else [d])]
    policies = sorted({str(t.get("policy")) for t in every})
    if (args.merge or args.chart is not None) and len(policies) > 1:
        flag = "--merge" if args.merge else "--chart"
        raise UsageError(f"{flag}: the files hold several policies ({', '.join(policies)}); one at a time")
    if args.merge:
        from ms_imagine.eval.paper import task_group
        from ms_imagine.tasks.registry import TASK_GROUPS, task_ids

        order = {e: i for i, e in enumerate(task_ids())}  # the paper's table order
        every = sorted(every, key=lambda t: order.get(t["env_id"], len(order)))
        groups = {g: [t for t in every if task_group(t["env_id"]) == g] for g in (*TASK_GROUPS, "other")}
        loaded = [(f"{g} ({len(ts)} tasks)", dict(policy=policies[0], tasks=ts)) for g, ts in groups.items() if ts]
    for title, data in loaded:
        print(f"{title}, policy {data.get('policy')}:\n")
        print(markdown_table(data, args.demos) + "\n")
    if args.chart is not None:
        from ms_imagine.eval.plots import success_bar_chart

        print(f"wrote {success_bar_chart(every, policies[0], Path(args.chart), args.demos)}")
    return 0


if __name__ == "__main__":
    sys.exit(run(Args, main))
