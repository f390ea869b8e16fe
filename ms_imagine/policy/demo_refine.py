"""The Imagination Policy refined by the demos: each imagined key-frame snapped to the nearest demo-registered one.

    policy = DemoRefinedPolicy(Policy.from_checkpoints(pick=..., place=...), MatchPolicy.from_training_set("six_10.h5"))
    grasp = policy.predict_pick(P_b, "pick up the phone")            # the same calls as Policy

Registration to the demos (ms_imagine.policy.match) is millimetre-precise where it finds the right fit, but on a
near-symmetric placement (the power supply) a flipped fit can score almost as well as the right one; the imagined
key-frame is centimetres off, but it knows which way round the goal is. So each key-frame takes every demo
candidate whose registration fit is within ``fit_margin`` of the best one, and returns the one whose action is
nearest the imagination's. ``metric`` "pose" (the default) measures it on the moved object (pick: the gripper at
the grasp) as the distance of its centroids plus 5 cm per radian of the rotation between the two; "chamfer" as
the chamfer distance of the two moved clouds, which a spin about an axis of symmetry does not change, but neither
does a quarter-turn of a flat blade about its length (the knife). The other candidates of the pool follow,
nearest first, as alternatives; the imagination is kept in extra["imagined"].

With ``average`` a place key-frame is not one demo's but the mean of those that agree with the snapped one (their
moved objects within ``AGREE`` m of it, by ``metric``): each demo's registration of the object's small first-frame
cloud errs on its own by about a degree (the charger), so the object's points moved by each agreeing demo are
averaged and the motion is the rigid fit onto that mean (an averaged frame). extra["averaged"] counts them.

With ``contact`` each demo's placement is registered by its contact region (the placement's points near where its
object went) into the observed placement, started where the imagination puts the object (MatchPolicy's ``near``),
instead of as a whole: where the placement's parts move from one episode to the next (a mug tree's branches: their
number, heights and turns), the whole-cloud fit lines up the trunk and puts the demo's branch where the observed tree
has none, while the imagination knows roughly where a branch is.

Without ``contact``, a place key-frame whose snapped goal lies more than ``FLIPPED`` from the imagined one may be a
flipped registration: a near-symmetric placement (a wine rack turned end for end) can fit every demo's cloud better
the wrong way round, so every candidate of the pool is wrong alike (the bottle put half a metre from the slot, out of
reach). It may as well be the imagination that is off (the plate's slots are centimetres apart, and the snap is
right). So the snap stands, and the demos are registered again by their contact regions started at the imagined
goal, as with ``contact``: those that land within ``FLIPPED`` of it (the fit margin taken among them) follow the
pool's candidates as fallbacks: alternatives tried only where none of those can be planned, and left out when the
agent ranks the grasps by whether their preplace can be reached, so an episode the pool's candidates serve runs as
it would without them (extra["fallbacks"] counts them).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ms_imagine.geometry import METRES_PER_RADIAN, invert_transform, rigid_fit, rotation_angle_deg, transform_points
from ms_imagine.point_registration import chamfer_distance

from .match import MatchPolicy
from .policy import Imagination, Policy

__all__ = ["DemoRefinedPolicy"]

_MAX_POINTS = 512  # points per cloud in the chamfer distance: millimetres do not need more
METRICS = ("pose", "chamfer")
AGREE = 0.003  # m: demos whose place is this near the snapped one are averaged with it (a flipped fit is cm off)
FLIPPED = 0.05  # m: a snapped goal this far from the imagined one is registered again (5 x the imagination's error)


def _subsample(points) -> np.ndarray:
    """At most _MAX_POINTS of the xyz of ``points``, the same ones on every call."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    return xyz[np.random.default_rng(0).permutation(len(xyz))[:_MAX_POINTS]]


def _ranked(best: Imagination) -> list[Imagination]:
    """A registration's candidates, best fit first."""
    return [best, *best.alternatives]


def _distance(metric: str, A: np.ndarray, B: np.ndarray, xyz: np.ndarray) -> float:
    """How far apart two rigid maps put the points ``xyz`` (m): see the module docstring."""
    a, b = transform_points(A, xyz), transform_points(B, xyz)
    if metric == "chamfer":
        return chamfer_distance(a, b)
    turn = np.radians(float(rotation_angle_deg(A[:3, :3] @ B[:3, :3].T)))
    return float(np.linalg.norm(a.mean(0) - b.mean(0))) + METRES_PER_RADIAN * turn


