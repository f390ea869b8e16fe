"""`ms-imagine eval`: ManiSkill-style evaluation of a policy: this package's (imagine, pose, match, expert) or another
project's (--policy MODULE:CLASS or path/to/file.py:CLASS; ms_imagine.policies.base says what it implements).

    ms-imagine eval -e StackWine-v1 [--policy imagine] -n 25 [--seed 10000] [--runs 3] [--json out.json] \
        [--video-dir videos/]
    ms-imagine eval -e rlbench --policy expert -n 25      # a table over the six RLBench tasks, like the paper's
    ms-imagine eval -e all --policy expert -n 50 --seed 0 # every task
    ms-imagine eval --policy match --help                 # a policy's own options

Each policy takes its own options (a flag of another policy is refused) and decides its defaults for each task, so
`-e all` runs every task as `-e ID` would; the resolved options are printed once per task and recorded in the JSON,
with the package version and the sha256 of every file the policy read.

Protocol (ManiSkill's fair evaluation): the env is reconfigured every episode (reconfiguration_freq=1),
terminations are ignored, and each episode runs the agent's whole key-frame sequence. `success_once` (success at
any step) is the main metric, with `success_at_end` and `episode_len` beside it. Episode i uses env seed S + i;
run r builds the policy with seed `policy_seed + r` (for each task afresh, so a task's episodes do not depend on the
tasks run before it). Test seeds start at 10000 by default, disjoint from demo seeds (0 up). A planning failure or an
exception fails that episode and is counted; Ctrl-C stops and still writes the JSON for the episodes done.
"""

from __future__ import annotations

import hashlib
import math
import sys
import time
import traceback
import warnings
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, Generic, Optional, TypeVar

import numpy as np
import tyro

from ms_imagine.usage import (INTERRUPTED, UsageError, at_least, choice, output_dir, output_file,
                              raise_if_interrupted, seed_range, write_json)

TEST_SEED = 10_000  # demos are generated from seed 0 upwards; evaluation seeds start here
FINAL_HOLD_STEPS = 10  # steps held after the agent's last key-frame, before success_at_end is read
DEFAULT_POLICY = "imagine"

O = TypeVar("O")


@dataclass
class Args(Generic[O]):
    options: Annotated[O, tyro.conf.arg(name=""), tyro.conf.OmitArgPrefixes]
    """the chosen policy's own options"""
    env_id: Annotated[str, tyro.conf.arg(aliases=["-e"])] = "StackWine-v1"
    """env id (the "ms_imagine:" prefix is accepted), a task group (rlbench, real-robot, long-horizon, articulated,
    ablation), or "all" for every task"""
    policy: str = DEFAULT_POLICY
    """imagine: the Imagination Policy; pose: the direct relative-pose baseline; match: the training-free baseline
    that registers the observed clouds to demos; expert: the ground-truth key-frame poses (the paper's upper bound);
    or another project's policy, MODULE:CLASS or path/to/file.py:CLASS. The options below are this policy's
    (`--policy NAME --help` lists another's)"""
    num_episodes: Annotated[int, tyro.conf.arg(aliases=["-n"])] = 10
    """episodes per run"""
    seed: int = TEST_SEED
    """episode i uses env seed seed + i"""
    runs: int = 1
    """evaluation runs, each with its own policy seed"""
    policy_seed: int = 0
    """run r builds the policy with seed policy_seed + r (the flow's noise and point draws)"""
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
    num_procs: int = 1
    """worker processes (ManiSkill's name): the runs of every task are dealt to them, each run in one process with
    its own simulator and policy, so the JSON is the serial one's; a worker that dies has its run tried once more"""
    resume: bool = False
    """continue the evaluation of --json: the runs it finished are kept, the others run (again, whole)"""


def _given_policy(argv: list[str]) -> str:
    """The --policy of a command line (the last one given), before it is parsed."""
    spec = DEFAULT_POLICY
    for i, token in enumerate(argv):
        if token == "--policy" and i + 1 < len(argv):
            spec = argv[i + 1]
        elif token.startswith("--policy="):
            spec = token.split("=", 1)[1]
    return spec


