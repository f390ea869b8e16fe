"""Key-frame experts: registry env id -> solve(env, seed) -> ExecResult.

The default expert reads the task's ground-truth key-frame poses (``env.unwrapped.keyframe_tcp_poses()``) and runs
them with ms_imagine.planning; preplace / place are recomputed after the lift from the actual grasp. A task that
needs something else registers its own with ``@register_expert("Id-v1")``.
"""

from __future__ import annotations

from typing import Callable, Optional

from ms_imagine.planning import ExecConfig, ExecResult, execute_keyframes

__all__ = ["EXPERTS", "register_expert", "get_expert", "solve_keyframes"]

EXPERTS: dict[str, Callable] = {}
EXPERT_CONFIGS: dict[str, ExecConfig] = {}


def register_expert(env_id: str):
    def deco(fn):
        EXPERTS[env_id] = fn
        return fn

    return deco


def solve_keyframes(env, seed: Optional[int] = None, cfg: Optional[ExecConfig] = None) -> ExecResult:
    """Reset with ``seed`` and execute the ground-truth key-frames."""
    env.reset(seed=seed)
    base = env.unwrapped
    if cfg is None:
        cfg = EXPERT_CONFIGS.get(base.spec.id if base.spec is not None else "", None)
    pick = base.keyframe_tcp_poses()["pick"]
    return execute_keyframes(
        env,
        pick,
        lambda: base.keyframe_tcp_poses()["preplace"],
        lambda: base.keyframe_tcp_poses()["place"],
        cfg,
    )


def solve_pick_only(env, seed: Optional[int] = None, cfg: Optional[ExecConfig] = None) -> ExecResult:
    """Reset with ``seed`` and execute a pick-only task's ground-truth grasp: pre-pick, pick, close, lift.

    A parallel-jaw grasp turned 180 deg about its approach axis is the same grasp; when the pre-pick of the task's
    grasp cannot be planned (the wrist's joint range), its twin is tried."""
    import sapien

    from ms_imagine.planning import KeyframeExecutor

    env.reset(seed=seed)
    base = env.unwrapped
    if cfg is None:
        cfg = EXPERT_CONFIGS.get(base.spec.id if base.spec is not None else "", None)
    ex = KeyframeExecutor(env, cfg)
    pick = base.keyframe_tcp_poses()["pick"]
    try:
        if not ex.pick(pick) and ex.failed_stage == "pre_pick":
            ex.failed_stage = None
            twin = pick.sp * sapien.Pose(q=[0.0, 0.0, 0.0, 1.0])  # 180 deg about the TCP z
            ex.pick(twin)
    except Exception as e:  # noqa: BLE001 - as execute_keyframes: a broken plan must not kill a benchmark
        ex.failed_stage = ex.failed_stage or f"error: {type(e).__name__}: {e}"
    return ex.result()


def get_expert(env_id: str) -> Callable:
    """The registered expert of env_id (tasks register theirs with ``register_expert`` when ms_imagine.tasks is
    imported), else the generic key-frame expert."""
    import ms_imagine.tasks  # noqa: F401 - registers the task-specific experts

    return EXPERTS.get(env_id, solve_keyframes)


EXPERTS["PickPart-v1"] = solve_pick_only
EXPERT_CONFIGS["PickPart-v1"] = ExecConfig(lift_height=0.15)  # m: a 10 cm lift is the success threshold
# RLBench's lifts; the held plate / roll is carried over the placement (see ExecConfig.carry_height), with 8 mm of
# obstacle clearance for the arm's tracking lag at speed
EXPERT_CONFIGS["PutPlateInColoredDishRack-v1"] = ExecConfig(lift_height=0.15, carry_height=0.42, obstacle_radius=0.008)
EXPERT_CONFIGS["PutToiletRollOnStand-v1"] = ExecConfig(lift_height=0.075, carry_height=0.40, obstacle_radius=0.008)
# Insertions into a slot / a socket: straight-line execution (see ms_imagine.planning, ExecConfig.straight_lines); the
# attached box grown 1 cm for the arm's lag at the end of the 22 cm knife; the place line at half speed
EXPERT_CONFIGS["PutKnifeInKnifeBlock-v1"] = ExecConfig(lift_height=0.15, straight_lines=True, attach_margin=0.01,
                                                       place_slow=2.0)
EXPERT_CONFIGS["PlugChargerInPowerSupply-v1"] = ExecConfig(straight_lines=True, attach_margin=0.01, place_slow=2.0)
EXPERT_CONFIGS["MugTree-v1"] = ExecConfig(hold_steps=40)  # the released mug swings on the branch, then rests
EXPERT_CONFIGS["PourBall-v1"] = ExecConfig(release=False, hold_steps=30)  # pour: keep the cup, let the ball settle
