"""`ms-imagine eval`: ManiSkill-style evaluation of the Imagination Policy or the key-frame expert.

    ms-imagine eval -e StackWine-v1 --policy imagine [--checkpoint DIR] -n 25 [--seed 10000] [--runs 3] \
        [--json out.json] [--video-dir videos/]
    ms-imagine eval -e rlbench --policy expert -n 25      # a table over the six RLBench tasks, like the paper's
    ms-imagine eval -e all --policy expert -n 50 --seed 0 # every task

Protocol (ManiSkill's fair evaluation): the env is reconfigured every episode (reconfiguration_freq=1),
terminations are ignored, and each episode runs the agent's whole key-frame sequence. `success_once` (success at
any step) is the main metric, with `success_at_end` and `episode_len` beside it. Episode i uses env seed S + i;
run r uses policy seed `policy_seed + r`. Test seeds start at 10000 by default, disjoint from demo seeds (0 up).
A planning failure or an exception fails that episode and is counted; Ctrl-C stops and still writes the JSON for
the episodes done.
"""

from __future__ import annotations

import math
import os
import sys
import time
import traceback
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Literal, Optional

import numpy as np
import tyro

from ms_imagine.eval.loading import (SHIPPED_DEMOS, check_demos_cover, demo_policy, input_paths, load_policy,
                                     model_folders, shipped_models, uses_demo_set)
from ms_imagine.usage import (INTERRUPTED, UsageError, at_least, choice, output_dir, output_file, raise_if_interrupted,
                              seed_range, write_json)

TEST_SEED = 10_000  # demos are generated from seed 0 upwards; evaluation seeds start here
SETTLE_STEPS = 10  # steps held after the agent's last key-frame, before success_at_end is read


@dataclass
class Args:
    env_id: Annotated[str, tyro.conf.arg(aliases=["-e"])] = "StackWine-v1"
    """env id (the "ms_imagine:" prefix is accepted), a task group (rlbench, real-robot, long-horizon, articulated,
    ablation), or "all" for every task"""
    policy: Literal["imagine", "expert", "match", "pose"] = "imagine"
    """imagine: the Imagination Policy; expert: the ground-truth key-frame poses (the paper's upper bound); match: the
    training-free baseline that registers the observed clouds to the demos of --data; pose: the direct relative-pose
    baseline of --checkpoint (`ms-imagine train --predicts pose`)"""
    data: Optional[str] = None
    """--policy match, or --refine demos: the training set (`ms-imagine demos convert`) whose demos it registers to;
    --refine demos with shipped models that ship their demos: default those (demos.h5 beside them)"""
    checkpoint: Optional[str] = None
    """folder holding the pick and place checkpoints (pick.pt / place.pt, or training folders pick/ and place/);
    default: each task's shipped models (its MODELS folder of ms_imagine/checkpoints; the pose baseline's is
    MODELS_pose)"""
    num_episodes: Annotated[int, tyro.conf.arg(aliases=["-n"])] = 10
    """episodes per run"""
    seed: int = TEST_SEED
    """episode i uses env seed seed + i"""
    runs: int = 1
    """evaluation runs, each with its own policy seed"""
    policy_seed: int = 0
    """run r samples the flow with seed policy_seed + r"""
    flow_steps: Annotated[Optional[int], tyro.conf.arg(aliases=["--steps"])] = None
    """Euler steps per generation (default: the checkpoint's config; --steps is a deprecated alias)"""
    refine: Literal["auto", "none", "icp", "demos"] = "auto"
    """--policy imagine: icp refines each Kabsch fit by registering the observed cloud onto the imagined one; demos
    snaps each key-frame to the nearest of those registered from the demos of --data; auto, for each task: demos
    with --data, or with shipped models that ship their demos (demos.h5 beside them), else none"""
    refine_metric: Literal["pose", "chamfer"] = "pose"
    """--refine demos: the distance to the imagined key-frame (ms_imagine.policy.demo_refine): pose (centroid + 5 cm
    per radian) or chamfer (blind to turns about an axis of symmetry)"""
    refine_average: bool = False
    """--refine demos: each place key-frame the mean of the demos that agree with the snapped one (an averaged frame;
    ms_imagine.policy.demo_refine)"""
    reobserve: bool = False
    """render again after the grasp and plan the place from the object as held"""
    grasp_settle: bool = False
    """--policy match, --refine demos (without --reobserve): plan the place for the object settled in the hand as
    the grasp's demos' objects did when their fingers closed (the training set's held poses; where they settled
    differently, one render after the lift tells which way this one did); default: held rigidly as it lay"""
    candidates: int = 8
    """generations per key-frame (one batch): the consensus one is executed, the others tried where it cannot be
    planned"""
    camera_size: int = 128
    """camera resolution"""
    json: Optional[str] = None
    """write the results here (atomically)"""
    video_dir: Optional[str] = None
    """write one mp4 per episode here"""
    video_size: int = 256
    """video resolution (square; the render camera's default is 512)"""
    video_every: int = 2
    """render a video frame every this many control steps (the fps is divided by it, so videos keep real time)"""
    image_dir: Optional[str] = None
    """write per-episode imagination PNGs here (default: next to the videos or the JSON)"""
    quiet: bool = False
    """no progress bar"""


