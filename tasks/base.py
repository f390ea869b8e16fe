"""Shared base of the ms-imagine tasks: table + Panda, RLBench-like cameras, segmentation roles, language,
key-frames with ground-truth gripper poses, and RLBench-style success helpers (DetectedCondition, NothingGrasped).

A new task subclasses :class:`ImagineTaskEnv` and implements (everything batched over ``num_envs``):

- ``INSTRUCTIONS``: episode instruction templates (``str.format`` fields come from ``instruction_fields``);
- ``KEYFRAMES``: the (pick, preplace, place) :class:`Keyframe` sequence, usually ``pick_and_place(...)``; its
  ``instruction`` may use the same fields;
- ``_load_task(options)``: build the actors; set ``self.moved_object`` (the actor of role "b");
- ``_initialize_task(env_idx, options)``: place them, drawing numbers only from ``self._batched_episode_rng[env_idx]``;
- ``role_entities()``: ``{"a": [placement actors/links], "b": [moved actors/links]}``;
- ``grasp_pose()``: batched world TCP pose of the pick key-frame;
- ``object_goal_pose()``: batched world pose of ``moved_object`` at the place key-frame
  (``object_preplace_pose()`` defaults to it raised by ``PREPLACE_HEIGHT``);
- ``_goal_detected()``: (B,) bool, the task's DetectedCondition (use ``points_in_box`` / ``points_in_cylinder``).

Optional: ``instruction_fields(i)``, ``_camera_configs()``, ``REQUIRE_RELEASE`` (NothingGrasped in success),
``PREPLACE_HEIGHT`` / ``object_preplace_pose()``, ``PLACE_CLEARANCE`` (release height above the goal),
``off_goal_offsets()`` (perturbations the tests expect to fail), ``_extra_metrics()``.

Multi-cycle tasks (several pick-place cycles, e.g. StackThreeChairs-v1) declare ``CYCLES`` instead of ``KEYFRAMES``:
one key-frame tuple per cycle. ``KEYFRAMES`` / ``keyframes(i)`` then hold the whole sequence, each
:class:`Keyframe` carrying its ``cycle`` index and a unique ``key`` ("pick", "preplace", "place" in cycle 0,
"pick_1", ... in cycle 1: the names of ``ExecResult.keyframe_steps``). The task implements
``cycle_moved_object(k)`` and ``cycle_role_entities(k)`` and ``_cycle_success(k)`` ((B,) bool, the k-th pick-place
done, released where REQUIRE_RELEASE). A current-cycle pointer ``self.cycle`` (0 after every reset; the same for all
sub-envs) is advanced with ``set_cycle(k)`` by whoever executes the episode (the expert, the agents); everything
per-key-frame follows it: ``moved_object``, ``role_entities()``, ``grasp_pose()``, ``object_goal_pose()``,
``keyframe_tcp_poses()``, ``cycle_keyframes(k)``. ``evaluate()`` does not: it reports ``cycle1_success``,
``cycle2_success``, ... and ``success`` (all cycles) from the scene alone. Single-cycle tasks are unchanged
(``num_cycles == 1``, every key-frame has cycle 0 and key == kind).

Articulated tasks (e.g. OpenMicrowave-v1, role "b" a link): ``set_moved_pose(pose)`` moves the joints to the pose
(a link cannot be teleported), and ``EXEC_CONFIG.place_motion = "screw"`` tells the executor to reach the place
key-frame along the screw (twist) from the grasp, which for a hinged link is the hinge arc; ``KEYFRAMES`` may leave
out preplace.

Every task declares its metadata (``GROUP``, ``SHORT_NAME``, ``PAPER_ORDER``, ``PAPER``, ``MODELS``) and its
execution options (``EXEC_CONFIG``, an ms_imagine.execution.config.ExecConfig) as class attributes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Union

import numpy as np
import sapien
import torch
from transforms3d.euler import euler2quat

from mani_skill.agents.robots import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs import Actor, Link
from mani_skill.utils.structs.pose import Pose

from ms_imagine.execution.config import ExecConfig
from ms_imagine.sim import (  # noqa: F401  (the task files import these from here)
    collision_mesh,
    detected,
    frame_points,
    mesh_file,
    points_in_box,
    points_in_cylinder,
    sample_actor_points,
    world_points,
)

__all__ = [
    "Keyframe",
    "KEYFRAME_KINDS",
    "ImagineTaskEnv",
    "ROBOT_BASE_POSE",
    "collision_mesh",
    "mesh_file",
    "sample_actor_points",
    "world_points",
    "frame_points",
    "points_in_box",
    "points_in_cylinder",
    "detected",
    "yaw_quat",
    "tcp_pose_from_axes",
    "local_to_world",
]

ROBOT_BASE_POSE = sapien.Pose(p=[-0.615, 0, 0])
KEYFRAME_KINDS = ("pick", "preplace", "place")
Entity = Union[Actor, Link]


@dataclass(frozen=True)
class Keyframe:
    """One key-frame of a task: which action it is, which roles' clouds it is conditioned on, and its language.

    kind: "pick" (roles ("gripper", "b")), "preplace" or "place" (roles ("a", "b")).
    instruction: per-step text, e.g. "pick up the phone"; may hold ``{fields}`` until formatted by the env.
    """

    kind: Literal["pick", "preplace", "place"]
    roles: tuple[str, str]
    instruction: str
    cycle: int = 0
    """pick-place cycle the key-frame belongs to (0 for single-cycle tasks)"""

    @property
    def key(self) -> str:
        """Unique name within the task's sequence: the kind in cycle 0, ``f"{kind}_{cycle}"`` after it."""
        return self.kind if self.cycle == 0 else f"{self.kind}_{self.cycle}"

    def __post_init__(self):
        if self.kind not in KEYFRAME_KINDS:
            raise ValueError(f"Keyframe.kind must be one of {KEYFRAME_KINDS}; got {self.kind!r}")
        if len(self.roles) != 2:
            raise ValueError(f"Keyframe.roles must be a pair; got {self.roles!r}")


