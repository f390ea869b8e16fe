"""Key-frame agents for the ManiSkill evaluation loop.

An agent runs one episode on an env that was just reset: it decides the key-frame TCP poses and executes them with
the shared motion-planned executor (ms_imagine.planning). The evaluation loop only calls `agent.run_episode(env)`.

- `ExpertAgent`: the ground-truth key-frame poses of the task (the paper's "Key-Frame Expert" upper bound).
- `ImagineAgent`: the Imagination Policy. It renders the cameras once at the first frame, segments P_a and P_b
  with the task's roles, asks the pick generator for the grasp and the place generator for preplace and place.
  With `reobserve=True` it renders again after the lift and plans the place from the object as held.

Multi-cycle tasks (``base.num_cycles > 1``, e.g. StackThreeChairs-v1) run pick / preplace / place once per cycle
(`run_cycles`): ``base.set_cycle(k)`` points the roles at cycle k, the agent re-observes the scene (renders only
at that decision point), and a fresh executor plans around the cycle's placement. Tasks with
``PLACE_MOTION == "screw"`` (OpenMicrowave-v1) reach the place key-frame along the screw from the grasp
(`ScrewPlaceExecutor`): for a door held by its handle that is the hinge arc.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Protocol

import numpy as np

from ms_imagine.geometry import matrix_to_pose, pose_to_matrix
from ms_imagine.planning import ExecConfig, ExecResult, KeyframeExecutor, execute_keyframes


@dataclass
class AgentResult:
    exec: ExecResult
    """what the executor did (failed_stage, key-frame steps)"""
    imaginations: list = field(default_factory=list)
    """the policy's predictions (ms_imagine.policy.Imagination), for pictures"""
    error: Optional[str] = None
    """an exception that ended the episode early"""


class KeyframeAgent(Protocol):
    name: str

    def run_episode(self, env) -> AgentResult: ...


def _exec_config(env) -> Optional[ExecConfig]:
    from ms_imagine.experts import EXPERT_CONFIGS

    spec = env.unwrapped.spec
    return EXPERT_CONFIGS.get(spec.id if spec is not None else "", None)


def _sp(pose):
    from mani_skill.utils.structs.pose import Pose, to_sapien_pose

    return to_sapien_pose(pose) if isinstance(pose, Pose) else pose


def screw_interpolation(T0: np.ndarray, T1: np.ndarray, max_angle: float, max_dist: float) -> list[np.ndarray]:
    """Poses along the screw motion (world frame) from T0 to T1 (4x4), ending at T1, in steps of at most max_angle
    rad and max_dist m: T(s) = rotation by s * angle about the screw axis, plus s * the translation along it."""
    from scipy.spatial.transform import Rotation

    Trel = T1 @ np.linalg.inv(T0)
    R, t = Trel[:3, :3], Trel[:3, 3]
    rv = Rotation.from_matrix(R).as_rotvec()
    angle = float(np.linalg.norm(rv))
    dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    n = max(1, int(np.ceil(max(angle / max_angle, dist / max_dist))))
    out = []
    if angle < 1e-6:  # pure translation
        for i in range(1, n + 1):
            T = T0.copy()
            T[:3, 3] += t * i / n
            out.append(T)
        return out
    w = rv / angle
    along = float(t @ w)
    c = np.linalg.lstsq(np.eye(3) - R, t - along * w, rcond=None)[0]  # a point on the screw axis
    for i in range(1, n + 1):
        s = i / n
        Rs = Rotation.from_rotvec(s * angle * w).as_matrix()
        Ts = np.eye(4)
        Ts[:3, :3] = Rs
        Ts[:3, 3] = c - Rs @ c + s * along * w
        out.append(Ts @ T0)
    out[-1] = T1.copy()
    return out


class ScrewPlaceExecutor(KeyframeExecutor):
    """KeyframeExecutor whose place stage follows the screw (constant twist, in the world frame) from the TCP pose
    after the pick to the place pose, in steps of at most ``max_angle`` / ``max_dist``, each a straight screw move
    without collision checks. For a place pose R_hinge(angle) * grasp that screw is the rotation about the hinge:
    the door's arc. (Candidate for ms_imagine.planning.)"""

    max_angle: float = np.deg2rad(15.0)
    max_dist: float = 0.03

    def place_screw(self, place_pose) -> bool:
        import sapien

        if self.failed_stage:
            return False
        self._set_obstacles(include_moved=False)
        goal = _sp(place_pose() if callable(place_pose) else place_pose)
        T0 = self.base.agent.tcp.pose.sp.to_transformation_matrix()
        path = screw_interpolation(T0, goal.to_transformation_matrix(), self.max_angle, self.max_dist)
        for T in path:
            if not self._move("place", sapien.Pose(T), collide=False, linear_only=True):
                return False
        self.keyframe_steps["place"] = self.steps
        return self.release_and_retreat()


