"""Measurements of the model on this machine: training step time, inference time per action, and the pick / place
error against the number of Euler steps on a held-out toy set (random pose, fresh surface sampling and the
inference-time voxel downsampling + resampling: the paper's pick-part protocol, on synthetic objects).

    python -m ms_imagine.policy.bench step-time --config cpu --kind pick
    python -m ms_imagine.policy.bench toy --config cpu --kind pick --train-steps 3000 --out runs/toy_pick
    python -m ms_imagine.policy.bench errors --checkpoint runs/toy_pick --steps 1000 100 20 10 5
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
import torch
import tyro

from ms_imagine.dataset import Sample, make_toy_set, read_training_set
from ms_imagine.geometry import rotation_angle_deg, transform_points

from .model import make_model
from .policy import Policy
from .train import Args as TrainArgs
from .train import collate, config_or_usage_error, parse_set, training_dataset
from .train import main as train_main

__all__ = ["pose_errors", "eval_pick", "eval_place", "step_time", "summarise"]


def summarise(values: Sequence[float]) -> dict:
    v = np.asarray(values, dtype=np.float64)
    return {"min": float(v.min()), "mean": float(v.mean()), "max": float(v.max()), "median": float(np.median(v))}


def pose_errors(T_pred: np.ndarray, T_true: np.ndarray, point: np.ndarray | None = None) -> tuple[float, float]:
    """(rotation error deg, translation error cm).  With `point` (3,), the translation error is that of the point
    moved by each transform (for a place motion: the object's centroid), else that of the translations."""
    rot = float(rotation_angle_deg(T_pred[:3, :3] @ T_true[:3, :3].T))
    if point is None:
        trans = float(np.linalg.norm(T_pred[:3, 3] - T_true[:3, 3]))
    else:
        trans = float(np.linalg.norm(transform_points(T_pred, point[None]) - transform_points(T_true, point[None])))
    return rot, trans * 100.0


def eval_pick(policy: Policy, samples: Sequence[Sample], steps: int | None = None) -> dict:
    """Grasp pose vs ground truth (the toy / converter convention: GT TCP pose = Tb^-1 when the canonical gripper
    frame is the TCP frame)."""
    rot, trans, secs = [], [], []
    for s in samples:
        pred = policy.predict_pick(s.pb, s.instruction, steps=steps)
        r, t = pose_errors(pred.pose, np.linalg.inv(s.Tb.astype(np.float64)))
        rot.append(r), trans.append(t), secs.append(pred.seconds)
    return {"rot_err_deg": summarise(rot), "trans_err_cm": summarise(trans), "seconds": summarise(secs),
            "n": len(samples)}


def eval_place(policy: Policy, samples: Sequence[Sample], steps: int | None = None) -> dict:
    """Object motion vs ground truth Ta^-1 Tb; translation error measured at the object's centroid."""
    rot, trans, secs = [], [], []
    for s in samples:
        pred = policy.predict_place(s.pa, s.pb, s.instruction, np.eye(4), stage=s.kind, steps=steps)
        gt = np.linalg.inv(s.Ta.astype(np.float64)) @ s.Tb.astype(np.float64)
        r, t = pose_errors(pred.motion, gt, point=s.pb[:, :3].astype(np.float64).mean(0))
        rot.append(r), trans.append(t), secs.append(pred.seconds)
    return {"rot_err_deg": summarise(rot), "trans_err_cm": summarise(trans), "seconds": summarise(secs),
            "n": len(samples)}


def step_time(cfg, kind: str, data: Path | Sequence[Path], steps: int = 20, warmup: int = 5, device: str = "cpu",
              autocast: str = "none", profile_rows: int = 0) -> dict:
    """Wall time of one optimisation step of a ``kind`` model with config ``cfg`` on the training set(s) ``data``
    (data loading excluded and measured separately).  autocast "bf16": forward and loss under CPU bfloat16 autocast.
    profile_rows > 0: also the torch.profiler table of the timed steps (operators by self CPU time), as text."""
    from contextlib import nullcontext

    ds = training_dataset(cfg, data, kind)
    model = make_model(cfg, kind).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
    cast = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if autocast == "bf16" else nullcontext
    t_step, t_data = [], []
    prof = None
    for i in range(warmup + steps):
        if i == warmup and profile_rows > 0:
            prof = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU])
            prof.__enter__()
        t0 = time.perf_counter()
        b = collate([ds[(i * cfg.batch_size + j) % len(ds)] for j in range(cfg.batch_size)])
        t1 = time.perf_counter()
        with cast():
            loss = model(b["pa"].to(device), b["pb"].to(device), b["target"].to(device), b["text"],
                         frames=(b["frame_a"].to(device), b["frame_b"].to(device)) if cfg.dense_frames else None)
        opt.zero_grad()
        loss.float().backward()
        opt.step()
        if device != "cpu":
            torch.cuda.synchronize()
        t2 = time.perf_counter()
        if i >= warmup:
            t_data.append(t1 - t0)
            t_step.append(t2 - t1)
    out = {"config": cfg.name, "kind": kind, "predicts": cfg.predicts, "batch_size": cfg.batch_size,
           "num_points": cfg.num_points, "params": sum(p.numel() for p in model.parameters()),
           "step_s": summarise(t_step), "data_s": summarise(t_data), "threads": torch.get_num_threads(),
           "device": device, "autocast": autocast}
    if prof is not None:
        prof.__exit__(None, None, None)
        out["profile"] = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=profile_rows)
    return out


