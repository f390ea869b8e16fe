"""Pictures: per-episode "imagination" PNGs (observed clouds, with the generated cloud in orange, as in the paper's
figures) and a bar chart of success per task beside the paper's numbers. Files are written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

ORANGE = (1.0, 0.55, 0.0)


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=90)
    os.replace(tmp, path)
    return path


def _equal_axes(ax, pts: np.ndarray) -> None:
    lo, hi = pts.min(0), pts.max(0)
    c, r = (lo + hi) / 2, max((hi - lo).max() / 2, 1e-3)
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)


def imagination_png(imaginations: list, path: Path, title: str = "", max_points: int = 1500) -> Path:
    """One panel per prediction: the observed P_a and P_b in their own colours, the imagined cloud in orange,
    in the world frame (pick: the gripper imagined at the grasp; place: the object imagined at its goal)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)

    def sub(x):
        return x[rng.choice(len(x), min(len(x), max_points), replace=False)]

    fig = plt.figure(figsize=(4.2 * len(imaginations), 4.4))
    for i, im in enumerate(imaginations):
        ax = fig.add_subplot(1, len(imaginations), i + 1, projection="3d")
        pa, pb, gen = sub(im.pa), sub(im.pb), sub(im.generated_world)
        if im.kind != "pick":  # the gripper cloud is not observed; the placement is
            ax.scatter(*pa[:, :3].T, s=1, c=np.clip(pa[:, 3:], 0, 1))
        ax.scatter(*pb[:, :3].T, s=1, c=np.clip(pb[:, 3:], 0, 1))
        ax.scatter(*gen.T, s=1, c=[ORANGE], alpha=0.5)
        _equal_axes(ax, np.concatenate([pa[:, :3], pb[:, :3], gen]) if im.kind != "pick" else np.concatenate([pb[:, :3], gen]))
        ax.set_title(f"{im.kind}: {im.text.split(': ', 1)[-1]}\n{im.steps} steps, {im.seconds:.2f} s", fontsize=8)
        ax.tick_params(labelsize=6)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def success_bar_chart(evaluations: list, path: Path) -> Path:
    """Grouped bars of success_once per task (with standard errors), one colour per evaluation
    (ms_imagine.eval.report.Evaluation), and the paper's figures beside them: the Imagination Policy with 10 demos,
    and the key-frame expert where an expert evaluation is among them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ms_imagine.eval.paper import paper_success, short_name
    from ms_imagine.registration import task_ids

    present = {t["env_id"] for e in evaluations for t in e.tasks}
    envs = [e for e in task_ids() if e in present] + sorted(present - set(task_ids()))
    def bars(e) -> list[tuple[float, float]]:
        return [(100 * t["success_once"], 100 * t["std_err"]) if (t := e.task(x)) else (0.0, 0.0) for x in envs]

    series = [(f"{e.name}: {e.policy}" + ("" if e.demos is None else f", {e.demos} demos"), bars(e))
              for e in evaluations]
    series.append(("paper, Imagination Policy (10 demos)", [(paper_success(x, "imagine", 10) or 0.0, 0.0) for x in envs]))
    if any(e.oracle for e in evaluations):
        series.append(("paper, key-frame expert", [(paper_success(x, "expert") or 0.0, 0.0) for x in envs]))
    x = np.arange(len(envs))
    width = 0.8 / len(series)
    fig, ax = plt.subplots(figsize=(min(16.0, max(6.0, 0.2 * len(envs) * len(series) + 2)), 4.2))
    for i, (label, vals) in enumerate(series):
        paper = label.startswith("paper")
        ax.bar(x - 0.4 + (i + 0.5) * width, [v for v, _ in vals], width, yerr=None if paper else [e for _, e in vals],
               label=label, color="0.55" if label.endswith("(10 demos)") and paper else ("0.8" if paper else None))
    ax.set_xticks(x, [short_name(e) for e in envs], rotation=25, fontsize=8, ha="right")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7, ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out
