"""The paper's reported figures, as the task files declare them (``PAPER``, ``SHORT_NAME``; ms_imagine.tasks.registry).

RLBench rows: success (%) on 25 test episodes, the mean of 3 runs, with 1, 5 or 10 demos; the key-frame expert row.
"""

from __future__ import annotations

__all__ = ["short_name", "paper_success", "rlbench_order"]


def _cls(env_id: str):
    from ms_imagine.tasks.registry import task_class

    return task_class(env_id)


def short_name(env_id: str) -> str:
    """The paper's name of a task (e.g. phone-on-base); the env id for a task this package does not have."""
    try:
        return _cls(env_id).SHORT_NAME or env_id
    except KeyError:
        return env_id


def paper_success(env_id: str, policy: str, demos: int | None = 10) -> float | None:
    """The paper's success (%) for env_id with ``policy`` ("imagine" or "rpdiff" with ``demos`` demos, or
    "expert"); None where it reports none."""
    try:
        paper = _cls(env_id).PAPER
    except KeyError:
        return None
    if policy == "expert":
        return paper.get("expert")
    return paper.get(policy, {}).get(demos)


def rlbench_order() -> list[str]:
    """The six RLBench tasks in the order of the paper's main table."""
    from ms_imagine.tasks.registry import task_ids

    return task_ids("rlbench")