def check_policy_flags(argv: list[str], cls, common: list[str]) -> None:
    """A flag of another of this package's policies, given to this one, is a UsageError that says whose it is."""
    from ms_imagine.policies import policy_class, policy_names
    from ms_imagine.usage import flags

    own = set(flags(cls.Options)) | set(common)
    for token in argv:
        word = token.split("=", 1)[0]
        if not word.startswith("--") or word in own or word in ("--help",):
            continue
        owners = [n for n in policy_names() if word in flags(policy_class(n).Options)]
        if owners:
            mine = ", ".join(flags(cls.Options)) or "none"
            raise UsageError(f"{word} is an option of --policy {' / '.join(owners)}, not of --policy "
                             f"{cls.name or cls.__name__} (its options: {mine})")


def policy_args_class(generic, argv: list[str]):
    """``generic[Options]`` for the --policy of ``argv`` (the command's flags and that policy's own options): a
    flag of another policy is refused first."""
    from ms_imagine.policies import policy_class
    from ms_imagine.usage import flags

    cls = policy_class(_given_policy(argv))
    check_policy_flags(argv, cls, flags(generic[cls.Options]))
    return generic[cls.Options]


def args_class(argv: list[str]):
    """eval's Args for the --policy of ``argv``."""
    return policy_args_class(Args, argv)


def policy_args(generic, policy: str, **kw):
    """``generic[Options]`` from keywords, the command's and the policy's options alike (for scripts and tests)."""
    from ms_imagine.policies import policy_class

    cls = policy_class(policy)
    own = {f.name for f in fields(cls.Options)}
    unknown = set(kw) - own - {f.name for f in fields(generic)}
    if unknown:
        raise UsageError(f"not options of this command or of --policy {policy}: {', '.join(sorted(unknown))}")
    options = cls.Options(**{k: v for k, v in kw.items() if k in own})
    return generic[cls.Options](options=options, policy=policy, **{k: v for k, v in kw.items() if k not in own})


def make_args(policy: str = DEFAULT_POLICY, **kw) -> Args:
    """eval's Args from keywords: ``make_args(env_id="PhoneOnBase-v1", policy="match", candidates=4)``."""
    return policy_args(Args, policy, **kw)


# ---------------------------------------------------------------------------------------------------------------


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
        for _ in range(FINAL_HOLD_STEPS):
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
        ep["pose_chosen"] = dict(result.exec.pose_chosen)  # 0: the policy's first choice was reachable
        # the ground truth a policy planning from the first observation does not see (ExecResult.grasp_shift)
        ep["grasp_shift"] = {k: {"mm": round(mm, 3), "deg": round(deg, 3)}
                             for k, (mm, deg) in result.exec.grasp_shift.items()}
        ep["preplace_error"] = {k: {"mm": round(mm, 3), "deg": round(deg, 3)}
                                for k, (mm, deg) in result.exec.preplace_error.items()}
    imagined = [p for p in result.predictions if hasattr(p, "generated_world")] if result is not None else []
    if image_path is not None and imagined:  # (a prediction without an imagined cloud has nothing to draw)
        from ms_imagine.eval.plots import imagination_png

        ep["image"] = str(imagination_png(imagined, image_path, title=f"{env.unwrapped.spec.id} seed {seed}"))
    return ep


def _hold_action(env):
    """pd_joint_pos action that holds the arm where it is and keeps the gripper as it is."""
    base = env.unwrapped
    qpos = base.agent.robot.get_qpos()[0].cpu().numpy()
    gripper = 1.0 if qpos[-1] > 0.02 else -1.0
    return np.concatenate([qpos[:7], [gripper]]).astype(np.float32)