# ---------------------------------------------------------------------------------------------------------------


def resolve_refine(args: Args, env_id: str) -> Args:
    """args for one task with --refine auto decided and --data defaulted (see Args.refine and Args.data): each task
    by its own shipped models, so `-e all` runs every task as `-e ID` would."""
    shipped = None
    if args.policy == "imagine" and args.checkpoint is None:
        folder = shipped_models(env_id)
        demos = folder / SHIPPED_DEMOS if folder is not None else None
        shipped = str(demos) if demos is not None and demos.is_file() else None
    refine = args.refine
    if refine == "auto":
        refine = "demos" if args.policy == "imagine" and (args.data or shipped) else "none"
    data = shipped if refine == "demos" and args.data is None else args.data
    return replace(args, refine=refine, data=data)


def check_policy_covers(policy, env) -> list[str]:
    """Warnings for key-frame texts of this task that the checkpoint was not trained on."""
    from ms_imagine.dataset import conditioning_text

    out = []
    base = env.unwrapped
    for kf in base.keyframes(0):
        kind = "pick" if kf.kind == "pick" else "place"
        known = policy.instructions(kind)
        text = conditioning_text(kf.kind, kf.instruction)
        if known and text not in known:
            out.append(f"{base.spec.id}: the {kind} checkpoint was not trained on {text!r}")
    envs = {k for kind in ("pick", "place") for k in ((policy.info.get(kind) or {}).get("data_summary") or {}).get("env_ids", {})}
    if envs and base.spec.id not in envs:
        out.append(f"{base.spec.id}: the checkpoint was trained on {sorted(envs)} only")
    return out


def check_settling_known(agent, policy, env_id: str) -> list[str]:
    """A warning where --grasp-settle cannot apply: the demo set records no grasp settling for this task."""
    from ms_imagine.policy.match import MatchPolicy

    demos = policy if isinstance(policy, MatchPolicy) else getattr(policy, "demos", None)
    if getattr(agent, "settle", False) and isinstance(demos, MatchPolicy) and not demos.knows_settling(env_id):
        return [f"{env_id}: the demo set records no grasp settling (converted without held poses): the place is "
                f"planned for the object held rigidly as it lay; reconvert it with `ms-imagine demos convert`"]
    return []


def make_env(env_id: str, camera_size: int, video_size: Optional[int] = None):
    """The evaluation env (no observation rendering: agents render at decision points); video_size: also a render
    camera of that resolution for videos."""
    import gymnasium as gym

    import ms_imagine  # noqa: F401

    video = dict(render_mode="rgb_array", human_render_camera_configs=dict(width=video_size, height=video_size))
    return gym.make(env_id, obs_mode="none", control_mode="pd_joint_pos", reconfiguration_freq=1,
                    camera_size=camera_size, **(video if video_size else {}))


def image_root(args: Args) -> Optional[str]:
    """Where the imagination pictures go: --image-dir, else beside the videos or the JSON."""
    return args.image_dir or args.video_dir or (str(Path(args.json).parent) if args.json else None)


def std_err(values: list[float]) -> float:
    if len(values) < 2:
        return 0.0
    return float(np.std(values, ddof=1) / math.sqrt(len(values)))


def _stage_metrics(info: dict) -> dict:
    """Per-stage success flags a multi-stage task reports (keys ending in _success, besides success; multi-cycle
    tasks: cycle1_success, cycle2_success, ...), read from evaluate() after the episode."""
    return {k: bool(np.asarray(v).reshape(-1)[0]) for k, v in info.items() if k.endswith("_success")}


