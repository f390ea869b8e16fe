"""The training-free match policy (after Match Policy, Huang et al., ICRA 2025): register the observed clouds onto the
stored demo clouds and reuse the demo's key-frame.

    policy = MatchPolicy.from_training_set("runs/data/train.h5")      # the file `ms-imagine train` reads
    grasp = policy.predict_pick(P_b, "pick up the phone")            # the same calls as ms_imagine.policy.Policy
    place = policy.predict_place(P_a, P_b, "put the phone on the base", tcp, stage="place")

For one key-frame it takes the demo samples of the same kind with the same conditioning text (the same instruction;
where none has it, the samples whose instruction shares the most words with it), registers each demo's P_b onto the
observed P_b (T_B) and, for place and preplace, each demo's P_a onto the observed P_a (T_A)
(ms_imagine.point_registration), and ranks the demos by the registration fit (place: the smaller of the two fits).
Where the demo's instruction and this one each name a colour (ms_imagine.policy.colours), T_A also brings the demo's
points of its colour onto the observed points of this one: the goal is the observed part of the named colour, not the
place where the demo's colour stood (the dish rack's three slots look alike). A demo's targets T_a, T_b then carry
over to the observed clouds as T_a T_A^-1 and T_b T_B^-1, and the actions are the imagination policy's
(ms_imagine.geometry.pick_action, place_action): the grasp T_B T_b^-1 and the object's motion T_A T_a^-1 T_b T_B^-1.
The best match is returned with the next ``candidates - 1`` matches as alternatives, which the agent tries where a
pose cannot be planned. With ``shortlist=K`` only the K demos whose clouds have the nearest shape distributions to the
observed ones (ms_imagine.geometry.distance_histogram, compared in L1; a place: P_a's and P_b's summed) are
registered, so a decision costs K registrations however many demos there are. A grasp also carries ``extra["settle"]``: how the demo's object settled in its hand as the
fingers closed (ms_imagine.dataset.grasp_settling; None where the demo did not record it), which an agent planning
its place from clouds observed before the grasp applies to the place (eval.agents). Given ``near``, a world point
where the object is to go (the imagination's goal, ms_imagine.policy.demo_refine), a place registers each demo's
contact region (its placement points within CONTACT_RADIUS of where its object went) there instead of the whole
placement: for placements whose parts move between episodes (a mug tree's branches).
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass

import numpy as np

from ms_imagine.dataset import (Sample, conditioning_text, episodes_per_env, grasp_settling, read_training_set,
                                tcp_in_gripper_attr)
from ms_imagine.geometry import distance_histogram, invert_transform, pick_action, place_action, transform_points
from ms_imagine.point_registration import (Fit, Prepared, prepare, register, register_parts, register_yaw,
                                          yaw_rotations)
from ms_imagine.template_frames import word_overlap

from .colours import colour_mask, named_colour

from .policy import Imagination

__all__ = ["MatchPolicy", "CONTACT_RADIUS"]

CONTACT_RADIUS = 0.015  # m: a demo placement's points this near its object at a place goal are where they touch


@dataclass
class _Demo:
    sample: Sample
    text: str
    key_a: str  # content hashes of the demo's clouds: an episode's key-frames share its first-frame clouds
    key_b: str
    settle: np.ndarray | None  # how the demo's grasp settled in the hand (dataset.grasp_settling)


def _goal_points(sample: Sample) -> np.ndarray:
    """(n, 3) a place or preplace sample's object points where its demo put them (its first-frame world)."""
    motion = place_action(sample.Ta.astype(np.float64), sample.Tb.astype(np.float64))
    return transform_points(motion, sample.pb[:, :3].astype(np.float64))


def _within(reference: np.ndarray, points: np.ndarray, radius: float) -> np.ndarray:
    """(len(points),) bool: which of ``points`` lie within ``radius`` of any of ``reference``."""
    from scipy.spatial import cKDTree

    return cKDTree(reference).query(points, distance_upper_bound=radius)[0] <= radius