class DemoRefinedPolicy:
    """An Imagination Policy whose key-frames are snapped to the demos' (see the module docstring)."""

    def __init__(self, policy: Policy, demos: MatchPolicy, *, fit_margin: float = 0.15, metric: str = "pose",
                 average: bool = False, shortlist: int | None = None, contact: bool = False) -> None:
        if not 0.0 <= fit_margin <= 1.0:
            raise ValueError(f"fit_margin={fit_margin}: must be in [0, 1]")
        if metric not in METRICS:
            raise ValueError(f"metric={metric!r}: must be one of {', '.join(METRICS)}")
        self.policy, self.demos, self.fit_margin, self.metric = policy, demos, fit_margin, metric
        self.average, self.shortlist, self.contact = average, shortlist, contact
        self.info = policy.info
        self.tcp_in_gripper = demos.tcp_in_gripper  # the returned poses are the demos' grasps
        self._gripper = None if policy.gripper is None else _subsample(policy.gripper["points"])

    @property
    def kinds(self) -> tuple[str, ...]:
        return self.policy.kinds

    def reseed(self, seed: int) -> None:
        self.policy.reseed(seed)  # (the snapping to the demos draws nothing)

    def instructions(self, kind: str) -> list[str]:
        return self.policy.instructions(kind)

    def _pool(self, ranked: list[Imagination]) -> list[Imagination]:
        """Those of ``ranked`` (best fit first) whose fit is within fit_margin of the first's."""
        return [d for d in ranked if d.extra["fit"] >= ranked[0].extra["fit"] - self.fit_margin]

    def _snapped(self, imagined: Imagination, pool: list[Imagination], distance, t0: float) -> Imagination:
        order = sorted(pool, key=distance)
        best = order[0]
        best.alternatives = order[1:]
        best.extra.update(imagined=imagined, snap_mm=1000 * distance(best))
        best.steps = imagined.steps  # the flow's steps that chose it (a registration alone has none)
        best.seconds = imagined.seconds + time.perf_counter() - t0
        return best

    def predict_pick(self, P_b, instruction: str, *, steps: int | None = None, stage: str = "pick",
                     candidates: int = 1) -> Imagination:
        imagined = self.policy.predict_pick(P_b, instruction, steps=steps, stage=stage, candidates=candidates)
        t0 = time.perf_counter()
        pool = self._pool(_ranked(self.demos.predict_pick(P_b, instruction, stage=stage,
                                                          candidates=len(self.demos.demos), shortlist=self.shortlist)))
        grasp = imagined.pose @ invert_transform(self.policy.tcp_in_gripper.numpy())
        demo_tcp = invert_transform(self.demos.tcp_in_gripper)

        def distance(d: Imagination) -> float:
            return _distance(self.metric, d.pose @ demo_tcp, grasp, self._gripper)

        return self._snapped(imagined, pool, distance, t0)

    def predict_place(self, P_a, P_b, instruction: str, current_tcp_pose, *, stage: str = "place",
                      steps: int | None = None, candidates: int = 1) -> Imagination:
        imagined = self.policy.predict_place(P_a, P_b, instruction, current_tcp_pose, stage=stage, steps=steps,
                                             candidates=candidates)
        t0 = time.perf_counter()
        xyz = _subsample(P_b)
        goal = transform_points(imagined.motion, xyz).mean(0)

        def query(near) -> list[Imagination]:
            return _ranked(self.demos.predict_place(P_a, P_b, instruction, current_tcp_pose, stage=stage,
                                                    candidates=len(self.demos.demos), shortlist=self.shortlist,
                                                    near=near))

        def distance(d: Imagination) -> float:
            return _distance(self.metric, d.motion, imagined.motion, xyz)

        def gap(d: Imagination) -> float:
            return float(np.linalg.norm(transform_points(d.motion, xyz).mean(0) - goal))

        best = self._snapped(imagined, self._pool(query(goal if self.contact else None)), distance, t0)
        if not self.contact and gap(best) > FLIPPED:
            near = [d for d in query(goal) if gap(d) <= FLIPPED]
            near = sorted(self._pool(near), key=distance) if near else []
            best.alternatives += near
            best.extra["fallbacks"] = len(near)
            best.seconds = imagined.seconds + time.perf_counter() - t0
        return self._averaged(best, xyz, np.asarray(current_tcp_pose, dtype=np.float64)) if self.average else best

    def _averaged(self, best: Imagination, xyz: np.ndarray, tcp: np.ndarray) -> Imagination:
        """``best`` with its motion the rigid fit onto the mean of the agreeing demos' moved points (see above)."""
        agree = [best, *(d for d in best.alternatives
                         if _distance(self.metric, d.motion, best.motion, xyz) <= AGREE)]
        motion = rigid_fit(xyz, np.mean([transform_points(d.motion, xyz) for d in agree], 0)).T
        return dataclasses.replace(best, pose=motion @ tcp, motion=motion, extra={**best.extra, "averaged": len(agree)})
