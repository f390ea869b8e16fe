"""The agent that runs a key-frame policy (ms_imagine.policies.KeyframePolicy) in the ManiSkill evaluation loop.

An agent runs one episode on an env that was just reset: it decides the key-frame TCP poses, and
ms_imagine.execution.runner.run_keyframes executes them, the same function for every policy and for the demo expert
(with the task's EXEC_CONFIG). The evaluation loop only calls `agent.run_episode(env)`; an EpisodePolicy (the
expert) is its own agent (``as_agent``).

`KeyframeAgent`: at the start of each cycle it renders the cameras once, segments P_a and P_b with the task's roles,
asks the policy for the grasp and then for preplace and place. With the policy's ``reobserve`` it renders again
after the lift and the place is predicted from the object as held. Otherwise it is predicted from the object as it
lay; where the policy knows how its demos' grasps settled in the hand as the fingers closed (a grasp's
``extra["settle"]``: the match and demo-refined policies), the policy's ``grasp_settle`` plans the place for the
object settled so (``settle_in_hand``). A grasp can settle more than one way (the charger tilts 2.6 deg one way or
the other on a coin toss of contact), so where the grasp candidates' demos settled differently, one render after
the lift tells which: the settling whose predicted object motion the observed object's registration lands nearest
(``KeyframeAgent._observed_settle``). The place itself stays planned from the first observation, whose clouds are
not occluded by the fingers.
"""

from __future__ import annotations

import numpy as np

from ms_imagine.execution.runner import Choices, run_keyframes
from ms_imagine.geometry import invert_transform, matrix_to_pose, pose_to_matrix, transform_points
from ms_imagine.policies.base import EpisodePolicy, EpisodeResult, KeyframePolicy


def settle_in_hand(grasp, executed: np.ndarray) -> np.ndarray | None:
    """How the object will settle in the hand that ran the TCP pose ``executed`` (4, 4) for the predicted ``grasp``:
    S (TCP frame, after = S @ before) of the grasp's demo (grasp.extra["settle"]) turned into the executed TCP's
    frame, which may be grasp.pose's 180-degree twin (the gripper's symmetry turns the settling with it). None where
    the grasp does not know it."""
    settle = grasp.extra.get("settle")
    if settle is None:
        return None
    offset = invert_transform(grasp.pose) @ executed
    return invert_transform(offset) @ np.asarray(settle, dtype=np.float64) @ offset


_SAME_SETTLE = 0.5  # mm, and deg: settlings nearer than this are one


def as_agent(policy):
    """What the evaluation loop runs for a policy: an EpisodePolicy itself, a KeyframePolicy through KeyframeAgent."""
    if isinstance(policy, EpisodePolicy):
        return policy
    if isinstance(policy, KeyframePolicy):
        return KeyframeAgent(policy)
    raise TypeError(f"{type(policy).__name__} is neither a KeyframePolicy nor an EpisodePolicy")


