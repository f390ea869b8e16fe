"""`ms-imagine demos generate`: motion-planned expert demos as ManiSkill trajectories (.h5 + .json).

    ms-imagine demos generate -e StackWine-v1 -n 10 [--seed 0] [--output-dir ROOT] [--num-procs 2] [--append | --overwrite]
    ms-imagine demos generate -e StackWine-v1 -n 100 --ray auto     # on a Ray cluster: one task per CPU

Runs the task's key-frame expert inside ManiSkill's RecordEpisode (obs_mode "none", control_mode "pd_joint_pos",
source_type "motionplanning") and writes ROOT/ENV_ID/motionplanning/trajectory.{h5,json}. Only successful episodes
are kept. Seeds are tried in order from --seed (with P processes, process p tries seed + p, seed + p + P, ...),
and each kept episode's seed is in the json as ManiSkill records it. Every json episode also carries
`instruction`, `keyframes`: [{kind, key, cycle, step, tcp_pose [x y z qw qx qy qz], roles, instruction}] and
`cycle_steps`: the step at which each pick-place cycle began (when the executor pointed the task at it with
`set_cycle`; [0] for single-cycle tasks), the frame a converter observes that cycle at.

Atomic: episodes are recorded into a hidden temporary folder next to the output and moved into place when the run
ends. Ctrl-C ends it too: the demos finished by then are kept as a valid trajectory pair, and the exit status is 130.
An existing output is never replaced silently: ``--append`` adds the new demos to it (skipping seeds it already
has), ``--overwrite`` replaces it.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import tyro

from ms_imagine.usage import (UsageError, at_least, catch_interrupts, choice, file_name, interrupted_status,
                              output_dir, raise_if_interrupted, run, seed_range, terminated)

SOURCE_TYPE = "motionplanning"
SOURCE_DESC = "ms-imagine key-frame expert: ground-truth key-frame poses executed with mplib (ms_imagine.execution)"


@dataclass
class Args:
    env_id: Annotated[str, tyro.conf.arg(aliases=["-e"])]
    """env id of an ms-imagine task (see `ms-imagine tasks`)"""
    num_demos: Annotated[int, tyro.conf.arg(aliases=["-n"])] = 10
    """number of successful demos to keep"""
    seed: int = 0
    """first episode seed"""
    output_dir: Annotated[Optional[str], tyro.conf.arg(aliases=["--record-dir"])] = None
    """output root; default ManiSkill's demo directory ($MS_ASSET_DIR or ~/.maniskill, then /demos)
    (--record-dir is a deprecated alias)"""
    append: bool = False
    """add the demos to an existing trajectory file (seeds it already holds are skipped)"""
    overwrite: bool = False
    """replace an existing trajectory file"""
    num_procs: Optional[int] = None
    """worker processes, each with its own simulator (default 1); with --ray, the Ray tasks (default: the cluster's
    CPUs)"""
    ray: Optional[str] = None
    """record on the Ray cluster at this address (what ray.init accepts: auto, HOST:PORT, ray://HOST:PORT), one Ray
    task per share of the seeds; each sends its demos back here. Needs the ray extra on every node"""
    max_attempts_factor: float = 3.0
    """give up after num_demos * this many (+ 10) failed seeds"""
    camera_size: Optional[int] = None
    """camera resolution recorded into env_kwargs, so replays and conversions render at it (default: the task's)"""
    traj_name: str = "trajectory"
    """file stem of the output"""
    quiet: bool = False
    """no progress bar"""


def output_paths(record_dir: Optional[str], env_id: str, traj_name: str = "trajectory") -> tuple[Path, Path]:
    from mani_skill import DEMO_DIR

    folder = Path(record_dir) if record_dir else DEMO_DIR
    h5 = folder / env_id / SOURCE_TYPE / f"{traj_name}.h5"
    return h5, h5.with_suffix(".json")


def check_env_id(env_id: str) -> str:
    """The env id without the "ms_imagine:" prefix; a UsageError for an id this package does not have."""
    from ms_imagine.list_tasks import registered_env_ids

    return choice("-e", env_id.removeprefix("ms_imagine:"), registered_env_ids(), "env id")


@contextlib.contextmanager
def _deferred_interrupt():
    """Ctrl-C (or SIGTERM) inside the block takes effect at its end, so an episode is written with its json record or
    not at all."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got = []
    old = {sig: signal.signal(sig, lambda *a: got.append(a)) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    if got:
        handler = old[got[0][0]]
        if callable(handler):  # the handler it would have met (catch_interrupts' records which signal it was)
            handler(*got[0])
        raise KeyboardInterrupt


def keyframe_records(base, steps: dict, tcp_poses: list[np.ndarray]) -> list[dict]:
    """json records of the key-frames the expert reached, in the task's key-frame order. ``steps`` is named by
    Keyframe.key ("pick", ..., "pick_1", ...: ExecResult.keyframe_steps), which is the kind in single-cycle tasks."""
    out = []
    for kf in base.keyframes(0):
        if kf.key not in steps:
            continue
        step = int(steps[kf.key])
        out.append(
            dict(kind=kf.kind, key=kf.key, cycle=int(kf.cycle), step=step,
                 tcp_pose=[float(v) for v in tcp_poses[step]], roles=list(kf.roles), instruction=kf.instruction)
        )
    return out


class CycleStarts:
    """Logs the env step at which each cycle begins: the runner (ms_imagine.execution.runner.run_keyframes) calls ``base.set_cycle(k)``
    right before they observe / plan cycle k, so the instance's set_cycle is wrapped to note elapsed_steps then.
    The last call per cycle counts (the one the cycle was executed under); cycle 0 begins at the reset."""

    def __init__(self, base):
        self.base = base
        self.steps: dict[int, int] = {}
        inner = base.set_cycle

        def set_cycle(k: int) -> None:
            inner(k)
            self.steps[int(k)] = int(base.elapsed_steps[0])

        base.set_cycle = set_cycle

    def clear(self) -> None:
        self.steps = {}

    def record(self, keyframes: list[dict]) -> list[int]:
        """[start step of cycle 0, 1, ...] for the cycles that have key-frames."""
        starts = {**self.steps, 0: 0}
        cycles = sorted({kf["cycle"] for kf in keyframes})
        missing = [c for c in cycles if c not in starts]
        if missing:
            raise RuntimeError(f"{self.base.spec.id}: the expert ran cycle(s) {missing} without set_cycle")
        return [starts[c] for c in range(max(cycles) + 1)]


def _record(env_id: str, seeds: list[int], want: int, out_dir: str, traj_name: str, max_failures: int,
            position: int = 0, quiet: bool = False, env_kwargs: Optional[dict] = None) -> dict:
    """Record `want` successful demos from `seeds` into out_dir/traj_name.{h5,json}. Returns counts; Ctrl-C stops it
    with the demos finished so far written (``interrupted`` True)."""
    import gymnasium as gym
    from tqdm import tqdm

    import ms_imagine  # noqa: F401
    from mani_skill.utils.io_utils import dump_json
    from mani_skill.utils.wrappers.record import RecordEpisode
    from ms_imagine.execution.runner import solve_expert
    from ms_imagine.wrappers import StepLog

    env = gym.make(env_id, obs_mode="none", control_mode="pd_joint_pos", render_mode=None, **(env_kwargs or {}))
    rec = RecordEpisode(env, out_dir, save_trajectory=True, trajectory_name=traj_name, save_video=False,
                        source_type=SOURCE_TYPE, source_desc=SOURCE_DESC, record_reward=False, save_on_reset=False)
    logged = StepLog(rec)
    starts = CycleStarts(env.unwrapped)
    kept, failed, failures, interrupted = 0, 0, {}, False
    catch_interrupts()  # also in a worker process
    bar = tqdm(total=want, desc=f"{env_id} [{position}]", position=position, dynamic_ncols=True, disable=quiet)
    t0 = time.time()
    try:
        for seed in seeds:
            raise_if_interrupted()  # one swallowed by the last reset's scene teardown (usage.catch_interrupts)
            if kept >= want or failed > max_failures:
                break
            starts.clear()
            result = solve_expert(logged, seed=seed)
            base = env.unwrapped
            if result.success:
                keyframes = keyframe_records(base, result.keyframe_steps, logged.tcp_poses)
                cycles = sorted({kf["cycle"] for kf in keyframes})
                if cycles != list(range(base.num_cycles)):  # "success" must mean every cycle was recorded
                    raise RuntimeError(f"{env_id} seed {seed}: solved, but key-frames of cycles {cycles} only "
                                       f"(of {base.num_cycles}); key-frame steps {result.keyframe_steps}")
                with _deferred_interrupt():
                    rec.flush_trajectory()
                    ep = rec._json_data["episodes"][-1]
                    ep["instruction"] = base.instruction[0]
                    ep["keyframes"] = keyframes
                    ep["cycle_steps"] = starts.record(keyframes)
                    dump_json(rec._json_path, rec._json_data, indent=2)
                kept += 1
                bar.update(1)
            else:
                rec.flush_trajectory(save=False)
                failed += 1
                reason = result.failed_stage or "not solved"
                failures[reason.split(":")[0]] = failures.get(reason.split(":")[0], 0) + 1
            bar.set_postfix(failed=failed)
    except KeyboardInterrupt:
        interrupted = True  # the episode under way is dropped (save_on_reset=False), the finished ones stay
    bar.close()
    rec.close()
    return dict(kept=kept, failed=failed, failures=failures, seconds=time.time() - t0, interrupted=interrupted)


def _recorded_seeds(json_path: Path) -> set[int]:
    import json

    episodes = json.loads(json_path.read_text()).get("episodes", [])
    return {int(e["episode_seed"]) for e in episodes if "episode_seed" in e}


def _record_star(kw):
    return _record(**kw)


def _record_elsewhere(kw) -> tuple[dict, Optional[bytes], Optional[bytes]]:
    """_record as a Ray task, on a machine that may not see this one's files: into a folder of its own, returning
    (its counts, the h5 and the json it wrote) for the caller to write."""
    with tempfile.TemporaryDirectory() as d:
        stats = _record(**{**kw, "out_dir": d, "quiet": True})
        h5 = Path(d) / f"{kw['traj_name']}.h5"
        if not stats["kept"]:
            return stats, None, None
        return stats, h5.read_bytes(), h5.with_suffix(".json").read_bytes()


def _record_on_ray(ray, jobs: list[dict], out_dir: Path) -> tuple[list[dict], bool]:
    """The jobs as Ray tasks (one CPU each, one retry where a worker dies): (their counts, whether Ctrl-C came); each
    finished job's demos are written into out_dir as it ends. A job whose retry died too counts as no demos, with
    the reason among its failures."""
    task = ray.remote(num_cpus=1, max_retries=1)(_record_elsewhere)
    running = {task.remote(job): job for job in jobs}
    stats: list[dict] = []

    def in_order() -> list[dict]:  # (the jobs' order, so the merged file is the one --num-procs writes)
        return sorted(stats, key=lambda s: [j["traj_name"] for j in jobs].index(s["part"]))

    try:
        while running:
            ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
            for ref in ready:
                job = running.pop(ref)
                try:
                    counts, h5, js = ray.get(ref)
                except ray.exceptions.RayError as e:
                    stats.append(dict(kept=0, failed=0, failures={f"job died twice ({type(e).__name__})": 1},
                                      seconds=0.0, interrupted=False, part=job["traj_name"]))
                    continue
                if h5 is not None:
                    (out_dir / f"{job['traj_name']}.h5").write_bytes(h5)
                    (out_dir / f"{job['traj_name']}.json").write_bytes(js)
                stats.append(dict(counts, part=job["traj_name"]))
    except KeyboardInterrupt:
        for ref in running:
            ray.cancel(ref, force=True)
        return in_order(), True
    finally:
        ray.shutdown()
    return in_order(), False


def _merge(parts: list[Path], out_h5: Path) -> None:
    from mani_skill.trajectory.merge_trajectory import merge_trajectories

    merge_trajectories(str(out_h5), [str(p) for p in parts])


def main(args: Args) -> int:
    env_id = check_env_id(args.env_id)
    for flag, value in (("--num-demos", args.num_demos), ("--num-procs", args.num_procs),
                        ("--camera-size", args.camera_size)):
        at_least(flag, value, 1)
    at_least("--max-attempts-factor", args.max_attempts_factor, 0)
    seed_range("--seed", args.seed, count=args.num_demos)
    file_name("--traj-name", args.traj_name)
    if args.append and args.overwrite:
        raise UsageError("--append and --overwrite: pass one of them")
    h5, js = output_paths(args.output_dir, env_id, args.traj_name)
    exists = h5.exists() or js.exists()
    if exists and not (args.append or args.overwrite):
        raise UsageError(f"{h5} exists; pass --append to add demos to it or --overwrite to replace it")
    if args.append and exists and not (h5.is_file() and js.is_file()):
        raise UsageError(f"--append: {h5} and {js} must both exist")
    output_dir("--output-dir", h5.parent)
    ray = None
    if args.ray is not None:
        from ms_imagine.eval.episodes import ray_connect, ray_slots

        ray = ray_connect(args.ray)
    skip = _recorded_seeds(js) if args.append and exists else set()
    tmp = Path(tempfile.mkdtemp(prefix=f".{args.traj_name}.partial-", dir=h5.parent))
    max_failures = int(args.num_demos * args.max_attempts_factor) + 10
    P = min(ray_slots(ray, args.num_procs) if ray is not None else args.num_procs or 1, args.num_demos)
    wants = [args.num_demos // P + (1 if p < args.num_demos % P else 0) for p in range(P)]
    horizon = args.num_demos + max_failures + 1 + len(skip)
    jobs = [
        dict(env_id=env_id, seeds=[s for k in range(horizon) if (s := args.seed + p + k * P) not in skip],
             want=wants[p], out_dir=str(tmp), traj_name=f"part{p}", max_failures=max_failures // P + 1, position=p,
             quiet=args.quiet, env_kwargs={} if args.camera_size is None else dict(camera_size=args.camera_size))
        for p in range(P)
    ]
    t0 = time.time()
    interrupted = False
    try:
        if ray is not None:
            stats, interrupted = _record_on_ray(ray, jobs, tmp)
        elif P == 1:
            stats = [_record(**jobs[0])]
        else:
            with mp.get_context("spawn").Pool(P) as pool:
                pending = pool.map_async(_record_star, jobs)
                try:
                    stats = pending.get()
                except KeyboardInterrupt:  # the workers got it too (Ctrl-C): they write what they finished and return
                    interrupted = True
                    if terminated():  # SIGTERM came to this process alone: pass it on
                        for process in pool._pool:
                            process.terminate()
                    stats = pending.get(timeout=300)
        interrupted = interrupted or any(s["interrupted"] for s in stats)
        kept = sum(s["kept"] for s in stats)
        failed = sum(s["failed"] for s in stats)
        parts = [tmp / f"{s.get('part', f'part{p}')}.h5" for p, s in enumerate(stats) if s["kept"]]
        if args.append and exists:
            parts = [h5, *parts]
        if kept == 0:
            if interrupted:
                print(f"interrupted: no demo finished; {h5} left as it was", file=sys.stderr)
                return interrupted_status()
            print(f"error: {env_id}: the expert failed on every seed tried ({failed}); nothing written",
                  file=sys.stderr)
            return 1
        if len(parts) == 1:
            final_h5 = parts[0]
        else:
            final_h5 = tmp / "merged.h5"
            _merge(parts, final_h5)
        with _deferred_interrupt():
            os.replace(final_h5.with_suffix(".json"), js)  # json first: an h5 without its json is not a valid pair
            os.replace(final_h5, h5)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    wall = time.time() - t0
    failures: dict = {}
    for s in stats:
        for k, v in s["failures"].items():
            failures[k] = failures.get(k, 0) + v
    print(f"{env_id}: kept {kept} successful demos, {failed} failed seeds"
          + (f" ({', '.join(f'{k}: {v}' for k, v in sorted(failures.items()))})" if failures else "")
          + f", {wall:.1f} s ({60 * kept / max(wall, 1e-9):.1f} demos/min)")
    print(f"wrote {h5}\n      {js}" + (" (appended)" if args.append and exists else ""))
    if interrupted:
        print(f"interrupted: kept the {kept} demos finished", file=sys.stderr)
        return interrupted_status()
    if kept < args.num_demos:
        print(f"warning: only {kept} of {args.num_demos} demos (gave up after {failed} failures)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(run(Args, main))
