"""Episode runners: one function executes any task's key-frames, for the expert and for learned agents alike.

    result = run_keyframes(env, decide)     # env reset; decide(k) -> (pick, preplace, place) for cycle k
    result = expert_episode(env)            # decide = the task's ground-truth key-frame poses
    result = solve_expert(env, seed)        # reset with seed, then expert_episode (what demos record)

``run_keyframes`` runs every pick-place cycle of the task (``base.num_cycles``; one for most tasks). For cycle k it
calls ``base.set_cycle(k)``, asks ``decide(k)`` (which may observe the scene: it runs right before the cycle is
planned), builds a fresh executor around the cycle's placement and runs pick, then the place stage the task's
``EXEC_CONFIG.place_motion`` names, then ``wait_for_rest``. A pose may be a pose, a callable evaluated when the arm
gets there, or :class:`Choices` (candidates, best first): a grasp whose pre-pick or pick cannot be planned gives way to
its 180-degree twin (``grasp_twins``) and then to the next candidate, and a preplace that cannot be planned, or one
from which the place cannot be, to the next preplace candidate. Before the pick, where the preplace can say where it
would go for each grasp (``Choices.for_grasp``), a grasp from which no preplace candidate can be reached gives way
to one from which one can (``ExecConfig.rank_by_reach``). A stage that still cannot be planned ends the episode: the
result's ``failed_stage`` names it (suffixed "_k" after cycle 0); an exception inside the planner does the same as
"error: ...". Nothing raises for planning failures.
"""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np
import sapien

from ms_imagine.geometry import METRES_PER_RADIAN, quat_angle

from .config import ExecConfig, ExecResult
from .executor import KeyframeExecutor, StageFailed, to_sapien

__all__ = ["Choices", "exec_config", "run_keyframes", "expert_decide", "expert_episode", "solve_expert"]

_TWIN = sapien.Pose(q=[0.0, 0.0, 0.0, 1.0])  # 180 deg about the TCP z (the approach axis)


class Choices:
    """Poses to try in order (best first): one key-frame's candidates. Calling it gives the current one, so it can be
    passed wherever the executor takes a pose or a callable; ``executed`` is the pose the executor actually ran (the
    current candidate, or its twin)."""

    for_grasp = None
    """A place stage's Choices may set this to a function: grasp TCP pose -> the poses this stage would offer were the
    object held by that grasp (the same object motions), so that run_keyframes can check them before the pick."""

    def __init__(self, poses: list):
        if not poses:
            raise ValueError("Choices needs at least one pose")
        self.poses = list(poses)
        self.index = 0
        self.executed = None

    def __call__(self):
        return self.poses[self.index]

    def advance(self) -> bool:
        """Move to the next candidate; False when there is none."""
        if self.index + 1 >= len(self.poses):
            return False
        self.index += 1
        return True


def exec_config(env) -> ExecConfig:
    """The execution options the task declares (``EXEC_CONFIG``); the defaults for a task that declares none."""
    return getattr(env.unwrapped, "EXEC_CONFIG", None) or ExecConfig()


def _as_choices(x) -> Choices:
    return x if isinstance(x, Choices) else Choices([x])


def _pick_first_reachable(ex: KeyframeExecutor, pick, chosen: Optional[dict] = None, key: str = "pick") -> None:
    """ex.pick with each candidate (and its twin, with cfg.grasp_twins) in turn while its pre-pick or pick cannot be
    planned: nothing is grasped then. Raises the last StageFailed when none can be. chosen[key]: the index of the
    pose executed among those tried (each candidate, then its twin), None while none could be planned."""
    choices = _as_choices(pick)
    chosen = {} if chosen is None else chosen
    chosen[key], tried = None, 0
    while True:
        pose = to_sapien(choices())
        failure = None
        for p in (pose, pose * _TWIN) if ex.cfg.grasp_twins else (pose,):
            try:
                ex.pick(p)
                choices.executed = p
                chosen[key] = tried
                return
            except StageFailed as f:
                if f.stage not in ("pre_pick", "pick"):
                    chosen[key] = tried  # (planned; a later stage failed)
                    raise
                failure = f
                tried += 1
        if not choices.advance():
            raise failure


def _rank_by_reach(ex: KeyframeExecutor, pick, preplace, chosen: dict, key: str) -> None:
    """Put first the first grasp candidate (as it is, or as its twin with cfg.grasp_twins) from which one of the
    preplace's candidates (``preplace.for_grasp``) has an IK solution clear of the scene (the object left out: it is
    in the hand by then); nothing moves. chosen[key]: that candidate's index, None where no candidate had one within
    cfg.reach_checks IK checks (the order is then kept)."""
    for_grasp = getattr(preplace, "for_grasp", None)
    if not (ex.cfg.rank_by_reach and isinstance(pick, Choices) and callable(for_grasp)):
        return
    ex.set_obstacles(include_moved=False)
    checks = 0
    chosen[key] = None
    for i, candidate in enumerate(pick.poses):
        grasp = to_sapien(candidate)
        for variant in (grasp, grasp * _TWIN) if ex.cfg.grasp_twins else (grasp,):
            for pose in for_grasp(variant):
                if checks >= ex.cfg.reach_checks:
                    return
                checks += 1
                if ex.reachable(pose):
                    chosen[key] = i
                    if i or variant is not grasp:
                        pick.poses = [variant] + [p for j, p in enumerate(pick.poses) if j != i]
                    return


