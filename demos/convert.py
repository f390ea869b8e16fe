"""`ms-imagine demos convert`: ManiSkill demo trajectories -> an Imagination Policy training set (h5).

    ms-imagine demos convert --traj-path A/trajectory.h5 [--traj-path B/trajectory.h5 ...] --out train.h5 \
        [--voxel-size 0.004] [--num-points 2048] [--cameras front wrist ...] [--camera-size 128]

For every episode and pick-place cycle it restores the recorded env state at the cycle's start (the first frame for
cycle 0; the json's `cycle_steps[k]` for a multi-cycle task's cycle k), points the task at the cycle
(`set_cycle(k)`: its roles and moved object), renders the task's cameras once (the decision point: the only frame
the cycle's samples need), segments the roles, and writes one sample per recorded key-frame of the cycle, with the
key-frame's (cycle's) instruction:

- pick:     P_a = the canonical gripper cloud (ms_imagine.gripper, TCP frame), P_b = the object at the cycle start;
            T_a = I, T_b = TCP_k^-1 . O_k . O_0^-1 (the object as held by the gripper in its canonical frame).
- preplace / place: P_a = the placement, P_b = the object, both at the cycle start;
            T_a = A_0^-1 (the placement canonicalised with its ground-truth pose), T_b = T_a . O_k . O_0^-1.

Every sample also records ``held`` = TCP_k^-1 . O_k, the object in the hand at the key-frame: the pick's (fingers
open) against the preplace's (closed, lifted, before any contact) is how the grasp settled as the fingers closed.

Here O_s is the object's recorded pose at step s (an actor's, or a link's such as a door's: read from the restored
state, never set), A_0 the placement's and TCP_k the gripper's at key-frame step k; "0" is the cycle's start.
P_a and P_b are stored as captured (before downsampling); --voxel-size and --num-points are stored as file attrs
for the Dataset. Several files (tasks) merge into one multi-task file. The output is written atomically.

Bad input (missing or corrupt h5/json, json/h5 mismatch, unknown env id, an episode whose restored state diverges
from the recording) stops with an error naming the file and the episode; nothing is written.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import tyro

from ms_imagine.usage import UsageError, interrupted_status, at_least, choice, input_files, output_file, run

# A restored first frame may differ from the recording by float noise only; anything larger means the task
# (geometry, randomisation) changed since the demo was recorded.
DIVERGENCE_TOL = 1e-3  # m


class DemoError(RuntimeError):
    """A demo file or episode cannot be converted; the message names the file and the episode."""


@dataclass
class Args:
    traj_path: Annotated[list[str], tyro.conf.UseAppendAction]
    """trajectory .h5 recorded by `ms-imagine demos generate` (repeat the flag for several files / tasks)"""
    out: Annotated[str, tyro.conf.arg(aliases=["--output"])]
    """the training-set .h5 to write (--output is a deprecated alias)"""
    overwrite: bool = False
    """replace --out if it exists (otherwise an existing file is an error)"""
    voxel_size: float = 0.004
    """m, the Dataset's voxel downsampling (stored as a file attr; clouds are stored before downsampling)"""
    num_points: int = 2048
    """points per cloud after resampling (stored as a file attr)"""
    cameras: Optional[list[str]] = None
    """camera uids to fuse (default: every camera of the task)"""
    camera_size: int = 128
    """camera resolution (square) used for rendering"""
    count: Optional[int] = None
    """convert at most this many episodes per file"""
    quiet: bool = False
    """no progress bar"""


@dataclass
class _Episode:
    episode_id: int
    seed: int
    reset_kwargs: dict
    keyframes: list = field(default_factory=list)
    cycle_steps: list = field(default_factory=lambda: [0])
    """step at which cycle k begins (recorded by `demos generate`; [0] where the json predates it)"""