def run_episode(env, log, agent, seed: int, max_steps: int, image_path: Optional[Path]) -> dict:
    t0 = time.time()
    log.reset(seed=seed)
    raise_if_interrupted()  # a Ctrl-C during the reset's scene teardown is swallowed there (usage.catch_interrupts)
    error, failed_stage, result = None, None, None
    try:
        result = agent.run_episode(log)
        failed_stage = result.exec.failed_stage
        for _ in range(SETTLE_STEPS):
            log.step(_hold_action(env))
    except Exception as e:  # noqa: BLE001 - one broken episode must not end the evaluation
        error = f"{type(e).__name__}: {e}"
        traceback.print_exc(limit=2, file=sys.stderr)
    succ = log.successes[: max_steps + 1]
    info = env.unwrapped.evaluate()
    ep = dict(seed=seed, success_once=bool(any(succ)), success_at_end=bool(succ[-1]) if succ else False,
              episode_len=min(log.steps, max_steps), wall_s=round(time.time() - t0, 3),
              failed_stage=failed_stage, error=error, instruction=env.unwrapped.instruction[0],
              **_stage_metrics({k: v for k, v in info.items()}))
    if result is not None:  # the step at which each key-frame (of each cycle: "pick_1", ...) was reached
        ep["keyframe_steps"] = {k: int(v) for k, v in result.exec.keyframe_steps.items()}
        ep["held_after_pick"] = {k: bool(v) for k, v in result.exec.held_after_pick.items()}
        # the ground truth a policy planning from the first observation does not see (ExecResult.grasp_shift)
        ep["grasp_shift"] = {k: {"mm": round(mm, 3), "deg": round(deg, 3)}
                             for k, (mm, deg) in result.exec.grasp_shift.items()}
        ep["preplace_error"] = {k: {"mm": round(mm, 3), "deg": round(deg, 3)}
                                for k, (mm, deg) in result.exec.preplace_error.items()}
    if image_path is not None and result is not None and result.imaginations:
        from ms_imagine.eval.plots import imagination_png

        ep["image"] = str(imagination_png(result.imaginations, image_path, title=f"{env.unwrapped.spec.id} seed {seed}"))
    return ep


def _hold_action(env):
    """pd_joint_pos action that holds the arm where it is and keeps the gripper as it is."""
    base = env.unwrapped
    qpos = base.agent.robot.get_qpos()[0].cpu().numpy()
    gripper = 1.0 if qpos[-1] > 0.02 else -1.0
    return np.concatenate([qpos[:7], [gripper]]).astype(np.float32)