def pick_and_place(pick: str, preplace: str | None, place: str) -> tuple[Keyframe, ...]:
    """The usual key-frame sequence and roles: pick (gripper, b), then preplace and place (a, b).

    ``preplace=None`` leaves it out (e.g. a screw place that starts from the grasp).
    """
    frames = [Keyframe("pick", ("gripper", "b"), pick)]
    if preplace is not None:
        frames.append(Keyframe("preplace", ("a", "b"), preplace))
    frames.append(Keyframe("place", ("a", "b"), place))
    return tuple(frames)


# ---------------------------------------------------------------------------------------------------------------
# Task-building helpers (batched, torch)


def yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    """(B,) yaw angles about world z -> (B, 4) wxyz quaternions."""
    half = yaw / 2
    z = torch.zeros_like(half)
    return torch.stack([torch.cos(half), z, z, torch.sin(half)], dim=-1)


def tcp_pose_from_axes(approach: torch.Tensor, closing: torch.Tensor, center: torch.Tensor) -> Pose:
    """Batched Panda TCP pose (as ``agent.build_grasp_pose``): z = approach, y = closing (orthogonalised),
    x = y cross z. Inputs (B, 3) world vectors; returns a batched Pose."""
    from mani_skill.utils.geometry.rotation_conversions import matrix_to_quaternion

    z = approach / approach.norm(dim=-1, keepdim=True)
    y = closing - (closing * z).sum(-1, keepdim=True) * z
    y = y / y.norm(dim=-1, keepdim=True)
    x = torch.cross(y, z, dim=-1)
    R = torch.stack([x, y, z], dim=-1)
    return Pose.create_from_pq(center, matrix_to_quaternion(R))


def local_to_world(frame: Pose, p_local, q_local=None) -> Pose:
    """frame (batched) * Pose(p_local, q_local); p_local (3,) or (B, 3)."""
    dev = frame.raw_pose.device
    p = torch.as_tensor(p_local, dtype=torch.float32, device=dev).expand(frame.raw_pose.shape[0], 3)
    if q_local is None:
        q = torch.tensor([1.0, 0, 0, 0], device=dev).expand(p.shape[0], 4)
    else:
        q = torch.as_tensor(q_local, dtype=torch.float32, device=dev).expand(p.shape[0], 4)
    return frame * Pose.create_from_pq(p, q)


def _pose_where(mask: torch.Tensor, a: Pose, b: Pose) -> Pose:
    return Pose.create(torch.where(mask[:, None], a.raw_pose, b.raw_pose))


# ---------------------------------------------------------------------------------------------------------------


