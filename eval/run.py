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
run r builds the policy with seed `policy_seed + r` and resets it before each episode with a seed of that and the env
seed alone, so an episode does not depend on the episodes or tasks run before it, nor on the process or machine that
runs it (`--num-procs`, `--ray`, `--resume`: ms_imagine.eval.episodes). Test seeds start at 10000 by default,
disjoint from demo seeds (0 up). A planning failure or an exception fails that episode and is counted; the JSON is
rewritten (atomically) as each episode finishes, and Ctrl-C stops with the episodes done kept.
"""

from __future__ import annotations

import hashlib
import math
import sys
import warnings
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, Generic, Optional, TypeVar

import numpy as np
import tyro

from ms_imagine.usage import (UsageError, interrupted_status, at_least, choice, output_dir, output_file,
                              seed_range, write_json)

TEST_SEED = 10_000  # demos are generated from seed 0 upwards; evaluation seeds start here
POLICY_RESET = "episode"  # the JSON's name of how policies are seeded: reset with each episode's seed (episodes.py)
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
    """run r builds the policy with seed policy_seed + r, and resets it before each episode with a seed of that run
    seed and the episode's env seed alone (the flow's noise and point draws)"""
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
    num_procs: Optional[int] = None
    """worker processes (ManiSkill's name; default 1, this process), each with its own simulator and policies: every
    task's episodes are dealt to them (the runs of one seed together), and the JSON is the serial one's; a worker
    that dies has its episodes tried once more. With --ray: the Ray tasks run at once (default: the cluster's CPUs)"""
    ray: Optional[str] = None
    """run the episodes as Ray tasks on the cluster at this address (what ray.init accepts: auto, HOST:PORT,
    ray://HOST:PORT); needs the ray extra, and ms-imagine installed on every node"""
    resume: bool = False
    """continue the evaluation of --json: the episodes it finished are kept, only the others run"""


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


def std_err(values: list[float]) -> float:
    if len(values) < 2:
        return 0.0
    return float(np.std(values, ddof=1) / math.sqrt(len(values)))


def task_result(args: Args, env_id: str, record: dict, demos, episodes: list[dict], warned: list[str]) -> dict:
    """One task's result (JSON layout) from its episodes so far, by run and seed; unfinished where one is missing."""
    episodes = sorted(episodes, key=lambda e: (e["run"], e["episode"]))
    out = dict(env_id=env_id, **record, num_episodes=args.num_episodes, runs=args.runs, seed=args.seed,
               policy_seed=args.policy_seed, policy_reset=POLICY_RESET, camera_size=args.camera_size, demos=demos,
               episodes=episodes, warnings=warned)
    return summarised(out, len(episodes) < args.num_episodes * args.runs)


def previous_episodes(args: Args, records: dict) -> tuple[dict, dict]:
    """--resume: the episodes the evaluation in --json finished {(env id, run, episode): record} and its warnings
    {env id: [...]}; a JSON of another evaluation (other tasks, policy, options or protocol) is a UsageError."""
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
                policy_reset=POLICY_RESET, camera_size=args.camera_size)
    done, warned = {}, {}
    for env_id, t in by_task.items():
        expected = {**same, "policy_label": records[env_id]["policy_label"],
                    "policy_options": records[env_id]["policy_options"]}
        for key, value in expected.items():
            if t.get(key) != value:
                raise UsageError(f"--resume: {args.json} has {key} {t.get(key)!r} for {env_id}; this evaluation "
                                 f"{value!r}")
        for ep in t["episodes"]:
            if ep.get("run") in range(args.runs) and ep.get("episode") in range(args.num_episodes):
                done[env_id, ep["run"], ep["episode"]] = ep
        if (env_id, 0, 0) in done:
            warned[env_id] = list(t.get("warnings", []))
    return done, warned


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
    out["std_err_episodes"] = episode_std_err(eps)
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

    from ms_imagine.policies.base import options_record, recorded_path

    return dict(policy=spec, policy_label=cls.label(options), policy_title=cls.title(options),
                policy_options=options_record(options),
                paper_row=cls.paper_row, ms_imagine_version=version("ms-imagine"),
                files={recorded_path(p): digests[p] for p in cls.files(options) if p in digests})


def _binomial_se(p: float, n: int) -> float:
    return float(math.sqrt(p * (1 - p) / n)) if n else 0.0


def episode_std_err(episodes: list[dict]) -> float:
    """The binomial standard error over the distinct episodes (seeds) of a task's result: the runs of an evaluation
    replay the same seeds, so the spread over runs hides how much another set of episodes would differ."""
    seeds = {e.get("seed", id(e)) for e in episodes}  # (an episode without a recorded seed counts as its own)
    if not seeds:
        return 0.0
    return _binomial_se(float(np.mean([e["success_once"] for e in episodes])), len(seeds))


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
    from ms_imagine.registration import TASK_GROUPS, task_ids

    name = choice("-e", name.removeprefix("ms_imagine:"), [*task_ids(), "all", *TASK_GROUPS], "env id or group")
    if name == "all":
        return task_ids()
    if name in TASK_GROUPS:
        return task_ids(name)
    return [name]


def main(args: Args) -> int:
    from ms_imagine.eval.episodes import Unit, image_root, run_here, run_in_processes, run_on_ray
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
    ray = None
    if args.ray is not None:
        from ms_imagine.eval.episodes import ray_connect

        ray = ray_connect(args.ray)  # (an unreachable cluster is a user mistake: said before any work)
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
    finished, warned = previous_episodes(args, records) if args.resume else ({}, {})
    todo = [Unit(e, i, runs) for e in env_ids for i in range(args.num_episodes)
            if (runs := tuple(r for r in range(args.runs) if (e, r, i) not in finished))]
    total = len(env_ids) * args.num_episodes * args.runs
    if args.resume:
        print(f"--resume: {len(finished)} of {total} episodes were done; running {total - len(finished)}")
    demos = {e: p.demo_count(e) for e, p in first.items()}

    def task_results() -> list[dict]:
        return [task_result(args, e, records[e], demos[e], [ep for (t, _, _), ep in finished.items() if t == e],
                            warned.get(e, []))
                for e in env_ids if any(t == e for t, _, _ in finished)]

    def layout(tasks: list[dict]) -> dict:
        return tasks[0] if len(env_ids) == 1 else dict(policy=args.policy, tasks=tasks)

    def written() -> None:  # the JSON as the work finishes: a crash keeps what was done
        if args.json:
            write_json(args.json, layout(task_results()))

    from tqdm import tqdm

    where = (f" on Ray ({args.ray})" if args.ray is not None else
             f" in {args.num_procs} processes" if (args.num_procs or 1) > 1 else "")
    bar = tqdm(total=total - len(finished), desc=f"{len(env_ids)} task{'s' * (len(env_ids) > 1)}{where}",
               dynamic_ncols=True, disable=args.quiet)

    def on_message(msg) -> None:
        kind, env_id, payload = msg
        if kind == "warnings":
            warned[env_id] = payload
            for w in payload:
                warnings.warn(w)
            return  # (written with the task's first episode)
        finished[env_id, payload["run"], payload["episode"]] = payload
        bar.update(1)
        eps = [ep["success_once"] for (t, _, _), ep in finished.items() if t == env_id]
        bar.set_postfix_str(f"{env_id} success_once={np.mean(eps):.3f}")
        written()

    def missing(unit):
        runs = tuple(r for r in unit.runs if (unit.env_id, r, unit.episode) not in finished)
        return Unit(unit.env_id, unit.episode, runs) if runs else None

    if args.ray is not None:
        interrupted = run_on_ray(ray, args, resolved, todo, on_message)
    elif (args.num_procs or 1) > 1:
        interrupted = run_in_processes(args, resolved, todo, on_message, missing)
    else:
        interrupted = run_here(args, resolved, todo, on_message, {(e, 0): p for e, p in first.items()})
    bar.close()
    if interrupted:
        print(f"\ninterrupted: writing the {len(finished)} episodes done",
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
    return interrupted_status() if interrupted else 0


if __name__ == "__main__":
    from ms_imagine.usage import run

    sys.exit(run(args_class, main))