def run_unit(args: Args, env_id: str, policy, r: int, on_episode=None, bar: bool = True) -> dict:
    """Run r of one task with its policy (a unit of work: a fresh env, so it runs alike in any process) ->
    {"run", "episodes", "warnings", "interrupted"}; ``on_episode(episode)`` after each."""
    from tqdm import tqdm

    from ms_imagine.eval.agents import as_agent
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
    out = dict(run=r, episodes=[], warnings=[], interrupted=False)
    agent = as_agent(policy)
    try:
        progress = tqdm(range(args.num_episodes), desc=f"{env_id} run {r}", dynamic_ncols=True,
                        disable=args.quiet or not bar)
        for i in progress:
            seed = args.seed + i
            if r == 0 and i == 0:
                log.reset(seed=seed)
                for w in policy.warnings(env):
                    warnings.warn(w)
                    out["warnings"].append(w)
            if video:
                wrapped.name_next_episode(f"run{r}_seed{seed}")
            img = Path(images) / env_id / f"run{r}_seed{seed}.png" if images else None
            ep = run_episode(env, log, agent, seed, max_steps, img)
            ep.update(run=r, episode=i)
            out["episodes"].append(ep)
            if on_episode is not None:
                on_episode(ep)
            progress.set_postfix(success_once=np.mean([e["success_once"] for e in out["episodes"]]))
        progress.close()
        if bar:
            tqdm.write(f"{env_id} run {r}: " + "  ".join(f"{k}: {v:.4f}"
                                                       for k, v in _summarise(out["episodes"]).items()))
    except KeyboardInterrupt:
        out["interrupted"] = True
    finally:
        if video:
            wrapped.close()
        else:
            env.close()
    return out


def task_result(args: Args, env_id: str, record: dict, demos, units: list[dict]) -> dict:
    """One task's result (JSON layout) from its runs' units so far; unfinished where a run is missing or cut short."""
    units = sorted(units, key=lambda u: u["run"])
    out = dict(env_id=env_id, **record, num_episodes=args.num_episodes, runs=args.runs, seed=args.seed,
               policy_seed=args.policy_seed, camera_size=args.camera_size, demos=demos,
               episodes=[e for u in units for e in u["episodes"]],
               warnings=[w for u in units for w in u["warnings"]])
    unfinished = len(units) < args.runs or any(u["interrupted"] for u in units)
    return summarised(out, unfinished)


def errored_unit(args: Args, r: int, reason: str) -> dict:
    """Run r recorded as failed episodes with the reason, where it could not be run (never dropped, never a success)."""
    eps = [dict(seed=args.seed + i, success_once=False, success_at_end=False, episode_len=0, wall_s=0.0,
                failed_stage=None, error=reason, run=r, episode=i) for i in range(args.num_episodes)]
    return dict(run=r, episodes=eps, warnings=[], interrupted=False)


_ticks = None  # a worker's queue of finished episodes (run_in_processes)


def _worker_start(policy: str, ticks) -> None:
    """A worker process: Ctrl-C kept as in the main process, the policy's module loaded (a file of another project's
    policy too, so its options unpickle), and the queue it reports finished episodes to."""
    from ms_imagine.policies import policy_class
    from ms_imagine.usage import catch_interrupts

    global _ticks
    catch_interrupts()
    policy_class(policy)
    _ticks = ticks


def _run_in_worker(args: Args, env_id: str, options, r: int) -> dict:
    from ms_imagine.policies import policy_class

    policy = policy_class(args.policy).create(options, env_id, args.policy_seed + r)
    return run_unit(args, env_id, policy, r, on_episode=lambda ep: _ticks.put(1), bar=False)


