"""Where an evaluation's episodes run: in this process, in worker processes (``--num-procs``), or as Ray tasks on a
cluster (``--ray ADDRESS``).

The work is a list of :class:`Unit` s, one per task and env seed, each holding the runs of that seed still to do (so
the runs that replay a seed share one process, and the registrations the refinement caches for its clouds). An
episode is a function of its task, run and seed alone: the scene is rebuilt at every reset, and the policy is reset
with the episode's own seed (``ms_imagine.policies.base.episode_policy_seed``). So units run in any order, in any
process, on any machine, and the JSON is the serial one's, episode by episode.

Every backend reports what finishes as messages to ``on_message``: ``("episode", env id, episode record)`` and
``("warnings", env id, [text, ...])`` (a task's, from its first run's first episode). A unit whose worker dies is
tried once more (worker processes: alone in a process of its own; Ray: the task's one retry); where it dies again, its
episodes not yet done are recorded as errored, with the reason: never dropped, never counted as successes.
"""

from __future__ import annotations

import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from ms_imagine.usage import raise_if_interrupted, terminated

FINAL_HOLD_STEPS = 10  # steps held after the agent's last key-frame, before success_at_end is read
DIED_TWICE = "its worker died, and again when it was tried once more"

Message = tuple  # ("episode", env id, dict) | ("warnings", env id, list[str])


@dataclass(frozen=True)
class Unit:
    """The episodes of one task and env seed (``seed + episode``), one per run in ``runs``."""

    env_id: str
    episode: int
    runs: tuple[int, ...]


def make_env(env_id: str, camera_size: int, video_size: Optional[int] = None):
    """The evaluation env (no observation rendering: agents render at decision points); video_size: also a render
    camera of that resolution for videos."""
    import gymnasium as gym

    import ms_imagine  # noqa: F401

    video = dict(render_mode="rgb_array", human_render_camera_configs=dict(width=video_size, height=video_size))
    return gym.make(env_id, obs_mode="none", control_mode="pd_joint_pos", reconfiguration_freq=1,
                    camera_size=camera_size, **(video if video_size else {}))


def time_limit(env_id: str) -> int:
    """The steps an episode of ``env_id`` has to succeed in: its registered max_episode_steps (the env made by
    gym.make carries no spec of its own here, so it is read from the registry)."""
    import gymnasium as gym

    return gym.spec(env_id).max_episode_steps or 10**9


def image_root(args) -> Optional[str]:
    """Where the imagination pictures go: --image-dir, else beside the videos or the JSON."""
    return args.image_dir or args.video_dir or (str(Path(args.json).parent) if args.json else None)


def _stage_metrics(info: dict) -> dict:
    """Per-stage success flags a multi-stage task reports (keys ending in _success, besides success; multi-cycle
    tasks: cycle1_success, cycle2_success, ...), read from evaluate() after the episode."""
    return {k: bool(np.asarray(v).reshape(-1)[0]) for k, v in info.items() if k.endswith("_success")}


def _hold_action(env):
    """pd_joint_pos action that holds the arm where it is and keeps the gripper as it is."""
    base = env.unwrapped
    qpos = base.agent.robot.get_qpos()[0].cpu().numpy()
    gripper = 1.0 if qpos[-1] > 0.02 else -1.0
    return np.concatenate([qpos[:7], [gripper]]).astype(np.float32)


def run_episode(env, log, agent, seed: int, max_steps: int, image_path: Optional[Path]) -> dict:
    """One episode of ``agent`` from env seed ``seed`` -> its JSON record (an exception fails it, with the reason)."""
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
              success_step=next((i for i, ok in enumerate(succ) if ok), None),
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
        # key-frames with fallback alternatives (a demo-refined place registered again at the imagined goal)
        ep["fallbacks"] = [p.kind for p in result.predictions if p.extra.get("fallbacks")]
    imagined = [p for p in result.predictions if hasattr(p, "generated_world")] if result is not None else []
    if image_path is not None and imagined:  # (a prediction without an imagined cloud has nothing to draw)
        from ms_imagine.eval.plots import imagination_png

        ep["image"] = str(imagination_png(imagined, image_path, title=f"{env.unwrapped.spec.id} seed {seed}"))
    return ep


