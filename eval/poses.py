"""`ms-imagine eval-poses`: the fast proxy for success. Each key-frame of held-out demos, predicted from the demo's own
observed clouds, against the demo's pose: minutes, not the hour a success-rate run takes.

    ms-imagine eval-poses --data held_out.h5 [--policy imagine] [--checkpoint DIR] [--json out.json]
    ms-imagine eval-poses --data held_out.h5 --policy match --demos train.h5

Any key-frame policy of `ms-imagine eval` (ms_imagine.policies.KeyframePolicy) with the same options and defaults.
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
from typing import Annotated, Generic, Optional, TypeVar

import numpy as np
import tyro

from ms_imagine.usage import UsageError, at_least, input_file, output_file, run, seed_range

__all__ = ["Args", "main", "pose_errors", "selection_criteria"]

O = TypeVar("O")


@dataclass
class Args(Generic[O]):
    options: Annotated[O, tyro.conf.arg(name=""), tyro.conf.OmitArgPrefixes]
    """the chosen policy's own options"""
    data: str
    """held-out training-set file: the key-frames to predict"""
    policy: str = "imagine"
    """a key-frame policy of `ms-imagine eval` (imagine, pose, match, or MODULE:CLASS / path/to/file.py:CLASS); the
    options below are this policy's (`--policy NAME --help` lists another's)"""
    limit: Optional[int] = None
    """score at most this many samples"""
    seed: int = 0
    """policy seed (the flow's noise and point draws)"""
    json: Optional[str] = None
    """write per-sample errors and the summary here"""


def args_class(argv: list[str]):
    from ms_imagine.eval.run import policy_args_class

    return policy_args_class(Args, argv)


def make_args(policy: str = "imagine", **kw) -> Args:
    """Args from keywords: ``make_args(data="val.h5", policy="match", demos="train.h5")``."""
    from ms_imagine.eval.run import policy_args

    return policy_args(Args, policy, **kw)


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


def _policies(args: Args, env_ids: list[str]):
    """{env id: the policy that predicts its key-frames}: one per distinct resolved options, so tasks that share
    their models and demos share one policy (and its random stream), as one model scored on all of them."""
    from ms_imagine.policies import KeyframePolicy, policy_class

    cls = policy_class(args.policy)
    if not issubclass(cls, KeyframePolicy):
        raise UsageError(f"--policy {args.policy}: eval-poses scores key-frame policies; this one runs whole episodes")
    resolved = {e: cls.resolve(args.options, e) for e in env_ids}
    built: dict = {}
    out = {}
    for e, options in resolved.items():
        key = repr(options)
        if key not in built:
            built[key] = cls.create(options, e, args.seed)
        out[e] = built[key]
    return cls, resolved, out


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
    at_least("--limit", args.limit, 1)
    seed_range("--seed", args.seed)
    data = input_file("--data", args.data)  # (these three before torch is imported: answered in a second)
    from ms_imagine.dataset import TrainingSetError, read_training_set, tcp_in_gripper_attr
    from ms_imagine.geometry import invert_transform
    from ms_imagine.policies.base import options_record

    try:
        samples, attrs = read_training_set(data)
        tcp_in_gripper = tcp_in_gripper_attr(attrs, args.data)
    except TrainingSetError as e:
        raise UsageError(f"--data: {e}") from None
    cls, resolved, policies = _policies(args, sorted({s.env_id for s in samples}))
    if args.json is not None:
        output_file("--json", args.json, inputs=[args.data, *(p for o in resolved.values() for p in cls.files(o))])
    rows, t0 = [], time.time()
    samples = [s for s in samples if ("pick" if s.kind == "pick" else "place") in policies[s.env_id].kinds]
    if not samples:
        raise UsageError(f"--data {args.data}: no key-frames of the kinds this checkpoint has models for")
    for s in samples[: args.limit]:
        policy = policies[s.env_id]
        pb = s.pb[:, :3].astype(np.float64)
        if s.kind == "pick":
            im = policy.predict_pick(s.pb, s.instruction)
            # the object in the data's canonical gripper frame (that of its T_b)
            pred = invert_transform(im.pose @ invert_transform(np.eye(4) if tcp_in_gripper is None else tcp_in_gripper))
            true = s.Tb.astype(np.float64)
        else:
            im = policy.predict_place(s.pa, s.pb, s.instruction, np.eye(4), s.kind)
            pred, true = im.motion, invert_transform(s.Ta.astype(np.float64)) @ s.Tb.astype(np.float64)
        rows.append(dict(env_id=s.env_id, kind=s.kind, source=s.source, seconds=im.seconds,
                         fallbacks=int(im.extra.get("fallbacks", 0)),  # (demo_refine's FLIPPED)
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

        options = {e: options_record(o) for e, o in resolved.items()}
        labels = sorted({cls.label(o) for o in resolved.values()})
        write_json(args.json, dict(policy=args.policy, policy_label="/".join(labels), policy_options=options,
                                   data=args.data, seed=args.seed, summary=summary, criteria=criteria, samples=rows))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(run(args_class, main))
