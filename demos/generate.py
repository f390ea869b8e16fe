"""`ms-imagine demos generate`: motion-planned expert demos as ManiSkill trajectories (.h5 + .json).

    ms-imagine demos generate -e StackWine-v1 -n 10 [--seed 0] [-o ROOT] [--num-procs 2]

Runs the task's key-frame expert inside ManiSkill's RecordEpisode (obs_mode "none", control_mode "pd_joint_pos",
source_type "motionplanning") and writes ROOT/ENV_ID/motionplanning/trajectory.{h5,json}. Only successful episodes
are kept. Seeds are tried in order from --seed (with P processes, process p tries seed + p, seed + p + P, ...),
and each kept episode's seed is in the json as ManiSkill records it. Every json episode also carries
`instruction`, `keyframes`: [{kind, key, cycle, step, tcp_pose [x y z qw qx qy qz], roles, instruction}] and
`cycle_steps`: the step at which each pick-place cycle began (when the executor pointed the task at it with
`set_cycle`; [0] for single-cycle tasks), the frame a converter observes that cycle at.

Atomic: episodes are recorded into a hidden temporary folder next to the output and moved into place only when
the run finishes, so an interrupted run never leaves a file that looks complete.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import tyro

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
    record_dir: Annotated[Optional[str], tyro.conf.arg(aliases=["-o"])] = None
    """output root; default ManiSkill's demo directory ($MS_ASSET_DIR or ~/.maniskill, then /demos)"""
    num_procs: int = 1
    """worker processes, each with its own simulator"""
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


def check_env_id(env_id: str) -> None:
    from ms_imagine.list_tasks import registered_env_ids

    ids = registered_env_ids()
    if env_id not in ids:
        raise SystemExit(f"unknown env id {env_id!r}; ms-imagine tasks: {', '.join(ids)}")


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
    """Record `want` successful demos from `seeds` into out_dir/traj_name.{h5,json}. Returns counts."""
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
    kept, failed, failures = 0, 0, {}
    bar = tqdm(total=want, desc=f"{env_id} [{position}]", position=position, dynamic_ncols=True, disable=quiet)
    t0 = time.time()
    for seed in seeds:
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
    bar.close()
    rec.close()
    return dict(kept=kept, failed=failed, failures=failures, seconds=time.time() - t0)


def _record_star(kw):
    return _record(**kw)


def _merge(parts: list[Path], out_h5: Path) -> None:
    from mani_skill.trajectory.merge_trajectory import merge_trajectories

    merge_trajectories(str(out_h5), [str(p) for p in parts])


def main(args: Args) -> int:
    check_env_id(args.env_id)
    if args.num_demos < 1 or args.num_procs < 1:
        raise SystemExit("--num-demos and --num-procs must be >= 1")
    h5, js = output_paths(args.record_dir, args.env_id, args.traj_name)
    h5.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{args.traj_name}.partial-", dir=h5.parent))
    max_failures = int(args.num_demos * args.max_attempts_factor) + 10
    P = min(args.num_procs, args.num_demos)
    wants = [args.num_demos // P + (1 if p < args.num_demos % P else 0) for p in range(P)]
    horizon = args.num_demos + max_failures + 1
    jobs = [
        dict(env_id=args.env_id, seeds=[args.seed + p + k * P for k in range(horizon)], want=wants[p],
             out_dir=str(tmp), traj_name=f"part{p}", max_failures=max_failures // P + 1, position=p,
             quiet=args.quiet, env_kwargs={} if args.camera_size is None else dict(camera_size=args.camera_size))
        for p in range(P)
    ]
    t0 = time.time()
    try:
        if P == 1:
            stats = [_record(**jobs[0])]
        else:
            with mp.get_context("spawn").Pool(P) as pool:
                stats = pool.map(_record_star, jobs)
        parts = [tmp / f"part{p}.h5" for p in range(P)]
        if P == 1:
            final_h5 = parts[0]
        else:
            final_h5 = tmp / "merged.h5"
            _merge(parts, final_h5)
        kept = sum(s["kept"] for s in stats)
        failed = sum(s["failed"] for s in stats)
        if kept == 0:
            raise SystemExit(f"{args.env_id}: the expert failed on every seed tried ({failed}); nothing written")
        os.replace(final_h5.with_suffix(".json"), js)  # json first: an h5 without its json is not a valid pair
        os.replace(final_h5, h5)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    wall = time.time() - t0
    failures: dict = {}
    for s in stats:
        for k, v in s["failures"].items():
            failures[k] = failures.get(k, 0) + v
    print(f"{args.env_id}: kept {kept} successful demos, {failed} failed seeds"
          + (f" ({', '.join(f'{k}: {v}' for k, v in sorted(failures.items()))})" if failures else "")
          + f", {wall:.1f} s ({60 * kept / max(wall, 1e-9):.1f} demos/min)")
    print(f"wrote {h5}\n      {js}")
    if kept < args.num_demos:
        print(f"warning: only {kept} of {args.num_demos} demos (gave up after {failed} failures)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args)))