def evaluate_task(args: Args, env_id: str, policies: list) -> dict:
    """All runs of one task -> the result dict (JSON layout)."""
    from tqdm import tqdm

    from ms_imagine.eval.agents import ExpertAgent, ImagineAgent
    from ms_imagine.wrappers import SparseVideoRecorder, StepLog

    video = args.video_dir is not None
    env = make_env(env_id, args.camera_size, args.video_size if video else None)
    max_steps = env.unwrapped.spec.max_episode_steps or 10**9
    wrapped = env
    if video:
        wrapped = SparseVideoRecorder(env, str(Path(args.video_dir) / env_id), every=args.video_every,
                                      save_on_reset=True)
    log = StepLog(wrapped)
    images = image_root(args)
    out = dict(env_id=env_id, policy=args.policy, checkpoint=None, num_episodes=args.num_episodes,
               runs=args.runs, seed=args.seed, episodes=[], warnings=[])
    if args.refine != "none":
        out["refine"] = args.refine
    if args.refine == "demos":
        out["refine_metric"] = args.refine_metric
        out["refine_average"] = args.refine_average
    if (args.policy == "match" or args.refine == "demos") and not args.reobserve:
        out["grasp_settle"] = args.grasp_settle
    interrupted = False
    try:
        for r in range(args.runs):
            if args.policy == "expert":
                agent = ExpertAgent()
            elif args.policy == "match":
                policy = policies[r]
                out["checkpoint"] = {"data": args.data}
                agent = ImagineAgent(policy, candidates=args.candidates, settle=args.grasp_settle)
            else:
                policy = policies[r]
                out["checkpoint"] = {k: v["path"] for k, v in policy.info.items()}
                if args.refine == "demos":
                    out["checkpoint"]["data"] = args.data
                agent = ImagineAgent(policy, steps=args.flow_steps, reobserve=args.reobserve, candidates=args.candidates,
                                     settle=args.grasp_settle)
            if args.policy != "expert":
                out["demos"] = policy_demos(policy, env_id)
            episodes = []
            bar = tqdm(range(args.num_episodes), desc=f"{env_id} run {r}", dynamic_ncols=True, disable=args.quiet)
            for i in bar:
                if r == 0 and i == 0 and args.policy != "expert":
                    log.reset(seed=args.seed)
                    for w in check_policy_covers(policy, env) + check_settling_known(agent, policy, env_id):
                        warnings.warn(w)
                        out["warnings"].append(w)
                img = (Path(images) / env_id / f"run{r}_seed{args.seed + i}.png") if images and args.policy != "expert" else None
                ep = run_episode(env, log, agent, args.seed + i, max_steps, img)
                ep.update(run=r, episode=i)
                episodes.append(ep)
                out["episodes"].append(ep)
                bar.set_postfix(success_once=np.mean([e["success_once"] for e in episodes]))
            bar.close()
            tqdm.write(f"{env_id} run {r}: " + "  ".join(f"{k}: {v:.4f}" for k, v in _summarise(episodes).items()))
    except KeyboardInterrupt:
        interrupted = True
        print(f"\ninterrupted: writing the {len(out['episodes'])} episodes done", file=sys.stderr)
    finally:
        if video:
            wrapped.close()
        else:
            env.close()
    eps = out["episodes"]
    out.update(_summarise(eps) if eps else dict(success_once=0.0, success_at_end=0.0, episode_len=0.0))
    # runs are the unit of the standard error (a run cut short by Ctrl-C counts with the episodes it has)
    per_run = [_summarise([e for e in eps if e["run"] == r])["success_once"] for r in sorted({e["run"] for e in eps})]
    out["success_once_per_run"] = per_run
    out["success_once"] = float(np.mean(per_run)) if per_run else 0.0
    out["std_err"] = std_err(per_run) if len(per_run) > 1 else _binomial_se(out["success_once"], len(eps))
    out["interrupted"] = interrupted
    stages = sorted({k for e in out["episodes"] for k in e if k.endswith("_success")})
    if stages:
        out["stages"] = {k: float(np.mean([e.get(k, False) for e in out["episodes"]])) for k in stages}
    return out


def policy_demos(policy, env_id: str) -> int | None:
    """How many demos of env_id the policy learned from (every model of it the same), None where unknown."""
    from ms_imagine.dataset import demos_of_task

    counts = {demos_of_task(v.get("data_summary"), env_id) for v in policy.info.values()}
    return counts.pop() if len(counts) == 1 else None


def _binomial_se(p: float, n: int) -> float:
    return float(math.sqrt(p * (1 - p) / n)) if n else 0.0


def _summarise(episodes: list[dict]) -> dict:
    return dict(success_once=float(np.mean([e["success_once"] for e in episodes])),
                success_at_end=float(np.mean([e["success_at_end"] for e in episodes])),
                episode_len=float(np.mean([e["episode_len"] for e in episodes])))


def print_table(results: list[dict], policy: str) -> None:
    from ms_imagine.eval.paper import paper_row, paper_success, short_name

    print(f"\n{'task':<18} {'success_once':>14} {'at_end':>8} {'len':>6}   paper (10 demos / expert)")
    for r in results:
        name = short_name(r["env_id"])
        paper = paper_success(r["env_id"], paper_row(policy))
        ps = f"{paper:.2f}" if paper is not None else "-"
        print(f"{name:<18} {100 * r['success_once']:>7.2f} +- {100 * r['std_err']:<5.2f}"
              f"{100 * r['success_at_end']:>7.1f} {r['episode_len']:>6.0f}   {ps}")


def resolve_env_ids(name: str) -> list[str]:
    """-e: an env id (with or without the "ms_imagine:" prefix), a task group, or "all"."""
    from ms_imagine.tasks.registry import TASK_GROUPS, task_ids

    name = choice("-e", name.removeprefix("ms_imagine:"), [*task_ids(), "all", *TASK_GROUPS], "env id or group")
    if name == "all":
        return task_ids()
    if name in TASK_GROUPS:
        return task_ids(name)
    return [name]


