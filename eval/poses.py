"""`ms-imagine eval-poses`: the fast proxy for success. Each key-frame of held-out demos, predicted from the demo's own
observed clouds, against the demo's pose: minutes, not the hour a success-rate run takes.

    ms-imagine eval-poses --policy imagine [--checkpoint DIR] --data held_out.h5 [--json out.json]
    ms-imagine eval-poses --policy match --demos train.h5 --data held_out.h5

For a pick sample the prediction is the grasp: the object as held, X = TCP^-1 (world -> TCP frame), against the
demo's T_b. For preplace / place it is the object's motion, M, against the demo's T_a^-1 T_b. Three errors per
key-frame:

- rotation (deg) of the predicted against the true object pose;
- translation (cm) of the object's centroid;
- chamfer (mm): the mean distance between the object's points moved by the prediction and by the truth, taken both
  ways. It is symmetry-aware: a bottle spun about its own axis, which no success check minds, scores near 0.

Held-out demos: `ms-imagine demos generate ... --seed 20000` (a seed range disjoint from the training demos and from
the evaluation's 10000+), converted with `ms-imagine demos convert`.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np

from ms_imagine.usage import UsageError, at_least, input_file, output_file, run, seed_range

__all__ = ["Args", "main", "pose_errors", "selection_criteria"]


@dataclass
class Args:
    data: str
    """held-out training-set file: the key-frames to predict"""
    policy: Literal["imagine", "match", "pose"] = "imagine"
    """imagine: the Imagination Policy of --checkpoint; match: registration to the demos of --demos; pose: the direct
    relative-pose baseline of --checkpoint"""
    checkpoint: Optional[str] = None
    """--policy imagine / pose: folder with pick.pt and / or place.pt, or the training folders pick/ and place/
    (default: the shipped models of the data's tasks); only the key-frames of the models it holds are scored"""
    demos: Optional[str] = None
    """--policy match, or --refine demos: the training set whose demos it registers to"""
    flow_steps: Optional[int] = None
    """Euler steps per generation (default: the checkpoint's config)"""
    refine: Literal["none", "icp", "demos"] = "none"
    """--policy imagine: icp refines each Kabsch fit by registering the observed cloud onto the imagined one; demos
    snaps each key-frame to the nearest of those registered from the demos of --demos"""
    refine_metric: Literal["pose", "chamfer"] = "pose"
    """--refine demos: the distance to the imagined key-frame (ms_imagine.policy.demo_refine): pose (centroid + 5 cm
    per radian) or chamfer (blind to turns about an axis of symmetry)"""
    refine_average: bool = False
    """--refine demos: each place key-frame the mean of the demos that agree with the snapped one (an averaged frame;
    ms_imagine.policy.demo_refine)"""
    candidates: int = 1
    """generations per key-frame; the consensus one is scored"""
    limit: Optional[int] = None
    """score at most this many samples"""
    seed: int = 0
    """policy seed (the flow's noise and point draws)"""
    json: Optional[str] = None
    """write per-sample errors and the summary here"""


def pose_errors(T_pred: np.ndarray, T_true: np.ndarray, points: np.ndarray) -> dict:
    """Errors between two rigid maps of the object ``points`` (n, 3): rotation (deg), centroid translation (cm),
    chamfer (mm)."""
    from ms_imagine.geometry import rotation_angle_deg
    from ms_imagine.point_registration import chamfer_distance

    moved_p = points @ T_pred[:3, :3].T + T_pred[:3, 3]
    moved_t = points @ T_true[:3, :3].T + T_true[:3, 3]
    return dict(rot_deg=float(rotation_angle_deg(T_pred[:3, :3] @ T_true[:3, :3].T)),
                trans_cm=100 * float(np.linalg.norm(moved_p.mean(0) - moved_t.mean(0))),
                chamfer_mm=1000 * chamfer_distance(moved_p, moved_t))


def _uses_demos(args: Args) -> bool:
    from ms_imagine.eval.loading import uses_demo_set

    return uses_demo_set(args.policy, args.refine, args.refine_metric, "--demos", args.demos, args.refine_average)


def _policy(args: Args, env_ids: list[str]):
    from ms_imagine.eval.loading import check_demos_cover, demo_policy, load_policy, model_folders

    demos = demo_policy("--demos", args.demos) if _uses_demos(args) else None
    if demos is not None:
        check_demos_cover("--demos", args.demos, demos, env_ids)
    if args.policy == "match":
        return demos

    folders = set(model_folders(args.checkpoint, env_ids, args.policy).values())
    if len(folders) > 1:
        raise UsageError(f"--checkpoint: the tasks of --data {args.data} have different shipped models "
                         f"({', '.join(sorted(folders))}); pass --checkpoint, or data of one model's tasks")
    return load_policy(folders.pop(), args.seed, args.flow_steps, args.refine, args.policy, required=False,
                       demos=demos, refine_metric=args.refine_metric,
                       refine_average=args.refine_average)


def _summary(rows: list[dict]) -> dict:
    out = {}
    for key in sorted({(r["env_id"], r["kind"]) for r in rows}):
        sel = [r for r in rows if (r["env_id"], r["kind"]) == key]
        out["/".join(key)] = {m: dict(mean=float(np.mean([r[m] for r in sel])), median=float(np.median([r[m] for r in sel])))
                             for m in ("rot_deg", "trans_cm", "chamfer_mm")} | {"n": len(sel)}
    return out


def selection_criteria(rows: list[dict]) -> dict:
    """The model-selection criteria of docs/model_selection.md, per model kind ("pick"; "place" = place + preplace):
    the mean over tasks of each task's median chamfer (mm), and of its mean rotation error (deg)."""
    out = {}
    for group, kinds in (("pick", ("pick",)), ("place", ("preplace", "place"))):
        tasks = sorted({r["env_id"] for r in rows if r["kind"] in kinds})
        if not tasks:
            continue
        per = [[r for r in rows if r["env_id"] == t and r["kind"] in kinds] for t in tasks]
        out[group] = dict(tasks=len(tasks),
                          chamfer_mm=float(np.mean([np.median([r["chamfer_mm"] for r in p]) for p in per])),
                          rot_deg=float(np.mean([np.mean([r["rot_deg"] for r in p]) for p in per])))
    return out


def main(args: Args) -> int:
    from ms_imagine.dataset import TrainingSetError, read_training_set
    from ms_imagine.geometry import invert_transform

    at_least("--candidates", args.candidates, 1)
    at_least("--flow-steps", args.flow_steps, 1)
    at_least("--limit", args.limit, 1)
    seed_range("--seed", args.seed)
    _uses_demos(args)
    if args.json is not None:
        from ms_imagine.eval.loading import CHECKPOINT_DIR, input_paths

        models = [args.checkpoint] if args.checkpoint else [d for d in CHECKPOINT_DIR.iterdir() if d.is_dir()]
        output_file("--json", args.json, inputs=[args.data, args.demos, *input_paths(models)])
    try:
        samples, _ = read_training_set(input_file("--data", args.data))
    except TrainingSetError as e:
        raise UsageError(f"--data: {e}") from None
    policy = _policy(args, sorted({s.env_id for s in samples}))
    tcp_in_gripper = getattr(policy, "tcp_in_gripper", None)
    tcp_in_gripper = np.eye(4) if tcp_in_gripper is None else np.asarray(tcp_in_gripper, dtype=np.float64)
    rows, t0 = [], time.time()
    samples = [s for s in samples if ("pick" if s.kind == "pick" else "place") in policy.kinds]
    if not samples:
        raise UsageError(f"--data {args.data}: no key-frames of the kinds this checkpoint has models for")
    for s in samples[: args.limit]:
        pb = s.pb[:, :3].astype(np.float64)
        if s.kind == "pick":
            im = policy.predict_pick(s.pb, s.instruction, steps=args.flow_steps, candidates=args.candidates)
            pred = invert_transform(im.pose @ invert_transform(tcp_in_gripper))  # world -> canonical gripper frame
            true = s.Tb.astype(np.float64)
        else:
            im = policy.predict_place(s.pa, s.pb, s.instruction, np.eye(4), stage=s.kind, steps=args.flow_steps,
                                      candidates=args.candidates)
            pred, true = im.motion, invert_transform(s.Ta.astype(np.float64)) @ s.Tb.astype(np.float64)
        rows.append(dict(env_id=s.env_id, kind=s.kind, source=s.source, seconds=im.seconds,
                         **pose_errors(np.asarray(pred, dtype=np.float64), true, pb)))
    summary = _summary(rows)
    criteria = selection_criteria(rows)
    print(f"{'task / key-frame':<44} {'n':>3} {'rot deg':>14} {'trans cm':>14} {'chamfer mm':>14}   (mean / median)")
    for key, v in summary.items():
        print(f"{key:<44} {v['n']:>3} " + " ".join(f"{v[m]['mean']:>6.2f} / {v[m]['median']:<5.2f}"
                                              for m in ("rot_deg", "trans_cm", "chamfer_mm")))
    for group, v in criteria.items():
        print(f"{group}: mean over {v['tasks']} tasks of the median chamfer {v['chamfer_mm']:.2f} mm, "
              f"of the mean rotation {v['rot_deg']:.1f} deg")
    print(f"{len(rows)} key-frames in {time.time() - t0:.0f} s ({np.mean([r['seconds'] for r in rows]):.2f} s each)")
    if args.json is not None:
        from ms_imagine.usage import write_json

        write_json(args.json, dict(policy=args.policy, data=args.data, checkpoint=args.checkpoint, demos=args.demos,
                                   refine=args.refine, candidates=args.candidates, summary=summary, criteria=criteria,
                                   samples=rows) | ({"refine_metric": args.refine_metric, "refine_average": args.refine_average}
                                                  if args.refine == "demos" else {}))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(run(Args, main))