def _load_trajectory(h5_path: Path):
    """Open and validate a trajectory pair -> (h5 file, json dict, episodes). Errors name the file."""
    import h5py

    if not h5_path.is_file():
        raise DemoError(f"{h5_path}: no such trajectory file")
    js_path = h5_path.with_suffix(".json")
    if not js_path.is_file():
        raise DemoError(f"{h5_path}: its json {js_path.name} is missing")
    try:
        meta = json.loads(js_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DemoError(f"{js_path}: not valid json ({e})") from e
    try:
        h5 = h5py.File(h5_path, "r")
    except OSError as e:
        raise DemoError(f"{h5_path}: not a readable HDF5 file ({e})") from e
    episodes = []
    for ep in meta.get("episodes", []):
        name = f"traj_{ep['episode_id']}"
        where = f"{h5_path} episode {ep['episode_id']}"
        if name not in h5:
            h5.close()
            raise DemoError(f"{where}: listed in {js_path.name} but {name} is not in the h5 (json/h5 mismatch)")
        if "env_states" not in h5[name]:
            h5.close()
            raise DemoError(f"{where}: no env_states (record with record_env_state=True)")
        if not ep.get("keyframes"):
            h5.close()
            raise DemoError(f"{where}: no key-frames in the json (was it recorded by `ms-imagine demos generate`?)")
        n_states = len(next(iter(h5[name]["env_states"]["actors"].values())))
        for kf in ep["keyframes"]:
            if not 0 <= kf["step"] < n_states:
                h5.close()
                raise DemoError(f"{where}: key-frame {kf.get('key', kf['kind'])} at step {kf['step']} is outside "
                                f"its {n_states} states")
        cycle_steps = [int(s) for s in ep.get("cycle_steps") or [0]]
        cycles = sorted({int(kf.get("cycle", 0)) for kf in ep["keyframes"]})
        if cycles[-1] >= len(cycle_steps):
            h5.close()
            raise DemoError(f"{where}: key-frames of cycle {cycles[-1]} but no start step for it (cycle_steps "
                            f"{cycle_steps}; regenerate with `ms-imagine demos generate`)")
        for c in cycles:
            first_kf = min(kf["step"] for kf in ep["keyframes"] if int(kf.get("cycle", 0)) == c)
            if not 0 <= cycle_steps[c] <= first_kf:
                h5.close()
                raise DemoError(f"{where}: cycle {c} starts at step {cycle_steps[c]}, after its first key-frame "
                                f"(step {first_kf})")
        episodes.append(_Episode(ep["episode_id"], ep.get("episode_seed", ep.get("reset_kwargs", {}).get("seed")),
                                 ep.get("reset_kwargs", {}) or {}, ep["keyframes"], cycle_steps))
    if not episodes:
        h5.close()
        raise DemoError(f"{js_path}: no episodes")
    return h5, meta, episodes


def _actor_state_error(state: dict, recorded: dict) -> float:
    """Max position difference (m) over the actors and articulation roots of two state dicts (and, for
    articulations, the max joint difference (rad / m): a hinged door's angle)."""
    worst = 0.0
    for group in ("actors", "articulations"):
        for name, rec in recorded.get(group, {}).items():
            cur = state.get(group, {}).get(name)
            if cur is None:
                return float("inf")
            cur = np.asarray(cur.cpu().numpy() if hasattr(cur, "cpu") else cur).reshape(-1)
            rec = np.asarray(rec).reshape(-1)
            if cur.shape != rec.shape:
                return float("inf")
            idx = slice(0, 3)
            worst = max(worst, float(np.abs(cur[idx] - rec[idx]).max()))
            if group == "articulations":  # [root pose 7, root vel 6, qpos n, qvel n]
                n = (len(rec) - 13) // 2
                if n > 0:
                    worst = max(worst, float(np.abs(cur[13:13 + n] - rec[13:13 + n]).max()))
    return worst


def placement_pose(base):
    """Ground-truth pose of the placement (role "a"): the task's placement_pose() or its first role-"a" entity."""
    if hasattr(base, "placement_pose"):
        return base.placement_pose()
    return base.role_entities()["a"][0].pose


def _make_env(env_id: str, meta: dict, camera_size: int):
    import gymnasium as gym

    kwargs = dict((meta.get("env_info") or {}).get("env_kwargs") or {})
    for k in ("obs_mode", "render_mode", "num_envs", "sim_backend"):
        kwargs.pop(k, None)
    kwargs["camera_size"] = camera_size
    return gym.make(env_id, obs_mode="rgb+depth+segmentation", render_mode=None, **kwargs)


def _matrix(pose) -> np.ndarray:
    from ms_imagine.geometry import pose_to_matrix

    """4x4 float64 of sub-env 0 of a batched Pose (an Actor's or a Link's)."""
    return pose_to_matrix(pose)[0].cpu().numpy().astype(np.float64)


def episode_samples(env, h5_group, ep: _Episode, where: str, cameras=None) -> list[dict]:
    """Samples (dicts for ms_imagine.dataset.write_training_set) of one episode: per cycle, one render at the
    cycle's start and one sample per key-frame of the cycle."""
    from mani_skill.trajectory.utils import index_dict

    from ms_imagine.geometry import invert_transform
    from ms_imagine.gripper import gripper_cloud
    from ms_imagine.perception import EmptySegmentationError, segment_roles_rgbd

    base = env.unwrapped
    env.reset(seed=ep.seed, options=ep.reset_kwargs.get("options") or {})
    states = h5_group["env_states"]
    err = _actor_state_error(base.get_state_dict(), index_dict(states, 0))
    if err > DIVERGENCE_TOL:
        raise DemoError(f"{where}: the reset state diverges from the recording by {err * 1000:.1f} mm "
                        f"(task changed since recording, or wrong seed)")
    gripper = gripper_cloud()
    cycles = sorted({int(kf.get("cycle", 0)) for kf in ep.keyframes})
    if cycles[-1] >= base.num_cycles:
        raise DemoError(f"{where}: key-frames of cycle {cycles[-1]} but {base.spec.id} has {base.num_cycles}")
    out = []
    try:
        for c in cycles:
            base.set_cycle(c)  # roles, moved_object and placement of cycle c
            base.set_state_dict(index_dict(states, ep.cycle_steps[c]))
            try:
                clouds = segment_roles_rgbd(base.get_obs(), env, 0, cameras=cameras)
            except EmptySegmentationError as e:
                raise DemoError(f"{where} cycle {c}: {e}") from e
            obj = base.moved_object
            O0 = _matrix(obj.pose)
            A0 = _matrix(placement_pose(base))
            for i, kf in enumerate(ep.keyframes):
                if int(kf.get("cycle", 0)) != c:
                    continue
                name = kf.get("key", kf["kind"])
                base.set_state_dict(index_dict(states, kf["step"]))
                Ok = _matrix(obj.pose)
                tcp = _matrix(base.agent.tcp.pose)
                recorded_tcp = np.asarray(kf["tcp_pose"][:3])
                if np.abs(tcp[:3, 3] - recorded_tcp).max() > DIVERGENCE_TOL:
                    raise DemoError(f"{where}: key-frame {name} TCP restored {tcp[:3, 3]} but recorded {recorded_tcp}")
                if kf["kind"] == "pick":
                    pa, Ta = gripper, np.eye(4)
                    Tb = invert_transform(tcp) @ Ok @ invert_transform(O0)
                else:
                    pa, Ta = clouds["a"], invert_transform(A0)
                    Tb = Ta @ Ok @ invert_transform(O0)
                pb = clouds["b"]
                pab = np.concatenate([pa[:, :3] @ Ta[:3, :3].T + Ta[:3, 3], pb[:, :3] @ Tb[:3, :3].T + Tb[:3, 3]])
                out.append(dict(pa=pa, pb=pb, Ta=Ta, Tb=Tb, pab=pab, kind=kf["kind"], instruction=kf["instruction"],
                                env_id=base.spec.id, episode_id=ep.episode_id, keyframe=i,
                                held=invert_transform(tcp) @ Ok))
    finally:
        base.set_cycle(0)
    return out


def convert(traj_paths: list[str], output: str, voxel_size=0.004, num_points=2048, cameras=None, camera_size=128,
            count=None, quiet=False) -> dict:
    """Render and convert every episode (the inputs checked first: check_inputs); on Ctrl-C the episodes finished so
    far are written, and the result says ``interrupted``."""
    from tqdm import tqdm

    import ms_imagine  # noqa: F401
    from ms_imagine.dataset import write_training_set

    check_inputs([Path(p) for p in traj_paths], cameras)
    samples, sources, interrupted = [], [], False
    t0 = time.time()
    n_episodes = 0
    for p in traj_paths:
        path = Path(p)
        h5, meta, episodes = _load_trajectory(path)
        with h5:
            env_id = meta["env_info"]["env_id"]
            env = _make_env(env_id, meta, camera_size)
            done = 0
            try:
                for ep in tqdm(episodes[:count], desc=f"convert {env_id}", dynamic_ncols=True, disable=quiet):
                    samples += episode_samples(env, h5[f"traj_{ep.episode_id}"], ep,
                                               f"{path} episode {ep.episode_id}", cameras)
                    n_episodes += 1
                    done += 1
            except KeyboardInterrupt:
                interrupted = True
            finally:
                env.close()
        sources.append(dict(path=str(path), env_id=env_id, episodes=done))
        if interrupted:
            break
    attrs = dict(source_trajectories=sources, voxel_size=float(voxel_size), num_points=int(num_points),
                 cameras=cameras or "all", camera_size=int(camera_size), format="ms-imagine training set v1")
    if samples:
        write_training_set(output, samples, attrs)
    return dict(samples=len(samples), episodes=n_episodes, seconds=time.time() - t0, interrupted=interrupted)


def check_inputs(traj_paths: list[Path], cameras: Optional[list[str]]) -> None:
    """Before any rendering: every trajectory pair is readable, of an ms-imagine task, and has the --cameras."""
    from ms_imagine.list_tasks import registered_env_ids
    from ms_imagine.tasks.registry import task_class

    for path in traj_paths:
        h5, meta, _ = _load_trajectory(path)
        h5.close()
        env_id = (meta.get("env_info") or {}).get("env_id")
        if env_id not in registered_env_ids():
            raise DemoError(f"{path}: unknown env id {env_id!r}; ms-imagine tasks: {', '.join(registered_env_ids())}")
        for uid in cameras or ():
            choice("--cameras", uid, task_class(env_id).CAMERA_UIDS, f"camera of {env_id}")


def main(args: Args) -> int:
    for flag, value in (("--num-points", args.num_points), ("--camera-size", args.camera_size), ("--count", args.count)):
        at_least(flag, value, 1)
    at_least("--voxel-size", args.voxel_size, 1e-6)
    trajs = input_files("--traj-path", args.traj_path)
    output_file("--out", args.out, overwrite=args.overwrite,
                inputs=[q for t in trajs for q in (t, t.with_suffix(".json"))])
    try:
        stats = convert(trajs, args.out, args.voxel_size, args.num_points, args.cameras,
                        args.camera_size, args.count, args.quiet)
    except DemoError as e:
        raise UsageError(str(e)) from None
    if stats["interrupted"]:
        print("interrupted: " + (f"wrote {args.out} with the {stats['episodes']} episodes converted so far"
                                  if stats["samples"] else "nothing converted, nothing written"), file=sys.stderr)
        return interrupted_status()
    rate = 60 * stats["samples"] / max(stats["seconds"], 1e-9)
    print(f"wrote {args.out}: {stats['samples']} samples from {stats['episodes']} episodes "
          f"in {stats['seconds']:.1f} s ({rate:.0f} samples/min)")
    return 0


if __name__ == "__main__":
    sys.exit(run(Args, main))