def errored(args, unit: Unit, reason: str) -> list[Message]:
    """The episodes of ``unit`` recorded as failed with the reason, where they could not be run."""
    return [("episode", unit.env_id, dict(seed=args.seed + unit.episode, success_once=False, success_at_end=False,
                                          episode_len=0, wall_s=0.0, failed_stage=None, error=reason, run=r,
                                          episode=unit.episode))
            for r in unit.runs]


class Episodes:
    """One process's share of an evaluation: its simulator (one task at a time) and its policies (per task and run),
    kept from one unit to the next. ``resolved``: {env id: the policy's options for it}; ``policies``: ones built
    already, {(env id, run): policy}."""

    def __init__(self, args, resolved: dict, policies: Optional[dict] = None):
        self.args, self.resolved = args, resolved
        self.policies = dict(policies or {})
        self.env_id = self.env = self.wrapped = self.log = None

    def _open(self, env_id: str) -> None:
        from ms_imagine.wrappers import SparseVideoRecorder, StepLog

        if env_id == self.env_id:
            return
        self.policies = {k: p for k, p in self.policies.items() if k[0] != self.env_id}  # (the task done with)
        self.close()
        args = self.args
        video = args.video_dir is not None
        self.env = make_env(env_id, args.camera_size, args.video_size if video else None)
        self.wrapped = (SparseVideoRecorder(self.env, str(Path(args.video_dir) / env_id), every=args.video_every,
                                            save_on_reset=True) if video else self.env)
        self.log = StepLog(self.wrapped)
        self.env_id = env_id

    def _agent(self, env_id: str, r: int):
        from ms_imagine.eval.agents import as_agent
        from ms_imagine.policies import policy_class

        if (env_id, r) not in self.policies:
            self.policies[env_id, r] = policy_class(self.args.policy).create(self.resolved[env_id], env_id,
                                                                             self.args.policy_seed + r)
        policy = self.policies[env_id, r]
        return policy, as_agent(policy)

    def run(self, unit: Unit, report: Callable[[Message], None]) -> bool:
        """Run ``unit``, reporting each episode as it finishes; returns whether Ctrl-C stopped it."""
        from ms_imagine.policies.base import episode_policy_seed

        args = self.args
        seed = args.seed + unit.episode
        images = image_root(args)
        try:
            self._open(unit.env_id)
            max_steps = time_limit(unit.env_id)
            for r in unit.runs:
                policy, agent = self._agent(unit.env_id, r)
                if r == 0 and unit.episode == 0:
                    self.log.reset(seed=seed)
                    report(("warnings", unit.env_id, list(policy.warnings(self.env))))
                if self.wrapped is not self.env:
                    self.wrapped.name_next_episode(f"run{r}_seed{seed}")
                policy.reset(episode_policy_seed(args.policy_seed + r, seed))
                img = Path(images) / unit.env_id / f"run{r}_seed{seed}.png" if images else None
                ep = run_episode(self.env, self.log, agent, seed, max_steps, img)
                if self.wrapped is not self.env:
                    self.wrapped.flush_video()  # now: a worker is not told when its last episode was
                ep.update(run=r, episode=unit.episode)
                report(("episode", unit.env_id, ep))
        except KeyboardInterrupt:
            return True
        return False

    def close(self) -> None:
        if self.wrapped is not None:
            self.wrapped.close()
        self.env_id = self.env = self.wrapped = self.log = None


def run_here(args, resolved: dict, units: list[Unit], on_message, policies: Optional[dict] = None) -> bool:
    """The units in this process, in order; returns whether Ctrl-C stopped them."""
    episodes = Episodes(args, resolved, policies)
    try:
        return any(episodes.run(u, on_message) for u in units)  # (any() stops at the first interrupted unit)
    finally:
        episodes.close()