def _follow_preplace(place: Choices, preplace: sapien.Pose) -> None:
    """Point the place candidates at the one that continues ``preplace``: the nearest, by distance plus 5 cm per
    radian of turn. A preplace and its place turn the object alike (the line between them is an approach), so a
    preplace from one side of a near-symmetric placement must not be followed by a place from the other."""

    def gap(p: sapien.Pose) -> float:
        return float(np.linalg.norm(p.p - preplace.p)) + METRES_PER_RADIAN * quat_angle(p.q, preplace.q)

    poses = [to_sapien(p) for p in place.poses]
    place.index = min(range(len(poses)), key=lambda i: gap(poses[i]))


def _place_first_reachable(ex: KeyframeExecutor, preplace, place, chosen: Optional[dict] = None,
                           key: str = "preplace") -> None:
    """ex.place, trying the next preplace candidate while the preplace pose cannot be planned, or the place cannot be
    from it (nothing moves on from the preplace then, so the arm goes to the next one from there), each with the place
    candidate that continues it (_follow_preplace; the first too with cfg.place_follows_preplace). chosen[key]: the
    index of the last preplace candidate planned, None while none could be. The failure raised is a place's where one
    was reached."""
    choices = preplace if isinstance(preplace, Choices) else None
    chosen = {} if chosen is None else chosen
    chosen[key] = None
    if ex.cfg.place_follows_preplace and choices is not None and isinstance(place, Choices):
        _follow_preplace(place, to_sapien(choices()))
    place_failure = None
    while True:
        try:
            ex.place(preplace, place)
            chosen[key] = choices.index if choices is not None else 0
            return
        except StageFailed as f:
            if f.stage != "preplace":
                chosen[key] = choices.index if choices is not None else 0  # (planned; a later stage failed)
            if f.stage == "place":
                place_failure = f
            if f.stage not in ("preplace", "place") or choices is None or not choices.advance():
                raise (place_failure or f) from None
            if isinstance(place, Choices):
                _follow_preplace(place, to_sapien(choices()))


def _cycle_key(kind: str, k: int) -> str:
    """A key-frame's name in cycle k (Keyframe.key): the kind in cycle 0, "pick_1", ... after it."""
    return kind if k == 0 else f"{kind}_{k}"


def run_keyframes(env, decide: Callable, cfg: Optional[ExecConfig] = None) -> ExecResult:
    """Run every cycle of the task on a reset env (see the module docstring). ``decide(k)`` returns (pick, preplace,
    place) for cycle k; preplace / place may be None where the cycle has no such key-frame. ``cfg``: default the
    task's EXEC_CONFIG. The result is the last cycle's, with every cycle's key-frame steps and grasps after the pick
    (named by Keyframe.key)."""
    base = env.unwrapped
    cfg = cfg or exec_config(env)
    steps: dict = {}
    shifts: dict = {}
    aims: dict = {}
    held: dict = {}
    chosen: dict = {}
    res = None
    for k in range(base.num_cycles):
        base.set_cycle(k)
        kinds = {kf.kind for kf in base.cycle_keyframes(k)}
        ex = KeyframeExecutor(env, cfg)
        failed = None
        pick_key = _cycle_key("pick", k)
        held[pick_key] = False
        try:
            pick, preplace, place = decide(k)
            if "place" in kinds and cfg.place_motion != "screw":
                _rank_by_reach(ex, pick, preplace, chosen, _cycle_key("reach_pick", k))
            _pick_first_reachable(ex, pick, chosen, pick_key)
            held[pick_key] = bool(base.agent.is_grasping(base.moved_object)[0])
            if "place" in kinds:
                if cfg.place_motion == "screw":
                    ex.place_screw(place)
                else:
                    _place_first_reachable(ex, preplace, place, chosen, _cycle_key("preplace", k))
            ex.wait_for_rest()
        except StageFailed as f:
            failed = f.stage
        except Exception as e:  # noqa: BLE001 - a broken plan or IK must not kill a benchmark or an evaluation run
            failed = f"error: {type(e).__name__}: {e}"
        if failed is not None and k:
            failed = f"{failed}_{k}"
        res = ex.result(failed)
        steps.update({_cycle_key(kind, k): v for kind, v in res.keyframe_steps.items()})
        shifts.update({_cycle_key(kind, k): v for kind, v in res.grasp_shift.items()})
        aims.update({_cycle_key(kind, k): v for kind, v in res.preplace_error.items()})
        if failed is not None:
            break
    res.keyframe_steps = steps
    res.grasp_shift = shifts
    res.preplace_error = aims
    res.held_after_pick = held
    res.pose_chosen = chosen
    return res


def expert_decide(env, aim: Optional[sapien.Pose] = None) -> Callable:
    """decide(k) of the key-frame expert: the task's ground-truth poses; preplace and place are read when the arm gets
    there, from the grasp as it is then. ``aim``: a rigid error in the moved object's frame; the preplace and place
    then put the object at its goal poses moved by it (a policy that aims that far off)."""
    base = env.unwrapped

    def place_pose(stage: str):
        def pose():
            tcp = to_sapien(base.keyframe_tcp_poses()[stage])
            if aim is None:
                return tcp
            held = to_sapien(base.object_in_tcp())
            return tcp * held * aim * held.inv()

        return pose

    def decide(k: int):
        return base.keyframe_tcp_poses()["pick"], place_pose("preplace"), place_pose("place")

    return decide


def expert_episode(env, cfg: Optional[ExecConfig] = None, aim: Optional[sapien.Pose] = None) -> ExecResult:
    """The key-frame expert (the paper's upper bound) on a reset env; ``aim``: see expert_decide."""
    return run_keyframes(env, expert_decide(env, aim), cfg)


def solve_expert(env, seed: Optional[int] = None, cfg: Optional[ExecConfig] = None) -> ExecResult:
    """Reset with ``seed`` and run the key-frame expert: what ``ms-imagine demos generate`` records and what
    ``ms-imagine eval --policy expert`` runs after its own reset."""
    env.reset(seed=seed)
    return expert_episode(env, cfg)
