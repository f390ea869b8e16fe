"""The object the evaluation loop calls: world-frame clouds and an instruction in, a world TCP pose out.

    policy = Policy.from_checkpoints(pick="runs/pick", place="runs/place")
    grasp = policy.predict_pick(P_b, "put the phone on the base")            # grasp.pose: (4, 4) world TCP
    pre = policy.predict_place(P_a, P_b, "put the phone on the base", tcp, stage="preplace")
    place = policy.predict_place(P_a, P_b, "put the phone on the base", tcp, stage="place")

Clouds are (n, 6) world xyz + rgb in [0, 1] (numpy or torch), segmented as in training.  Each call preprocesses
like training (centre, voxel-downsample, resample to the config's num_points), generates the imagined cloud
(Euler steps: `steps`, default the config's sample_steps), fits T_a / T_b and applies the action formulas of
`ms_imagine.policy.actions`.  The model is conditioned on `conditioning_text(stage, instruction)`, as in training.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np
import torch

from ms_imagine.dataset import conditioning_text, preprocess_cloud
from ms_imagine.policies.base import Keyframe
from ms_imagine.geometry import METRES_PER_RADIAN, invert_transform, rigid_fit, transform_points

from .actions import pick_pose_world, place_motion_world, place_tcp_world, translation
from .checkpoint import load_checkpoint, model_from_checkpoint
from ms_imagine.frames import SIGN_FLIPS, flipped
from .model import ImaginationModel

__all__ = ["Imagination", "Policy", "auto_device"]


def auto_device(device: str | torch.device = "auto") -> torch.device:
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


@dataclass
class Imagination(Keyframe):
    """One prediction (a Keyframe, with what was imagined).  Arrays are float64 numpy.

    pose: (4, 4) world TCP pose to go to (pick: the grasp; place / preplace: the TCP pose that puts the object there).
    motion: (4, 4) world rigid motion of object b (place / preplace; identity for pick).
    generated: (n_a + n_b, 3) the imagined cloud in the model's target frame; generated_world: the same mapped into
    the world (pick: the gripper drawn at the grasp; place: the object drawn at its goal beside the placement).
    pa, pb: (N, 6) the world-frame points the model saw (after downsampling / resampling), in `generated`'s order.
    T_a, T_b: (4, 4) the Kabsch fits from the centred inputs; fit_rmse_a / fit_rmse_b (m): how rigid the imagined
    parts are (a confidence signal).  seconds: wall time of the call.
    """

    motion: np.ndarray  # (required here: the imagination always has one)
    generated: np.ndarray
    generated_world: np.ndarray
    pa: np.ndarray
    pb: np.ndarray
    T_a: np.ndarray
    T_b: np.ndarray
    fit_rmse_a: float
    fit_rmse_b: float
    steps: int
    text: str


def _cloud(x, name: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x).detach().cpu().double()
    if t.ndim != 2 or t.shape[1] not in (3, 6) or t.shape[0] < 3:
        raise ValueError(f"{name} must be an (n >= 3, 6) xyz + rgb cloud; got {tuple(t.shape)}")
    if t.shape[1] == 3:
        raise ValueError(f"{name} has no colours ((n, 3)); the model takes (n, 6) xyz + rgb in [0, 1]")
    return t


class Policy:
    """Imagination Policy: a picker and / or a placer (each an ImaginationModel) behind world-frame methods."""

    def __init__(self, pick: ImaginationModel | None = None, place: ImaginationModel | None = None, *,
                 gripper: dict | None = None, tcp_in_gripper: torch.Tensor | np.ndarray | None = None,
                 steps: int | None = None, voxel_size: float | None = None, seed: int = 0,
                 device: str | torch.device = "auto", info: dict | None = None, refine: str = "none") -> None:
        """refine: "none" (the Kabsch fits of the imagined cloud) or "icp": each fit then refined by registering the
        observed cloud onto the imagined one (small_gicp GICP started from the fit; ms_imagine.point_registration)."""
        if refine not in ("none", "icp"):
            raise ValueError(f"refine={refine!r}: must be 'none' or 'icp'")
        self.refine = refine
        if pick is None and place is None:
            raise ValueError("Policy needs a pick model, a place model, or both")
        if pick is not None and pick.kind != "pick":
            raise ValueError(f"the pick model is a {pick.kind!r} model")
        if place is not None and place.kind != "place":
            raise ValueError(f"the place model is a {place.kind!r} model")
        if pick is not None and gripper is None:
            raise ValueError("a pick model needs the canonical gripper cloud (gripper={'points', 'hold'})")
        self.device = auto_device(device)
        self.pick_model = pick.to(self.device).eval() if pick is not None else None
        self.place_model = place.to(self.device).eval() if place is not None else None
        self.gripper = gripper
        self.tcp_in_gripper = (torch.eye(4, dtype=torch.float64) if tcp_in_gripper is None
                               else torch.as_tensor(tcp_in_gripper, dtype=torch.float64))
        self.steps = steps
        self.voxel_size = voxel_size  # None: each model's config
        self.info = info or {}
        self.generator = torch.Generator().manual_seed(seed)

    def reseed(self, seed: int) -> None:
        """Restart the random draws (the flow's noise, the point subsampling) from ``seed``."""
        self.generator.manual_seed(int(seed))

    @property
    def kinds(self) -> tuple[str, ...]:
        """The key-frame kinds this policy has a model for ("pick", "place")."""
        return tuple(k for k, m in (("pick", self.pick_model), ("place", self.place_model)) if m is not None)

    # --- construction --------------------------------------------------------------------------------------------
    @classmethod
    def from_checkpoints(cls, pick: str | os.PathLike | None = None, place: str | os.PathLike | None = None, *,
                         steps: int | None = None, seed: int = 0, device: str | torch.device = "auto",
                         config_overrides: dict | None = None, refine: str = "none") -> "Policy":
        """Load a picker and / or a placer (files or training output folders)."""
        models, info, gripper, tcp = {}, {}, None, None
        for kind, path in (("pick", pick), ("place", place)):
            if path is None:
                continue
            ckpt = load_checkpoint(path)
            models[kind] = model_from_checkpoint(ckpt, kind=kind, config_overrides=config_overrides)
            info[kind] = {"path": ckpt["path"], "step": ckpt.get("step"), "data_summary": ckpt.get("data_summary"),
                          "config": ckpt["config"]}
            if kind == "pick":
                gripper, tcp = ckpt.get("gripper"), ckpt.get("tcp_in_gripper")
                if gripper is None:
                    raise ValueError(f"{ckpt['path']}: pick checkpoint without the canonical gripper cloud")
        return cls(models.get("pick"), models.get("place"), gripper=gripper, tcp_in_gripper=tcp, steps=steps,
                   seed=seed, device=device, info=info, refine=refine)

    def instructions(self, kind: str) -> list[str]:
        """The conditioning texts the model of `kind` was trained on (from its checkpoint's data summary)."""
        return list(((self.info.get(kind) or {}).get("data_summary") or {}).get("texts", []))

    # --- helpers -------------------------------------------------------------------------------------------------

    def _sample(self, model, pa_c, pb_c, text, steps, a_hold=None, frames=None):
        """pa_c (K, n_a, 6), pb_c (K, n_b, 6) -> generated (K, n_a + n_b, 3) float64, steps: one batched generation."""
        steps = steps or self.steps or model.cfg.sample_steps
        dev = self.device
        gen = model.sample(pa_c.to(dev), pb_c.to(dev), [text] * pa_c.shape[0], steps=steps,
                           a_hold=None if a_hold is None else a_hold.to(dev, torch.float32),
                           generator=self.generator, frames=tuple(f.to(dev) for f in frames) if frames else None)
        return gen.double().cpu(), steps

    def _draws(self, model, cloud: torch.Tensor, k: int, part: str, instruction: str):
        """k independent resampling draws of one cloud ``part`` ("pa" or "pb"), voxelised once: (K, N, C), (K, N)
        rows, centroid, (K, 3, 3) frames (the model's template frames where it has them)."""
        vs = model.cfg.voxel_size if self.voxel_size is None else self.voxel_size
        frame_of = model.frame_templates.frame_of(part, instruction) if model.frame_templates is not None else None
        clouds, rows, c, frame = preprocess_cloud(cloud, model.cfg.num_points, vs, generator=self.generator,
                                                  with_frame=True, draws=k, frame_of=frame_of)
        frames = frame.expand(k, 3, 3)
        if model.cfg.frame_flips:  # frame averaging: the candidates run in the frame set's members in turn
            frames = flipped(frames, torch.arange(k) % SIGN_FLIPS.shape[0])
        return clouds, rows, c, frames.contiguous()

    def _refined(self, observed: torch.Tensor, imagined: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
        """(K, n, 3) observed (centred) and imagined points, (K, 4, 4) Kabsch fits -> the fits, ICP-refined where
        self.refine is "icp" (GICP from the fit, on 4 mm voxels; ms_imagine.point_registration)."""
        if self.refine == "none":
            return T
        from ms_imagine.point_registration import prepare, register

        out = T.clone()
        for k in range(T.shape[0]):
            src = prepare(observed[k].numpy(), 0.004, coarse=False)
            tgt = prepare(imagined[k].numpy(), 0.004, coarse=False)
            out[k] = torch.from_numpy(register(src, tgt, starts=[T[k].numpy()], refine=1).T)
        return out

    @staticmethod
    def _ranked(ims: list[Imagination]) -> Imagination:
        """The consensus imagination: the one whose action (pick: the TCP pose; place: the object's motion) is nearest
        to the others' (median distance, 1 rad counted as 5 cm), with the others, nearest first, in
        alternatives.  Independent draws scatter around the model's answer; the medoid is the least noisy
        of them, and on a symmetric object it sits in the mode most draws chose."""
        if len(ims) == 1:
            return ims[0]
        T = np.stack([im.pose if im.kind == "pick" else im.motion for im in ims])
        dt = np.linalg.norm(T[:, None, :3, 3] - T[None, :, :3, 3], axis=-1)
        cos = (np.einsum("iab,jab->ij", T[:, :3, :3], T[:, :3, :3]) - 1) / 2
        d = dt + METRES_PER_RADIAN * np.arccos(np.clip(cos, -1, 1))
        np.fill_diagonal(d, np.nan)
        score = np.nanmedian(d, axis=1)
        order = [ims[i] for i in np.argsort(score, kind="stable")]
        best = order[0]
        best.alternatives = order[1:]
        return best

    # --- the two calls -------------------------------------------------------------------------------------------
    def predict_pick(self, P_b, instruction: str, *, steps: int | None = None, stage: str = "pick",
                     candidates: int = 1) -> Imagination:
        """Grasp pose (world TCP, (4, 4)) for object cloud P_b (n, 6), and the imagined cloud.

        candidates > 1 generates that many in one batch (independent point draws and noise) and returns the consensus
        one (`_ranked`), with the rest, nearest first, in its alternatives (e.g. for an agent to try when a grasp
        cannot be reached)."""
        if self.pick_model is None:
            raise RuntimeError("this Policy has no pick model")
        if candidates < 1:
            raise ValueError(f"candidates={candidates}: must be >= 1")
        t0 = time.perf_counter()
        m = self.pick_model
        pb = _cloud(P_b, "P_b")
        g_points = torch.as_tensor(self.gripper["points"]).double()
        g_hold = torch.as_tensor(self.gripper["hold"]).double()
        pa_c, ia, _, fr_a = self._draws(m, g_points, candidates, "pa", instruction)
        pb_c, _, c_b, fr_b = self._draws(m, pb, candidates, "pb", instruction)
        text = conditioning_text(stage, instruction)
        hold = torch.stack([g_hold[r] for r in ia])
        gen, steps = self._sample(m, pa_c, pb_c, text, steps, a_hold=hold,
                                  frames=(fr_a, fr_b) if m.cfg.dense_frames else None)
        n_a = pa_c.shape[1]
        fa = rigid_fit(pa_c[..., :3].double(), gen[:, :n_a])  # the held gripper: only for the record
        fb = rigid_fit(pb_c[..., :3].double(), gen[:, n_a:])
        T_bs = self._refined(pb_c[..., :3].double(), gen[:, n_a:], fb.T)
        seconds = time.perf_counter() - t0
        ims = []
        for k in range(candidates):
            grasp_frame = pick_pose_world(T_bs[k], c_b)  # canonical gripper frame in the world
            pose = grasp_frame @ self.tcp_in_gripper
            world = transform_points(grasp_frame, gen[k])
            pa_w = torch.cat([transform_points(grasp_frame, hold[k]), pa_c[k, :, 3:].double()], 1)
            pb_w = torch.cat([pb_c[k, :, :3].double() + c_b, pb_c[k, :, 3:].double()], 1)
            ims.append(Imagination("pick", pose.numpy(), np.eye(4), gen[k].numpy(), world.numpy(), pa_w.numpy(),
                                   pb_w.numpy(), fa.T[k].numpy(), T_bs[k].numpy(), float(fa.rmse[k]),
                                   float(fb.rmse[k]), steps, text, seconds=seconds))
        return self._ranked(ims)

    def predict_place(self, P_a, P_b, instruction: str, current_tcp_pose, *, stage: str = "place",
                      steps: int | None = None, candidates: int = 1) -> Imagination:
        """TCP pose (world, (4, 4)) that moves the held object P_b to its goal relative to the placement P_a
        (stage "place" or "preplace"), and the imagined cloud.  current_tcp_pose: (4, 4) world TCP pose now, with
        the object held rigidly.  candidates: as in predict_pick."""
        if self.place_model is None:
            raise RuntimeError("this Policy has no place model")
        if stage not in ("place", "preplace"):
            raise ValueError(f"stage={stage!r}: must be 'place' or 'preplace'")
        if candidates < 1:
            raise ValueError(f"candidates={candidates}: must be >= 1")
        t0 = time.perf_counter()
        m = self.place_model
        pa, pb = _cloud(P_a, "P_a"), _cloud(P_b, "P_b")
        tcp = torch.as_tensor(np.asarray(current_tcp_pose), dtype=torch.float64)
        if tcp.shape != (4, 4):
            raise ValueError(f"current_tcp_pose must be (4, 4); got {tuple(tcp.shape)}")
        pa_c, _, c_a, fr_a = self._draws(m, pa, candidates, "pa", instruction)
        pb_c, _, c_b, fr_b = self._draws(m, pb, candidates, "pb", instruction)
        text = conditioning_text(stage, instruction)
        gen, steps = self._sample(m, pa_c, pb_c, text, steps, frames=(fr_a, fr_b) if m.cfg.dense_frames else None)
        n_a = pa_c.shape[1]
        fa = rigid_fit(pa_c[..., :3].double(), gen[:, :n_a])
        fb = rigid_fit(pb_c[..., :3].double(), gen[:, n_a:])
        T_as = self._refined(pa_c[..., :3].double(), gen[:, :n_a], fa.T)
        T_bs = self._refined(pb_c[..., :3].double(), gen[:, n_a:], fb.T)
        seconds = time.perf_counter() - t0
        ims = []
        for k in range(candidates):
            T_a, T_b = T_as[k], T_bs[k]
            motion = place_motion_world(T_a, T_b, c_a, c_b)
            pose = place_tcp_world(motion, tcp)
            to_world = translation(c_a) @ invert_transform(T_a)  # target frame -> world, through the placement
            world = transform_points(to_world, gen[k])
            pa_w = torch.cat([pa_c[k, :, :3].double() + c_a, pa_c[k, :, 3:].double()], 1)
            pb_w = torch.cat([pb_c[k, :, :3].double() + c_b, pb_c[k, :, 3:].double()], 1)
            ims.append(Imagination(stage, pose.numpy(), motion.numpy(), gen[k].numpy(), world.numpy(), pa_w.numpy(),
                                   pb_w.numpy(), T_a.numpy(), T_b.numpy(), float(fa.rmse[k]), float(fb.rmse[k]), steps,
                                   text, seconds=seconds))
        return self._ranked(ims)
