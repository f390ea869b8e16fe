"""Train an Imagination Policy picker or placer.

    python -m ms_imagine.policy.train --data F.h5 [--data G.h5 ...] --kind pick --config cpu --steps 3000 --out DIR
    torchrun --nproc-per-node K -m ms_imagine.policy.train ...        # data-parallel (DDP), same flags

Every step draws a fresh uniform SO(3) rotation of each input cloud (the Dataset), a batch of samples (with
replacement), noise and times; AdamW with linear warm-up and the config's schedule.  DIR/checkpoint.pt (weights,
optimizer, RNG: for --resume) is written atomically every --checkpoint-every steps and at the end, and DIR/model.pt
(weights, config and data summary only: what Policy and evaluation load) at the end; DIR/metrics.jsonl gets a line
(step, loss, lr, step time) every 10 steps. Ctrl-C saves the steps done (resume with --resume) and exits 130.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Sequence
from typing import Annotated, Literal

import tyro

from ms_imagine.usage import UsageError, at_least, input_files, not_an_input, output_dir, seed_range, torch_device

__all__ = ["Args", "collate", "config_or_usage_error", "lr_at", "main", "parse_set"]


@dataclass
class Args:
    data: Annotated[list[Path], tyro.conf.UseAppendAction]
    """Training-set h5 file(s) (the demos converter's format); repeat --data for several (multi-task)."""
    kind: Literal["pick", "place"] = "pick"
    """Which model: the picker ("pick" samples) or the placer ("preplace" + "place" samples)."""
    samples: list[Literal["pick", "preplace", "place"]] | None = None
    """Train on these sample kinds instead of the kind's own (e.g. --kind place --samples pick: pair generation of
    the pick samples, the pick-part ablation's "place" row)."""
    config: Literal["cpu", "paper"] = "cpu"
    """Model preset: "cpu" (small, rotation-invariant by construction) or "paper" (PVCNN, 2048 points)."""
    steps: int = 3000
    """Total optimisation steps, and the length of the learning-rate schedule (a resumed run continues up to this
    number on its original schedule)."""
    out: Path = Path("runs/imagine")
    """Output folder for checkpoint.pt and model.pt."""
    resume: bool = False
    """Continue from OUT/checkpoint.pt (its config must match --config)."""
    seed: int = 0
    """Seed of torch's RNG (batches, rotations, noise, times, initial weights)."""
    batch_size: int | None = None
    """Samples per step per process (default: the config's)."""
    lr: float | None = None
    """Peak learning rate (default: the config's)."""
    num_points: int | None = None
    """Points per cloud (default: the config's)."""
    checkpoint_every: int = 500
    """Steps between checkpoints."""
    max_minutes: float | None = None
    """Stop early (with a checkpoint) after this much wall time."""
    num_workers: int = 0
    """DataLoader worker processes (0: load in the training process)."""
    device: str = "auto"
    """"auto" (cuda when present), "cpu" or "cuda"."""
    threads: int | None = None
    """torch CPU threads (default: torch's choice)."""
    clip_path: str | None = None
    """Use the CLIP ViT-B/32 text encoder from this local path instead of the built-in hashed one."""
    predicts: Literal["points", "pose"] | None = None
    """Override what the model generates: "points" (the Imagination Policy) or "pose" (the direct relative-pose
    baseline, RPDiff-style: loaded by `ms-imagine eval --policy pose`)."""
    encoder_frame: Literal["none", "pca", "vn"] | None = None
    """Override the config's encoder input frame (ablation: "none" = raw xyz + SO(3) augmentation only, the place
    target in the world frame: the paper's recipe; "vn": a learned equivariant frame, ImagineConfig.encoder_frame)."""
    set: tuple[str, ...] = ()
    """Other config fields as KEY=VALUE (VALUE in JSON), e.g. --set gen_channels=[256,256,256] dropout=0.1."""
    quiet: bool = False
    """No progress bar."""


def lr_at(cfg, step: int, total: int, base_lr: float) -> float:
    """Learning rate at `step` (0-based) of a run of `total` steps: linear warm-up, then the config's schedule."""
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return base_lr * (step + 1) / cfg.warmup_steps
    if cfg.lr_schedule == "constant":
        return base_lr
    if cfg.lr_schedule == "exponential":
        return base_lr * 0.998 ** (step // 100)
    span = max(total - cfg.warmup_steps, 1)
    frac = min(max(step - cfg.warmup_steps, 0) / span, 1.0)
    lo = base_lr * cfg.lr_min_ratio
    return lo + 0.5 * (base_lr - lo) * (1 + math.cos(math.pi * frac))


def collate(items: list[dict]) -> dict:
    import torch

    out = {k: torch.stack([it[k] for it in items]) for k in ("pa", "pb", "target", "rot_a", "rot_b", "frame_a",
                                                               "frame_b")}
    out["text"] = [it["text"] for it in items]
    out["kind"] = [it["kind"] for it in items]
    out["index"] = torch.tensor([it["index"] for it in items])
    return out


def parse_set(items: Sequence[str]) -> dict:
    """`--set KEY=VALUE ...` -> config overrides (VALUE read as JSON, else as a bare string); a KEY that is no config
    field is a usage error."""
    from .config import ImagineConfig

    overrides = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise UsageError(f"--set {item!r}: expected KEY=VALUE")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value  # a bare string
    unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(ImagineConfig)})
    if unknown:
        raise UsageError(f"--set: unknown config fields {unknown}")
    return overrides