def run_in_processes(args: Args, resolved: dict, todo: list, finished: dict, written) -> bool:
    """The runs ``todo`` [(env id, run)] in --num-procs worker processes; each finished run goes into ``finished``
    and the JSON (``written``). Where a worker dies (killed, out of memory) the pool cannot say whose run it was, so
    each run it had not finished is tried once more in a worker of its own; a run that kills that one too is recorded
    as errored episodes. Returns whether Ctrl-C stopped it (the workers keep the episodes they finished)."""
    import multiprocessing
    import queue
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    from tqdm import tqdm

    ctx = multiprocessing.get_context("spawn")  # (no forked copies of a simulator or of torch's threads)
    ticks = ctx.Manager().Queue()
    bar = tqdm(total=len(todo) * args.num_episodes, desc=f"{len(todo)} runs in {args.num_procs} processes",
               dynamic_ncols=True, disable=args.quiet)

    def pool(workers: int):
        return ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_start, initargs=(args.policy, ticks))

    def drain():
        while True:
            try:
                bar.update(ticks.get_nowait())
            except queue.Empty:
                return

    def collect(futures: dict, on_death) -> bool:
        """Wait for ``futures`` {future: (env id, run)}; True where Ctrl-C came."""
        try:
            while futures:
                ready, _ = wait(futures, timeout=0.5, return_when=FIRST_COMPLETED)
                drain()
                for f in ready:
                    unit = futures.pop(f)
                    try:
                        finished[unit] = f.result()
                    except BrokenProcessPool as e:
                        on_death(unit, e)
                        continue
                    written()
                    if finished[unit]["interrupted"]:
                        return True
        except KeyboardInterrupt:  # the workers had it too: they return the episodes they finished
            for f, unit in futures.items():
                try:
                    finished[unit] = f.result(timeout=120)
                except Exception:  # noqa: BLE001 - a worker that went with the Ctrl-C: its run is not done
                    pass
            written()
            return True
        return False

    def died_again(unit, error) -> None:
        finished[unit] = errored_unit(args, unit[1], f"its worker died, and again when it ran alone ({error})")

    suspects: list = []
    with pool(args.num_procs) as shared:
        interrupted = collect({shared.submit(_run_in_worker, args, e, resolved[e], r): (e, r) for e, r in todo},
                              lambda unit, e: suspects.append(unit))
    for i in range(0, len(suspects), args.num_procs):  # each alone: a second death is its own
        if interrupted:
            break
        batch = suspects[i: i + args.num_procs]
        alone = [pool(1) for _ in batch]
        try:
            interrupted = collect({p.submit(_run_in_worker, args, e, resolved[e], r): (e, r)
                                   for p, (e, r) in zip(alone, batch)}, died_again)
        finally:
            for p in alone:
                p.shutdown()
        written()
    drain()
    bar.close()
    return interrupted


def previous_units(args: Args, records: dict) -> dict:
    """--resume: the runs the evaluation in --json finished {(env id, run): unit}; a JSON of another evaluation (other
    tasks, policy, options or protocol) is a UsageError."""
    import json

    if args.json is None or not Path(args.json).is_file():
        raise UsageError("--resume continues the evaluation in --json FILE; give the FILE it wrote")
    try:
        data = json.loads(Path(args.json).read_text())
        tasks = data["tasks"] if "tasks" in data else [data]
        by_task = {t["env_id"]: t for t in tasks}
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise UsageError(f"--resume: {args.json} is not an evaluation JSON ({e})") from None
    other = sorted(set(by_task) - set(records))
    if other:
        raise UsageError(f"--resume: {args.json} evaluates {', '.join(other)} too; give the same -e")
    same = dict(num_episodes=args.num_episodes, runs=args.runs, seed=args.seed, policy_seed=args.policy_seed,
                camera_size=args.camera_size)
    units = {}
    for env_id, t in by_task.items():
        expected = {**same, "policy_label": records[env_id]["policy_label"],
                    "policy_options": records[env_id]["policy_options"]}
        for key, value in expected.items():
            if t.get(key) != value:
                raise UsageError(f"--resume: {args.json} has {key} {t.get(key)!r} for {env_id}; this evaluation "
                                 f"{value!r}")
        for r in range(args.runs):
            eps = [ep for ep in t["episodes"] if ep.get("run") == r]
            if len(eps) == args.num_episodes:
                units[env_id, r] = dict(run=r, episodes=eps, warnings=t.get("warnings", []) if r == 0 else [],
                                        interrupted=False)
    return units


