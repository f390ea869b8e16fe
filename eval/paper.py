"""The paper's reported figures, as the task files declare them (``PAPER``, ``SHORT_NAME``; ms_imagine.registration).

RLBench rows: success (%) on 25 test episodes, the mean of 3 runs, with 1, 5 or 10 demos; the key-frame expert row.
"""

from __future__ import annotations

__all__ = ["short_name", "paper_success", "paper_stages", "paper_row", "task_group", "rlbench_order"]

_PAPER_ROWS = {"expert": "expert", "pose": "rpdiff"}


def paper_row(policy: str) -> str:
    """The paper's row to put beside an evaluation of ``policy``: the key-frame expert's for the expert, RPDiff's for
    the direct-pose baseline, the Imagination Policy's otherwise."""
    return _PAPER_ROWS.get(policy, "imagine")


def _cls(env_id: str):
    """The task's declared metadata, read from its file (ms_imagine.registration); KeyError for another task."""
    from ms_imagine.registration import declared_tasks

    return declared_tasks()[env_id]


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


def paper_stages(env_id: str) -> dict:
    """The paper's per-stage success (%) of a multi-stage task (e.g. the chairs' cycles); {} where it gives none."""
    try:
        return dict(_cls(env_id).PAPER.get("stages", {}))
    except KeyError:
        return {}


def task_group(env_id: str) -> str:
    """The task's group (ms_imagine.registration.TASK_GROUPS); "other" for a task this package does not have."""
    try:
        return _cls(env_id).GROUP
    except KeyError:
        return "other"


def rlbench_order() -> list[str]:
    """The six RLBench tasks in the order of the paper's main table."""
    from ms_imagine.registration import task_ids

    return task_ids("rlbench")
