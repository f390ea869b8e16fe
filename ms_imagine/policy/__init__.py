"""Imagination Policy (Huang et al., CoRL 2024) in pure PyTorch.

Modules: config (ImagineConfig, presets "paper" / "cpu"), frames (canonical PCA frames), pvcnn, encoders,
language, generator, model (flow loss + Euler sampler), actions (Kabsch fits -> world poses), checkpoint,
policy (what the evaluation loop calls), train (the training entry point).
"""

from .actions import fit_parts, pick_pose_world, place_motion_world, place_tcp_world
from .checkpoint import CheckpointError, load_checkpoint, model_from_checkpoint, save_checkpoint
from .config import CONFIGS, ConfigMismatchError, ImagineConfig, get_config
from .language import ClipUnavailableError
from .model import ImaginationModel
from .policy import Imagination, Policy

__all__ = [
    "ImagineConfig", "CONFIGS", "get_config", "ConfigMismatchError",
    "ImaginationModel", "Policy", "Imagination",
    "save_checkpoint", "load_checkpoint", "model_from_checkpoint", "CheckpointError", "ClipUnavailableError",
    "fit_parts", "pick_pose_world", "place_motion_world", "place_tcp_world",
]