# ------------------------------------------------------------------------------------------ worker processes
_worker: Optional[Episodes] = None
_messages = None


def _die_with_parent() -> None:
    """On Linux, end this process when the evaluation that spawned it dies: killed outright (SIGKILL), it cannot stop
    its pool, whose workers would otherwise run on orphaned, for hours, reporting to no one. SIGKILL: with the
    evaluation gone there is nothing left to report to."""
    import os
    import signal

    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
        if os.getppid() == 1:  # (it died before the request)
            os._exit(1)


def _worker_start(args, resolved: dict, messages) -> None:
    """A worker process: ended with its evaluation (_die_with_parent), Ctrl-C kept as in the main process, the
    policy's module loaded (a file of another project's policy too, so its options unpickle), and the queue it reports
    to."""
    from ms_imagine.policies import policy_class
    from ms_imagine.usage import catch_interrupts

    global _worker, _messages
    _die_with_parent()
    catch_interrupts()
    policy_class(args.policy)
    _worker, _messages = Episodes(args, resolved), messages


def _run_in_worker(unit: Unit) -> bool:
    _messages.put(("start", unit))
    return _worker.run(unit, _messages.put)


def run_in_processes(args, resolved: dict, units: list[Unit], on_message, missing) -> bool:
    """The units in ``args.num_procs`` spawned worker processes, each keeping its simulator and policies from unit to
    unit. Where a worker dies (killed, out of memory), the units it and the others were running are each tried once
    more alone, in a process of their own (the pool cannot say whose death it was), and the units not begun go to a
    fresh pool; a unit that kills its process alone too is recorded as errored. ``missing(unit)``: the unit less the
    runs that have finished (None where none is left). Returns whether Ctrl-C stopped it."""
    import multiprocessing
    import queue
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool
    from multiprocessing.managers import SyncManager

    ctx = multiprocessing.get_context("spawn")  # (no forked copies of a simulator or of torch's threads)
    manager = SyncManager(ctx=ctx)
    manager.start(_die_with_parent)  # (its server process too is left running where the evaluation is killed)
    messages = manager.Queue()
    started: set = set()

    def drain() -> None:
        while True:
            try:
                msg = messages.get_nowait()
            except queue.Empty:
                return
            if msg[0] == "start":
                started.add(msg[1])
            else:
                on_message(msg)

    def run_pool(todo: list[Unit], workers: int) -> tuple[bool, list[Unit]]:
        """(whether Ctrl-C came, the units a worker's death kept from finishing)"""
        broken: list[Unit] = []
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_start,
                                 initargs=(args, resolved, messages)) as pool:
            futures = {pool.submit(_run_in_worker, u): u for u in todo}
            try:
                while futures:
                    ready, _ = wait(futures, timeout=0.5, return_when=FIRST_COMPLETED)
                    drain()
                    for f in ready:
                        unit = futures.pop(f)
                        try:
                            if f.result():
                                return True, []
                        except BrokenProcessPool:
                            broken.append(unit)
            except KeyboardInterrupt:  # the workers had it too (Ctrl-C): they report the episodes they finished
                if terminated():  # SIGTERM came to this process alone: pass it on (each worker handles it once)
                    for process in list(pool._processes.values()):
                        process.terminate()
                for f in futures:
                    try:
                        f.result(timeout=120)
                    except Exception:  # noqa: BLE001 - a worker that went with the Ctrl-C
                        pass
                drain()
                return True, []
        drain()  # (what a dead worker reported before it died is in the queue)
        return False, broken

    todo = list(units)
    while todo:
        interrupted, broken = run_pool(todo, args.num_procs)
        if interrupted:
            return True
        suspects = [m for u in broken if u in started and (m := missing(u)) is not None]
        todo = [m for u in broken if u not in started and (m := missing(u)) is not None]
        for unit in suspects:  # each alone: a second death is its own
            started.clear()
            interrupted, died = run_pool([unit], 1)
            if interrupted:
                return True
            for u in died:
                if (m := missing(u)) is not None:
                    for msg in errored(args, m, DIED_TWICE):
                        on_message(msg)
    return False