class KeyframeAgent:
    """A key-frame policy acting through the key-frame executor: each decision's ``alternatives`` are tried, in
    order, where its pre-pick or preplace pose cannot be planned (e.g. a grasp from the far side of a body of
    revolution, which a rotation-invariant model cannot tell from the near side)."""

    def __init__(self, policy: KeyframePolicy):
        self.policy = policy
        self.reobserve = policy.reobserve
        self.settle = policy.grasp_settle and not policy.reobserve  # (re-observed, the object is seen as held)

    def _clouds(self, env) -> dict:
        """The segmented clouds {"a": P_a, "b": P_b}, (n, 6) float64 numpy (the interface's type)."""
        from ms_imagine.perception import observe, segment_roles

        clouds = segment_roles(observe(env, "pointcloud"), env, 0)
        return {role: np.asarray(cloud, dtype=np.float64) for role, cloud in clouds.items()}

    def _observed_settle(self, env, first_b: np.ndarray, grasps: list, executed: np.ndarray) -> np.ndarray | None:
        """The settling of the object in the hand (settle_in_hand) among those of the grasp candidates' demos: the
        only one, or the one whose object motion (the TCP's since the grasp, with the settling) is nearest the
        registration of the first-frame object cloud onto the object observed now, in the hand."""
        import sapien

        from ms_imagine.execution.executor import pose_gap
        from ms_imagine.point_registration import prepare, register

        settles: list = []
        for g in grasps:
            S = settle_in_hand(g, executed)
            if S is not None and all(max(pose_gap(sapien.Pose(S), sapien.Pose(o))) > _SAME_SETTLE for o in settles):
                settles.append(S)
        if len(settles) <= 1:
            return settles[0] if settles else None
        base = env.unwrapped
        now = pose_to_matrix(base.agent.tcp.pose)[0].numpy().astype(np.float64)
        motions = [now @ S @ invert_transform(executed) for S in settles]
        first, held = prepare(first_b[:, :3], coarse=False), prepare(self._clouds(env)["b"][:, :3], coarse=False)
        seen = register(first, held, starts=motions, refine=len(motions)).T
        xyz = first.points
        gaps = [np.linalg.norm(transform_points(M, xyz) - transform_points(seen, xyz), axis=1).mean() for M in motions]
        return settles[int(np.argmin(gaps))]

    def run_episode(self, env) -> EpisodeResult:
        predictions: list = []

        def decide(k):
            pick, fns = self._cycle(env, k, predictions)
            return pick, fns["preplace"], fns["place"]

        return EpisodeResult(run_keyframes(env, decide), predictions)

    def _cycle(self, env, k: int, predictions: list):
        """Observe, predict the grasp of cycle k; return it and the place-stage callables {stage: fn}."""
        agent, base = self, env.unwrapped
        # per-step language, as in the authors' data: "pick up the wine by the neck", "place the wine on the rack"
        text = {kf.kind: kf.instruction for kf in base.cycle_keyframes(k)}
        clouds = self._clouds(env)  # the only render before the grasp (of this cycle)
        after_lift: dict = {}
        grasp = self.policy.predict_pick(clouds["b"], text["pick"])
        grasps = [grasp, *grasp.alternatives]
        predictions.append(grasp)
        pick = Choices([matrix_to_pose(g.pose) for g in grasps])

        imagined: dict = {}  # stage -> (the TCP it was predicted for, its candidates' TCP poses, how many fallbacks)

        def candidates(tcp: np.ndarray, im) -> tuple:
            return tcp, [x.pose for x in (im, *im.alternatives)], int(im.extra.get("fallbacks", 0))

        def imagine(stage: str, tcp: np.ndarray | None = None):
            # the executor may ask again (a corrective move); without new observations a second generation
            # would only resample the noise, so each stage is generated once for a grasp (with its candidates)
            if self.reobserve:
                if stage not in imagined:
                    if not after_lift:  # one render serves preplace and place
                        after_lift["clouds"] = self._clouds(env)
                        after_lift["tcp"] = pose_to_matrix(base.agent.tcp.pose)[0].numpy().astype(np.float64)
                    im = self.policy.predict_place(after_lift["clouds"]["a"], after_lift["clouds"]["b"], text[stage],
                                                   after_lift["tcp"], stage)
                    predictions.append(im)
                    imagined[stage] = candidates(after_lift["tcp"], im)
                return imagined[stage]
            # the object observed where it lay, held by the grasp executed, or (asked before the pick, for
            # rank_by_reach) by the first candidate; a policy is asked again only where another grasp was executed
            tcp = pose_to_matrix(pick.poses[0]) if tcp is None else tcp
            if stage not in imagined or not np.allclose(imagined[stage][0], tcp, atol=1e-9):
                im = self.policy.predict_place(clouds["a"], clouds["b"], text[stage], tcp, stage)
                predictions.append(im)
                imagined[stage] = candidates(tcp, im)
            return imagined[stage]

        def generate(stage: str):
            """The stage's candidates for the grasp as executed (and as it settled, with grasp_settle)."""
            executed = None if self.reobserve else pose_to_matrix(pick.executed)
            tcp, poses, _ = imagine(stage, executed)
            if self.settle and "settle" not in after_lift:  # one look serves preplace and place
                after_lift["settle"] = self._observed_settle(env, clouds["b"], grasps, tcp)
            settle = after_lift.get("settle")
            unsettle = np.eye(4) if settle is None else invert_transform(settle)
            return [matrix_to_pose(P @ unsettle) for P in poses]

        def for_grasp(grasp) -> list:
            """Where the preplace candidates would put the TCP for another grasp: the object motions of the first
            candidate's imagination (pose @ tcp^-1, the rigid hold the interface assumes), moved with the grasp; its
            fallbacks left out (a grasp is not put first for a preplace that is only a fallback)."""
            tcp, poses, fallbacks = imagine("preplace")
            move = invert_transform(tcp) @ pose_to_matrix(grasp)
            return [matrix_to_pose(P @ move) for P in poses[: len(poses) - fallbacks]]

        class StageChoices(Choices):  # generated when the arm first gets to the stage
            def __init__(self, stage):
                self.stage, self.index, self.executed = stage, 0, None
                self.for_grasp = for_grasp if stage == "preplace" and not agent.reobserve else None
                self._poses = None

            @property
            def poses(self):
                if self._poses is None:
                    self._poses = generate(self.stage)
                return self._poses

        return pick, {s: StageChoices(s) for s in ("preplace", "place")}
