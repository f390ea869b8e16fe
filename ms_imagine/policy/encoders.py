"""Point encoders phi_a, phi_b: XYZ + RGB in, a 64-d feature per point out.

`PointEncoder` wraps a backbone (PVCNN or PointNet) with the input frame: "none" feeds the centred xyz (the paper:
rotation invariance is learned from SO(3) augmentation), "pca" feeds xyz in the cloud's canonical PCA frame
(`frames.pca_frame`) and "vn" in a learned equivariant frame (`vn.VNFrame`), so with either of the last two the
features are invariant to rotating and translating the input by construction.
Both are permutation-equivariant: permuting the input points permutes the output features the same way.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from ms_imagine.frames import rotation_from_6d, to_canonical

from .colours import colour_mask, named_colour
from .config import ImagineConfig
from .pvcnn import PVCNNEncoder
from .vn import VNFrame

__all__ = ["PointNetEncoder", "PointEncoder", "RotationAlign", "COORD_SCALE", "KINDS", "encoder_frames",
           "colour_cues"]

COORD_SCALE = 10.0  # network inputs are xyz / 0.1 m, so a tabletop object's coordinates are O(1)


class PointNetEncoder(nn.Module):
    """PointNet per-point encoder: shared MLP, max-pooled global feature concatenated back, shared MLP head.

    (points (B, N, C_in)) -> (B, N, out_dim).
    """

    def __init__(self, in_channels: int, channels: tuple[int, ...], global_dim: int, out_dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_channels
        for c in channels:
            layers += [nn.Linear(prev, c), nn.SiLU()]
            prev = c
        self.local = nn.Sequential(*layers)
        self.global_mlp = nn.Sequential(nn.Linear(prev, global_dim), nn.SiLU())
        head = max(out_dim * 2, 128)
        self.head = nn.Sequential(nn.Linear(prev + global_dim, head), nn.SiLU(), nn.Linear(head, out_dim))

    def forward(self, points: torch.Tensor, coords: torch.Tensor | None = None) -> torch.Tensor:
        h = self.local(points)
        g = self.global_mlp(h).amax(dim=1, keepdim=True)
        return self.head(torch.cat([h, g.expand(-1, h.shape[1], -1)], dim=-1))


KINDS = ("pick", "place")  # the two generative models: the picker and the placer


def encoder_frames(model: nn.Module, pa: torch.Tensor, pb: torch.Tensor, texts: Sequence[str], frames):
    """The frames each of a model's encoders takes (None: the encoder computes its own, or has none), after checking
    that the batch sizes agree.  frames: (frame_a, frame_b) from preprocessing, or None."""
    if pa.shape[0] != pb.shape[0] or len(texts) != pa.shape[0]:
        raise ValueError(f"batch sizes differ: pa {pa.shape[0]}, pb {pb.shape[0]}, texts {len(texts)}")
    if frames is None or model.cfg.encoder_frame == "none":
        return None, None
    fa, fb = frames
    return (fa if model.phi_a.frame == model.cfg.encoder_frame else None), fb


def colour_cues(cfg: ImagineConfig, points: torch.Tensor, texts: Sequence[str]) -> torch.Tensor | None:
    """(B, N, 1): 1 where a point's rgb (points[..., 3:6]) has the colour texts[b] names (ImagineConfig.colour_cue);
    None where the config has no cue."""
    if not cfg.colour_cue:
        return None
    cue = torch.zeros(points.shape[0], points.shape[1], 1, dtype=points.dtype, device=points.device)
    for b, text in enumerate(texts):
        name = named_colour(text)
        if name is not None:
            mask = colour_mask(points[b, :, 3:6].detach().cpu().double().numpy(), name)
            cue[b, :, 0] = torch.from_numpy(mask).to(cue)
    return cue


class RotationAlign(nn.Module):
    """A T-Net that outputs a rotation: (B, N, C) point features -> (B, 3, 3), the identity at initialisation."""

    def __init__(self, in_channels: int, width: int = 128) -> None:
        super().__init__()
        self.local = nn.Sequential(nn.Linear(in_channels, 64), nn.SiLU(), nn.Linear(64, width), nn.SiLU())
        self.head = nn.Sequential(nn.Linear(width, 64), nn.SiLU(), nn.Linear(64, 6))
        nn.init.zeros_(self.head[-1].weight)
        with torch.no_grad():
            self.head[-1].bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]))

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        return rotation_from_6d(self.head(self.local(feats).amax(dim=1)))


class PointEncoder(nn.Module):
    """phi: (B, N, 6) xyz + rgb (rgb in [0, 1]) -> (B, N, feat_dim)."""

    def __init__(self, cfg: ImagineConfig, frame: str | None = None) -> None:
        super().__init__()
        self.frame = cfg.encoder_frame if frame is None else frame
        self.use_color = cfg.use_color
        self.colour_cue = cfg.colour_cue
        in_ch = (6 if cfg.use_color else 3) + int(cfg.colour_cue)
        if cfg.encoder == "pvcnn":
            self.backbone: nn.Module = PVCNNEncoder(in_ch, cfg.encoder_channels, cfg.encoder_resolutions,
                                                    cfg.encoder_global, cfg.feat_dim, dropout=cfg.dropout)
        else:
            self.backbone = PointNetEncoder(in_ch, cfg.encoder_channels, cfg.encoder_global, cfg.feat_dim)
        # a linear path from the (canonical) input to the features: the target of a sample is a rigid, i.e. linear,
        # function of its canonical coordinates, which this makes easy to express precisely
        self.skip = nn.Linear(in_ch, cfg.feat_dim)
        self.align = RotationAlign(in_ch) if cfg.encoder_align and self.frame == "pca" else None
        if self.frame == "vn":
            self.vn_frame = VNFrame(cfg.vn_channels)

    def learned_frame(self, xyz: torch.Tensor) -> torch.Tensor:
        """The "vn" frame (B, 3, 3) of the points xyz (B, N, 3), computed on them centred."""
        return self.vn_frame(xyz - xyz.mean(dim=1, keepdim=True))

    def canonical_xyz(self, xyz: torch.Tensor, frame: torch.Tensor | None = None) -> torch.Tensor:
        """frame (B, 3, 3): a frame computed by the caller for a cloud that is centred already (a PCA frame of the
        whole cloud, ImagineConfig.dense_frames; the model's own learned frame of a placement, whose target is
        expressed in it); None: the frame of these points, centred on their mean."""
        if self.frame in ("pca", "vn") and frame is not None:
            return xyz @ frame.to(xyz)
        if self.frame == "pca":
            return to_canonical(xyz)
        centred = xyz - xyz.mean(dim=1, keepdim=True)
        if self.frame == "vn":
            return centred @ self.vn_frame(centred)
        return centred

    def forward(self, points: torch.Tensor, frame: torch.Tensor | None = None,
                cue: torch.Tensor | None = None) -> torch.Tensor:
        """cue: (B, N, 1) the colour cue (`colour_cues`), which an encoder of a config with colour_cue needs."""
        if points.ndim != 3 or points.shape[-1] < 3:
            raise ValueError(f"encoder input must be (B, N, 3 or 6); got {tuple(points.shape)}")
        if frame is not None and frame.shape != (points.shape[0], 3, 3):
            raise ValueError(f"frame must be (B, 3, 3) = {(points.shape[0], 3, 3)}; got {tuple(frame.shape)}")
        xyz = self.canonical_xyz(points[..., :3], frame)
        if self.use_color and points.shape[-1] < 6:
            raise ValueError(f"this encoder uses colour: input must be (B, N, 6); got {tuple(points.shape)}")

        if self.colour_cue and (cue is None or cue.shape != (*points.shape[:2], 1)):
            raise ValueError(f"this encoder takes a colour cue of shape {(*points.shape[:2], 1)}")
        extra = [points[..., 3:6]] if self.use_color else []
        extra += [cue.to(points)] if self.colour_cue else []

        def features(xyz):
            return torch.cat([xyz * COORD_SCALE, *extra], dim=-1)

        if self.align is not None:
            xyz = xyz @ self.align(features(xyz))
        feats = features(xyz)
        return self.backbone(feats, xyz) + self.skip(feats)