class Choices:
    """Poses to try in order (best first): the policy's candidates for one key-frame.  Calling it gives the current
    one, so it can be passed wherever the executor takes a pose or a callable."""

    def __init__(self, poses: list):
        if not poses:
            raise ValueError("Choices needs at least one pose")
        self.poses = list(poses)
        self.index = 0

    def __call__(self):
        return self.poses[self.index]

    def advance(self) -> bool:
        """Move to the next candidate; False when there is none."""
        if self.index + 1 >= len(self.poses):
            return False
        self.index += 1
        return True


def _resolve_choices(x):
    return x if isinstance(x, Choices) else None


def pick_first_reachable(ex: KeyframeExecutor, pick) -> bool:
    """ex.pick with each candidate grasp in turn while the pre-pick cannot be planned (nothing has moved then); a
    plain pose is one candidate."""
    choices = _resolve_choices(pick)
    while True:
        pose = pick() if callable(pick) else pick
        if ex.pick(pose):
            return True
        if ex.failed_stage != "pre_pick" or choices is None or not choices.advance():
            return False
        ex.failed_stage = None


def place_first_reachable(ex: KeyframeExecutor, preplace, place) -> bool:
    """ex.place, trying the next preplace candidate while the preplace pose cannot be planned."""
    choices = _resolve_choices(preplace)
    while True:
        if ex.place(preplace, place):
            return True
        if ex.failed_stage != "preplace" or choices is None or not choices.advance():
            return False
        ex.failed_stage = None


def run_keyframes(env, pick, preplace, place, cfg: Optional[ExecConfig] = None) -> ExecResult:
    """execute_keyframes, with candidate lists (`Choices`) tried in order where a pre-pick or preplace pose cannot
    be planned.  Planning failures and errors end the episode with failed_stage set; nothing raises."""
    ex = KeyframeExecutor(env, cfg)
    try:
        if pick_first_reachable(ex, pick):
            place_first_reachable(ex, preplace, place)
    except Exception as e:  # noqa: BLE001 - as execute_keyframes: a broken plan must not kill an evaluation
        ex.failed_stage = ex.failed_stage or f"error: {type(e).__name__}: {e}"
    return ex.result()


def run_cycles(env, decide, cfg: Optional[ExecConfig] = None) -> ExecResult:
    """Run every pick-place cycle of the task on a reset env. ``decide(k)`` (called after ``set_cycle(k)``, so it
    sees the cycle's roles) returns (pick, preplace, place): poses, or callables evaluated when the arm gets there;
    preplace / place may be None where the cycle has no such key-frame. Each cycle gets its own executor (its
    collision world is the cycle's placement). The result is the last cycle's, with every cycle's key-frame steps
    (named by Keyframe.key) and the failed stage suffixed "_k" after cycle 0; a failed cycle ends the episode."""
    base = env.unwrapped
    steps: dict = {}
    res = None
    for k in range(base.num_cycles):
        base.set_cycle(k)
        kinds = {kf.kind for kf in base.cycle_keyframes(k)}
        ex = (ScrewPlaceExecutor if base.PLACE_MOTION == "screw" else KeyframeExecutor)(env, cfg)
        try:
            pick, preplace, place = decide(k)
            if pick_first_reachable(ex, pick) and "place" in kinds:
                if base.PLACE_MOTION == "screw":
                    ex.place_screw(place)
                else:
                    place_first_reachable(ex, preplace, place)
        except Exception as e:  # noqa: BLE001 - as execute_keyframes: a broken plan must not kill an evaluation
            ex.failed_stage = ex.failed_stage or f"error: {type(e).__name__}: {e}"
        res = ex.result()
        steps.update({(kind if k == 0 else f"{kind}_{k}"): v for kind, v in res.keyframe_steps.items()})
        if res.failed_stage is not None:
            if k:
                res.failed_stage = f"{res.failed_stage}_{k}"
                res.message = f"could not plan stage {res.failed_stage!r}"
            break
    res.keyframe_steps = steps
    return res


