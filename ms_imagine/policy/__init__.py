"""Imagination Policy (Huang et al., CoRL 2024) in pure PyTorch.

Modules: config (ImagineConfig, presets "paper" / "cpu"), frames (canonical PCA frames), pvcnn, encoders,
language, generator, model (flow loss + Euler sampler), actions (Kabsch fits -> world poses), checkpoint,
policy (what the evaluation loop calls), match (the training-free registration baseline), train (the training entry
point).

The names below load their module on first use, so ``ms-imagine train --help`` does not wait for torch.
"""

import importlib

_EXPORTS = {
    "ImagineConfig": "config", "CONFIGS": "config", "get_config": "config", "ConfigMismatchError": "config",
    "ImaginationModel": "model", "Policy": "policy", "Imagination": "policy", "MatchPolicy": "match",
    "save_checkpoint": "checkpoint", "load_checkpoint": "checkpoint", "model_from_checkpoint": "checkpoint",
    "CheckpointError": "checkpoint", "ClipUnavailableError": "language",
    "fit_parts": "actions", "pick_pose_world": "actions", "place_motion_world": "actions", "place_tcp_world": "actions",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