# ------------------------------------------------------------------------------------------------------- Ray
_ray_episodes: Optional[tuple] = None  # a Ray worker's (args, resolved, Episodes), kept from task to task


def _ray_unit(args, resolved: dict, unit: Unit) -> list[Message]:
    """One unit as a Ray task: its messages, returned when it ends."""
    global _ray_episodes
    if _ray_episodes is None or _ray_episodes[:2] != (args, resolved):
        if _ray_episodes is not None:
            _ray_episodes[2].close()
        from ms_imagine.policies import policy_class

        policy_class(args.policy)
        _ray_episodes = (args, resolved, Episodes(args, resolved))
    out: list[Message] = []
    _ray_episodes[2].run(unit, out.append)
    return out


def ray_connect(address: str, flag: str = "--ray"):
    """``ray.init(address)`` (what ray.init accepts: "auto", HOST:PORT, ray://HOST:PORT), quietly; a missing Ray or
    an unreachable cluster is a UsageError."""
    import logging

    from ms_imagine.usage import UsageError

    try:
        import ray
    except ImportError:
        raise UsageError(f"{flag} needs Ray: pip install 'ms-imagine[ray]'") from None
    host, _, port = address.rpartition(":")
    if "://" not in address and host and port.isdigit():  # (ray.init waits for an absent head without end)
        import socket

        try:
            socket.create_connection((host, int(port)), timeout=10).close()
        except OSError as e:
            raise UsageError(f"{flag} {address}: no Ray cluster there ({e.strerror or e})") from None
    try:
        ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
    except ray.exceptions.AuthenticationError as e:  # (a ConnectionError too)
        raise UsageError(f"{flag} {address}: {str(e).split('. ')[0]} (RAY_AUTH_TOKEN, as on the head)") from None
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise UsageError(f"{flag} {address}: no Ray cluster there ({str(e).splitlines()[0]})") from None
    return ray


def ray_slots(ray, given: Optional[int]) -> int:
    """How many Ray tasks to keep running at once: ``given``, else the cluster's CPUs."""
    return given if given is not None else max(1, int(ray.cluster_resources().get("CPU", 1)))


def run_on_ray(ray, args, resolved: dict, units: list[Unit], on_message) -> bool:
    """The units' episodes as Ray tasks on the cluster ``ray`` is connected to (ray_connect), one episode each (a task's result comes back
    only when it ends, so a task that dies loses no other episode), one CPU each, at most --num-procs at once (default:
    the cluster's CPUs); a task whose worker dies is retried once by Ray. Returns whether Ctrl-C stopped it."""
    task = ray.remote(num_cpus=1, max_retries=1)(_ray_unit)
    slots = ray_slots(ray, args.num_procs)
    todo, running = [Unit(u.env_id, u.episode, (r,)) for u in units for r in u.runs], {}
    try:
        while todo or running:
            while todo and len(running) < slots:
                unit = todo.pop(0)
                running[task.remote(args, resolved, unit)] = unit
            ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
            for ref in ready:
                unit = running.pop(ref)
                try:
                    messages = ray.get(ref)
                except ray.exceptions.RayError as e:  # its retry died too, or the task raised
                    crashed = isinstance(e, (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                                             ray.exceptions.OutOfMemoryError))
                    why = DIED_TWICE if crashed else "its Ray task failed"
                    messages = errored(args, unit, f"{why} ({type(e).__name__}: {str(e).splitlines()[0]})")
                for msg in messages:
                    on_message(msg)
    except KeyboardInterrupt:
        for ref in running:
            ray.cancel(ref, force=True)
        return True
    finally:
        ray.shutdown()
    return False
