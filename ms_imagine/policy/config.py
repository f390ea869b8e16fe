"""The model's one typed config, and the two named presets (`paper`, `cpu`).

Every field is a primitive (str / int / float / bool / tuple of int / None), so a config round-trips through a
`weights_only=True` checkpoint as a plain dict (`to_dict` / `from_dict`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

__all__ = ["ImagineConfig", "CONFIGS", "get_config", "ConfigMismatchError"]

_ENCODERS = ("pvcnn", "pointnet")
_GENERATORS = ("pvcnn", "pointnet")
_FRAMES = ("none", "pca", "vn")
_LANGUAGES = ("hashed", "clip")
_SCHEDULES = ("cosine", "exponential", "constant")
_PLACE_FRAMES = ("world", "placement")
_PREDICTS = ("points", "pose")
_FRAME_SOURCES = ("pca", "template")


class ConfigMismatchError(ValueError):
    """A checkpoint was written with a config other than the one asked for."""


@dataclass(frozen=True)
class ImagineConfig:
    """Architecture, data and optimisation settings of one Imagination Policy model (pick or place)."""

    name: str = "custom"
    """Preset name, for humans ("paper", "cpu" or anything else)."""

    predicts: str = "points"
    """What the model generates: "points" (the imagined cloud P_ab: the Imagination Policy) or "pose" (the relative
    pose of P_b directly, by flow on SE(3): the RPDiff-style baseline, ms_imagine.policy.pose; needs place_frame
    "placement")."""

    # --- data -----------------------------------------------------------------------------------------------
    num_points: int = 2048
    """Points per cloud after voxel downsampling and resampling (P_a and P_b each)."""
    voxel_size: float = 0.004
    """Voxel-grid size (m) of the downsampling before resampling; 0 disables it."""
    center_place_target: bool = True
    """Place mode: shift each target P_ab to its centroid (a_place = T_a^-1 T_b is unchanged by a common shift)."""

    place_frame: str = "world"
    """Frame of the place target P_ab: "world" (the demo's world axes, centred: the paper) or "placement" (the
    placement P_a's own canonical PCA frame, needs encoder_frame "pca" and dense_frames). The encoders' features are
    rotation invariant, so in the world frame the placement's world orientation, which varies between demos, cannot
    be inferred and the target is a blur over it; in the placement's frame the P_a part of P_ab is the input itself,
    held fixed like the pick model's gripper, and only the object's points are generated."""

    # --- encoders phi_a, phi_b -------------------------------------------------------------------------------
    encoder: str = "pvcnn"
    """Point encoder backbone: "pvcnn" (point-voxel CNN, pure PyTorch) or "pointnet" (ablation)."""
    encoder_frame: str = "none"
    """Input frame of the encoders: "none" (raw centred xyz; rotation invariance only from SO(3) augmentation, as in
    the paper), "pca" (xyz in the cloud's PCA frame with third-moment sign disambiguation: rotation invariant by
    construction, which makes the paper's Propositions exact) or "vn" (xyz in a frame that a small Vector-Neuron
    network predicts, rotation-equivariant by construction and trained by the flow loss, Kaba et al. 2023: invariant
    like "pca", without its jumps on near-symmetric shapes; ms_imagine.policy.vn). With place_frame "placement",
    the place target is expressed in the placement's learned frame."""
    vn_channels: int = 32
    """Width (vector channels) of the "vn" frame network."""
    dense_frames: bool = False
    """With encoder_frame "pca": compute each cloud's frame from the whole voxelised cloud (preprocessing passes it
    to the model) instead of from the num_points the encoder sees, whose random draws flip a near-symmetric cloud's
    frame often (measured on the StackWine / PhoneOnBase demos: 13-79% of draws)."""
    frame_source: str = "pca"
    """With encoder_frame "pca" and dense_frames, where each cloud's frame comes from: "pca" (its PCA frame) or
    "template" (the rotation that registers its task's template cloud onto it, ms_imagine.template_frames: the same
    canonical pose in every episode, where a partial view's PCA frame swings; the PCA frame where the registration
    fails). The templates are the first training demo's clouds of each task, and ship in the checkpoint."""
    frame_flips: bool = False
    """With encoder_frame "pca": stochastic frame averaging over the frame's sign ambiguity (Puny et al. 2022).
    Training draws one of the four proper sign flips of each input's PCA frame at random (targets expressed in a
    flipped frame follow it), so the model never relies on third-moment signs, which flip on near-symmetric and
    partial clouds; at inference, candidate k uses flip k mod 4 and the consensus of the candidates is taken."""
    encoder_align: bool = False
    """With encoder_frame "pca": a learned input alignment (PointNet's T-Net, constrained to a rotation) turns the
    canonical coordinates before the backbone. A PCA frame of a partial cloud jitters between views (measured on the
    PickPart-v1 demos: 4-10 deg mean within one grasp mode), which the target then has to absorb; the alignment is
    trained by the flow loss to undo it."""
    encoder_channels: tuple[int, ...] = (64, 128, 256)
    """Widths of the encoder's point / PVConv blocks."""
    encoder_resolutions: tuple[int, ...] = (32, 16, 16)
    """Voxel resolution of each PVConv block (pvcnn only; one per encoder_channels entry)."""
    encoder_global: int = 512
    """Width of the encoder's global (max-pooled) feature concatenated to every point."""
    feat_dim: int = 64
    """Per-point feature size output by each encoder (the paper: 64)."""
    use_color: bool = True
    """Feed RGB (in [0, 1]) to the encoders beside xyz."""
    colour_cue: bool = False
    """One more input channel per point: 1 where its colour is the one the instruction names (exactly one colour
    word, ms_imagine.policy.colours), else 0. It means the same for every colour, so an instruction naming a colour
    the demos never named still points at its part; the hashed text encoder cannot relate colour words."""
    pick_gripper_canonical: bool = True
    """Pick mode: the gripper cloud P_a, whose pose is always the canonical one, enters phi_a as it is: not rotated
    by the augmentation and not put in a PCA frame (a parallel gripper is mirror symmetric, so its PCA frame is
    ambiguous).  False: P_a is treated like any input cloud."""

    # --- language --------------------------------------------------------------------------------------------
    language: str = "hashed"
    """Instruction encoder: "hashed" (built in, deterministic word/char n-gram features, no download) or "clip"
    (CLIP ViT-B/32 text tower loaded from clip_path; never downloaded)."""
    clip_path: str | None = None
    """Local path of CLIP ViT-B/32 weights (a `clip` .pt file or an `open_clip` checkpoint); needed for "clip"."""
    hash_dim: int = 1024
    """Size of the hashed n-gram feature vector (the "hashed" encoder)."""
    lang_dim: int = 32
    """Language feature size after the Linear projection (the paper: 32)."""

    # --- generator v(x_t, F_a, F_b, f_l, t, mask) -------------------------------------------------------------
    generator: str = "pvcnn"
    """Velocity network backbone: "pvcnn" (PVConv blocks over x_t) or "pointnet" (per-point MLP blocks with
    global context)."""
    gen_channels: tuple[int, ...] = (256, 256, 256, 256)
    """Width of each generator block."""
    gen_resolutions: tuple[int, ...] = (32, 16, 8, 16)
    """Voxel resolution of each generator block (pvcnn only; one per gen_channels entry)."""
    time_dim: int = 32
    """Sinusoidal time embedding size (the paper: 32)."""
    mask_dim: int = 32
    """Sinusoidal a/b-mask embedding size (the paper: 32)."""
    dropout: float = 0.1
    """Dropout in the voxel branches and generator blocks."""

    # --- flow -------------------------------------------------------------------------------------------------
    noise_std: float = 0.1
    """Std (m) of the Gaussian X_0."""
    sample_steps: int = 1000
    """Default number of Euler steps when sampling."""

    # --- optimisation -----------------------------------------------------------------------------------------
    batch_size: int = 8
    """Samples per optimisation step (per process under DDP)."""
    lr: float = 1e-4
    """Peak learning rate (AdamW)."""
    weight_decay: float = 1e-6
    """AdamW weight decay."""
    lr_schedule: str = "cosine"
    """"cosine" (to lr_min_ratio * lr over the run), "exponential" (x0.998 every 100 steps, as the authors) or
    "constant"."""
    lr_min_ratio: float = 0.05
    """Final lr as a fraction of lr (cosine schedule)."""
    warmup_steps: int = 200
    """Linear lr warm-up steps."""
    grad_clip: float = 1.0
    """Gradient-norm clip (0 disables)."""
    ema_power: float = 0.0
    """> 0: keep an exponential moving average of the weights, with decay 1 - (1 + updates)^-ema_power (diffusion
    policy's EMAModel warm-up; 2/3 there), capped at ema_max_decay; model.pt then holds the average. 0: off."""
    ema_max_decay: float = 0.9999
    """The moving average's largest decay."""
    augment_keep_min: float = 1.0
    """Random-downsampling augmentation (the paper trains with it): each training draw keeps a uniform fraction in
    [augment_keep_min, 1] of a cloud's voxelised points, frames included, as the pick-part protocol does at test time;
    1 disables it."""

    def __post_init__(self) -> None:
        def bad(name: str, value: Any, why: str) -> None:
            raise ValueError(f"ImagineConfig.{name}={value!r}: {why}")

        # tuples may arrive as lists from a checkpoint dict or a CLI
        for name in ("encoder_channels", "encoder_resolutions", "gen_channels", "gen_resolutions"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
            value = getattr(self, name)
            if not isinstance(value, tuple) or not value or not all(isinstance(v, int) and v > 0 for v in value):
                bad(name, value, "must be a non-empty tuple of positive ints")
        for name in ("num_points", "encoder_global", "feat_dim", "hash_dim", "lang_dim", "time_dim", "mask_dim",
                     "sample_steps", "batch_size", "vn_channels"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                bad(name, value, "must be a positive int")
        if self.num_points < 8:
            bad("num_points", self.num_points, "must be >= 8")
        if self.time_dim % 2 or self.mask_dim % 2:
            bad("time_dim" if self.time_dim % 2 else "mask_dim",
                self.time_dim if self.time_dim % 2 else self.mask_dim, "must be even (sin/cos pairs)")
        if self.encoder not in _ENCODERS:
            bad("encoder", self.encoder, f"must be one of {_ENCODERS}")
        if self.generator not in _GENERATORS:
            bad("generator", self.generator, f"must be one of {_GENERATORS}")
        if self.encoder_frame not in _FRAMES:
            bad("encoder_frame", self.encoder_frame, f"must be one of {_FRAMES}")
        if self.encoder_align and self.encoder_frame != "pca":
            bad("encoder_align", self.encoder_align, 'aligns the PCA frame: needs encoder_frame="pca"')
        if self.frame_flips and not (self.encoder_frame == "pca" and self.dense_frames):
            bad("frame_flips", self.frame_flips, 'flips the PCA frames: needs encoder_frame="pca" and dense_frames')
        if self.frame_source not in _FRAME_SOURCES:
            bad("frame_source", self.frame_source, f"must be one of {_FRAME_SOURCES}")
        if self.frame_source == "template" and not (self.encoder_frame == "pca" and self.dense_frames):
            bad("frame_source", self.frame_source, 'registers whole clouds: needs encoder_frame="pca" and dense_frames')
        if self.frame_source == "template" and self.frame_flips:
            bad("frame_flips", self.frame_flips, 'flips PCA frames: not with frame_source="template"')
        if self.colour_cue and not self.use_color:
            bad("colour_cue", self.colour_cue, "reads the points' colours: needs use_color")
        if self.predicts not in _PREDICTS:
            bad("predicts", self.predicts, f"must be one of {_PREDICTS}")
        if self.predicts == "pose" and self.place_frame != "placement":
            bad("predicts", self.predicts, 'the pose model predicts P_b relative to the held placement: needs '
                'place_frame="placement"')
        if self.place_frame not in _PLACE_FRAMES:
            bad("place_frame", self.place_frame, f"must be one of {_PLACE_FRAMES}")
        if self.place_frame == "placement" and not ((self.encoder_frame == "pca" and self.dense_frames)
                                                     or self.encoder_frame == "vn"):
            bad("place_frame", self.place_frame, 'the placement\'s frame needs encoder_frame="pca" with dense_frames, '
                'or encoder_frame="vn"')
        if self.encoder_frame == "vn" and self.dense_frames:
            bad("dense_frames", self.dense_frames, 'computes PCA frames: encoder_frame="vn" learns its own')
        if self.encoder_frame == "vn" and self.predicts == "pose":
            bad("encoder_frame", self.encoder_frame, 'the pose baseline expresses its target in PCA frames: use "pca"')
        if self.language not in _LANGUAGES:
            bad("language", self.language, f"must be one of {_LANGUAGES}")
        if not 0.0 <= self.ema_power <= 10.0:
            bad("ema_power", self.ema_power, "must be in [0, 10] (0: no moving average)")
        if not 0.0 <= self.ema_max_decay < 1.0:
            bad("ema_max_decay", self.ema_max_decay, "must be in [0, 1)")
        if self.lr_schedule not in _SCHEDULES:
            bad("lr_schedule", self.lr_schedule, f"must be one of {_SCHEDULES}")
        if self.encoder == "pvcnn" and len(self.encoder_resolutions) != len(self.encoder_channels):
            bad("encoder_resolutions", self.encoder_resolutions,
                f"needs one entry per encoder_channels entry ({len(self.encoder_channels)})")
        if self.generator == "pvcnn" and len(self.gen_resolutions) != len(self.gen_channels):
            bad("gen_resolutions", self.gen_resolutions,
                f"needs one entry per gen_channels entry ({len(self.gen_channels)})")
        for name in ("encoder_resolutions", "gen_resolutions"):
            if any(r < 2 for r in getattr(self, name)):
                bad(name, getattr(self, name), "voxel resolutions must be >= 2")
        if self.language == "clip" and not self.clip_path:
            bad("clip_path", self.clip_path, 'language="clip" needs a local path to CLIP ViT-B/32 weights')
        for name in ("voxel_size", "dropout", "weight_decay", "grad_clip"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or value < 0:
                bad(name, value, "must be a number >= 0")
        if self.dropout >= 1:
            bad("dropout", self.dropout, "must be < 1")
        for name in ("noise_std", "lr"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or value <= 0:
                bad(name, value, "must be a number > 0")
        if not 0 <= self.lr_min_ratio <= 1:
            bad("lr_min_ratio", self.lr_min_ratio, "must be in [0, 1]")
        if not isinstance(self.warmup_steps, int) or self.warmup_steps < 0:
            bad("warmup_steps", self.warmup_steps, "must be an int >= 0")

    # --- (de)serialisation --------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Primitive-only dict (tuples become lists) for checkpoints."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ImagineConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigMismatchError(f"unknown config fields {unknown} (checkpoint from another version?)")
        return cls(**d)

    def replace(self, **changes: Any) -> "ImagineConfig":
        return dataclasses.replace(self, **changes)

    def diff(self, other: "ImagineConfig", ignore: tuple[str, ...] = ()) -> dict[str, tuple[Any, Any]]:
        """{field: (self value, other value)} for every field that differs (except those in ignore)."""
        a, b = self.to_dict(), other.to_dict()
        return {k: (a[k], b[k]) for k in a if k not in ignore and a[k] != b[k]}

    # Fields that do not change the network's weights: a checkpoint may be used with other values of these.
    NON_ARCH_FIELDS = ("name", "voxel_size", "sample_steps", "batch_size", "lr", "weight_decay", "lr_schedule",
                       "lr_min_ratio", "warmup_steps", "grad_clip", "dropout", "clip_path", "augment_keep_min",
                       "ema_power", "ema_max_decay")


# The paper (Experiments): 2048 points per cloud, PVCNN encoders with 64-d output, CLIP -> 32, 32-d time and mask
# embeddings (163-d generator input per point), raw xyz + SO(3) augmentation, 1000 Euler steps.  Batch 8 instead of
# the authors' 1 (their GPU code ran one example per step); lr 1e-4 as in the paper's text.
PAPER = ImagineConfig(
    name="paper",
    num_points=2048,
    encoder="pvcnn",
    encoder_frame="none",
    encoder_channels=(64, 128, 256),
    encoder_resolutions=(32, 16, 16),
    encoder_global=512,
    generator="pvcnn",
    gen_channels=(256, 256, 256, 256),
    gen_resolutions=(32, 16, 8, 16),
    sample_steps=1000,
    batch_size=8,
    lr=1e-4,
    lr_schedule="cosine",
    warmup_steps=500,
)

# This 2-core CPU: rotation invariance by construction (PCA frame), the place target in the placement's frame (chosen
# on the validation proxy, docs/model_selection.md), small PointNet encoders and an MLP-with-global-
# context generator, 512 points per cloud, few Euler steps (rectified flow: 20 are as good as 1000 here; see the
# benchmark in ms_imagine.policy.bench).
CPU = ImagineConfig(
    name="cpu",
    num_points=256,
    dense_frames=True,
    place_frame="placement",
    encoder="pointnet",
    encoder_frame="pca",
    encoder_channels=(64, 128),
    encoder_resolutions=(16, 8),
    encoder_global=128,
    generator="pointnet",
    gen_channels=(128, 128, 128),
    gen_resolutions=(16, 8, 16),
    dropout=0.0,
    sample_steps=20,
    batch_size=16,
    lr=1e-3,
    weight_decay=1e-4,
    lr_schedule="cosine",
    warmup_steps=100,
)

CONFIGS: dict[str, ImagineConfig] = {"paper": PAPER, "cpu": CPU}


def get_config(name: str, **overrides: Any) -> ImagineConfig:
    """A named preset ("paper" or "cpu"), optionally with some fields replaced."""
    if name not in CONFIGS:
        raise ValueError(f"unknown config {name!r}; choose one of {sorted(CONFIGS)}")
    return CONFIGS[name].replace(**overrides) if overrides else CONFIGS[name]
