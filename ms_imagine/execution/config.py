"""What a task declares about its execution (``ExecConfig``, a class attribute ``EXEC_CONFIG`` of the task, the way
ManiSkill tasks declare their ``SimConfig``) and what an executed episode returns (``ExecResult``).

Plain data: importing this module imports no simulator and no planner.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

__all__ = ["ExecConfig", "ExecResult"]


@dataclass(frozen=True)
class ExecConfig:
    # ---- the motions
    pre_pick_dist: float = 0.08
    """m, pre-pick pose = pick pose backed off along the gripper approach (TCP -z)"""
    lift_height: float = 0.10
    """m, world +z lift after closing"""
    retreat_dist: float = 0.08
    """m, retreat along TCP -z after opening"""
    gripper_steps: int = 10
    """env steps to close / open the gripper"""
    motion_hold_steps: int = 8
    """env steps held at the end of each arm motion"""
    joint_vel_limits: float = 0.9
    joint_acc_limits: float = 0.9
    pose_tol: tuple[float, float] = (0.003, 0.02)
    """(m, rad) end-pose tolerance of a motion; screw plans that end farther off are replaced / corrected"""
    carry_height: Optional[float] = None
    """m, world TCP height for the transport to preplace: when set, the hand goes straight up to it, turns in place to
    the preplace orientation, moves level above the preplace pose and descends: a predictable transport that keeps a
    large held object (a plate, a roll) well above the placement, where the PD arm's lag behind a fast RRT path would
    eat the planner's clearance"""
    straight_lines: bool = False
    """straight-line execution for tight insertions (see ms_imagine.execution.executor): approach configurations
    chosen from the pick / place pose, pick / lift / place / retreat as load-compensated straight TCP lines"""
    place_slow: float = 1.0
    """with straight_lines: the place line runs this many times its time-optimal duration (the arm lags less)"""
    place_linear: bool = True
    """preplace -> place as a straight screw motion without collision checks (contact is intended); with
    straight_lines the place move is always a straight line without collision checks"""
    place_motion: Literal["transport", "screw"] = "transport"
    """transport: lift, carry to preplace, place; screw: from the grasp straight to the place key-frame along the
    constant twist between them (for a door held by its handle, the hinge arc), in steps of at most
    ``screw_max_angle`` / ``screw_max_dist``"""
    screw_max_angle: float = 0.2618
    """rad (15 deg), step of the screw place"""
    screw_max_dist: float = 0.03
    """m, step of the screw place"""
    release: bool = True
    """open the gripper at the place key-frame and retreat; False keeps holding the object there (e.g. pouring)"""
    hold_steps: int = 0
    """env steps to stay still at the end (after the retreat, or at the place pose without release), so that the scene
    comes to rest before success is read"""
    rest_max_steps: int = 0
    """after the last key-frame, stay still until the moved object is at rest (``rest_speed``), at most this many
    more env steps (a mug swinging on its branch)"""
    rest_speed: tuple[float, float] = (0.02, 0.5)
    """(m/s, rad/s) below which the moved object counts as at rest for ``rest_max_steps``"""
    grasp_twins: bool = False
    """where a grasp's pre-pick or pick cannot be planned, try the same grasp turned 180 deg about its approach axis
    (the same parallel-jaw grasp; the wrist's joint range may allow only one), before the next candidate"""
    rank_by_reach: bool = True
    """before the first motion of a cycle, where the decisions offer grasp candidates and can say where each would
    put the preplace (``Choices.for_grasp``): the first grasp (or its twin, with grasp_twins) from which a preplace
    candidate has a collision-free IK solution is tried first (run_keyframes). A grasp whose preplace the arm cannot
    reach would otherwise be executed and the episode lost at the preplace. At most ``reach_checks`` IK checks"""
    reach_checks: int = 32
    """the most IK checks rank_by_reach spends on a cycle (each about 40 IK restarts)"""
    place_follows_preplace: bool = False
    """a policy's place candidate executed is the one that continues its preplace candidate executed (the nearest, by
    distance plus 5 cm per radian), not the one it ranked first: the two are ranked each on its own, and a place from
    another demo or sample than the preplace's turns the object on the way (a free spin about a stem); where the
    first preplace cannot be planned, the place always follows the next"""

    # ---- the collision world
    collision_roles: tuple[str, ...] = ("a",)
    """roles whose (sampled collision-shape) points the planner avoids; the table top and the task's
    ``obstacle_entities()`` are always added"""
    obstacle_radius: float = 0.004
    """m, radius of each obstacle point: the clearance the planner keeps"""
    attach: Literal["box", "mesh", "none"] = "box"
    """how the grasped object is modelled on the hand while transporting: its oriented bounding box, its own collision
    mesh (a BVH: a mug's handle opening stays free for a branch to enter), or not at all"""
    attach_margin: Optional[float] = None
    """m added on every side of the attached bounding box; None: the box grown by 2 %.  The PD arm lags about a
    centimetre off a fast RRT path at the end of a long held object (a 22 cm knife)"""

    # ---- the planner's search
    rrt_time: float = 1.5
    """wall s of OMPL planning time of the first RRTConnect attempt; attempt k (from 0) gets min(k + 1, 3) times it"""
    rrt_cpu_budget: float = 9.0
    """CPU seconds (process time) of RRTConnect attempts per plan. OMPL stops a search by wall time, so on a loaded
    machine each attempt searches less; attempts go on until this much CPU time is spent, which makes the search,
    and so the outcome, independent of the load"""
    rrt_max_attempts: int = 30
    """hard cap on attempts per plan (a wall-time guard for a machine with almost no CPU to give)"""
    ik_samples: int = 40
    """random restarts of mplib's IK when choosing an RRT goal configuration"""

    def __post_init__(self):
        if self.attach not in ("box", "mesh", "none"):
            raise ValueError(f"ExecConfig.attach must be 'box', 'mesh' or 'none'; got {self.attach!r}")
        if self.place_motion not in ("transport", "screw"):
            raise ValueError(f"ExecConfig.place_motion must be 'transport' or 'screw'; got {self.place_motion!r}")


