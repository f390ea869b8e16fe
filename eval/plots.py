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


def success_bar_chart(results: list[dict], policy: str, path: Path, demos: int = 10) -> Path:
    """Bars of success_once per task (with standard errors) and the paper's figure beside each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ms_imagine.eval.paper import paper_row, paper_success, short_name

    names = [short_name(r["env_id"]) for r in results]
    ours = [100 * r["success_once"] for r in results]
    err = [100 * r["std_err"] for r in results]
    row = paper_row(policy)
    paper = [paper_success(r["env_id"], row, demos) for r in results]
    x = np.arange(len(results))
    fig, ax = plt.subplots(figsize=(1.4 * len(results) + 2, 3.8))
    ax.bar(x - 0.2, ours, 0.4, yerr=err, label=f"ms-imagine ({policy})", color="tab:orange")
    ax.bar(x + 0.2, [p if p is not None else 0 for p in paper], 0.4,
           label=f"paper, {row}" + ("" if row == "expert" else f" ({demos} demos)"), color="tab:gray")
    ax.set_xticks(x, names, rotation=20, fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out
