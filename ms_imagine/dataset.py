"""Imagination Policy training sets: the h5 format, a reader, an atomic writer, the torch Dataset and a toy set.

File format (one sample per keyframe; P_a and P_b as captured, before downsampling):

| dataset / attr                   | shape, type      | meaning                                                          |
|----------------------------------|------------------|------------------------------------------------------------------|
| `samples/<i>/pa`                 | (n, 6) float32   | xyz + rgb in [0, 1]                                              |
| `samples/<i>/pb`                 | (m, 6) float32   | xyz + rgb in [0, 1]                                              |
| `samples/<i>/Ta`, `samples/<i>/Tb` | (4, 4) float32 | Ta applied to pa[:, :3] = pab[:n]; Tb applied to pb[:, :3] = pab[n:] |
| `samples/<i>/pab`                | (n + m, 3) float32 | the target cloud                                               |
| sample attr `kind`               | str              | "pick", "preplace" or "place"                                    |
| sample attrs `instruction`, `env_id`, `episode_id`, `keyframe` |  | where the sample came from                          |
| file attrs                       |                  | source trajectories, voxel size, cameras (free-form)             |
| optional file attr `tcp_in_gripper` | (4, 4) or JSON | the TCP pose in the canonical gripper cloud's frame (pick; identity when absent) |

Pick samples: P_a is the canonical gripper cloud (Ta = identity in practice) and the target is the object posed in the
canonical gripper frame.  Preplace / place: P_a is the placement and P_b the object.

`ImagineDataset` item (per __getitem__, with fresh randomness each time): each input cloud is centred, rotated by
its own uniform random SO(3) rotation (training augmentation; the target is NOT rotated), voxel-downsampled,
and resampled to `num_points`; the target holds the same points' rows of pab.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from ms_imagine.frames import flipped, pca_frame
from ms_imagine.geometry import random_rotations, resample, transform_points, voxel_downsample

__all__ = [
    "SAMPLE_KINDS",
    "KIND_GROUPS",
    "TrainingSetError",
    "Sample",
    "conditioning_text",
    "read_training_set",
    "write_training_set",
    "merge_training_sets",
    "episodes_per_env",
    "tcp_in_gripper_attr",
    "grasp_settling",
    "demos_of_task",
    "preprocess_cloud",
    "ImagineDataset",
    "toy_gripper_cloud",
    "make_toy_set",
]

SAMPLE_KINDS = ("pick", "preplace", "place")
KIND_GROUPS = {"pick": ("pick",), "place": ("preplace", "place")}


class TrainingSetError(ValueError):
    """A training-set file is corrupt or does not follow the format; the message names the file (and sample)."""


@dataclass
class Sample:
    """One keyframe sample (numpy float32 arrays)."""

    pa: np.ndarray  # (n, 6)
    pb: np.ndarray  # (m, 6)
    Ta: np.ndarray  # (4, 4)
    Tb: np.ndarray  # (4, 4)
    pab: np.ndarray  # (n + m, 3)
    kind: str
    instruction: str
    env_id: str = ""
    episode_id: int = -1
    keyframe: int = -1
    held: np.ndarray | None = None  # (4, 4) the object's pose in the TCP frame at the key-frame (None: not recorded)
    source: str = field(default="", compare=False)  # "file.h5:samples/<i>" when read from disk


def conditioning_text(kind: str, instruction: str) -> str:
    """The text the model is conditioned on: the keyframe kind and the instruction ("preplace: put the ...").
    One placer serves preplace and place, told apart by this text."""
    return f"{kind}: {instruction}"


def _as_str(v: Any) -> str:
    if isinstance(v, bytes):
        return v.decode("utf-8")
    if isinstance(v, np.ndarray) and v.shape == ():
        return _as_str(v[()])
    return str(v)


def _check_sample(s: Sample, where: str, rigid_tol: float | None) -> None:
    def bad(msg: str) -> None:
        raise TrainingSetError(f"{where}: {msg}")

    for name, arr, shape in (("pa", s.pa, (None, 6)), ("pb", s.pb, (None, 6)), ("Ta", s.Ta, (4, 4)),
                             ("Tb", s.Tb, (4, 4)), ("pab", s.pab, (None, 3))):
        if not isinstance(arr, np.ndarray) or arr.ndim != 2 or any(d is not None and d != a for d, a in zip(shape, arr.shape)):
            bad(f"{name} must have shape {tuple('n' if d is None else d for d in shape)}; got "
                f"{getattr(arr, 'shape', type(arr).__name__)}")
        if not np.isfinite(arr).all():
            bad(f"{name} has non-finite values")
    if s.held is not None and (np.shape(s.held) != (4, 4) or not np.isfinite(s.held).all()):
        bad(f"held must be a finite (4, 4) pose; got shape {np.shape(s.held)}")
    n, m = s.pa.shape[0], s.pb.shape[0]
    if n < 3 or m < 3:
        bad(f"pa and pb need >= 3 points; got {n} and {m}")
    if s.pab.shape[0] != n + m:
        bad(f"pab has {s.pab.shape[0]} rows; expected n + m = {n} + {m}")
    if s.kind not in SAMPLE_KINDS:
        bad(f"kind={s.kind!r} must be one of {SAMPLE_KINDS}")
    if rigid_tol is not None:
        ea = np.abs(transform_points(s.Ta.astype(np.float64), s.pa[:, :3].astype(np.float64)) - s.pab[:n]).max()
        eb = np.abs(transform_points(s.Tb.astype(np.float64), s.pb[:, :3].astype(np.float64)) - s.pab[n:]).max()
        if max(ea, eb) > rigid_tol:
            bad(f"pab is not Ta pa U Tb pb: max error {max(ea, eb) * 1000:.2f} mm > {rigid_tol * 1000:.2f} mm")


def read_training_set(path: str | os.PathLike, rigid_tol: float | None = None) -> tuple[list[Sample], dict]:
    """Read every sample of one file -> (samples, file attrs).  Raises FileNotFoundError / TrainingSetError, both
    naming the file (and the sample)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"training set not found: {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise TrainingSetError(f"{path}: not a readable HDF5 file ({e})") from e
    samples: list[Sample] = []
    with f:
        attrs = {k: (_as_str(v) if isinstance(v, (bytes, str)) else v) for k, v in f.attrs.items()}
        if "samples" not in f or not isinstance(f["samples"], h5py.Group):
            raise TrainingSetError(f"{path}: no 'samples' group (is this an Imagination Policy training set?)")
        group = f["samples"]
        names = sorted(group.keys(), key=lambda k: (0, int(k)) if k.isdigit() else (1, k))
        for name in names:
            where = f"{path}:samples/{name}"
            g = group[name]
            try:
                arrays = {k: np.asarray(g[k][()], dtype=np.float32) for k in ("pa", "pb", "Ta", "Tb", "pab")}
                a = g.attrs
                s = Sample(**arrays, kind=_as_str(a["kind"]), instruction=_as_str(a["instruction"]),
                           env_id=_as_str(a.get("env_id", "")), episode_id=int(a.get("episode_id", -1)),
                           keyframe=int(a.get("keyframe", -1)),
                           held=np.asarray(g["held"][()], dtype=np.float32) if "held" in g else None, source=where)
            except KeyError as e:
                raise TrainingSetError(f"{where}: missing {e.args[0]!r}") from e
            except (OSError, ValueError, TypeError) as e:
                raise TrainingSetError(f"{where}: unreadable ({e})") from e
            _check_sample(s, where, rigid_tol)
            samples.append(s)
    if not samples:
        raise TrainingSetError(f"{path}: contains no samples")
    return samples, attrs