def config_or_usage_error(name: str, overrides: dict):
    """The preset ``name`` with ``overrides``; an invalid value is a usage error (one line)."""
    from .config import get_config

    try:
        return get_config(name, **overrides)
    except (ValueError, TypeError) as e:
        raise UsageError(f"--set / --config: {e}") from None


def training_dataset(cfg, data, kind: str, sample_kinds=None):
    """The augmented Dataset a model of config ``cfg`` trains on (pick or place samples of the ``data`` files)."""
    from ms_imagine.dataset import ImagineDataset

    return ImagineDataset(data, kind, cfg.num_points, cfg.voxel_size, augment=True,
                          center_place_target=cfg.center_place_target, sample_kinds=sample_kinds,
                          rotate_a=not (kind == "pick" and cfg.pick_gripper_canonical),
                          keep_min=cfg.augment_keep_min, place_frame=cfg.place_frame, frame_flips=cfg.frame_flips,
                          placement_pca=cfg.encoder_frame == "pca")


def _dist_env() -> tuple[int, int, int] | None:
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), int(os.environ.get("LOCAL_RANK", 0))
    return None


OUTPUTS = ("checkpoint.pt", "model.pt", "metrics.jsonl")  # what a training writes into --out


def _check(args: Args) -> None:
    """Every user mistake that can be seen before the data is read."""
    for flag, value, low in (("--steps", args.steps, 1), ("--batch-size", args.batch_size, 1),
                             ("--num-points", args.num_points, 16), ("--checkpoint-every", args.checkpoint_every, 1),
                             ("--max-minutes", args.max_minutes, 1e-6), ("--num-workers", args.num_workers, 0),
                             ("--threads", args.threads, 1), ("--lr", args.lr, 1e-12)):
        at_least(flag, value, low)
    seed_range("--seed", args.seed, count=int(os.environ.get("WORLD_SIZE", 1)))  # rank r trains with seed + r
    torch_device("--device", args.device)
    data = input_files("--data", args.data)
    out = Path(args.out)
    for name in OUTPUTS:
        not_an_input("--out", out / name, data)
    if (out / "checkpoint.pt").exists() and not args.resume:
        raise UsageError(f"--out {args.out} already holds a checkpoint.pt; pass --resume to continue it or choose "
                         f"another --out")
    output_dir("--out", out)


