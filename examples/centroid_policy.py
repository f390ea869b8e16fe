"""A training-free policy for `ms-imagine eval`: grasp the object from above at its centroid, across its long axis,
and set it down on the centroid of the placement with the two long axes aligned.

    ms-imagine eval -e PhoneOnBase-v1 --policy examples/centroid_policy.py:CentroidPolicy -n 5
    ms-imagine eval -e PhoneOnBase-v1 --policy examples/centroid_policy.py:CentroidPolicy --help   # its options

It sees what the Imagination Policy sees (the segmented world-frame clouds: P_b the object, P_a the placement)
and runs through the same agent, executor, JSON, videos and report.
"""

from dataclasses import dataclass

import numpy as np

from ms_imagine.geometry import transform_points
from ms_imagine.policies import Keyframe, KeyframePolicy


@dataclass
class CentroidOptions:
    grasp_depth: float = 0.02
    """how far below the object's top the fingertips close (m)"""
    preplace_height: float = 0.05
    """how high above its place the object is brought first (m)"""


def long_axis(cloud: np.ndarray) -> np.ndarray:
    """The horizontal direction along which the cloud's points spread most (unit, z = 0)."""
    xy = cloud[:, :2] - cloud[:, :2].mean(0)
    _, vectors = np.linalg.eigh(xy.T @ xy)
    return np.array([*vectors[:, -1], 0.0])


def yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class CentroidPolicy(KeyframePolicy):
    name = "centroid"
    Options = CentroidOptions

    def __init__(self, options: CentroidOptions):
        self.options = options

    @classmethod
    def create(cls, options: CentroidOptions, env_id: str, seed: int) -> "CentroidPolicy":
        return cls(options)

    def predict_pick(self, P_b, instruction):
        xyz = P_b[:, :3]
        approach = np.array([0.0, 0.0, -1.0])  # the TCP's z axis: straight down
        closing = np.cross(approach, long_axis(xyz))  # its y axis: the fingers close across the long axis
        pose = np.eye(4)
        pose[:3, :3] = np.stack([np.cross(closing, approach), closing, approach], axis=1)
        pose[:3, 3] = [*xyz[:, :2].mean(0), xyz[:, 2].max() - self.options.grasp_depth]
        return Keyframe("pick", pose)

    def predict_place(self, P_a, P_b, instruction, tcp, stage):
        a, b = P_a[:, :3], P_b[:, :3]
        turn = np.arctan2(*long_axis(a)[[1, 0]]) - np.arctan2(*long_axis(b)[[1, 0]])
        lift = self.options.preplace_height if stage == "preplace" else 0.005
        candidates = []
        for extra_turn in (0.0, np.pi):  # a long axis has two directions: the other is the alternative
            motion = np.eye(4)
            motion[:3, :3] = yaw(turn + extra_turn)
            moved = transform_points(motion, b)
            motion[:3, 3] = [*(a[:, :2].mean(0) - moved[:, :2].mean(0)), a[:, 2].max() + lift - moved[:, 2].min()]
            candidates.append(Keyframe(stage, motion @ tcp, motion))  # the TCP moves with the held object
        best, *others = candidates
        best.alternatives = others
        return best