def main(args: Args) -> int:
    for flag, value in (("--num-episodes", args.num_episodes), ("--runs", args.runs), ("--flow-steps", args.flow_steps),
                        ("--candidates", args.candidates), ("--camera-size", args.camera_size),
                        ("--video-size", args.video_size), ("--video-every", args.video_every)):
        at_least(flag, value, 1)
    seed_range("--seed", args.seed, count=args.num_episodes)
    seed_range("--policy-seed", args.policy_seed, count=args.runs)
    for flag, given, allowed in (("--checkpoint", args.checkpoint is not None, ("imagine", "pose")),
                                 ("--refine", args.refine not in ("none", "auto"), ("imagine", "pose"))):
        if given and args.policy not in allowed:
            raise UsageError(f"{flag} is for --policy {' / '.join(allowed)}; this is --policy {args.policy}")
    env_ids = resolve_env_ids(args.env_id)
    tasks = {e: resolve_refine(args, e) for e in env_ids}  # each task's own resolved options
    uses_demos = {e: uses_demo_set(a.policy, a.refine, a.refine_metric, "--data", a.data, a.refine_average)
                  for e, a in tasks.items()}
    if args.grasp_settle and (args.reobserve or not all(uses_demos.values())):
        raise UsageError("--grasp-settle is for --policy match or --refine demos, without --reobserve (which sees the "
                         "object as held)")
    folders = model_folders(args.checkpoint, env_ids, args.policy) if args.policy in ("imagine", "pose") else {}
    data_paths = list(dict.fromkeys(a.data for a in tasks.values() if a.data is not None))
    replaced = args.json is not None and Path(args.json).is_file()
    if args.json is not None:
        output_file("--json", args.json, inputs=[*data_paths, *input_paths(set(folders.values()))])
    for flag, folder in (("--video-dir", args.video_dir), ("--image-dir", args.image_dir)):
        if folder is not None:
            if args.json is not None and os.path.realpath(folder) == os.path.realpath(args.json):
                raise UsageError(f"{flag} {folder} is the --json file; give a folder of its own")
            output_dir(flag, folder)
    # a task has a demo set exactly where its policy registers to one (uses_demo_set); deterministic, one
    # MatchPolicy per demo set serves every run and every task of it
    demo_sets = {path: demo_policy("--data", path) for path in data_paths}
    for path, demos in demo_sets.items():
        check_demos_cover("--data", path, demos, [e for e, a in tasks.items() if a.data == path])
    policies: dict[str, list] = {}  # env id -> one policy per run
    loaded: dict[tuple, list] = {}  # (model folder, refine, demo set) -> one policy per run
    for e, a in tasks.items():
        demos = demo_sets.get(a.data)
        if a.policy == "match":
            policies[e] = [demos] * a.runs
        elif e in folders:
            key = (folders[e], a.refine, a.data)
            if key not in loaded:
                loaded[key] = [load_policy(folders[e], a.policy_seed + r, a.flow_steps, a.refine, a.policy,
                                           demos=demos, refine_metric=a.refine_metric,
                                           refine_average=a.refine_average) for r in range(a.runs)]
            policies[e] = loaded[key]
    results = []
    for env_id in env_ids:
        res = evaluate_task(tasks[env_id], env_id, policies.get(env_id, []))
        results.append(res)
        stages = "".join(f"  {k}: {v:.4f}" for k, v in res.get("stages", {}).items())  # multi-stage tasks
        print(f"{env_id}: success_once: {res['success_once']:.4f} +- {res['std_err']:.4f}  "
              f"success_at_end: {res['success_at_end']:.4f}  episode_len: {res['episode_len']:.1f}{stages}")
        if res["interrupted"]:
            break
    if len(results) > 1:
        print_table(results, args.policy)
    if args.json:
        write_json(args.json, results[0] if len(results) == 1 else dict(policy=args.policy, tasks=results))
        print(f"wrote {args.json}" + (" (replacing the earlier file)" if replaced else ""))
        if len(results) > 1:
            from ms_imagine.eval.plots import success_bar_chart
            from ms_imagine.eval.report import Evaluation

            demos = {r.get("demos") for r in results}
            evaluation = Evaluation(Path(args.json).stem, args.policy, demos.pop() if len(demos) == 1 else None, results)
            png = success_bar_chart([evaluation], Path(args.json).with_suffix(".png"))
            print(f"wrote {png}")
    for label, root, pattern in (("videos", args.video_dir, "*.mp4"), ("imagination pictures", image_root(args), "*.png")):
        for env_id in env_ids if root is not None else ():
            found = len(list((Path(root) / env_id).glob(pattern)))
            if found:
                print(f"{label}: {Path(root) / env_id}/ ({found} {pattern[2:]})")
    return INTERRUPTED if any(r["interrupted"] for r in results) else 0


if __name__ == "__main__":
    from ms_imagine.usage import run

    sys.exit(run(Args, main))
