"""`ms-imagine report`: evaluation JSONs -> the paper's tables, with the paper's figures beside ours.

    ms-imagine report RESULTS [RESULTS ...] [--chart PNG] [--update FILE | --check FILE]

RESULTS are JSON files written by `ms-imagine eval --json` or `ms-imagine eval-pickpart --json`, or folders of them
(searched recursively). The JSONs of one folder that share a policy and a demo count are one evaluation (an
evaluation split over several processes writes one JSON per task), named by the folder's path below RESULTS (the
folder's own name for the JSONs at its top); a JSON given on its own is named by its file name.

The report prints every table its inputs cover:
- ``main``: the RLBench tasks (the paper's Table 1), one row per evaluation, with the paper's rows (the Imagination
  Policy with 1, 5 and 10 demos, RPDiff, the key-frame expert);
- ``real-robot``: pick completions, place completions (of the picks) and success, as the paper's real-robot table;
- ``long-horizon``: the chairs' first pick-place, the second (of the episodes whose first succeeded, as the paper
  counts it: its overall rate is the product), overall, and the key-frame expert as the oracle;
- ``articulated``: the microwave's grasp (the handle held after the pick) and open (success), and the oracle;
- ``pick-part``: the pick-part ablation's min / mean / max errors;
- ``late``: the successes recorded past their task's time limit (JSONs written before eval read it);
- ``detail NAME``: one evaluation task by task (successes, the standard error over the runs and the binomial one over
  the episodes, episode length, wall time, how the failures ended, the paper's figure);
- ``causes NAME``: its failures by cause (a key-frame not planned, dropped, an error, executed and missed), with the
  median preplace error and grasp shift of the misses and of the successes.

``--update FILE`` rewrites each block of FILE between ``<!-- report TABLE -->`` and ``<!-- /report -->`` with that
table (BENCHMARKS.md's result tables are such blocks, made from docs/results); ``--check FILE`` exits 1 where a
block differs from what the results give.
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Optional

import tyro

from ms_imagine.usage import UsageError, file_key, input_file, not_an_input, output_file, run

__all__ = ["Args", "main", "markdown_table", "Evaluation", "load_results", "tables", "update_blocks"]


@dataclass
class Args:
    results: Annotated[list[str], tyro.conf.Positional]
    """JSON files written by `ms-imagine eval --json` or `eval-pickpart --json`, or folders of them"""
    demos: int = 10
    """the demo count of an evaluation whose JSON does not record it (older files, or a policy without one)"""
    chart: Optional[str] = None
    """also write a bar chart (PNG) of every evaluated task's success beside the paper's figure"""
    update: Optional[str] = None
    """rewrite the report blocks (<!-- report TABLE --> ... <!-- /report -->) of this markdown file"""
    check: Optional[str] = None
    """exit 1 where a report block of this markdown file differs from what the results give"""
    same_as: Optional[str] = None
    """a reproduction check: exit 1 where an episode of RESULTS differs from the episode of the same task, run and
    seed in these results (a JSON or a folder of them) in its success, failed stage or key-frame steps"""


# the row order of the labels eval records (each policy's label of its options: "+" eval --refine; older JSONs also
# name --refine-average and --grasp-settle where they were on; another label sorts after these), and the titles of
# older JSONs, which record none
POLICY_ORDER = ("imagine", "imagine+demos", "imagine+demos+average+settle", "imagine+icp", "pose", "match", "expert")
POLICY_NAMES = {"imagine": "Imagination Policy (ms-imagine)",
                "imagine+demos": "Imagination Policy, refined by the demos (ms-imagine)",
                "imagine+demos+average+settle": "Imagination Policy, refined by the demos, averaged and settled "
                                                "(ms-imagine)",
                "imagine+icp": "Imagination Policy, ICP-refined (ms-imagine)", "pose": "direct relative pose (ms-imagine)",
                "match": "match policy (ms-imagine)", "expert": "key-frame expert (ms-imagine)"}


@dataclass
class Evaluation:
    """One evaluation: the tasks of one policy with one demo count, from one folder (or file)."""
    name: str
    policy: str
    demos: Optional[int]
    tasks: list = field(default_factory=list)

    def task(self, env_id: str) -> Optional[dict]:
        return next((t for t in self.tasks if t["env_id"] == env_id), None)

    @property
    def oracle(self) -> bool:
        """An evaluation of the key-frame expert (compared with the paper's expert row: the tables' oracle)."""
        return any(_paper_row(t, self.policy) == "expert" for t in self.tasks)

    @property
    def label(self) -> str:
        """The policy's title, as eval recorded it; for an evaluation of other test seeds than the protocol's
        (10000+), those seeds too (the expert's evaluations are its seeds-0+ success rates)."""
        from ms_imagine.eval.run import TEST_SEED

        titles = {t["policy_title"] for t in self.tasks if t.get("policy_title")}
        name = titles.pop() if len(titles) == 1 else POLICY_NAMES.get(self.policy, self.policy)
        seeds = sorted({t.get("seed", TEST_SEED) for t in self.tasks})
        if self.oracle or seeds == [TEST_SEED]:
            return name
        return f"{name}, seeds {' / '.join(f'{s}+' for s in seeds)}"


# ------------------------------------------------------------------------------------------------------ reading
def _read(path: Path) -> dict:
    try:
        data = json.loads(Path(input_file("results", path)).read_text())
    except json.JSONDecodeError as e:
        raise UsageError(f"{path}: not an evaluation JSON ({e})") from None
    return data


def _kind(data) -> Optional[str]:
    if not isinstance(data, dict):
        return None
    if "tasks" in data or ("episodes" in data and "env_id" in data):  # (a demo trajectory's json has episodes too)
        return "eval"
    if "protocol" in data and "pick" in data and "rot_err_deg" in (data.get("pick") or {}):
        return "pick-part"
    return None


def _paper_row(t: dict, label: str) -> str:
    """The paper's row a task's result is compared with: as eval recorded it (none recorded: the paper's method),
    or for an older JSON by its policy's label."""
    from ms_imagine.eval.paper import paper_row

    if "paper_row" in t:
        return t["paper_row"] or "imagine"
    return paper_row(label.split("+")[0])


def _older_label(t: dict, data: dict) -> str:
    """The label of a result JSON written before eval recorded one: the policy, then its refinement options."""
    policy = str(t.get("policy") or data.get("policy"))
    refine = t.get("refine") or data.get("refine") or "none"
    if refine != "none":
        policy = f"{policy}+{refine}"
    for option, suffix in (("refine_average", "average"), ("grasp_settle", "settle")):
        if t.get(option, data.get(option)):
            policy = f"{policy}+{suffix}"
    return policy


def load_results(given: list[str], default_demos: int = 10) -> tuple[list[Evaluation], dict[str, dict]]:
    """The evaluations and pick-part results under the given files / folders (see the module docstring)."""
    groups: dict[tuple, Evaluation] = {}
    pickpart: dict[str, dict] = {}
    seen: dict[tuple, Path] = {}
    for item in map(Path, given):
        if not item.exists():
            raise UsageError(f"results: {item}: no such file or folder")
        if item.is_dir():
            found = sorted(item.rglob("*.json"))
            if not found:
                raise UsageError(f"results: {item} holds no .json files")
        else:
            found = [item]
        for path in found:
            if file_key(path) in seen:  # a file given twice, or in a folder given too
                raise UsageError(f"results: {path} given twice (also as {seen[file_key(path)]}); give each once")
            seen[file_key(path)] = path
            data = _read(path)
            kind = _kind(data)
            if kind is None:
                if not item.is_dir():
                    raise UsageError(f"{path}: not an evaluation JSON (no tasks or episodes)")
                continue  # another JSON in a results folder (e.g. a pose-proxy file)
            if item.is_dir():
                rel = str(path.parent.relative_to(item))
                name = item.name if rel == "." else rel
            else:
                name = path.stem
            if kind == "pick-part":
                pickpart[f"{name}/{path.stem}" if item.is_dir() else name] = data
                continue
            for t in (data["tasks"] if "tasks" in data else [data]):
                policy = t.get("policy_label") or _older_label(t, data)
                demos = None if _paper_row(t, policy) == "expert" else (t.get("demos") or default_demos)
                key = (name, policy, demos)
                groups.setdefault(key, Evaluation(name, policy, demos)).tasks.append(t)
    evals = list(groups.values())
    names = Counter(e.name for e in evals)
    for e in evals:  # one folder holding several policies or demo counts: say which in the name
        if names[e.name] > 1:
            e.name = f"{e.name} ({e.policy}" + ("" if e.demos is None else f", {e.demos} demos") + ")"
    from ms_imagine.registration import task_ids

    order = {e: i for i, e in enumerate(task_ids())}  # the paper's table order
    for e in evals:
        e.tasks.sort(key=lambda t: order.get(t["env_id"], len(order)))
    evals.sort(key=lambda e: (POLICY_ORDER.index(e.policy) if e.policy in POLICY_ORDER else len(POLICY_ORDER),
                              e.demos or 0, e.name))
    return evals, pickpart


# ------------------------------------------------------------------------------------------------------ tables
def _pct(x: Optional[float], se: Optional[float] = None) -> str:
    if x is None:
        return "-"
    return f"{100 * x:.1f}" + ("" if se is None else f" +- {100 * se:.1f}")


def _paper(x: Optional[float]) -> str:
    return "-" if x is None else f"{x:.2f}"


def _failures(episodes: list[dict]) -> str:
    ends = Counter((e.get("failed_stage") or ("error" if e.get("error") else "executed")).split(":")[0]
                   for e in episodes if not e["success_once"])
    return ", ".join(f"{k} {v}" for k, v in sorted(ends.items())) or "-"


_NOT_PLANNED = {"pre_pick": "pick", "pick": "pick", "lift": "pick", "preplace": "preplace", "place": "place"}


def _failure_cause(ep: dict) -> str:
    """How a failed episode ended: "pick", "preplace" or "place" not planned (in any cycle), "error", "dropped" (a pick
    that held nothing, the rest executed) or "executed" (every motion ran and the goal was missed)."""
    stage = ep.get("failed_stage")
    if stage and stage != "retreat":  # (the object was released where it went before a retreat that failed)
        return _NOT_PLANNED.get(re.sub(r"_\d+$", "", stage), "error")
    if ep.get("error"):
        return "error"
    return "dropped" if not all((ep.get("held_after_pick") or {}).values()) else "executed"


def _median_gap(episodes: list[dict], key: str) -> str:
    """The (upper) median mm / deg over the episodes of their first record of ``key`` (preplace_error,
    grasp_shift), each on its own."""
    gaps = [next(iter(e[key].values())) for e in episodes if e.get(key)]
    if not gaps:
        return "-"
    return (f"{sorted(g['mm'] for g in gaps)[len(gaps) // 2]:.1f} / {sorted(g['deg'] for g in gaps)[len(gaps) // 2]:.1f}"
            f" ({len(gaps)})")


def causes_table(data: dict) -> str:
    """One evaluation's failures by cause, task by task (``data`` as markdown_table's): the episodes whose key-frames
    could not be planned (by the first that could not), that dropped the object, that ended in an error, and that
    executed every motion and missed; with the median preplace error (the held object at the preplace key-frame
    against the nearest pose the task accepts there) of the executed misses beside the successes', and the median
    grasp shift of each (how far closing the fingers turned the object in the hand)."""
    from ms_imagine.eval.paper import short_name

    lines = ["| task | failures | not planned: pick / preplace / place | dropped | error | executed, missed | "
             "preplace error mm / deg (episodes): missed | successes | grasp shift mm / deg: missed | successes |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for t in data["tasks"] if "tasks" in data else [data]:
        eps = t["episodes"]
        ended = [(e, _failure_cause(e)) for e in eps if not e["success_once"]]
        failed, causes = [e for e, _ in ended], Counter(c for _, c in ended)
        missed = [e for e, c in ended if c == "executed"]
        won = [e for e in eps if e["success_once"]]
        lines.append(f"| {short_name(t['env_id'])} | {len(failed)}/{len(eps)} | "
                     f"{causes['pick']} / {causes['preplace']} / {causes['place']} | {causes['dropped']} | "
                     f"{causes['error']} | {causes['executed']} | {_median_gap(missed, 'preplace_error')} | "
                     f"{_median_gap(won, 'preplace_error')} | {_median_gap(missed, 'grasp_shift')} | "
                     f"{_median_gap(won, 'grasp_shift')} |")
    return "\n".join(lines)


def markdown_table(data: dict, demos: int = 10) -> str:
    """One evaluation task by task (``data``: {"policy", "tasks"} or one task's JSON), the paper's figure beside."""
    from ms_imagine.eval.paper import paper_row as row_of, paper_success, short_name

    tasks = data["tasks"] if "tasks" in data else [data]
    policy = data.get("policy") or tasks[0].get("policy")
    paper_row = _paper_row(tasks[0], policy) if tasks else row_of(policy)
    paper_col = "paper, expert" if paper_row == "expert" else f"paper, {paper_row} ({demos} demos)"
    from ms_imagine.eval.run import episode_std_err

    lines = [f"| task | successes | success_once | +- over episodes | success_at_end | episode_len | wall s / episode | "
             f"failures | {paper_col} |", "|---|---|---|---|---|---|---|---|---|"]
    means = []
    for t in tasks:
        eps = t["episodes"]
        k = sum(e["success_once"] for e in eps)
        wall = sum(e.get("wall_s", 0.0) for e in eps) / max(len(eps), 1)
        means.append(t["success_once"])
        lines.append(f"| {short_name(t['env_id'])} | {k}/{len(eps)} | {_pct(t['success_once'], t['std_err'])} | "
                     f"{_pct(episode_std_err(eps))} | {_pct(t['success_at_end'])} | {t['episode_len']:.0f} | {wall:.1f} | {_failures(eps)} | "
                     f"{_paper(paper_success(t['env_id'], paper_row, demos))} |")
    if len(tasks) > 1:
        lines.append(f"| mean | | {100 * sum(means) / len(means):.1f} | | | | | | |")
    return "\n".join(lines)


def _main_table(evals: list[Evaluation]) -> Optional[str]:
    from ms_imagine.eval.paper import paper_success, short_name
    from ms_imagine.registration import task_ids

    six = task_ids("rlbench")
    rows = [e for e in evals if any(e.task(t) for t in six)]
    if not rows:
        return None
    lines = ["| model | demos | " + " | ".join(short_name(t) for t in six) + " | mean |",
             "|---|---|" + "---|" * (len(six) + 1)]
    for e in rows:
        cells = [e.task(t) for t in six]
        mean = (sum(c["success_once"] for c in cells) / len(cells)) if all(cells) else None
        lines.append(f"| {e.label} | {e.demos or ''} | "
                     + " | ".join("-" if c is None else _pct(c["success_once"], c["std_err"]) for c in cells)
                     + f" | {_pct(mean)} |")
    for row, label, counts in (("imagine", "paper: Imagination Policy", (1, 5, 10)), ("rpdiff", "paper: RPDiff", (10,)),
                               ("expert", "paper: key-frame expert", (None,))):
        for n in counts:
            vals = [paper_success(t, row, n) for t in six]
            mean = sum(vals) / len(vals) if all(v is not None for v in vals) else None
            lines.append(f"| {label} | {n or ''} | " + " | ".join(_paper(v) for v in vals) + f" | {_paper(mean)} |")
    return "\n".join(lines)


def _held(ep: dict) -> Optional[bool]:
    """Whether the first pick held the object; None for an episode recorded before grasps were."""
    h = ep.get("held_after_pick")
    return None if h is None else bool(h.get("pick", False))


def _rate(k: int, n: int) -> str:
    return f"{k}/{n} ({100 * k / n:.1f})" if n else "0/0"


def _group_table(evals: list[Evaluation], group: str, headers: list[str], cells) -> Optional[str]:
    """One row per evaluated task of ``group`` (the expert's evaluations are the oracle, not rows): task, model,
    demos, then ``cells(evaluation, task)`` under ``headers``; None where no evaluation covers the group."""
    from ms_imagine.eval.paper import short_name, task_group

    rows = [(e, t) for e in evals if not e.oracle for t in e.tasks if task_group(t["env_id"]) == group]
    if not rows:
        return None
    head = ["task", "model", "demos", *headers]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e, t in rows:
        lines.append("| " + " | ".join([short_name(t["env_id"]), e.label, str(e.demos or ""), *cells(e, t)]) + " |")
    return "\n".join(lines)


def _oracle(evals: list[Evaluation], env_id: str) -> str:
    t = next((e.task(env_id) for e in evals if e.oracle and e.task(env_id)), None)
    return "-" if t is None else _pct(t["success_once"], t["std_err"])


def _run_rates(eps: list[dict], num, den=None) -> tuple[Optional[float], Optional[float]]:
    """The mean over runs of (episodes where num) / (episodes where den; all where None), with its standard error."""
    rates = []
    for r in sorted({x.get("run", 0) for x in eps}):
        sel = [x for x in eps if x.get("run", 0) == r and (den is None or den(x))]
        if sel:
            rates.append(sum(1 for x in sel if num(x)) / len(sel))
    if not rates:
        return None, None
    mean = sum(rates) / len(rates)
    se = (math.sqrt(sum((v - mean) ** 2 for v in rates) / (len(rates) - 1) / len(rates)) if len(rates) > 1 else None)
    return mean, se


def _real_robot_table(evals: list[Evaluation]) -> Optional[str]:
    from ms_imagine.eval.paper import paper_stages, paper_success

    def cells(e, t):
        eps = t["episodes"]
        if all(_held(x) is not None for x in eps):
            picked = [x for x in eps if _held(x)]
            pick, place = _rate(len(picked), len(eps)), _rate(sum(x["success_once"] for x in picked), len(picked))
        else:
            pick = place = "-"  # an evaluation from before the grasps were recorded
        p = paper_stages(t["env_id"])
        paper = (p.get("pick"), p.get("place"), paper_success(t["env_id"], "imagine", e.demos))
        return [pick, place, _pct(t["success_once"], t["std_err"]), " / ".join(map(_paper, paper))]

    return _group_table(evals, "real-robot", ["pick completions", "place completions (of the picks)", "success",
                                              "paper: pick / place / success"], cells)


def _long_horizon_table(evals: list[Evaluation]) -> Optional[str]:
    from ms_imagine.eval.paper import paper_stages, paper_success

    def cells(e, t):
        eps = t["episodes"]
        first = _run_rates(eps, lambda x: x.get("cycle1_success", False))
        second = _run_rates(eps, lambda x: x.get("cycle2_success", False), lambda x: x.get("cycle1_success", False))
        p = paper_stages(t["env_id"])
        paper = (p.get("cycle1_success"), p.get("cycle2_success"), paper_success(t["env_id"], "imagine", e.demos),
                 paper_success(t["env_id"], "expert"))
        return [_pct(*first), _pct(*second), _pct(t["success_once"], t["std_err"]), _oracle(evals, t["env_id"]),
                " / ".join(map(_paper, paper))]

    return _group_table(evals, "long-horizon", ["first pick-place", "second pick-place (of the first's)", "overall",
                                                "oracle (ms-imagine expert)", "paper: first / second / overall / oracle"],
                        cells)


def _articulated_table(evals: list[Evaluation]) -> Optional[str]:
    from ms_imagine.eval.paper import paper_success

    def cells(e, t):
        eps = t["episodes"]
        grasp = _pct(*_run_rates(eps, lambda x: bool(_held(x)))) if all(_held(x) is not None for x in eps) else "-"
        paper = (paper_success(t["env_id"], "imagine", e.demos), paper_success(t["env_id"], "expert"))
        return [grasp, _pct(t["success_once"], t["std_err"]), _oracle(evals, t["env_id"]), " / ".join(map(_paper, paper))]

    return _group_table(evals, "articulated", ["grasp (handle held after the pick)", "open (success)",
                                               "oracle (ms-imagine expert)", "paper: success / oracle"], cells)


def _pick_part_table(pickpart: dict[str, dict]) -> Optional[str]:
    if not pickpart:
        return None

    def cells(r: dict) -> str:
        rot, tr = r["rot_err_deg"], r["trans_err_cm"]
        return (" / ".join(f"{rot[k]:.2f}" for k in ("min", "mean", "max")) + " | "
                + " / ".join(f"{tr[k]:.2f}" for k in ("min", "mean", "max")))

    lines = ["| run | held-out observations | pick rotation min / mean / max (deg) | pick translation (cm) | "
             "place rotation (deg) | place translation (cm) |", "|---|---|---|---|---|---|"]
    paper = None
    for name, d in pickpart.items():
        proto = d.get("protocol", {})
        where = proto.get("data") or f"{proto.get('runs')} runs, seeds {proto.get('seed')}+"
        lines.append(f"| {name} | {where} | " + " | ".join(cells(d[k]) if k in d else "- | -" for k in ("pick", "place"))
                     + " |")
        paper = paper or d.get("paper")
    if paper:
        lines.append("| paper | 100 runs | " + " | ".join(cells(paper[k]) for k in ("pick", "place")) + " |")
    return "\n".join(lines)


def late_table(evals: list[Evaluation]) -> Optional[str]:
    """The successes recorded past their task's time limit (max_episode_steps), by evaluation and task: JSONs
    written before eval read the limit, which counted a success at any step. "after it": a key-frame was reached
    after the limit, so the success came after it too; "may be": the episode ran past the limit, and whether it
    succeeded before is not recorded (eval now records ``success_step``). The last column drops the first kind.
    None where every success came within the limit."""
    from ms_imagine.eval.paper import short_name
    from ms_imagine.registration import declared_tasks

    limits = {env_id: task.max_episode_steps for env_id, task in declared_tasks().items()}
    lines = []
    for e in evals:
        for t in e.tasks:
            limit, eps = limits.get(t["env_id"]), t.get("episodes") or []
            won = [ep for ep in eps if ep.get("success_once")]
            over = [ep for ep in won if limit and ep.get("episode_len", 0) > limit]
            if not over:
                continue
            late = [ep for ep in over if max((ep.get("keyframe_steps") or {}).values(), default=0) > limit]
            lines.append(f"| {e.name} | {short_name(t['env_id'])} | {limit} | {len(won)}/{len(eps)} | {len(late)} | "
                         f"{len(over) - len(late)} | {100 * t['success_once']:.1f} | "
                         f"{100 * (len(won) - len(late)) / len(eps):.1f} |")
    if not lines:
        return None
    head = ("| evaluation | task | time limit (steps) | successes | after it | may be after it | success_once | "
            "without those after it |\n|---|---|---|---|---|---|---|---|")
    return "\n".join([head, *lines])


def tables(evals: list[Evaluation], pickpart: dict[str, dict]) -> dict[str, str]:
    """Every table the results cover, by its block name (see the module docstring)."""
    out = {}
    for name, fn in (("main", lambda: _main_table(evals)), ("real-robot", lambda: _real_robot_table(evals)),
                     ("long-horizon", lambda: _long_horizon_table(evals)),
                     ("articulated", lambda: _articulated_table(evals)), ("pick-part", lambda: _pick_part_table(pickpart)),
                     ("late", lambda: late_table(evals))):
        table = fn()
        if table is not None:
            out[name] = table
    for e in evals:
        out[f"detail {e.name}"] = markdown_table(dict(policy=e.policy, tasks=e.tasks), e.demos or 10)
        out[f"causes {e.name}"] = causes_table(dict(policy=e.policy, tasks=e.tasks))
    return out


# ------------------------------------------------------------------------------------------------------ blocks
_BLOCK = re.compile(r"(<!-- report (?P<name>[^>]*?) -->\n)(?P<body>.*?)(<!-- /report -->)", re.S)


def update_blocks(text: str, made: dict[str, str]) -> tuple[str, list[str]]:
    """``text`` with each report block replaced by its table, and the names of the blocks that changed. A block whose
    table the results do not cover is a UsageError naming the tables they do."""
    changed = []

    def repl(m):
        name = m.group("name").strip()
        if name not in made:
            raise UsageError(f"report block {name!r}: the results give no such table; they give "
                             + ", ".join(repr(k) for k in made))
        body = made[name] + "\n"
        if body != m.group("body"):
            changed.append(name)
        return m.group(1) + body + m.group(4)

    return _BLOCK.sub(repl, text), changed


USAGE = "ms-imagine report RESULTS... [--chart PNG] [--update DOC | --check DOC]"


def _tasks(given: list[str]):
    """Every task result of every evaluation under the given files / folders."""
    for item in map(Path, given):
        for path in sorted(item.rglob("*.json")) if item.is_dir() else [item]:
            data = _read(path)
            if _kind(data) == "eval":
                yield from data["tasks"] if "tasks" in data else [data]


def _episodes(given: list[str]) -> dict[tuple, dict]:
    """{(env id, run, seed): episode} of every evaluation under the given files / folders."""
    return {(t["env_id"], e.get("run", 0), e["seed"]): e for t in _tasks(given) for e in t["episodes"]}


SAME = ("success_once", "failed_stage", "keyframe_steps")  # what a reproduction must repeat, episode by episode


def same_episodes(results: list[str], reference: str) -> tuple[int, list[str]]:
    """(episodes compared, a line per difference) between the results and a reference, on the episodes both have."""
    ours, theirs = _episodes(results), _episodes([reference])
    common = sorted(set(ours) & set(theirs))
    differences = [f"{k[0]} run {k[1]} seed {k[2]}: {field} {ours[k].get(field)!r} here, {theirs[k].get(field)!r} "
                   f"there" for k in common for field in SAME if ours[k].get(field) != theirs[k].get(field)]
    return len(common), differences


def main(args: Args) -> int:
    if not args.results:
        raise UsageError(f"RESULTS is required: the eval JSONs or folders of them (usage: {USAGE})")
    if args.update is not None and args.check is not None:
        raise UsageError("--update and --check: give one of them")
    for flag, value in (("--update", args.update), ("--check", args.check)):
        if value is not None:
            input_file(flag, value)
    if args.chart is not None:
        chart = output_file("--chart", args.chart, inputs=[args.update, args.check])
        for item in map(Path, args.results):  # the JSONs under a folder of results are inputs too
            not_an_input("--chart", chart, item.rglob("*.json") if item.is_dir() else [item])
    evals, pickpart = load_results(args.results, args.demos)
    if args.same_as is not None:
        if not Path(args.same_as).exists():
            raise UsageError(f"--same-as {args.same_as}: no such file or folder")
        compared, differences = same_episodes(args.results, args.same_as)
        if not compared:
            raise UsageError(f"--same-as {args.same_as}: no episode of the same task, run and seed as the results")
        for line in differences:
            print(line)
        seeded = {side: {t.get("policy_reset", "run") for t in _tasks(paths)}
                  for side, paths in (("here", args.results), ("there", [args.same_as]))}
        if differences and seeded["here"] != seeded["there"]:  # (older JSONs: a run's noise ran on across episodes)
            print(f"note: the policies were seeded per {' and '.join(sorted(seeded['here']))} here, per "
                  f"{' and '.join(sorted(seeded['there']))} there: a policy that draws random numbers draws "
                  f"others, episode by episode")
        print(f"{compared} episodes compared with {args.same_as}: "
              + (f"{len({d.split(':')[0] for d in differences})} differ" if differences else "all the same"))
        return 1 if differences else 0
    made = tables(evals, pickpart)
    target = args.update or args.check
    if target is not None:
        text = Path(target).read_text()
        if not _BLOCK.search(text):
            raise UsageError(f"{target}: no report blocks (<!-- report TABLE --> ... <!-- /report -->)")
        new, changed = update_blocks(text, made)
        if args.check is not None:
            if changed:
                print(f"{target}: out of date with the results: {', '.join(changed)} "
                      f"(ms-imagine report {' '.join(args.results)} --update {target})", file=sys.stderr)
                return 1
            print(f"{target}: every report block matches the results")
            return 0
        tmp = Path(target).with_name(f".{Path(target).name}.tmp-{os.getpid()}")
        tmp.write_text(new)
        os.replace(tmp, target)
        print(f"{target}: rewrote {', '.join(changed) if changed else 'nothing (up to date)'}")
    else:
        for name, table in made.items():
            print(f"{name}:\n\n{table}\n")
    if args.chart is not None:
        from ms_imagine.eval.plots import success_bar_chart

        print(f"wrote {success_bar_chart(evals, Path(args.chart))}")
    return 0


if __name__ == "__main__":
    sys.exit(run(Args, main))