def summarised(out: dict, interrupted: bool) -> dict:
    """A task's result with its summary (over the episodes it has so far) filled in."""
    out = dict(out)
    eps = out["episodes"]
    out.update(_summarise(eps) if eps else dict(success_once=0.0, success_at_end=0.0, episode_len=0.0))
    # runs are the unit of the standard error (a run cut short by Ctrl-C counts with the episodes it has)
    per_run = [_summarise([e for e in eps if e["run"] == r])["success_once"] for r in sorted({e["run"] for e in eps})]
    out["success_once_per_run"] = per_run
    out["success_once"] = float(np.mean(per_run)) if per_run else 0.0
    out["std_err"] = std_err(per_run) if len(per_run) > 1 else _binomial_se(out["success_once"], len(eps))
    out["interrupted"] = interrupted
    # in how many episodes a policy's first choice could not be planned, per key-frame (its twin is another choice)
    keys = sorted({k for e in eps for k in e.get("pose_chosen", {})})
    out["first_choice_unreachable"] = {k: sum(e["pose_chosen"][k] != 0 for e in eps if k in e.get("pose_chosen", {}))
                                       for k in keys}
    stages = sorted({k for e in out["episodes"] for k in e if k.endswith("_success")})
    if stages:
        out["stages"] = {k: float(np.mean([e.get(k, False) for e in out["episodes"]])) for k in stages}
    return out


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def policy_record(cls, spec: str, options, digests: dict[Path, str]) -> dict:
    """What a result JSON says of its policy: enough to tell what produced it, and to run it again."""
    from importlib.metadata import version

    from ms_imagine.policies.base import options_record

    return dict(policy=spec, policy_label=cls.label(options), policy_title=cls.title(options),
                policy_options=options_record(options),
                paper_row=cls.paper_row, ms_imagine_version=version("ms-imagine"),
                files={str(p): digests[p] for p in cls.files(options) if p in digests})


def _binomial_se(p: float, n: int) -> float:
    return float(math.sqrt(p * (1 - p) / n)) if n else 0.0


def _summarise(episodes: list[dict]) -> dict:
    return dict(success_once=float(np.mean([e["success_once"] for e in episodes])),
                success_at_end=float(np.mean([e["success_at_end"] for e in episodes])),
                episode_len=float(np.mean([e["episode_len"] for e in episodes])))


