"""The direct relative-pose baseline (RPDiff-style): the Imagination Policy's encoders and language, but a rectified
flow on the pose of P_b instead of on points.

It shares the ImaginationModel's interface (`kind`, `holds_a`, `condition`, `forward` = the loss, `sample` = the
goal cloud), so the Policy, its candidates and its action formulas serve both: `sample` returns the imagined cloud
[P_a held | P_b moved rigidly by the sampled pose], whose Kabsch fits are the pose itself.

The target frame is the imagination model's (pick: the canonical gripper's; place: the placement's own PCA frame,
ImagineConfig.place_frame "placement"), so both are trained on the same items of the same Dataset; the target pose
(R_1, p_1) is the exact rigid fit of the input P_b to its target rows.

Flow on R^3 x SO(3): R_0 uniform on SO(3), p_0 ~ N(0, noise_std^2); R_t = R_0 exp(t log(R_0^T R_1)) (the geodesic),
p_t = (1 - t) p_0 + t p_1.  The network sees P_b moved to the current pose and predicts the constant velocity of
that path in the target frame: the angular velocity omega = R_t log(R_0^T R_1) about the moved cloud's centroid and
the linear velocity p_1 - p_0.  Euler steps R <- exp(omega dt) R, p <- p + v dt keep the pose a proper rigid
transform at every step.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from ms_imagine.geometry import random_rotations, rigid_fit, so3_exp, so3_log

from .config import ImagineConfig
from .encoders import COORD_SCALE, KINDS, PointEncoder, colour_cues, encoder_frames
from .generator import TimeEmbedding
from .language import LanguageEncoder

__all__ = ["PoseModel"]


def _mlp(*widths: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(widths) - 1):
        layers.append(nn.Linear(widths[i], widths[i + 1]))
        if i < len(widths) - 2:
            layers.append(nn.SiLU())
    return nn.Sequential(*layers)


class PoseModel(nn.Module):
    """f_pose: (P_a, P_b, instruction) -> the relative pose of P_b, by flow on SE(3) (a picker or a placer)."""

    def __init__(self, cfg: ImagineConfig, kind: str) -> None:
        super().__init__()
        if kind not in KINDS:
            raise ValueError(f"kind={kind!r}: must be one of {KINDS}")
        if kind == "place" and cfg.place_frame != "placement":
            raise ValueError('the pose model predicts P_b relative to the held placement: needs place_frame '
                             '"placement"')
        self.cfg = cfg
        self.kind = kind
        self.holds_a = True
        self.phi_a = PointEncoder(cfg, frame="none" if kind == "pick" and cfg.pick_gripper_canonical else None)
        self.phi_b = PointEncoder(cfg)
        self.language = LanguageEncoder(cfg)
        self.time = TimeEmbedding(cfg.time_dim)
        width = cfg.gen_channels[0]
        self.points_a = _mlp(3 + cfg.feat_dim, width, width)
        self.points_b = _mlp(3 + cfg.feat_dim, width, width)
        head_in = 2 * width + cfg.lang_dim + cfg.time_dim + 9 + 3
        self.head = _mlp(head_in, *cfg.gen_channels, 6)

    # --- conditioning (once per generation) ------------------------------------------------------------------
    def condition(self, pa: torch.Tensor, pb: torch.Tensor, texts: Sequence[str], frames=None,
                  a_hold: torch.Tensor | None = None) -> dict:
        """pa (B, n_a, 6), pb (B, n_b, 6) centred clouds -> the per-generation context (features, language, the held
        P_a).  frames: as in ImaginationModel.condition; a_hold: P_a's held positions (default: its canonical
        coordinates, the place target frame)."""
        fa, fb = encoder_frames(self, pa, pb, texts, frames)
        if a_hold is None:
            if self.kind == "pick":
                raise ValueError("the pick model needs a_hold (the canonical gripper points)")
            a_hold = self.phi_a.canonical_xyz(pa[..., :3], fa)
        feat_a = self.phi_a(pa, fa, colour_cues(self.cfg, pa, texts))
        feat_b = self.phi_b(pb, fb, colour_cues(self.cfg, pb, texts))
        pooled_a = self.points_a(torch.cat([a_hold.to(feat_a) * COORD_SCALE, feat_a], -1)).amax(1)
        return {"pooled_a": pooled_a, "feat_b": feat_b, "lang": self.language(list(texts)), "a_hold": a_hold,
                "pb": pb[..., :3]}

    def velocity(self, R: torch.Tensor, p: torch.Tensor, t: torch.Tensor, ctx: dict
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """Current pose (R (B, 3, 3), p (B, 3) m) and time (B,) -> (omega (B, 3) rad, v (B, 3) m) per unit t."""
        moved = ctx["pb"] @ R.transpose(1, 2) + p[:, None, :]
        pooled_b = self.points_b(torch.cat([moved * COORD_SCALE, ctx["feat_b"]], -1)).amax(1)
        inp = torch.cat([ctx["pooled_a"], pooled_b, ctx["lang"], self.time(t), R.flatten(1), p * COORD_SCALE], -1)
        out = self.head(inp)
        return out[:, :3], out[:, 3:] / COORD_SCALE

    # --- training --------------------------------------------------------------------------------------------
    def forward(self, pa: torch.Tensor, pb: torch.Tensor, target: torch.Tensor, texts: Sequence[str],
                x0: torch.Tensor | None = None, t: torch.Tensor | None = None, frames=None) -> torch.Tensor:
        """The flow-matching loss on the pose (a scalar).  target (B, n_a + n_b, 3) = P_ab, as for the imagination
        model; x0 is not used (the start is a random pose)."""
        B, n_a = pa.shape[0], pa.shape[1]
        if target.shape != (B, n_a + pb.shape[1], 3):
            raise ValueError(f"target must be (B, n_a + n_b, 3) = {(B, n_a + pb.shape[1], 3)}; "
                             f"got {tuple(target.shape)}")
        goal = rigid_fit(pb[..., :3].double(), target[:, n_a:].double())
        R1, p1 = goal.R, goal.t
        R0 = random_rotations(B, dtype=torch.float64, device=target.device)
        p0 = torch.randn(B, 3, dtype=torch.float64, device=target.device) * self.cfg.noise_std
        if t is None:  # stratified over the batch, as the imagination model
            u = (torch.arange(B, device=target.device) + torch.rand(B, device=target.device)) / B
            t = u[torch.randperm(B, device=target.device)]
        t64 = t.double()
        body = so3_log(R0.transpose(1, 2) @ R1)  # (B, 3): the body-frame rotation of the whole path
        Rt = R0 @ so3_exp(t64[:, None] * body)
        pt = (1 - t64[:, None]) * p0 + t64[:, None] * p1
        omega_true, v_true = (Rt @ body[..., None])[..., 0], p1 - p0
        ctx = self.condition(pa, pb, texts, frames, a_hold=target[:, :n_a] if self.kind == "pick" else None)
        omega, v = self.velocity(Rt.float(), pt.float(), t.float(), ctx)
        err = ((omega - omega_true.float()) ** 2).sum(-1) + ((COORD_SCALE * (v - v_true.float())) ** 2).sum(-1)
        return err.mean()

    # --- sampling --------------------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(self, pa: torch.Tensor, pb: torch.Tensor, texts: Sequence[str], steps: int | None = None,
               a_hold: torch.Tensor | None = None, generator: torch.Generator | None = None,
               x0: torch.Tensor | None = None, return_trajectory: bool = False, frames=None, return_pose=False):
        """The goal cloud (B, n_a + n_b, 3): [a_hold | P_b moved by the sampled pose], after `steps` Euler steps from
        a random pose (drawn on the CPU from `generator`).  return_pose: also (R (B, 3, 3), p (B, 3)).  x0 and
        return_trajectory exist for the ImaginationModel interface (x0 unused; the trajectory is the moved clouds)."""
        steps = self.cfg.sample_steps if steps is None else int(steps)
        if steps < 1:
            raise ValueError(f"steps={steps}: must be >= 1")
        B = pa.shape[0]
        ctx = self.condition(pa, pb, texts, frames, a_hold=a_hold)
        R = random_rotations(B, generator=generator).to(pa.device, pa.dtype)
        p = (torch.randn(B, 3, generator=generator) * self.cfg.noise_std).to(pa.device, pa.dtype)
        hold = ctx["a_hold"].to(pa.dtype)

        def cloud():
            return torch.cat([hold, ctx["pb"] @ R.transpose(1, 2) + p[:, None, :]], dim=1)

        traj = [cloud()] if return_trajectory else None
        dt = 1.0 / steps
        for i in range(steps):
            omega, v = self.velocity(R, p, torch.full((B,), i * dt, device=pa.device, dtype=pa.dtype), ctx)
            R = so3_exp(omega * dt) @ R
            p = p + v * dt
            if traj is not None:
                traj.append(cloud())
        out = cloud()
        if return_pose:
            return out, (R, p)
        return (out, traj) if return_trajectory else out