@dataclass
class Args:
    mode: tyro.conf.Positional[Literal["step-time", "toy", "errors"]]
    """step-time: training step time; toy: make a toy set, train, evaluate; errors: evaluate a checkpoint on a
    held-out toy set at each --steps (errors and time per action)."""
    config: Literal["cpu", "paper"] = "cpu"
    """Model preset (step-time, toy)."""
    kind: Literal["pick", "place"] = "pick"
    """Which model."""
    checkpoint: Path | None = None
    """Checkpoint (file or training folder) for errors."""
    out: Path = Path("runs/toy")
    """Training output folder (toy)."""
    train_steps: int = 3000
    """Training steps (toy)."""
    max_minutes: float | None = None
    """Training time cap (toy)."""
    samples_per_task: int = 16
    """Training samples per (object, grasp) or (pair, kind) in the toy set."""
    eval_samples: int = 100
    """Held-out toy samples evaluated (the paper's protocol: 100 runs)."""
    steps: list[int] = field(default_factory=lambda: [1000, 100, 20, 10, 5])
    """Euler step counts to evaluate."""
    noise: float = 0.0
    """Gaussian noise (m) on the toy clouds."""
    threads: int | None = None
    """torch CPU threads."""
    device: str = "cpu"
    """Device for step-time / evaluation."""
    seed: int = 0
    """Training seed."""
    encoder_frame: Literal["none", "pca"] | None = None
    """Override the config's encoder input frame (toy): "none" = plain SO(3) augmentation, "pca" = invariant."""
    set: tuple[str, ...] = ()
    """Other config fields as KEY=VALUE (toy; see the training entry point)."""
    batch_size: int | None = None
    """Batch size for step-time (default: the config's)."""
    timing_steps: int = 20
    """Timed optimisation steps (step-time; after 5 warm-up steps, or 1 when --timing-steps < 5)."""
    data: Path | None = None
    """step-time: a training set (`ms-imagine demos convert`) to time on (default: a small synthetic toy set)."""
    predicts: Literal["points", "pose"] | None = None
    """step-time: time the direct relative-pose model instead of the imagination model ("pose")."""
    autocast: Literal["none", "bf16"] = "none"
    """step-time: run the forward pass under CPU bfloat16 autocast."""
    profile: int = 0
    """step-time: print torch.profiler's table of the timed steps, this many operators (by self CPU time)."""
    json_out: Path | None = None
    """Write the results here as JSON."""