def print_table(results: list[dict], paper_row: Optional[str]) -> None:
    from ms_imagine.eval.paper import paper_success, short_name

    print(f"\n{'task':<18} {'success_once':>14} {'at_end':>8} {'len':>6}   paper (10 demos / expert)")
    for r in results:
        name = short_name(r["env_id"])
        paper = paper_success(r["env_id"], paper_row) if paper_row else None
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
    from ms_imagine.policies import KeyframePolicy, policy_class

    for flag, value in (("--num-episodes", args.num_episodes), ("--runs", args.runs),
                        ("--camera-size", args.camera_size), ("--video-size", args.video_size),
                        ("--video-every", args.video_every), ("--num-procs", args.num_procs)):
        at_least(flag, value, 1)
    seed_range("--seed", args.seed, count=args.num_episodes)
    seed_range("--policy-seed", args.policy_seed, count=args.runs)
    cls = policy_class(args.policy)
    if not isinstance(args.options, cls.Options):
        raise UsageError(f"--policy {args.policy} takes {cls.Options.__name__}, not {type(args.options).__name__}")
    env_ids = resolve_env_ids(args.env_id)
    resolved = {e: cls.resolve(args.options, e) for e in env_ids}  # each task's own defaults, checked
    inputs = list(dict.fromkeys(p for o in resolved.values() for p in cls.files(o)))
    replaced = args.json is not None and Path(args.json).is_file() and not args.resume
    if args.resume and args.json is None:
        raise UsageError("--resume continues the evaluation in --json FILE; give the FILE it wrote")
    if args.json is not None:
        output_file("--json", args.json, inputs=inputs)
    for flag, folder in (("--video-dir", args.video_dir), ("--image-dir", args.image_dir)):
        if folder is not None:
            if args.json is not None and Path(folder).resolve() == Path(args.json).resolve():
                raise UsageError(f"{flag} {folder} is the --json file; give a folder of its own")
            output_dir(flag, folder)
    digests = {p: sha256(p) for p in inputs if p.is_file()}
    records, first = {}, {}
    for e, options in resolved.items():
        records[e] = policy_record(cls, args.policy, options, digests)
        given = records[e]["policy_options"]
        print(f"{e}: --policy {args.policy} ({records[e]['policy_label']})"
              + (": " + ", ".join(f"{k}={v}" for k, v in given.items()) if given else ""))
        first[e] = cls.create(options, e, args.policy_seed)  # run 0's: every task's is checked before any work
        if isinstance(first[e], KeyframePolicy):
            missing = [k for k in ("pick", "place") if k not in first[e].kinds]
            if missing:
                raise UsageError(f"--policy {args.policy}: it has no {' or '.join(missing)} model for {e}")
    done = previous_units(args, records) if args.resume else {}
    todo = [(e, r) for e in env_ids for r in range(args.runs) if (e, r) not in done]
    if args.resume:
        print(f"--resume: {len(done)} of {len(done) + len(todo)} runs were done; running {len(todo)}")
    finished = dict(done)  # (env id, run) -> unit
    demos = {e: p.demo_count(e) for e, p in first.items()}

    def task_results() -> list[dict]:
        return [task_result(args, e, records[e], demos[e], [u for (t, _), u in finished.items() if t == e])
                for e in env_ids if any(t == e for t, _ in finished)]

    def layout(tasks: list[dict]) -> dict:
        return tasks[0] if len(env_ids) == 1 else dict(policy=args.policy, tasks=tasks)

    def written() -> None:  # the JSON as the work finishes: a crash keeps what was done
        if args.json:
            write_json(args.json, layout(task_results()))

    interrupted = False
    if args.num_procs == 1:
        for e, r in todo:
            policy = first[e] if r == 0 else cls.create(resolved[e], e, args.policy_seed + r)
            partial = dict(run=r, episodes=[], warnings=[], interrupted=True)

            def keep(ep, partial=partial, key=(e, r)):
                partial["episodes"].append(ep)
                finished[key] = partial
                written()

            unit = run_unit(args, e, policy, r, keep)
            finished[e, r] = unit
            written()
            if unit["interrupted"]:
                interrupted = True
                break
    else:
        interrupted = run_in_processes(args, resolved, todo, finished, written)
    if interrupted:
        print(f"\ninterrupted: writing the {sum(len(u['episodes']) for u in finished.values())} episodes done",
              file=sys.stderr)
    results = task_results()
    for res in results:
        stages = "".join(f"  {k}: {v:.4f}" for k, v in res.get("stages", {}).items())  # multi-stage tasks
        print(f"{res['env_id']}: success_once: {res['success_once']:.4f} +- {res['std_err']:.4f}  "
              f"success_at_end: {res['success_at_end']:.4f}  episode_len: {res['episode_len']:.1f}{stages}")
    if len(results) > 1:
        print_table(results, cls.paper_row)
    if args.json:
        write_json(args.json, layout(results))
        print(f"wrote {args.json}" + (" (replacing the earlier file)" if replaced else ""))
        if len(results) > 1:
            from ms_imagine.eval.plots import success_bar_chart
            from ms_imagine.eval.report import Evaluation

            counts = {r.get("demos") for r in results}
            labels = {r["policy_label"] for r in results}
            evaluation = Evaluation(Path(args.json).stem, labels.pop() if len(labels) == 1 else args.policy,
                                    counts.pop() if len(counts) == 1 else None, results)
            png = success_bar_chart([evaluation], Path(args.json).with_suffix(".png"))
            print(f"wrote {png}")
    for label, root, pattern in (("videos", args.video_dir, "*.mp4"), ("imagination pictures", image_root(args), "*.png")):
        for env_id in env_ids if root is not None else ():
            found = len(list((Path(root) / env_id).glob(pattern)))
            if found:
                print(f"{label}: {Path(root) / env_id}/ ({found} {pattern[2:]})")
    return INTERRUPTED if interrupted else 0


if __name__ == "__main__":
    from ms_imagine.usage import run

    sys.exit(run(args_class, main))
