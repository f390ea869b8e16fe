"""The canonical gripper cloud P_a for pick generation: points on the Panda hand and open fingers, in the TCP frame.

It is sampled once, reproducibly, from the collision geometry in mani_skill's bundled panda_v2.urdf (the hand mesh
and the finger boxes, fingers fully open) and shipped as `assets/panda_gripper_cloud.npy`. `gripper_cloud()` loads
the shipped file; `sample_gripper_cloud()` regenerates it (a test checks the two agree).
TCP frame (ManiSkill's panda_hand_tcp): +z is the approach direction, +-y the finger closing axis.
"""

from __future__ import annotations

import os
import tempfile
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path

import numpy as np

ASSET = Path(__file__).parent / "assets" / "panda_gripper_cloud.npy"
NUM_POINTS = 4096
FINGER_OPENING = 0.04  # m, each finger's joint position when open (the Panda's upper limit)
HAND_RGB = (0.85, 0.85, 0.85)  # the Panda hand is white
FINGER_RGB = (0.25, 0.25, 0.25)  # the fingers are dark, which tells the encoder where they are
_SEED = 0


def _rpy_matrix(r, p, y):
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _origin(el) -> np.ndarray:
    T = np.eye(4)
    o = el.find("origin") if el is not None else None
    if o is not None:
        T[:3, :3] = _rpy_matrix(*[float(v) for v in o.get("rpy", "0 0 0").split()])
        T[:3, 3] = [float(v) for v in o.get("xyz", "0 0 0").split()]
    return T


def _gripper_meshes():
    """(trimesh, rgb) pieces of the hand and open fingers, posed in the TCP frame."""
    import trimesh
    from mani_skill import PACKAGE_ASSET_DIR

    urdf = Path(PACKAGE_ASSET_DIR) / "robots" / "panda" / "panda_v2.urdf"
    root = ET.parse(urdf).getroot()
    links = {l.get("name"): l for l in root.findall("link")}
    joints = {j.find("child").get("link"): j for j in root.findall("joint")}
    hand_T_tcp = _origin(joints["panda_hand_tcp"])
    tcp_T_hand = np.linalg.inv(hand_T_tcp)

    pieces = []
    for col in links["panda_hand"].findall("collision"):
        mesh = trimesh.load(urdf.parent / col.find("geometry/mesh").get("filename"), force="mesh")
        mesh.apply_transform(tcp_T_hand @ _origin(col))
        pieces.append((mesh, HAND_RGB))
    for name in ("panda_leftfinger", "panda_rightfinger"):
        joint = joints[name]
        axis = np.array([float(v) for v in joint.find("axis").get("xyz").split()])
        hand_T_finger = _origin(joint)
        hand_T_finger[:3, 3] += FINGER_OPENING * axis
        for col in links[name].findall("collision"):
            box = trimesh.creation.box(extents=[float(v) for v in col.find("geometry/box").get("size").split()])
            box.apply_transform(tcp_T_hand @ hand_T_finger @ _origin(col))
            pieces.append((box, FINGER_RGB))
    return pieces


def sample_gripper_cloud(num_points: int = NUM_POINTS, seed: int = _SEED) -> np.ndarray:
    """(num_points, 6) float32 xyz (TCP frame, m) + rgb in [0, 1], area-uniform on the gripper's surface."""
    pieces = _gripper_meshes()
    areas = np.array([m.area for m, _ in pieces])
    rng = np.random.default_rng(seed)
    counts = rng.multinomial(num_points, areas / areas.sum())
    out = []
    for (mesh, rgb), k in zip(pieces, counts):
        if k == 0:
            continue
        tri = mesh.triangles[rng.choice(len(mesh.faces), size=k, p=mesh.area_faces / mesh.area)]
        u, v = rng.random((2, k, 1))
        flip = (u + v) > 1
        u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
        xyz = tri[:, 0] + u * (tri[:, 1] - tri[:, 0]) + v * (tri[:, 2] - tri[:, 0])
        out.append(np.concatenate([xyz, np.broadcast_to(rgb, (k, 3))], axis=1))
    return np.concatenate(out).astype(np.float32)


@lru_cache(maxsize=1)
def _load_shipped() -> np.ndarray:
    if not ASSET.exists():
        raise FileNotFoundError(f"{ASSET} is missing; regenerate it with `python -m ms_imagine.gripper`")
    cloud = np.load(ASSET)
    if cloud.ndim != 2 or cloud.shape[1] != 6:
        raise ValueError(f"{ASSET} has shape {cloud.shape}, expected (N, 6); regenerate it")
    return cloud


def gripper_cloud() -> np.ndarray:
    """The shipped canonical gripper cloud, (4096, 6) float32, TCP frame. A copy: callers may modify it."""
    return _load_shipped().copy()


def write_gripper_cloud(path: Path = ASSET) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    cloud = sample_gripper_cloud()  # before the temporary file exists, so a failure leaves nothing behind
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".gripper-", suffix=".npy")
    os.close(fd)
    try:
        np.save(tmp, cloud)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


if __name__ == "__main__":
    print(write_gripper_cloud())