def _eval_set(kind: str, n: int, noise: float, seed: int = 12345) -> list[Sample]:
    kinds = ("pick",) if kind == "pick" else ("preplace", "place")
    per = max(1, -(-n // (6 if kind == "pick" else 3 * len(kinds))))
    with tempfile.TemporaryDirectory() as d:
        p = make_toy_set(Path(d) / "eval.h5", samples_per_task=per, kinds=kinds, noise=noise, seed=seed)
        samples, _ = read_training_set(p)
    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(samples))[:n]
    return [samples[i] for i in sorted(idx)]


def _errors(args: Args, checkpoint: Path) -> dict:
    kw = {"pick": checkpoint} if args.kind == "pick" else {"place": checkpoint}
    policy = Policy.from_checkpoints(**kw, device=args.device, seed=0)
    samples = _eval_set(args.kind, args.eval_samples, args.noise)
    out = {}
    for st in args.steps:
        policy.generator.manual_seed(0)
        fn = eval_pick if args.kind == "pick" else eval_place
        r = fn(policy, samples, steps=st)
        out[str(st)] = r
        print(f"steps {st:5d}: rot err deg min/mean/max {r['rot_err_deg']['min']:.2f} / {r['rot_err_deg']['mean']:.2f}"
              f" / {r['rot_err_deg']['max']:.2f}   trans err cm {r['trans_err_cm']['min']:.2f} / "
              f"{r['trans_err_cm']['mean']:.2f} / {r['trans_err_cm']['max']:.2f}   "
              f"{r['seconds']['mean'] * 1000:.1f} ms per action", flush=True)
    return out


def main(args: Args) -> dict:
    if args.threads:
        torch.set_num_threads(args.threads)
    result: dict = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}}
    if args.mode == "step-time":
        overrides = parse_set(args.set)
        if args.batch_size:
            overrides["batch_size"] = args.batch_size
        if args.predicts:
            overrides["predicts"] = args.predicts
        cfg = config_or_usage_error(args.config, overrides)
        with tempfile.TemporaryDirectory() as d:
            kinds = ("pick",) if args.kind == "pick" else ("preplace", "place")
            data = args.data or make_toy_set(Path(d) / "toy.h5", samples_per_task=2, kinds=kinds)
            r = step_time(cfg, args.kind, data, steps=args.timing_steps, warmup=5 if args.timing_steps >= 5 else 1,
                          device=args.device, autocast=args.autocast, profile_rows=args.profile)
        if "profile" in r:
            print(r["profile"])
        print(f"{args.config} {args.kind} ({r['predicts']}): {r['params'] / 1e6:.2f} M params, batch "
              f"{r['batch_size']} x {r['num_points']} points per cloud: step {r['step_s']['mean'] * 1000:.0f} ms "
              f"(median {r['step_s']['median'] * 1000:.0f}), data {r['data_s']['mean'] * 1000:.0f} ms, "
              f"{r['threads']} threads, {r['device']}, autocast {r['autocast']}")
        result["step_time"] = r
    elif args.mode == "toy":
        kinds = ("pick",) if args.kind == "pick" else ("preplace", "place")
        args.out.mkdir(parents=True, exist_ok=True)
        data = make_toy_set(args.out / "toy_train.h5", samples_per_task=args.samples_per_task, kinds=kinds,
                            noise=args.noise, seed=args.seed)
        t = train_main(TrainArgs(data=[data], kind=args.kind, config=args.config, steps=args.train_steps,
                                 out=args.out, seed=args.seed, max_minutes=args.max_minutes, resume=True,
                                 threads=args.threads, encoder_frame=args.encoder_frame,
                                 set=args.set))
        print(f"trained {t['step']} steps in {t['seconds']:.0f} s ({t['step_seconds'] * 1000:.0f} ms/step), "
              f"loss {t['loss']:.4g}")
        result["train"] = t
        result["errors"] = _errors(args, Path(t["model"]))
    else:
        if args.checkpoint is None:
            raise SystemExit("--checkpoint is required for errors")
        result["errors"] = _errors(args, args.checkpoint)
    if args.json_out:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(json.dumps(result, indent=2, default=str))
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