def expert_cycles(env, cfg: Optional[ExecConfig] = None) -> ExecResult:
    """The ground-truth key-frames of every cycle (preplace / place from the actual grasp) on a reset env."""
    base = env.unwrapped

    def decide(k):
        return (base.keyframe_tcp_poses()["pick"], lambda: base.keyframe_tcp_poses()["preplace"],
                lambda: base.keyframe_tcp_poses()["place"])

    return run_cycles(env, decide, cfg)


def _multi_stage(base) -> bool:
    return base.num_cycles > 1 or base.PLACE_MOTION != "transport"


class ExpertAgent:
    """Ground-truth key-frame poses from the simulator state, through the same execution as the policy."""

    name = "expert"

    def run_episode(self, env) -> AgentResult:
        base = env.unwrapped
        if _multi_stage(base):
            return AgentResult(expert_cycles(env, _exec_config(env)))
        pick = base.keyframe_tcp_poses()["pick"]
        res = execute_keyframes(env, pick, lambda: base.keyframe_tcp_poses()["preplace"],
                                lambda: base.keyframe_tcp_poses()["place"], _exec_config(env))
        return AgentResult(res)


class ImagineAgent:
    """The Imagination Policy acting through the key-frame executor."""

    name = "imagine"

    def __init__(self, policy, steps: Optional[int] = None, reobserve: bool = False, cameras=None,
                 candidates: int = 8):
        """candidates: generations per key-frame, in one batch; the consensus one (Policy._ranked) is tried first
        and the others, in order, where its pre-pick or preplace pose cannot be planned (e.g. a grasp from the far
        side of a body of revolution, which a rotation-invariant model cannot tell from the near side)."""
        if candidates < 1:
            raise ValueError(f"candidates={candidates}: must be >= 1")
        self.policy = policy
        self.steps = steps
        self.reobserve = reobserve
        self.cameras = cameras
        self.candidates = candidates

    def _clouds(self, env) -> dict:
        from ms_imagine.perception import observe, segment_roles

        return segment_roles(observe(env, "pointcloud"), env, 0)

    def run_episode(self, env) -> AgentResult:
        base = env.unwrapped
        imaginations: list = []
        if _multi_stage(base):
            def decide(k):
                pick, fns = self._cycle(env, k, imaginations)
                return pick, fns.get("preplace"), fns.get("place")

            return AgentResult(run_cycles(env, decide, _exec_config(env)), imaginations)
        pick, fns = self._cycle(env, 0, imaginations)
        res = run_keyframes(env, pick, fns["preplace"], fns["place"], _exec_config(env))
        return AgentResult(res, imaginations)

    def _cycle(self, env, k: int, imaginations: list):
        """Observe, predict the grasp of cycle k; return it and the place-stage callables {stage: fn}."""
        base = env.unwrapped
        # per-step language, as in the authors' data: "pick up the wine by the neck", "place the wine on the rack"
        text = {kf.kind: kf.instruction for kf in base.cycle_keyframes(k)}
        clouds = self._clouds(env)  # the only render before the grasp (of this cycle)
        after_lift: dict = {}
        grasp = self.policy.predict_pick(clouds["b"], text["pick"], steps=self.steps, candidates=self.candidates)
        grasps = [grasp, *getattr(grasp, "extra", {}).get("alternatives", [])]
        imaginations.append(grasp)
        pick = Choices([matrix_to_pose(g.pose) for g in grasps])

        predicted: dict = {}

        def generate(stage: str):
            # the executor may ask again (a corrective move); without new observations a second generation
            # would only resample the noise, so each stage is generated once (with its candidates)
            if stage not in predicted:
                if self.reobserve:
                    if not after_lift:  # one render serves preplace and place
                        after_lift["clouds"] = self._clouds(env)
                        after_lift["tcp"] = pose_to_matrix(base.agent.tcp.pose)[0].numpy().astype(np.float64)
                    clouds_now, tcp = after_lift["clouds"], after_lift["tcp"]
                else:
                    # the object observed where it lay: the executed grasp pose is the TCP that holds it there
                    clouds_now, tcp = clouds, grasps[pick.index].pose
                im = self.policy.predict_place(clouds_now["a"], clouds_now["b"], text[stage], tcp, stage=stage,
                                               steps=self.steps, candidates=self.candidates)
                imaginations.append(im)
                predicted[stage] = [matrix_to_pose(x.pose) for x in (im, *getattr(im, "extra", {}).get("alternatives", []))]
            return predicted[stage]

        class StageChoices(Choices):  # generated when the arm first gets to the stage
            def __init__(self, stage):
                self.stage, self.index = stage, 0

            @property
            def poses(self):
                return generate(self.stage)

        return pick, {s: StageChoices(s) for s in ("preplace", "place")}