@dataclass
class ExecResult:
    success: bool = False
    """the env's info["success"] after the last step"""
    failed_stage: Optional[str] = None
    """the stage that could not be planned (None when all were executed); "error: ..." for an exception"""
    keyframe_steps: dict = field(default_factory=dict)
    """env step index (elapsed_steps) at which each key-frame pose was reached, named by ``Keyframe.key``"""
    held_after_pick: dict = field(default_factory=dict)
    """whether the moved object was in the hand after each pick stage ran (False where the pick could not be planned),
    named by ``Keyframe.key``: the paper's pick completions (and the microwave's grasp)"""
    grasp_shift: dict = field(default_factory=dict)
    """(mm, deg) by which closing the fingers and lifting moved the object in the hand, after each pick that lifted,
    named by ``Keyframe.key``"""
    preplace_error: dict = field(default_factory=dict)
    """(mm, deg) between the moved object and the task's preplace pose when the arm reached each preplace key-frame
    (before any contact), named by ``Keyframe.key``: how precisely the place was aimed"""
    pose_chosen: dict = field(default_factory=dict)
    """for each pick and preplace, named by ``Keyframe.key``: the index of the pose planned among those tried in
    order (a pick's candidates, each then its twin; a preplace's candidates), None where none could be: 0 where the
    policy's first choice was reachable (run_keyframes); and "reach_pick" (cycle k: "reach_pick_k") where rank_by_reach
    checked: the index of the grasp candidate it put first, 0 where the policy's first had a reachable preplace,
    None where none had"""
    elapsed_steps: int = 0
    info: dict = field(default_factory=dict)
    message: str = ""