def write_training_set(path: str | os.PathLike, samples: Iterable[Sample | dict], attrs: dict | None = None,
                       rigid_tol: float | None = 1e-3) -> Path:
    """Write samples (Sample objects or dicts with its fields) to `path`, atomically: a temporary file in the same
    folder is written completely, then moved over `path` with os.replace, so `path` is never half-written.
    Each sample is checked (shapes, finite values, kind, and pab = Ta pa U Tb pb within rigid_tol metres, unless
    rigid_tol is None).  File attrs: str / int / float as is; anything else is stored as JSON text."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            for k, v in (attrs or {}).items():
                f.attrs[k] = v if isinstance(v, (str, int, float, np.integer, np.floating)) else json.dumps(v)
            group = f.create_group("samples")
            count = 0
            for i, s in enumerate(samples):
                if isinstance(s, dict):
                    s = Sample(**{k: v for k, v in s.items() if k != "source"})
                s = Sample(pa=np.asarray(s.pa, np.float32), pb=np.asarray(s.pb, np.float32),
                           Ta=np.asarray(s.Ta, np.float32), Tb=np.asarray(s.Tb, np.float32),
                           pab=np.asarray(s.pab, np.float32), kind=s.kind, instruction=s.instruction,
                           env_id=s.env_id, episode_id=int(s.episode_id), keyframe=int(s.keyframe),
                           held=None if s.held is None else np.asarray(s.held, np.float32))
                _check_sample(s, f"{path} (sample {i})", rigid_tol)
                g = group.create_group(str(i))
                for k in ("pa", "pb", "pab"):  # gzip + shuffle: the point clouds take 40% less room
                    g.create_dataset(k, data=getattr(s, k), compression="gzip", compression_opts=4, shuffle=True)
                for k in ("Ta", "Tb", "held"):
                    if getattr(s, k) is not None:
                        g.create_dataset(k, data=getattr(s, k))
                g.attrs["kind"] = s.kind
                g.attrs["instruction"] = s.instruction
                g.attrs["env_id"] = s.env_id
                g.attrs["episode_id"] = s.episode_id
                g.attrs["keyframe"] = s.keyframe
                count += 1
            if count == 0:
                raise TrainingSetError(f"{path}: no samples to write")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def merge_training_sets(inputs: Sequence[str | os.PathLike], out: str | os.PathLike) -> Path:
    """Merge several files (e.g. one per task) into one multi-task file; file attrs are kept per input under
    "merged_from"."""
    samples: list[Sample] = []
    merged = []
    for p in inputs:
        s, a = read_training_set(p)
        samples += s
        merged.append({"file": str(p), "attrs": {k: (v if isinstance(v, (str, int, float)) else str(v)) for k, v in a.items()}})
    return write_training_set(out, samples, {"merged_from": merged})


# ---------------------------------------------------------------------------------------------------------------
# Preprocessing shared by training and inference


def dense_frame(xyz: torch.Tensor) -> torch.Tensor:
    """(n, 3) centred points -> (3, 3) float32 PCA frame (ms_imagine.frames.pca_frame) of all of them.

    Computed on the whole voxelised cloud rather than on the few points the encoder sees, so that the frame does not
    flip between random draws of those points."""
    return pca_frame(xyz.double()[None])[1][0].float()


def preprocess_cloud(points: torch.Tensor | np.ndarray, num_points: int, voxel_size: float = 0.004,
                     rotation: torch.Tensor | None = None, generator: torch.Generator | None = None,
                     with_frame: bool = False, draws: int | None = None, frame_of=None):
    """Centre, optionally rotate, voxel-downsample and resample one cloud.

    points (n, C) with xyz first -> (cloud (num_points, C) float32: xyz centred (then rotated), other columns as
    given; idx (num_points,) long: the rows of `points` used; centroid (3,) float64 of the input xyz), plus, with
    with_frame, the (3, 3) `dense_frame` of the voxelised cloud (frame_of: a function of its centred (m, 3) xyz
    that computes the frame instead, e.g. a FrameTemplates' frame).  draws=K: K independent resamplings of the one
    voxelised cloud, cloud (K, num_points, C) and idx (K, num_points) (the voxel grid and the frame are computed
    once).
    """
    p = torch.as_tensor(np.asarray(points) if isinstance(points, np.ndarray) else points).double()
    if p.ndim != 2 or p.shape[1] < 3 or p.shape[0] == 0:
        raise ValueError(f"a point cloud must be a non-empty (n, C>=3) array; got {tuple(p.shape)}")
    c = p[:, :3].mean(0)
    xyz = p[:, :3] - c
    if rotation is not None:
        xyz = xyz @ rotation.double().T
    idx = torch.arange(p.shape[0], dtype=torch.float64)[:, None]
    aug = torch.cat([xyz, p[:, 3:], idx], dim=1)
    if voxel_size and voxel_size > 0:
        aug = voxel_downsample(aug, voxel_size)
    frame = (frame_of or dense_frame)(aug[:, :3]) if with_frame else None
    if draws is None:
        aug = resample(aug, num_points, generator=generator)
    else:
        aug = torch.stack([resample(aug, num_points, generator=generator) for _ in range(draws)])
    if with_frame:
        return aug[..., :-1].float(), aug[..., -1].long(), c, frame
    return aug[..., :-1].float(), aug[..., -1].long(), c


class ImagineDataset(Dataset):
    """Samples of one model kind ("pick", or "place" = preplace + place) from one or more training-set files.

    Each item is a dict: pa (N, 6), pb (N, 6) float32 (centred, randomly rotated when augment, downsampled,
    resampled), target (2N, 3) float32 (the same points' rows of pab, unrotated; place targets shifted to their
    centroid when center_place_target), text (conditioning_text), kind, index, rot_a / rot_b (3, 3) the rotations
    used.  rotate_a=False leaves P_a unrotated (pick: the gripper is always in its canonical pose).  Randomness
    comes from torch's global RNG (DataLoader seeds each worker).
    """

    def __init__(self, paths: str | os.PathLike | Sequence[str | os.PathLike], kind: str, num_points: int,
                 voxel_size: float = 0.004, augment: bool = True, center_place_target: bool = True,
                 sample_kinds: Sequence[str] | None = None, rotate_a: bool = True, keep_min: float = 1.0,
                 place_frame: str = "world", frame_flips: bool = False, placement_pca: bool = True) -> None:
        """sample_kinds: the sample kinds to use (default KIND_GROUPS[kind]); e.g. kind "place" with ("pick",) is a
        pair-generation model of the pick samples (the pick-part ablation's "place" row).  keep_min < 1 (with
        augment): each draw keeps a uniform fraction in [keep_min, 1] of the voxelised points (random downsampling;
        the frame is that of the kept points).  place_frame "placement" (kind "place"): the target is P_ab in the
        drawn P_a's canonical frame (`dense_frame`), so its P_a rows are the drawn P_a's canonical coordinates
        (ImagineConfig.place_frame); center_place_target is then moot.  placement_pca False: the target stays in
        the drawn P_a's centred, rotated coordinates, for a model that puts it in a frame it learns (encoder_frame
        "vn").  frame_flips (with augment): each draw's frames get a random proper sign flip
        (ImagineConfig.frame_flips).  Setting ``templates`` (a FrameTemplates, as training does for
        ImagineConfig.frame_source "template") makes each cloud's frame its registration to its task's template,
        computed once on the unrotated cloud and turned with the draw's rotation."""
        if place_frame not in ("world", "placement"):
            raise ValueError(f"place_frame={place_frame!r}: must be 'world' or 'placement'")
        if not 0.0 < keep_min <= 1.0:
            raise ValueError(f"keep_min={keep_min}: must be in (0, 1]")
        if kind not in KIND_GROUPS:
            raise ValueError(f"kind={kind!r}: must be one of {sorted(KIND_GROUPS)}")
        sample_kinds = tuple(sample_kinds) if sample_kinds else KIND_GROUPS[kind]
        bad = sorted(set(sample_kinds) - set(SAMPLE_KINDS))
        if bad:
            raise ValueError(f"sample_kinds {bad}: must be among {SAMPLE_KINDS}")
        if isinstance(paths, (str, os.PathLike)):
            paths = [paths]
        if not paths:
            raise ValueError("ImagineDataset needs at least one training-set file")
        self.paths = [Path(p) for p in paths]
        self.kind = kind
        self.num_points = num_points
        self.voxel_size = voxel_size
        self.augment = augment
        self.center_place_target = center_place_target
        self.rotate_a = rotate_a
        self.keep_min = keep_min
        self.place_frame = place_frame if kind == "place" else "world"
        self.placement_pca = placement_pca
        self.frame_flips = frame_flips
        self.templates = None  # a FrameTemplates: see the docstring
        self._template_frames: dict[tuple[int, str], torch.Tensor] = {}
        self.samples: list[Sample] = []
        self.file_attrs: dict[str, dict] = {}
        for p in self.paths:
            samples, attrs = read_training_set(p)
            self.file_attrs[str(p)] = attrs
            self.samples += [s for s in samples if s.kind in sample_kinds]
        if not self.samples:
            raise TrainingSetError(
                f"no {'/'.join(sample_kinds)} samples in {', '.join(map(str, self.paths))}")
        self._voxel_rows: dict[tuple[int, str], torch.Tensor] = {}

    def _rows(self, i: int, part: str) -> torch.Tensor:
        """Rows of sample i's cloud `part` kept by the voxel downsampling, computed once: downsampling the unrotated
        cloud (as at inference, where clouds arrive in the world frame) instead of every rotated copy halves the cost
        of an item."""
        key = (i, part)
        if key not in self._voxel_rows:
            cloud = torch.from_numpy(getattr(self.samples[i], part)[:, :3]).double()
            rows = torch.arange(cloud.shape[0], dtype=torch.float64)[:, None]
            aug = torch.cat([cloud, rows], 1)
            if self.voxel_size and self.voxel_size > 0:
                aug = voxel_downsample(aug, self.voxel_size)
            self._voxel_rows[key] = aug[:, -1].long()
        return self._voxel_rows[key]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict:
        s = self.samples[i]
        ra = rb = torch.eye(3, dtype=torch.float64)
        if self.augment:
            rots = random_rotations(2, dtype=torch.float64)
            rb = rots[1]
            if self.rotate_a:
                ra = rots[0]
        pa, ia, frame_a = self._draw(i, "pa", ra)
        pb, ib, frame_b = self._draw(i, "pb", rb)
        n = s.pa.shape[0]
        pab = torch.from_numpy(s.pab).double()
        target = torch.cat([pab[:n][ia], pab[n:][ib]], dim=0)
        if self.place_frame == "placement":
            # world -> the sample's P_a coordinates (T_a^-1) -> the drawn P_a's centred, rotated, canonical coordinates
            Ta = torch.from_numpy(s.Ta).double()
            original = (target - Ta[:3, 3]) @ Ta[:3, :3]
            target = (original - torch.from_numpy(s.pa[:, :3]).double().mean(0)) @ ra.T
            if self.placement_pca:
                target = target @ frame_a.double()
        elif self.kind == "place" and self.center_place_target:
            target = target - pab.mean(0)
        return {"pa": pa, "pb": pb, "target": target.float(), "text": conditioning_text(s.kind, s.instruction),
                "kind": s.kind, "index": i, "rot_a": ra.float(), "rot_b": rb.float(), "frame_a": frame_a,
                "frame_b": frame_b}

    def _draw(self, i: int, part: str, rotation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """As preprocess_cloud(cloud, num_points, voxel_size, rotation, with_frame=True), with the voxel rows cached:
        (cloud (num_points, C) float32, rows, PCA frame (3, 3) float32 of the whole voxelised cloud)."""
        cloud = torch.from_numpy(getattr(self.samples[i], part)).double()
        voxel_rows = self._rows(i, part)
        if self.augment and self.keep_min < 1.0:
            frac = self.keep_min + (1.0 - self.keep_min) * float(torch.rand(()))
            kept = voxel_rows[torch.rand(voxel_rows.shape[0]) < frac]
            voxel_rows = kept if kept.shape[0] >= 16 else voxel_rows
        c = cloud[:, :3].mean(0)
        rows = voxel_rows[resample(torch.arange(voxel_rows.shape[0])[:, None], self.num_points)[:, 0]]
        p = cloud[rows]
        xyz = (p[:, :3] - c) @ rotation.T
        if self.templates is not None and part in self.templates.clouds:
            frame = rotation.float() @ self.template_frame(i, part)
        else:
            frame = dense_frame((cloud[voxel_rows, :3] - c) @ rotation.T)
        if self.augment and self.frame_flips:
            frame = flipped(frame, int(torch.randint(4, ())))
        return torch.cat([xyz, p[:, 3:]], 1).float(), rows, frame

    def template_frame(self, i: int, part: str) -> torch.Tensor:
        """The (3, 3) template frame of sample i's unrotated cloud `part` (all its voxelised points), computed once."""
        key = (i, part)
        if key not in self._template_frames:
            s = self.samples[i]
            cloud = torch.from_numpy(getattr(s, part)[:, :3]).double()[self._rows(i, part)]
            self._template_frames[key] = self.templates.frame(cloud - cloud.mean(0), part, s.instruction)
        return self._template_frames[key]

    def gripper(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Pick sets: (pa (n, 6), pab[:n] (n, 3)) of the first sample: the canonical gripper cloud and its held
        positions, which the Policy needs at inference."""
        if self.kind != "pick":
            return None
        s = self.samples[0]
        return s.pa, s.pab[: s.pa.shape[0]]

    def tcp_in_gripper(self) -> torch.Tensor | None:
        """The optional file attr `tcp_in_gripper` (first file that has it) as a (4, 4) float64 tensor."""
        for path, attrs in self.file_attrs.items():
            T = tcp_in_gripper_attr(attrs, path)
            if T is not None:
                return torch.from_numpy(T)
        return None

    def summary(self) -> dict:
        """What the model is trained on (primitive types only, for the checkpoint)."""
        def count(key) -> dict[str, int]:
            out: dict[str, int] = {}
            for s in self.samples:
                k = key(s)
                out[k] = out.get(k, 0) + 1
            return dict(sorted(out.items()))

        return {
            "files": [str(p) for p in self.paths],
            "kind": self.kind,
            "num_samples": len(self.samples),
            "kinds": count(lambda s: s.kind),
            "env_ids": count(lambda s: s.env_id),
            "instructions": count(lambda s: s.instruction),
            "texts": sorted({conditioning_text(s.kind, s.instruction) for s in self.samples}),
            "episodes": len({(s.env_id, s.episode_id) for s in self.samples}),
            "episodes_per_env": episodes_per_env(self.samples),
        }


def tcp_in_gripper_attr(attrs: dict, where) -> np.ndarray | None:
    """A training set's optional attr `tcp_in_gripper` as a (4, 4) float64 array (None where absent)."""
    if "tcp_in_gripper" not in attrs:
        return None
    v = attrs["tcp_in_gripper"]
    try:
        return np.asarray(json.loads(v) if isinstance(v, str) else v, dtype=np.float64).reshape(4, 4)
    except ValueError as e:
        raise TrainingSetError(f"{where}: attr tcp_in_gripper is not a 4x4 matrix ({e})") from e


def episodes_per_env(samples: Iterable[Sample]) -> dict[str, int]:
    """How many demos (episodes) of each task the samples come from."""
    episodes: dict[str, set] = {}
    for s in samples:
        episodes.setdefault(s.env_id, set()).add(s.episode_id)
    return {e: len(v) for e, v in sorted(episodes.items())}


def grasp_settling(samples: Sequence[Sample]) -> list[np.ndarray | None]:
    """For each pick sample, how its demo's grasp settled as the fingers closed: S (4, 4, TCP frame) with
    held(preplace) = S @ held(pick), from the pick and the cycle's preplace that follows it (the first key-frame after
    the lift, before any contact); None for the other samples and where the demo did not record both. A place planned
    from the object as it lay, held by that grasp as it was observed, puts the object where the demo's did when its
    TCP target is T @ S^-1."""
    order = sorted(range(len(samples)), key=lambda i: (samples[i].env_id, samples[i].episode_id, samples[i].keyframe))
    out: list[np.ndarray | None] = [None] * len(samples)
    pick = None  # the index of the episode's last pick, until its preplace
    for i in order:
        s = samples[i]
        if s.kind == "pick":
            pick = i
        elif s.kind == "preplace" and pick is not None:
            p = samples[pick]
            if (p.env_id, p.episode_id) == (s.env_id, s.episode_id) and p.held is not None and s.held is not None:
                out[pick] = s.held.astype(np.float64) @ np.linalg.inv(p.held.astype(np.float64))
            pick = None
    return out


def demos_of_task(summary: dict | None, env_id: str) -> int | None:
    """The number of demos of ``env_id`` a data summary (a checkpoint's ``data_summary``) covers; None where it has
    none. Summaries written before ``episodes_per_env`` existed give their mean per task (their sets are balanced)."""
    summary = summary or {}
    if "episodes_per_env" in summary:
        return summary["episodes_per_env"].get(env_id)
    envs = summary.get("env_ids") or {}
    if env_id not in envs or not summary.get("episodes"):
        return None
    return round(summary["episodes"] / len(envs))


# ---------------------------------------------------------------------------------------------------------------
# A synthetic toy set (tests, benchmarks): box-built coloured objects, a canonical gripper, known grasps


def _box_surface(center, half, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniform on the surface of an axis-aligned box."""
    half = np.asarray(half, float)
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]]) * 2  # per face pair
    face = rng.choice(3, size=n, p=areas / areas.sum())
    pts = rng.uniform(-1, 1, size=(n, 3))
    pts[np.arange(n), face] = rng.choice([-1.0, 1.0], size=n)
    return pts * half + np.asarray(center, float)


def _parts_cloud(parts, n: int, rng: np.random.Generator) -> np.ndarray:
    """parts: [(center, half, rgb)] -> (n, 6) surface points, split by area."""
    areas = np.array([8 * (h[0] * h[1] + h[0] * h[2] + h[1] * h[2]) for _, h, _ in parts])
    counts = rng.multinomial(n, areas / areas.sum())
    out = []
    for (c, h, rgb), k in zip(parts, counts):
        xyz = _box_surface(c, h, int(k), rng)
        out.append(np.concatenate([xyz, np.broadcast_to(np.asarray(rgb, float), (int(k), 3))], axis=1))
    return np.concatenate(out).astype(np.float32)


# Objects in their own frame (m), built from boxes (center, half size, rgb) with deliberately asymmetric mass, so
# their PCA frames (cpu config) are well defined: eigenvalue ratios <= 0.12 and |third-moment skewness| >= 0.2 on
# the first two axes (no sign flips over 40 resamplings of 500 points).  Each object has two named grasps (TCP pose
# in the object frame: z = approach axis, fingers along y).
_TOY_OBJECTS = {
    "hammer": [((0.0, 0.0, 0.0), (0.10, 0.012, 0.012), (0.8, 0.5, 0.2)),
               ((0.085, 0.03, 0.0), (0.018, 0.05, 0.02), (0.3, 0.3, 0.35)),
               ((-0.06, 0.0, 0.02), (0.035, 0.012, 0.008), (0.1, 0.1, 0.1))],
    "wrench": [((0.0, 0.0, 0.0), (0.09, 0.01, 0.008), (0.6, 0.6, 0.65)),
               ((-0.08, -0.025, 0.0), (0.02, 0.04, 0.012), (0.5, 0.5, 0.55)),
               ((0.05, 0.0, 0.012), (0.025, 0.01, 0.005), (0.9, 0.1, 0.1))],
    "spatula": [((0.0, 0.0, 0.0), (0.07, 0.008, 0.008), (0.2, 0.2, 0.2)),
                ((0.1, 0.04, 0.0), (0.035, 0.03, 0.004), (0.7, 0.7, 0.75)),
                ((0.0, 0.0, -0.012), (0.03, 0.006, 0.004), (0.1, 0.6, 0.9))],
}


def _rot(axis: str, deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def _T(R=np.eye(3), t=(0, 0, 0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


_DOWN = _rot("x", 180)  # TCP z axis pointing down (-z of the object frame)
_TOY_GRASPS = {
    "hammer": {"handle": _T(_DOWN, (-0.05, 0, 0.0)), "head": _T(_DOWN @ _rot("z", 90), (0.085, 0.03, 0.0))},
    "wrench": {"handle": _T(_DOWN, (0.03, 0, 0.0)), "head": _T(_DOWN @ _rot("z", 90), (-0.08, -0.025, 0.0))},
    "spatula": {"handle": _T(_DOWN, (-0.04, 0, 0.0)), "blade": _T(_DOWN @ _rot("z", 90), (0.1, 0.04, 0.0))},
}


def toy_gripper_cloud(n: int = 800, seed: int = 0) -> np.ndarray:
    """(n, 6) a Panda-like parallel gripper in its TCP frame (z = approach, fingers along y), grey palm, darker
    fingers; the left finger is a bit lighter so the cloud is not mirror symmetric."""
    rng = np.random.default_rng(seed)
    parts = [((0.0, 0.0, -0.075), (0.012, 0.10, 0.015), (0.6, 0.6, 0.6)),
             ((0.0, 0.045, -0.03), (0.01, 0.006, 0.03), (0.35, 0.35, 0.35)),
             ((0.0, -0.045, -0.03), (0.01, 0.006, 0.03), (0.5, 0.5, 0.5)),
             ((0.0, 0.0, -0.10), (0.03, 0.03, 0.01), (0.8, 0.8, 0.8))]
    return _parts_cloud(parts, n, rng)


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return _T(R, rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.2]))


def toy_object_cloud(name: str, n: int, rng: np.random.Generator) -> np.ndarray:
    return _parts_cloud(_TOY_OBJECTS[name], n, rng)


def make_toy_set(path: str | os.PathLike, samples_per_task: int = 4, objects: Sequence[str] | None = None,
                 kinds: Sequence[str] = ("pick",), num_object_points: int = 600, noise: float = 0.0,
                 seed: int = 0) -> Path:
    """Write a synthetic training set with known ground truth.

    pick: for each object and each of its two grasps (instruction "grasp the <object> by the <part>"),
    `samples_per_task` samples of the object at a random world pose (fresh surface points each time, optional
    Gaussian noise in metres); P_a is `toy_gripper_cloud()`, Ta = I, Tb = (world pose of the grasp)^-1.
    preplace / place: P_a is one object (the placement), P_b another, at random poses; the target is P_b resting
    on P_a's top (place) or 5 cm above it (preplace), with P_a canonicalised by its ground-truth pose.
    """
    rng = np.random.default_rng(seed)
    objects = list(objects or _TOY_OBJECTS)
    gripper = toy_gripper_cloud(seed=seed)
    out: list[Sample] = []
    ep = 0
    for kind in kinds:
        if kind not in SAMPLE_KINDS:
            raise ValueError(f"kind={kind!r}: must be one of {SAMPLE_KINDS}")
    if "pick" in kinds:
        for obj in objects:
            for part, G in _TOY_GRASPS[obj].items():
                for _ in range(samples_per_task):
                    local = toy_object_cloud(obj, num_object_points, rng)
                    W = _random_pose(rng)
                    pb = np.concatenate([transform_points(W, local[:, :3].astype(np.float64)), local[:, 3:]], 1)
                    pb[:, :3] += rng.normal(scale=noise, size=pb[:, :3].shape) if noise > 0 else 0.0
                    Tb = np.linalg.inv(W @ G)
                    pab = np.concatenate([gripper[:, :3], transform_points(Tb, pb[:, :3])], 0)
                    out.append(Sample(pa=gripper, pb=pb.astype(np.float32), Ta=np.eye(4, dtype=np.float32),
                                      Tb=Tb.astype(np.float32), pab=pab.astype(np.float32), kind="pick",
                                      instruction=f"grasp the {obj} by the {part}", env_id="Toy-v1",
                                      episode_id=ep, keyframe=0))
                    ep += 1
    place_kinds = [k for k in kinds if k != "pick"]
    if place_kinds:
        pairs = [(a, b) for a in objects for b in objects if a != b][: max(1, len(objects))]
        for a, b in pairs:
            for _ in range(samples_per_task):
                la = toy_object_cloud(a, num_object_points, rng)
                lb = toy_object_cloud(b, num_object_points, rng)
                Wa, Wb = _random_pose(rng), _random_pose(rng)
                pa = np.concatenate([transform_points(Wa, la[:, :3].astype(np.float64)), la[:, 3:]], 1)
                pb = np.concatenate([transform_points(Wb, lb[:, :3].astype(np.float64)), lb[:, 3:]], 1)
                for k_i, kind in enumerate(place_kinds):
                    lift = 0.05 if kind == "preplace" else 0.0
                    H = _T(_rot("z", 30), (0.0, 0.0, 0.07 + lift))  # b's pose in a's frame at the goal
                    Ta = np.linalg.inv(Wa)
                    Tb = H @ np.linalg.inv(Wb)
                    pab = np.concatenate([transform_points(Ta, pa[:, :3]), transform_points(Tb, pb[:, :3])], 0)
                    out.append(Sample(pa=pa.astype(np.float32), pb=pb.astype(np.float32), Ta=Ta.astype(np.float32),
                                      Tb=Tb.astype(np.float32), pab=pab.astype(np.float32), kind=kind,
                                      instruction=f"put the {b} on the {a}", env_id="Toy-v1", episode_id=ep,
                                      keyframe=1 + k_i))
                ep += 1
    attrs = {"source": "ms_imagine.dataset.make_toy_set", "seed": seed, "voxel_size": 0.004,
             "cameras": json.dumps([])}
    return write_training_set(path, out, attrs)
