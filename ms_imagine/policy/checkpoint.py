"""Checkpoints: weights + config + a summary of the training data, loadable with torch.load(weights_only=True).

Layout (tensors and primitive containers only):
    format "ms-imagine-policy", version, kind ("pick" | "place"), config (ImagineConfig.to_dict()),
    model (state_dict), step, data_summary (files, env ids, instructions, sample counts),
    gripper (pick only: {"points": (n, 6), "hold": (n, 3)} the canonical gripper cloud and its held positions),
    tcp_in_gripper ((4, 4) the TCP pose in the canonical gripper frame), templates (config frame_source "template":
    FrameTemplates.to_dict(), the clouds the frames are registered to), and for resuming: optimizer, rng, extra.
Writes are atomic (temporary file, then os.replace).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from .config import ConfigMismatchError, ImagineConfig
from .model import ImaginationModel, make_model
from .pose import PoseModel

__all__ = ["FORMAT", "VERSION", "CheckpointError", "save_checkpoint", "load_checkpoint", "model_from_checkpoint",
           "check_config", "resolve_checkpoint"]

FORMAT = "ms-imagine-policy"
VERSION = 1


class CheckpointError(ValueError):
    """A file is not a readable ms-imagine policy checkpoint (the message names it)."""


def _unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if hasattr(model, "module") else model


def save_checkpoint(path: str | os.PathLike, model: torch.nn.Module, *, step: int, data_summary: dict,
                    gripper: dict | None = None, tcp_in_gripper: torch.Tensor | None = None,
                    templates: dict | None = None, optimizer: torch.optim.Optimizer | None = None, rng: dict | None = None,
                    extra: dict | None = None) -> Path:
    """Atomically write a checkpoint of `model` (an ImaginationModel or a PoseModel, or DDP around one)."""
    m = _unwrap(model)
    if not isinstance(m, (ImaginationModel, PoseModel)):
        raise TypeError(f"save_checkpoint needs an ImaginationModel or a PoseModel; got {type(m).__name__}")
    ckpt: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "kind": m.kind,
        "config": m.cfg.to_dict(),
        "model": {k: v.detach().cpu() for k, v in m.state_dict().items()},
        "step": int(step),
        "data_summary": data_summary,
        "gripper": gripper,
        "tcp_in_gripper": (torch.eye(4, dtype=torch.float64) if tcp_in_gripper is None
                           else torch.as_tensor(tcp_in_gripper, dtype=torch.float64)),
        "templates": templates,
    }
    if optimizer is not None:
        ckpt["optimizer"] = optimizer.state_dict()
    if rng is not None:
        ckpt["rng"] = rng
    if extra is not None:
        ckpt["extra"] = extra
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        torch.save(ckpt, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A checkpoint file, or a training output folder (its model.pt, else checkpoint.pt)."""
    p = Path(path)
    if p.is_dir():
        for name in ("model.pt", "checkpoint.pt"):
            if (p / name).is_file():
                return p / name
        raise FileNotFoundError(f"no model.pt or checkpoint.pt in {p}")
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    return p


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """torch.load(..., weights_only=True) plus format checks."""
    p = resolve_checkpoint(path)
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # unpickling errors come in many types
        # (in our own words: PyTorch's message advises weights_only=False, which would run arbitrary code)
        raise CheckpointError(f"{p}: not a loadable checkpoint (a torch file of tensors and plain data; "
                              f"torch.load raised {type(e).__name__})") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not an ms-imagine policy checkpoint (format={ckpt.get('format') if isinstance(ckpt, dict) else None!r})")
    if ckpt.get("version") != VERSION:
        raise CheckpointError(f"{p}: checkpoint version {ckpt.get('version')} is not supported (expected {VERSION})")
    for key in ("kind", "config", "model"):
        if key not in ckpt:
            raise CheckpointError(f"{p}: checkpoint lacks {key!r}")
    ckpt["path"] = str(p)
    return ckpt


def check_config(saved: ImagineConfig, expected: ImagineConfig, where: str = "checkpoint",
                 ignore: tuple[str, ...] = ImagineConfig.NON_ARCH_FIELDS) -> None:
    """Raise ConfigMismatchError listing every architecture field where `saved` and `expected` differ."""
    diff = saved.diff(expected, ignore=ignore)
    if diff:
        lines = ", ".join(f"{k}: saved {a!r} vs requested {b!r}" for k, (a, b) in sorted(diff.items()))
        raise ConfigMismatchError(
            f"{where} was trained with config {saved.name!r}, which differs from the requested {expected.name!r} in "
            f"{lines}")


def model_from_checkpoint(ckpt: dict | str | os.PathLike, expected_config: ImagineConfig | None = None,
                          kind: str | None = None, map_location: str | torch.device = "cpu",
                          config_overrides: dict | None = None) -> ImaginationModel | PoseModel:
    """Build the model a checkpoint describes and load its weights.

    expected_config / kind: raise ConfigMismatchError / ValueError when the checkpoint does not match them.
    config_overrides: non-architecture fields to change (e.g. {"clip_path": ...} or {"sample_steps": 20}).
    """
    if not isinstance(ckpt, dict):
        ckpt = load_checkpoint(ckpt, map_location)
    where = ckpt.get("path", "checkpoint")
    try:
        cfg = ImagineConfig.from_dict(dict(ckpt["config"]))
    except (ValueError, TypeError) as e:
        raise ConfigMismatchError(f"{where}: its config is not valid here ({e})") from e
    if config_overrides:
        bad = sorted(set(config_overrides) - set(ImagineConfig.NON_ARCH_FIELDS))
        if bad:
            raise ValueError(f"config_overrides may only change non-architecture fields; got {bad}")
        cfg = cfg.replace(**config_overrides)
    if expected_config is not None:
        check_config(cfg, expected_config, where)
    if kind is not None and ckpt["kind"] != kind:
        raise ValueError(f"{where} is a {ckpt['kind']!r} model; a {kind!r} model was asked for")
    model = make_model(cfg, ckpt["kind"])
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise ConfigMismatchError(f"{where}: weights do not fit its config {cfg.name!r} ({e})") from e
    if cfg.frame_source == "template":
        from ms_imagine.template_frames import FrameTemplates

        if not ckpt.get("templates"):
            raise CheckpointError(f"{where}: its config registers frames to templates, and it has none")
        model.frame_templates = FrameTemplates.from_dict(ckpt["templates"])
    return model.to(map_location).eval()