def _key(cloud) -> str:
    xyz = np.ascontiguousarray(np.asarray(cloud, dtype=np.float64)[:, :3])
    return hashlib.sha1(xyz.tobytes()).hexdigest()


class MatchPolicy:
    """Key-frames by registration to stored demos (see the module docstring); no training, no model."""

    kinds = ("pick", "place")  # every kind: the demos hold both

    def __init__(self, samples: list[Sample], *, tcp_in_gripper: np.ndarray | None = None, voxel: float = 0.004,
                 inlier_dist: float = 0.005, info: dict | None = None) -> None:
        if not samples:
            raise ValueError("MatchPolicy needs at least one demo sample")
        self.demos = [_Demo(s, conditioning_text(s.kind, s.instruction), _key(s.pa), _key(s.pb), settle)
                      for s, settle in zip(samples, grasp_settling(samples))]
        self.tcp_in_gripper = np.eye(4) if tcp_in_gripper is None else np.asarray(tcp_in_gripper, dtype=np.float64)
        self.voxel, self.inlier_dist = voxel, inlier_dist
        self.info = info or {}
        self._clouds: dict[str, Prepared] = {}  # prepared demo clouds, by content
        self._observed: dict[str, Prepared] = {}
        self._fits: dict[tuple, Fit] = {}  # (demo cloud, observed cloud[, colours]) -> registration
        self._parts: dict[tuple[str, str], Prepared | None] = {}  # (cloud, colour) -> its points of that colour
        self._shapes: dict[str, np.ndarray] = {}  # cloud -> its distance histogram
        self._contacts: dict[str, tuple | None] = {}  # a demo's placement cloud -> its contact region (_contact_region)

    @classmethod
    def from_training_set(cls, path: str | os.PathLike, **kw) -> "MatchPolicy":
        samples, attrs = read_training_set(path)
        tcp = tcp_in_gripper_attr(attrs, path)
        summary = {"env_ids": sorted({s.env_id for s in samples}), "episodes_per_env": episodes_per_env(samples),
                   "texts": sorted({conditioning_text(s.kind, s.instruction) for s in samples})}
        info = {k: {"path": str(path), "step": None, "data_summary": summary} for k in ("pick", "place")}
        return cls(samples, tcp_in_gripper=tcp, info=info, **kw)

    @property
    def env_ids(self) -> list[str]:
        """The tasks the demos are of."""
        return sorted({d.sample.env_id for d in self.demos})

    def knows_settling(self, env_id: str) -> bool:
        """Whether the demos of ``env_id`` recorded how their grasps settled (training sets converted with ``held``
        poses)."""
        return any(d.settle is not None for d in self.demos if d.sample.env_id == env_id)

    def instructions(self, kind: str) -> list[str]:
        """The conditioning texts of the stored samples of ``kind`` ("pick", or "place" for preplace and place)."""
        kinds = ("pick",) if kind == "pick" else ("preplace", "place")
        return sorted({d.text for d in self.demos if d.sample.kind in kinds})

    # ------------------------------------------------------------------------------------------------------------
    _KEEP_OBSERVED = 256  # observed clouds (and their fits) kept: an evaluation's runs replay the same episodes

    def _prepare_observed(self, cloud) -> str:
        """An observed cloud is prepared once (an episode's pick, preplace and place see the same ones, and so do the
        runs of an evaluation that replay its seeds); its key."""
        key = _key(cloud)
        if key in self._observed:
            self._observed[key] = self._observed.pop(key)  # most recently used last
        else:
            if len(self._observed) >= self._KEEP_OBSERVED:  # forget the least recently used and its fits
                old = next(iter(self._observed))
                del self._observed[old]
                self._fits = {k: f for k, f in self._fits.items() if k[1] != old}
                self._parts = {k: p for k, p in self._parts.items() if k[0] != old}
                self._shapes.pop(old, None)
            self._observed[key] = prepare(np.asarray(cloud, dtype=np.float64)[:, :3], self.voxel)
        return key

    def _candidates(self, kind: str, text: str) -> list[_Demo]:
        """The demos of this key-frame kind with the same conditioning text; where none has it, those whose text shares
        the most words with it (Jaccard overlap): the same task's demos with another colour or object name, not every
        task's."""
        same_kind = [d for d in self.demos if d.sample.kind == kind]
        if not same_kind:
            raise RuntimeError(f"the match policy's demos have no {kind!r} samples")
        exact = [d for d in same_kind if d.text == text]
        if exact:
            return exact
        overlap = [word_overlap(text, d.text) for d in same_kind]
        best = max(overlap)
        return [d for d, o in zip(same_kind, overlap) if o == best]

    def _shape(self, key: str, cloud: np.ndarray) -> np.ndarray:
        if key not in self._shapes:
            self._shapes[key] = distance_histogram(np.asarray(cloud, dtype=np.float64)[:, :3])
        return self._shapes[key]

    def _shortlisted(self, demos: list[_Demo], shortlist: int | None, pb: tuple[str, np.ndarray],
                     pa: tuple[str, np.ndarray] | None = None) -> list[_Demo]:
        """The ``shortlist`` demos whose clouds' shape distributions are nearest the observed (key, cloud) ``pb`` and
        ``pa`` (where given), in their order; all of them where ``shortlist`` is None, 0 or not fewer."""
        if not shortlist or len(demos) <= shortlist:
            return demos
        cost = np.array([np.abs(self._shape(d.key_b, d.sample.pb) - self._shape(*pb)).sum() for d in demos])
        if pa is not None:
            cost += [np.abs(self._shape(d.key_a, d.sample.pa) - self._shape(*pa)).sum() for d in demos]
        return [demos[i] for i in sorted(np.argsort(cost, kind="stable")[:shortlist])]

    def _fit(self, demo_key: str, demo_cloud: np.ndarray, observed_key: str) -> Fit:
        """The registration of a demo cloud onto an observed one, computed once per pair: the three key-frames of a
        demo episode share its clouds."""
        if (demo_key, observed_key) not in self._fits:
            if demo_key not in self._clouds:
                self._clouds[demo_key] = prepare(demo_cloud, self.voxel)
            self._fits[demo_key, observed_key] = register(self._clouds[demo_key], self._observed[observed_key],
                                                          inlier_dist=self.inlier_dist)
        return self._fits[demo_key, observed_key]

    _MIN_PART, _MAX_PART_SHARE = 10, 1 / 3  # a colour part: at least 10 points, and not most of the cloud

    def _part(self, key: str, cloud: np.ndarray, colour: str | None) -> Prepared | None:
        """The points of ``cloud`` rendered in ``colour``, prepared for registration; None where there are too few
        to locate, or so many that the colour does not single out a part (a rack's frame is "silver")."""
        if colour is None:
            return None
        if (key, colour) not in self._parts:
            mask = colour_mask(cloud[:, 3:6], colour)
            ok = mask.sum() >= self._MIN_PART and mask.mean() <= self._MAX_PART_SHARE
            self._parts[key, colour] = prepare(cloud[mask, :3], self.voxel, coarse=False) if ok else None
        return self._parts[key, colour]

    def _placement_fit(self, demo: _Demo, observed_key: str, observed: np.ndarray, instruction: str) -> Fit:
        """The demo's placement registered onto the observed one; where both instructions name a colour (the demo's
        own, and this one), moved so that the two named parts coincide as well (register_parts): "between the azure
        pillars" then means the observed azure pillars, whichever slot the demo's colour stood at."""
        fit = self._fit(demo.key_a, demo.sample.pa, observed_key)
        colours = named_colour(demo.sample.instruction), named_colour(instruction)
        if None in colours:
            return fit
        key = (demo.key_a, observed_key, *colours)
        if key not in self._fits:
            demo_part = self._part(demo.key_a, demo.sample.pa.astype(np.float64), colours[0])
            observed_part = self._part(observed_key, observed, colours[1])
            self._fits[key] = fit if demo_part is None or observed_part is None else register_parts(
                self._clouds[demo.key_a], self._observed[observed_key], demo_part, observed_part, fit,
                inlier_dist=self.inlier_dist)
        return self._fits[key]

    def _contact_region(self, key_a: str) -> tuple[Prepared, np.ndarray] | None:
        """The demo placement's points within CONTACT_RADIUS of its object at the goal of any of its episode's place
        and preplace key-frames (they share the cloud), prepared, and those goal points; None where fewer than 10."""
        if key_a not in self._contacts:
            own = [d.sample for d in self.demos if d.key_a == key_a and d.sample.kind in ("preplace", "place")]
            pa = own[0].pa[:, :3].astype(np.float64)
            goal = np.concatenate([_goal_points(s) for s in own])
            near = _within(goal, pa, CONTACT_RADIUS)
            self._contacts[key_a] = (prepare(pa[near], self.voxel), goal) if near.sum() >= 10 else None
        return self._contacts[key_a]

    _NEAR_YAWS = 12  # turns about the vertical tried at the local fit's start

    def _contact_fit(self, demo: _Demo, observed_key: str, whole: Fit, near: np.ndarray) -> Fit:
        """The demo's contact region (_contact_region) registered into the observed placement cloud in a turn about
        the vertical and a translation (register_yaw: both placements stand on the table, and a contact part such as a
        branch is symmetric about its own axis), started with the demo's goal at ``near`` (where the object is to go,
        e.g. the imagination's goal) under the whole-cloud fit's yaw turned by each of _NEAR_YAWS, and from the whole
        fit's yaw and place: a placement whose parts move from episode to episode (a mug tree's branches) is then met
        where the object goes, not where the rest of it lies. A fit scores the smaller of the region's inlier share
        and the share of the observed points near the moved goal that the moved region covers, so a region that
        slides along a part (a branch) off its end loses. ``whole`` where the region is too small to register. An
        episode's region is registered once per observed cloud, from the first key-frame's ``near`` (its preplace's),
        so the preplace and the place of one demo carry one registration and continue each other as in the demo."""
        key = (demo.key_a, observed_key, "contact")
        if key not in self._fits:
            self._fits[key] = self._register_contact(demo, observed_key, whole, near)
        return self._fits[key]

    def _register_contact(self, demo: _Demo, observed_key: str, whole: Fit, near: np.ndarray) -> Fit:
        contact = self._contact_region(demo.key_a)
        if contact is None:
            return whole
        region, goal = contact
        observed = self._observed[observed_key]
        centre = _goal_points(demo.sample).mean(0)
        R = whole.T[:3, :3]
        (level,) = yaw_rotations(1, np.arctan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1]))
        first = np.eye(4)
        first[:3, :3], first[:3, 3] = level, whole.T[:3, 3] + (R - level) @ centre  # the whole fit's goal, levelled
        starts = [first]
        for turn in yaw_rotations(self._NEAR_YAWS):
            T = np.eye(4)
            T[:3, :3] = turn @ level
            T[:3, 3] = np.asarray(near, dtype=np.float64) - T[:3, :3] @ centre
            starts.append(T)
        best, best_score = whole, None
        for T0 in starts:
            fit = register_yaw(region, observed, T0, inlier_dist=self.inlier_dist, part=True)
            touched = observed.points[_within(transform_points(fit.T, goal), observed.points, CONTACT_RADIUS)]
            covered = _within(transform_points(fit.T, region.points), touched, self.inlier_dist).mean() \
                if len(touched) else 0.0
            score = (min(fit.fit, float(covered)), -fit.rmse)
            if best_score is None or score > best_score:
                best, best_score = Fit(fit.T, score[0], fit.rmse), score
        return best

    @staticmethod
    def _ranked(ims: list[Imagination], candidates: int) -> Imagination:
        ims = sorted(ims, key=lambda im: -im.extra["fit"])[:candidates]
        best = ims[0]
        best.alternatives = ims[1:]
        return best

    def predict_pick(self, P_b, instruction: str, *, steps: int | None = None, stage: str = "pick",
                     candidates: int = 1, shortlist: int | None = None) -> Imagination:
        """World TCP grasp (4, 4) for the object cloud P_b (n, 6): the best-registered demo's grasp."""
        if candidates < 1:
            raise ValueError(f"candidates={candidates}: must be >= 1")
        t0 = time.perf_counter()
        text = conditioning_text(stage, instruction)
        pb = np.asarray(P_b, dtype=np.float64)
        obs_b = self._prepare_observed(pb)
        ims = []
        for demo in self._shortlisted(self._candidates("pick", text), shortlist, (obs_b, pb)):
            s = demo.sample
            fb = self._fit(demo.key_b, s.pb, obs_b)
            T_b = s.Tb.astype(np.float64) @ invert_transform(fb.T)
            grasp_frame = pick_action(T_b)
            pose = grasp_frame @ self.tcp_in_gripper
            world = transform_points(grasp_frame, s.pab.astype(np.float64))
            held = np.concatenate([world[: len(s.pa)], s.pa[:, 3:]], 1)  # the demo's gripper, at the grasp
            ims.append(Imagination("pick", pose, np.eye(4), s.pab.astype(np.float64), world, held, pb, np.eye(4), T_b,
                                   0.0, fb.rmse, 0, text,
                                   extra={"fit": fb.fit, "demo": s.source, "settle": demo.settle}))
        best = self._ranked(ims, candidates)
        best.seconds = time.perf_counter() - t0
        return best

    def predict_place(self, P_a, P_b, instruction: str, current_tcp_pose, *, stage: str = "place",
                      steps: int | None = None, candidates: int = 1, shortlist: int | None = None,
                      near: np.ndarray | None = None) -> Imagination:
        """World TCP pose (4, 4) that puts the held object P_b where the best-registered demo put it relative to the
        placement P_a; current_tcp_pose: the TCP pose holding the object as P_b shows it. ``near`` (3,): a world
        point near which the object's centroid is to go; each demo's placement is then registered by its contact
        region there (_contact_fit), not as a whole."""
        if stage not in ("place", "preplace"):
            raise ValueError(f"stage={stage!r}: must be 'place' or 'preplace'")
        if candidates < 1:
            raise ValueError(f"candidates={candidates}: must be >= 1")
        t0 = time.perf_counter()
        text = conditioning_text(stage, instruction)
        pa, pb = np.asarray(P_a, dtype=np.float64), np.asarray(P_b, dtype=np.float64)
        tcp = np.asarray(current_tcp_pose, dtype=np.float64)
        obs_a, obs_b = self._prepare_observed(pa), self._prepare_observed(pb)
        ims = []
        for demo in self._shortlisted(self._candidates(stage, text), shortlist, (obs_b, pb), (obs_a, pa)):
            s = demo.sample
            fa, fb = self._placement_fit(demo, obs_a, pa, instruction), self._fit(demo.key_b, s.pb, obs_b)
            if near is not None:
                fa = self._contact_fit(demo, obs_a, fa, near)
            T_a = s.Ta.astype(np.float64) @ invert_transform(fa.T)
            T_b = s.Tb.astype(np.float64) @ invert_transform(fb.T)
            motion = place_action(T_a, T_b)
            world = transform_points(invert_transform(T_a), s.pab.astype(np.float64))
            ims.append(Imagination(stage, motion @ tcp, motion, s.pab.astype(np.float64), world, pa, pb, T_a, T_b,
                                   fa.rmse, fb.rmse, 0, text,
                                   extra={"fit": min(fa.fit, fb.fit), "fit_a": fa.fit, "fit_b": fb.fit,
                                          "demo": s.source}))
        best = self._ranked(ims, candidates)
        best.seconds = time.perf_counter() - t0
        return best
