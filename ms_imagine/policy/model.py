"""f_gen: encoders + language + velocity network, the rectified-flow loss and the batched Euler sampler.

Layout of every joint cloud: [P_a points (n_a) | P_b points (n_b)].

- Training (`forward` returns the loss): X_0 ~ N(0, noise_std^2), t ~ U(0, 1) (stratified over the batch),
  X_t = t P_ab + (1 - t) X_0, target velocity P_ab - X_0; the squared error is summed over points and xyz and
  averaged over the batch.
  Pick mode (and place mode with the config's place_frame "placement"): the P_a part of X_t is held at its target
  position P_ab[:n_a] (the canonical gripper; the placement in its own frame) for every t and only P_b's points are
  in the loss.  Place mode in the world frame: every point is generated and in the loss.
- Sampling (`sample`): the encoders and the language run once; then N Euler steps
  X_{t + 1/N} = X_t + v(X_t, t) / N from X_0 (where P_a is held: it stays at `a_hold`).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from .config import ImagineConfig
from .encoders import KINDS, PointEncoder, colour_cues, encoder_frames
from .generator import make_generator
from .language import LanguageEncoder
from .pose import PoseModel

__all__ = ["ImaginationModel", "make_model"]

class ImaginationModel(nn.Module):
    """One generative model f_gen (a picker or a placer)."""

    def __init__(self, cfg: ImagineConfig, kind: str) -> None:
        super().__init__()
        if kind not in KINDS:
            raise ValueError(f"kind={kind!r}: must be one of {KINDS}")
        self.cfg = cfg
        self.kind = kind
        self.phi_a = PointEncoder(cfg, frame="none" if kind == "pick" and cfg.pick_gripper_canonical else None)
        self.phi_b = PointEncoder(cfg)
        self.language = LanguageEncoder(cfg)
        self.generator = make_generator(cfg)
        self.holds_a = kind == "pick" or cfg.place_frame == "placement"
        """P_a's part of the imagined cloud is given (a_hold), not generated."""
        self.learns_target_frame = kind == "place" and self.holds_a and self.phi_a.frame == "vn"
        """The place target is expressed in the placement's learned frame, which the model computes itself."""

    def placement_frame(self, pa: torch.Tensor) -> torch.Tensor:
        """The learned frame (B, 3, 3) of the placement clouds pa (B, n_a, C) (a model that learns_target_frame)."""
        return self.phi_a.learned_frame(pa[..., :3])

    # --- conditioning (once per generation) ------------------------------------------------------------------
    def condition(self, pa: torch.Tensor, pb: torch.Tensor, texts: Sequence[str], frames=None) -> dict:
        """pa (B, n_a, 6), pb (B, n_b, 6) centred clouds, texts (B,) -> the generator's per-generation context.

        frames: (frame_a, frame_b), each (B, 3, 3), the clouds' PCA frames from preprocessing (the config's
        dense_frames, with pca encoders: the Policy and the Dataset pass them); None: each encoder takes the frame of
        the points it is given.  Ignored by encoders without a PCA frame."""
        fa, fb = encoder_frames(self, pa, pb, texts, frames)
        cue_a, cue_b = colour_cues(self.cfg, pa, texts), colour_cues(self.cfg, pb, texts)
        feats = torch.cat([self.phi_a(pa, fa, cue_a), self.phi_b(pb, fb, cue_b)], dim=1)
        lang = self.language(list(texts))
        return self.generator.prepare(feats, lang, pa.shape[1])

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, ctx: dict) -> torch.Tensor:
        return self.generator(x_t, t, ctx)

    # --- training --------------------------------------------------------------------------------------------
    def forward(self, pa: torch.Tensor, pb: torch.Tensor, target: torch.Tensor, texts: Sequence[str],
                x0: torch.Tensor | None = None, t: torch.Tensor | None = None, frames=None) -> torch.Tensor:
        """The rectified-flow loss (a scalar).  target (B, n_a + n_b, 3) = P_ab, unrotated."""
        B, n_a = pa.shape[0], pa.shape[1]
        if target.shape != (B, n_a + pb.shape[1], 3):
            raise ValueError(f"target must be (B, n_a + n_b, 3) = {(B, n_a + pb.shape[1], 3)}; got {tuple(target.shape)}")
        if self.learns_target_frame:  # the target in the placement's learned frame, as the placement is fed
            frame_a = self.placement_frame(pa)
            target = target @ frame_a.detach()
            frames = (frame_a, None)
        ctx = self.condition(pa, pb, texts, frames)
        if x0 is None:
            x0 = torch.randn_like(target) * self.cfg.noise_std
        if self.holds_a:
            x0 = torch.cat([target[:, :n_a], x0[:, n_a:]], dim=1)
        if t is None:  # t ~ U(0, 1), stratified over the batch (same marginal, lower-variance gradient)
            u = (torch.arange(B, device=target.device) + torch.rand(B, device=target.device)) / B
            t = u[torch.randperm(B, device=target.device)].to(target.dtype)
        x_t = t[:, None, None] * target + (1 - t[:, None, None]) * x0
        err = (self.velocity(x_t, t, ctx) - (target - x0)) ** 2
        if self.holds_a:
            err = err[:, n_a:]
        return err.sum(dim=(1, 2)).mean()

    # --- sampling --------------------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(self, pa: torch.Tensor, pb: torch.Tensor, texts: Sequence[str], steps: int | None = None,
               a_hold: torch.Tensor | None = None, generator: torch.Generator | None = None,
               x0: torch.Tensor | None = None, return_trajectory: bool = False, frames=None):
        """Generate P_ab_hat (B, n_a + n_b, 3) with `steps` Euler steps (default cfg.sample_steps).

        A model that holds P_a (`holds_a`) keeps P_a's part at a_hold (B, n_a, 3): the canonical gripper, which a
        pick model needs to be given; a place model defaults to P_a's own canonical coordinates.  With
        return_trajectory the states X_0 .. X_1 come back too, as a list of (B, n_a + n_b, 3).  frames: as in
        `condition`.  x0 (B, n_a + n_b, 3) replaces the random start N(0, noise_std^2) (drawn on the CPU from
        `generator`, so it is reproducible on any device).
        """
        steps = self.cfg.sample_steps if steps is None else int(steps)
        if steps < 1:
            raise ValueError(f"steps={steps}: must be >= 1")
        B, n_a, n_b = pa.shape[0], pa.shape[1], pb.shape[1]
        if self.learns_target_frame:
            frames = (self.placement_frame(pa), None)
        ctx = self.condition(pa, pb, texts, frames)
        if x0 is None:
            x0 = torch.randn(B, n_a + n_b, 3, generator=generator, device="cpu") * self.cfg.noise_std
        x = x0.to(pa.device, pa.dtype)
        if self.holds_a and self.kind == "place" and a_hold is None:  # the placement in its own canonical frame
            a_hold = self.phi_a.canonical_xyz(pa[..., :3], frames[0] if frames is not None else None)
        if self.holds_a:
            if a_hold is None or a_hold.shape != (B, n_a, 3):
                raise ValueError(f"{self.kind} sampling needs a_hold of shape {(B, n_a, 3)} (P_a's held points)")
            x = torch.cat([a_hold.to(x), x[:, n_a:]], dim=1)
        traj = [x.clone()] if return_trajectory else None
        dt = 1.0 / steps
        for i in range(steps):
            t = torch.full((B,), i * dt, device=x.device, dtype=x.dtype)
            v = self.velocity(x, t, ctx)
            if self.holds_a:
                v[:, :n_a] = 0
            x = x + v * dt
            if traj is not None:
                traj.append(x.clone())
        return (x, traj) if return_trajectory else x


def make_model(cfg: ImagineConfig, kind: str) -> nn.Module:
    """The model a config describes: an ImaginationModel (predicts "points") or the pose baseline (predicts "pose")."""
    model = PoseModel(cfg, kind) if cfg.predicts == "pose" else ImaginationModel(cfg, kind)
    model.frame_templates = None  # a FrameTemplates where cfg.frame_source is "template" (set by training / loading)
    return model