def main(args: Args) -> dict:
    """Train; returns {"checkpoint", "model", "step", "loss", "seconds", "step_seconds"}."""
    import torch
    from torch.utils.data import DataLoader, RandomSampler
    from tqdm import tqdm

    from ms_imagine.dataset import TrainingSetError

    from .checkpoint import CheckpointError, check_config, load_checkpoint, save_checkpoint
    from .config import ConfigMismatchError, ImagineConfig
    from .model import make_model
    from .policy import auto_device

    _check(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    dist = _dist_env()
    rank, world, local_rank = dist if dist else (0, 1, 0)
    device = auto_device(args.device)
    if dist:
        import torch.distributed as tdist

        if device.type == "cuda":
            device = torch.device("cuda", local_rank)
            torch.cuda.set_device(device)
        tdist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    is_main = rank == 0

    overrides = {}
    if args.batch_size is not None:
        overrides["batch_size"] = args.batch_size
    if args.lr is not None:
        overrides["lr"] = args.lr
    if args.num_points is not None:
        overrides["num_points"] = args.num_points
    if args.clip_path is not None:
        overrides.update(language="clip", clip_path=args.clip_path)
    if args.predicts is not None:
        overrides["predicts"] = args.predicts
    if args.encoder_frame is not None:
        overrides["encoder_frame"] = args.encoder_frame
        if args.encoder_frame == "none":  # raw xyz: no PCA frames to compute or to express the place target in
            overrides.update(dense_frames=False, place_frame="world")
        elif args.encoder_frame == "vn":  # a learned frame: no PCA frames to compute
            overrides.update(dense_frames=False, frame_flips=False, encoder_align=False)
    overrides.update(parse_set(args.set))
    cfg = config_or_usage_error(args.config, overrides)

    out = Path(args.out)
    ckpt_path, model_path = out / "checkpoint.pt", out / "model.pt"
    resume = None
    if args.resume and ckpt_path.is_file():
        try:
            resume = load_checkpoint(ckpt_path)
            saved = ImagineConfig.from_dict(dict(resume["config"]))
            check_config(saved, cfg, str(ckpt_path))  # the architecture must match; optimisation settings may change
        except (CheckpointError, ConfigMismatchError) as e:
            raise UsageError(f"--resume: {e}") from None
        changed = saved.diff(cfg, ignore=("name",))
        if changed and is_main:
            tqdm.write(f"resuming with changed settings: {changed}")
        if resume["kind"] != args.kind:
            raise UsageError(f"--resume: {ckpt_path} is a {resume['kind']!r} run; --kind {args.kind} was given")
        done = int(resume["step"])
        if done > args.steps:
            raise UsageError(f"--steps {args.steps}: {ckpt_path} is already at step {done}; pass a larger --steps "
                             f"to train on")
        if done == args.steps and model_path.is_file():  # a finished stage of a resumable schedule: change nothing
            if is_main:
                tqdm.write(f"{model_path} is already at step {done} (--steps {args.steps}): nothing to do")
            return {"checkpoint": str(ckpt_path), "model": str(model_path), "step": done,
                    "loss": (resume.get("extra") or {}).get("loss"), "seconds": 0.0, "step_seconds": 0.0}
    elif args.resume and is_main:
        tqdm.write(f"--resume: no {ckpt_path} yet; starting from scratch")

    torch.manual_seed(args.seed + rank)
    try:
        dataset = training_dataset(cfg, args.data, args.kind, args.samples)
    except (TrainingSetError, FileNotFoundError) as e:  # not a training set, or no samples of this --kind
        raise UsageError(f"--data: {e}") from None
    summary = dataset.summary()
    gripper, tcp_in_gripper = None, None
    if args.kind == "pick":
        g_points, g_hold = dataset.gripper()
        gripper = {"points": torch.from_numpy(g_points), "hold": torch.from_numpy(g_hold)}
        tcp_in_gripper = dataset.tcp_in_gripper()

    model = make_model(cfg, args.kind).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, schedule = 0, args.steps  # the schedule's length: a resumed run keeps the original one
    if resume is not None:
        model.load_state_dict(resume["model"])
        if "optimizer" in resume:
            opt.load_state_dict(resume["optimizer"])
        step = int(resume["step"])
        schedule = int((resume.get("extra") or {}).get("schedule_steps") or args.steps)
        if schedule != args.steps and is_main:
            tqdm.write(f"--resume: the learning-rate schedule stays the original run's ({schedule} steps); "
                       f"training stops at --steps {args.steps}")
        rng = resume.get("rng") or {}
        if f"cpu_{rank}" in rng:
            torch.set_rng_state(rng[f"cpu_{rank}"])
        else:  # a rank whose state was not saved: a stream of its own, not the one it began the run with
            torch.manual_seed(args.seed + rank + step * world)
        if resume.get("data_summary", {}).get("files") != summary["files"] and is_main:
            tqdm.write(f"warning: resuming with other data files than {ckpt_path} was trained on")
    train_model: torch.nn.Module = model
    if dist:
        from torch.nn.parallel import DistributedDataParallel as DDP

        train_model = DDP(model, device_ids=[device.index] if device.type == "cuda" else None)

    remaining = max(args.steps - step, 0)
    sampler = RandomSampler(dataset, replacement=True, num_samples=max(remaining, 1) * cfg.batch_size)
    loader = DataLoader(dataset, batch_size=cfg.batch_size, sampler=sampler, collate_fn=collate,
                        num_workers=args.num_workers, persistent_workers=args.num_workers > 0, drop_last=True)

    def rng_states(gather: bool) -> dict:
        """Each rank's RNG state, so that a resume restores every rank's stream (not rank 0's alone)."""
        if not dist or not gather:
            return {f"cpu_{rank}": torch.get_rng_state()}
        import torch.distributed as tdist

        states = [None] * world
        tdist.all_gather_object(states, torch.get_rng_state())  # a collective: every rank calls save()
        return {f"cpu_{r}": state for r, state in enumerate(states)}

    def save(final: bool = False, gather: bool = True) -> None:
        rng = rng_states(gather)
        if not is_main:
            return
        extra = {"schedule_steps": schedule,
                 "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "data"},
                 "data": [str(p) for p in args.data], "world_size": world, "loss": float(ema or 0.0)}
        save_checkpoint(ckpt_path, model, step=step, data_summary=summary, gripper=gripper,
                        tcp_in_gripper=tcp_in_gripper, optimizer=opt, rng=rng, extra=extra)
        if final:
            save_checkpoint(model_path, model, step=step, data_summary=summary, gripper=gripper,
                            tcp_in_gripper=tcp_in_gripper, extra=extra)

    bar = tqdm(total=args.steps, initial=step, dynamic_ncols=True, disable=not is_main or args.quiet,
               desc=f"train {args.kind} [{cfg.name}]")
    ema = (resume.get("extra") or {}).get("loss") if resume is not None else None  # the loss it was saved at
    t_start = time.perf_counter()
    t_steps, n_timed = 0.0, 0
    train_model.train()
    stopped_early = False
    metrics = open(out / "metrics.jsonl", "a") if is_main else None
    try:
        for batch in loader:
            if step >= args.steps:
                break
            t0 = time.perf_counter()
            lr = lr_at(cfg, step, schedule, cfg.lr)
            for group in opt.param_groups:
                group["lr"] = lr
            loss = train_model(batch["pa"].to(device), batch["pb"].to(device), batch["target"].to(device), batch["text"],
                               frames=(batch["frame_a"].to(device), batch["frame_b"].to(device)) if cfg.dense_frames else None)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            value = float(loss.detach())
            if not math.isfinite(value):
                raise FloatingPointError(f"loss became {value} at step {step}; lower --lr")
            ema = value if ema is None else 0.98 * ema + 0.02 * value
            if step > 5:  # skip warm-up iterations in the timing
                t_steps += time.perf_counter() - t0
                n_timed += 1
            bar.update(1)
            if step % 10 == 0 or step == args.steps:
                bar.set_postfix(loss=f"{ema:.4g}", lr=f"{lr:.2e}")
                if metrics is not None:
                    metrics.write(json.dumps(dict(step=step, loss=value, loss_ema=ema, lr=lr,
                                                  step_s=round(time.perf_counter() - t0, 4))) + "\n")
                    metrics.flush()
            if step % args.checkpoint_every == 0:
                save()
            if args.max_minutes is not None and time.perf_counter() - t_start > 60 * args.max_minutes:
                stopped_early = True
                break
    except KeyboardInterrupt:
        bar.close()
        save(gather=False)  # no collective here: another rank may be gone (its stream restarts from the seed)
        if is_main:
            tqdm.write(f"interrupted at step {step}: {ckpt_path} holds it; continue with --resume", file=sys.stderr)
        raise
    finally:
        if metrics is not None:
            metrics.close()
    bar.close()
    save(final=True)
    if is_main:
        if stopped_early:
            tqdm.write(f"stopped after {args.max_minutes} min at step {step}")
        tqdm.write(f"wrote {model_path} (step {step}, loss {ema:.4g}), {ckpt_path} and {out / 'metrics.jsonl'}")
    if dist:
        import torch.distributed as tdist

        tdist.destroy_process_group()
    return {"checkpoint": str(ckpt_path), "model": str(model_path), "step": step, "loss": ema,
            "seconds": time.perf_counter() - t_start, "step_seconds": t_steps / max(n_timed, 1)}


if __name__ == "__main__":
    from ms_imagine.usage import run

    sys.exit(run(Args, main))