class ImagineTaskEnv(BaseEnv):
    """Base of all ms-imagine tasks (see the module docstring for what a subclass implements).

    Public state per episode: ``instruction`` (list[str], one per sub-env), ``keyframes(i)``,
    ``keyframe_tcp_poses()``, ``role_entities()``, ``role_segmentation_ids()``.
    """

    SUPPORTED_ROBOTS = ["panda"]
    SUPPORTED_REWARD_MODES = ["sparse", "none"]
    agent: Panda

    # ---- metadata (ms_imagine.tasks.registry reads these; a new task file needs nothing registered elsewhere)
    GROUP: str = ""
    """the paper's family: rlbench, real-robot, long-horizon, articulated or ablation"""
    SHORT_NAME: str = ""
    """the paper's name, e.g. phone-on-base"""
    PAPER_ORDER: int = 99
    """position in the paper's tables"""
    PAPER: dict = {}
    """the paper's success rates (%): {"imagine": {demos: %}, "expert": %, "stages": {metric: %}}"""
    MODELS: str | None = None
    """the folder of ms_imagine/checkpoints with this task's shipped pick.pt / place.pt (its multi-task model; the
    direct-pose baseline's in MODELS + "_pose"); None: none shipped yet"""
    PLACEMENT_VARIES: bool = False
    """whether the placement's parts move from one episode to the next (a mug tree's branches): a policy that reuses
    a demo's place then registers the part where the demo's object went, not the whole placement (eval's
    --refine-contact auto)"""
    GRASP_SETTLES: bool = False
    """whether the held object turns in the hand as the fingers close, enough to miss the place (a mug by its handle):
    a policy that reuses a demo's place then plans it for the object settled as the demo's did (eval's
    --grasp-settle auto, where the demo set records how its grasps settled)"""
    TIGHT_PLACE: bool = False
    """whether the place leaves under a millimetre of clearance (a plug's prongs in their holes), finer than one
    demo's registration: a policy that reuses demos' places then averages those of the demos that agree (eval's
    --refine-average auto)"""
    EXEC_CONFIG: ExecConfig = ExecConfig()
    """how the key-frames are executed (ms_imagine.execution), for the expert and every agent alike"""

    INSTRUCTIONS: tuple[str, ...] = ()
    KEYFRAMES: tuple[Keyframe, ...] = ()
    CYCLES: tuple[tuple[Keyframe, ...], ...] = ()  # multi-cycle tasks: key-frames per cycle (KEYFRAMES is derived)
    REQUIRE_RELEASE: bool = True  # NothingGrasped is part of success
    PREPLACE_HEIGHT: float = 0.10  # m, default preplace = goal raised along world z
    PLACE_CLEARANCE: float = 0.0  # m, the place key-frame holds the object this far above its goal (release drop)
    PREPLACED_TOL: float = 0.025  # m, progress key "preplaced": object within this of the preplace pose
    CAMERA_UIDS: tuple[str, ...] = ("front", "left_shoulder", "right_shoulder", "wrist")  # keep in step with _camera_configs

    moved_object: Actor  # role "b": set in _load_task (multi-cycle: by set_cycle)
    cycle: int = 0  # current pick-place cycle (see the module docstring)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if cls.__dict__.get("CYCLES"):
            cls.KEYFRAMES = tuple(
                Keyframe(k.kind, k.roles, k.instruction, cycle=c) for c, kfs in enumerate(cls.CYCLES) for k in kfs
            )

    def __init__(self, *args, robot_uids="panda", camera_size: int = 128, robot_init_qpos_noise: float = 0.02, **kwargs):
        if int(camera_size) <= 0:
            raise ValueError(f"camera_size must be a positive int; got {camera_size}")
        self.camera_size = int(camera_size)
        self.robot_init_qpos_noise = robot_init_qpos_noise
        self.instruction: list[str] = []
        if "render_backend" not in kwargs and not torch.cuda.is_available():
            kwargs["render_backend"] = "cpu"  # what ManiSkill falls back to anyway, without its warning
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ----------------------------------------------------------------------------------------------- sensors
    def _camera_configs(self) -> list[CameraConfig]:
        """RLBench-like front / left_shoulder / right_shoulder / wrist cameras. Override for other rigs."""
        s = self.camera_size
        target = [-0.05, 0.0, 0.05]
        return [
            CameraConfig("front", sapien_utils.look_at([0.75, 0.0, 0.62], target), s, s, 0.9, 0.01, 3.0),
            CameraConfig("left_shoulder", sapien_utils.look_at([-0.5, 0.42, 0.62], target), s, s, 1.0, 0.01, 3.0),
            CameraConfig("right_shoulder", sapien_utils.look_at([-0.5, -0.42, 0.62], target), s, s, 1.0, 0.01, 3.0),
            CameraConfig(
                "wrist",
                sapien.Pose([0.035, 0, 0.036], euler2quat(0, -np.pi / 2, np.pi)),
                s,
                s,
                1.2,
                0.01,
                3.0,
                mount=self.agent.robot.links_map["panda_hand"],
            ),
        ]

    @property
    def _default_sensor_configs(self):
        return self._camera_configs()

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([0.45, 0.6, 0.55], [-0.05, 0.0, 0.05])
        return CameraConfig("render_camera", pose, 512, 512, 1.0, 0.01, 10.0)

    # ----------------------------------------------------------------------------------------------- scene
    def _load_agent(self, options: dict):
        super()._load_agent(options, ROBOT_BASE_POSE)

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self._load_task(options)
        if self.CYCLES:
            self.set_cycle(0)
        if getattr(self, "moved_object", None) is None:
            raise NotImplementedError(f"{type(self).__name__}._load_task must set self.moved_object")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            self.table_scene.initialize(env_idx)
            if self.CYCLES:
                self.set_cycle(0)
            self._initialize_task(env_idx, options)
            self._draw_instructions(env_idx)

    def _draw_instructions(self, env_idx: torch.Tensor):
        if not self.INSTRUCTIONS:
            raise NotImplementedError(f"{type(self).__name__}.INSTRUCTIONS is empty")
        if len(self.instruction) != self.num_envs:
            self.instruction = [""] * self.num_envs
        idx = self._batched_episode_rng[env_idx].randint(0, len(self.INSTRUCTIONS))
        for i, k in zip(env_idx.tolist(), np.atleast_1d(idx).tolist()):
            self.instruction[i] = self.INSTRUCTIONS[k].format(**self.instruction_fields(i))

    # ----------------------------------------------------------------------------------------------- task API
    def _load_task(self, options: dict):
        raise NotImplementedError

    def _initialize_task(self, env_idx: torch.Tensor, options: dict):
        raise NotImplementedError

    def role_entities(self) -> dict[str, list[Entity]]:
        """{"a": placement actors/links, "b": moved actors/links} (multi-cycle: those of the current cycle)."""
        if self.CYCLES:
            return self.cycle_role_entities(self.cycle)
        raise NotImplementedError

    def obstacle_entities(self) -> list[Entity]:
        """Entities in neither role that motion planning must avoid (a pedestal, a stand); default none."""
        return []

    def instruction_fields(self, i: int) -> dict:
        """Template fields of sub-env i (e.g. {"slot": "left"}); default none."""
        return {}

    def keyframes(self, i: int = 0) -> list[Keyframe]:
        """The key-frame sequence of sub-env i with per-step instructions formatted."""
        f = self.instruction_fields(i)
        return [Keyframe(k.kind, k.roles, k.instruction.format(**f), k.cycle) for k in self.KEYFRAMES]

    # ----------------------------------------------------------------------------------------------- cycles
    @property
    def num_cycles(self) -> int:
        return max(1, len(self.CYCLES))

    def set_cycle(self, k: int) -> None:
        """Point the per-key-frame API (moved_object, roles, poses) at cycle k (all sub-envs)."""
        if not 0 <= k < self.num_cycles:
            raise ValueError(f"{type(self).__name__}: cycle {k} out of range 0..{self.num_cycles - 1}")
        self.cycle = int(k)
        if self.CYCLES:
            self.moved_object = self.cycle_moved_object(self.cycle)

    def cycle_keyframes(self, k: int, i: int = 0) -> list[Keyframe]:
        """The key-frames of cycle k of sub-env i (instructions formatted)."""
        return [kf for kf in self.keyframes(i) if kf.cycle == k]

    def cycle_moved_object(self, k: int) -> Entity:
        """Multi-cycle tasks: the entity moved in cycle k."""
        raise NotImplementedError

    def cycle_role_entities(self, k: int) -> dict[str, list[Entity]]:
        """Multi-cycle tasks: ``{"a": placement, "b": moved}`` entities of cycle k."""
        raise NotImplementedError

    def _cycle_success(self, k: int) -> torch.Tensor:
        """Multi-cycle tasks: (B,) bool, pick-place k is done (independent of the current-cycle pointer)."""
        raise NotImplementedError

    def set_moved_pose(self, pose: Pose) -> None:
        """Teleport moved_object to ``pose`` (tests, resets). An articulated task moves its joints instead."""
        self.moved_object.set_pose(pose)

    def grasp_pose(self) -> Pose:
        """Batched world TCP pose of the pick key-frame, from the current object pose."""
        raise NotImplementedError

    def object_goal_pose(self) -> Pose:
        """Batched world pose of moved_object at the place key-frame."""
        raise NotImplementedError

    def object_preplace_pose(self) -> Pose:
        """Batched world pose of moved_object at the preplace key-frame (default: goal raised PREPLACE_HEIGHT)."""
        g = self.object_goal_pose()
        return Pose.create_from_pq(g.p + torch.tensor([0.0, 0.0, self.PREPLACE_HEIGHT], device=self.device), g.q)

    def object_preplace_options(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Every preplace pose of moved_object the task would accept, as (B, K, 4, 4) world poses and a (B, K) mask of
        those in use: the execution's preplace_error is measured to the nearest (default: object_preplace_pose alone;
        a task with several goals, such as a tree's branches, lists each)."""
        T = self.object_preplace_pose().to_transformation_matrix()[:, None]
        return T, torch.ones(T.shape[:2], dtype=torch.bool, device=self.device)

    def _goal_detected(self) -> torch.Tensor:
        """(B,) bool: the task's RLBench DetectedCondition(s)."""
        raise NotImplementedError

    def off_goal_offsets(self) -> list[np.ndarray]:
        """World-frame offsets (m) of the goal pose at which success must be False (used by the tests)."""
        return [np.array([0.0, 0.0, 0.03])]

    def _extra_metrics(self) -> dict:
        return {}

    # ----------------------------------------------------------------------------------------------- key-frame GT
    def object_in_tcp(self) -> Pose:
        """Batched pose of moved_object in the TCP frame: the actual one where it is grasped, else the one the
        pick key-frame would give (object pose relative to grasp_pose())."""
        obj = self.moved_object.pose
        held = self.agent.is_grasping(self.moved_object)
        actual = self.agent.tcp.pose.inv() * obj
        planned = self.grasp_pose().inv() * obj
        return _pose_where(held, actual, planned)

    def keyframe_tcp_poses(self) -> dict[str, Pose]:
        """Ground-truth world TCP poses {"pick", "preplace", "place"} (batched) from the simulator state: pick is the
        grasp pose; preplace / place keep the object rigid in the gripper (current grasp) at its target poses (the
        place one PLACE_CLEARANCE above the goal)."""
        obj_in_tcp_inv = self.object_in_tcp().inv()
        goal = self.object_goal_pose()
        lift = torch.tensor([0.0, 0.0, self.PLACE_CLEARANCE], device=self.device)
        return {
            "pick": self.grasp_pose(),
            "preplace": self.object_preplace_pose() * obj_in_tcp_inv,
            "place": Pose.create_from_pq(goal.p + lift, goal.q) * obj_in_tcp_inv,
        }

    # ----------------------------------------------------------------------------------------------- segmentation
    def role_segmentation_ids(self) -> dict[str, torch.Tensor]:
        """{role: (B, K) int per-scene segmentation ids of that role's actors/links}."""
        out = {}
        for role, ents in self.role_entities().items():
            out[role] = torch.stack([e.per_scene_id.to(self.device) for e in ents], dim=-1)
        return out

    # ----------------------------------------------------------------------------------------------- success
    def evaluate(self) -> dict:
        grasped = self.agent.is_grasping(self.moved_object)
        in_goal = self._goal_detected()
        pre = self.object_preplace_pose()
        preplaced = torch.linalg.norm(self.moved_object.pose.p - pre.p, dim=-1) <= self.PREPLACED_TOL
        success = in_goal & ~grasped if self.REQUIRE_RELEASE else in_goal
        out = dict(success=success, grasped=grasped, preplaced=preplaced, in_goal=in_goal)
        if self.CYCLES:  # grasped / preplaced / in_goal follow the pointer; success is every cycle's
            per = [self._cycle_success(k) for k in range(self.num_cycles)]
            for k, v in enumerate(per):
                out[f"cycle{k + 1}_success"] = v
            out["success"] = torch.stack(per, 0).all(0)
        out.update(self._extra_metrics())
        return out

    def compute_sparse_reward(self, obs, action, info):
        return info["success"].float()

    def _get_obs_extra(self, info: dict):
        obs = dict(tcp_pose=self.agent.tcp.pose.raw_pose)
        if self.obs_mode_struct.use_state:
            obs.update(obj_pose=self.moved_object.pose.raw_pose, goal_pose=self.object_goal_pose().raw_pose)
        return obs
