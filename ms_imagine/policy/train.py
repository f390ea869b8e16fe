"""Train an Imagination Policy picker or placer.

    python -m ms_imagine.policy.train --data F.h5 [--data G.h5 ...] --kind pick --config cpu --steps 3000 --out DIR
    torchrun --nproc-per-node K -m ms_imagine.policy.train ...        # data-parallel (DDP), same flags

Every step draws a fresh uniform SO(3) rotation of each input cloud (the Dataset), a batch of samples (with
replacement), noise and times; AdamW with linear warm-up and the config's schedule.  DIR/checkpoint.pt (weights,
optimizer, RNG: for --resume) is written atomically every --checkpoint-every steps and at the end, and DIR/model.pt
(weights, config and data summary only: what Policy and evaluation load) at the end; DIR/metrics.jsonl gets a line
(step, loss, lr, step time) every 10 steps, and with --val-data the flow loss on held-out samples every --val-every
steps. With the config's ema_power > 0, an exponential moving average of the weights is kept (the warm-up decay of
diffusion policy's EMAModel, through torch.optim.swa_utils.AveragedModel): model.pt holds it, so evaluation uses
it. Ctrl-C saves the steps done (resume with --resume) and exits 130.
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

from ms_imagine.usage import (UsageError, at_least, file_key, input_files, not_an_input, output_dir, seed_range,
                              torch_device)

__all__ = ["Args", "Trainer", "collate", "config_or_usage_error", "ema_decay", "lr_at", "main", "parse_set"]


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
    """Other config fields as KEY=VALUE (VALUE in JSON), e.g. --set gen_channels=[256,256,256] dropout=0.1 or
    --set ema_power=0.6667 (a moving average of the weights)."""
    val_data: Annotated[list[Path], tyro.conf.UseAppendAction] = dataclasses.field(default_factory=list)
    """Held-out training-set file(s) (not trained on): their flow loss goes to metrics.jsonl every --val-every steps
    (val_loss; val_loss_ema for the averaged weights)."""
    val_every: int = 500
    """Steps between validation losses (with --val-data)."""
    val_batches: int = 8
    """Batches of held-out samples per validation loss (the same draws every time: a fixed seed)."""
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


def ema_decay(cfg, updates: int) -> float:
    """The moving average's decay after ``updates`` updates: 1 - (1 + updates)^-ema_power, at most ema_max_decay (the
    warm-up of diffusion policy's EMAModel: early weights are forgotten fast, late ones slowly)."""
    return min(cfg.ema_max_decay, 1.0 - (1.0 + updates) ** -cfg.ema_power)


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
                             ("--val-every", args.val_every, 1), ("--val-batches", args.val_batches, 1),
                             ("--num-points", args.num_points, 16), ("--checkpoint-every", args.checkpoint_every, 1),
                             ("--max-minutes", args.max_minutes, 1e-6), ("--num-workers", args.num_workers, 0),
                             ("--threads", args.threads, 1), ("--lr", args.lr, 1e-12)):
        at_least(flag, value, low)
    seed_range("--seed", args.seed, count=int(os.environ.get("WORLD_SIZE", 1)))  # rank r trains with seed + r
    torch_device("--device", args.device)
    data = input_files("--data", args.data)
    held_out = input_files("--val-data", args.val_data, required=False)
    overlap = {file_key(p) for p in data} & {file_key(p) for p in held_out}
    if overlap:
        raise UsageError("--val-data: a file given as --data too; validation needs samples not trained on")
    out = Path(args.out)
    for name in OUTPUTS:
        not_an_input("--out", out / name, [*data, *held_out])
    if (out / "checkpoint.pt").exists() and not args.resume:
        raise UsageError(f"--out {args.out} already holds a checkpoint.pt; pass --resume to continue it or choose "
                         f"another --out")
    output_dir("--out", out)


class Trainer:
    """One training run, step by step: ``Trainer(args).run()`` is ``ms-imagine train``."""

    def __init__(self, args: Args):
        _check(args)  # (before torch is imported: a mistake is answered in a second)
        import torch

        from .policy import auto_device

        if args.threads:
            torch.set_num_threads(args.threads)
        self.args = args
        dist = _dist_env()
        self.dist = dist is not None
        self.rank, self.world, local_rank = dist if dist else (0, 1, 0)
        self.is_main = self.rank == 0
        self.device = auto_device(args.device)
        if self.dist:
            import torch.distributed as tdist

            if self.device.type == "cuda":
                self.device = torch.device("cuda", local_rank)
                torch.cuda.set_device(self.device)
            tdist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        self.cfg = config_or_usage_error(args.config, self._overrides())
        self.out = Path(args.out)
        self.ckpt_path, self.model_path = self.out / "checkpoint.pt", self.out / "model.pt"
        self.resume = self._resumed()
        self.step, self.loss_ema = 0, None

    # --- set-up ---------------------------------------------------------------------------------------------------
    def _overrides(self) -> dict:
        """The config fields the flags change."""
        args, overrides = self.args, {}
        for name, value in (("batch_size", args.batch_size), ("lr", args.lr), ("num_points", args.num_points),
                            ("predicts", args.predicts), ("encoder_frame", args.encoder_frame)):
            if value is not None:
                overrides[name] = value
        if args.clip_path is not None:
            overrides.update(language="clip", clip_path=args.clip_path)
        if args.encoder_frame == "none":  # raw xyz: no PCA frames to compute or to express the place target in
            overrides.update(dense_frames=False, place_frame="world")
        elif args.encoder_frame == "vn":  # a learned frame: no PCA frames to compute
            overrides.update(dense_frames=False, frame_flips=False, encoder_align=False)
        overrides.update(parse_set(args.set))
        return overrides

    def _resumed(self) -> dict | None:
        """The checkpoint to continue (--resume), checked against the flags; None to start afresh."""
        from tqdm import tqdm

        from .checkpoint import CheckpointError, check_config, load_checkpoint
        from .config import ConfigMismatchError, ImagineConfig

        args = self.args
        if not args.resume:
            return None
        if not self.ckpt_path.is_file():
            if self.is_main:
                tqdm.write(f"--resume: no {self.ckpt_path} yet; starting from scratch")
            return None
        try:
            resume = load_checkpoint(self.ckpt_path)
            saved = ImagineConfig.from_dict(dict(resume["config"]))
            check_config(saved, self.cfg, str(self.ckpt_path))  # the architecture must match; settings may change
        except (CheckpointError, ConfigMismatchError) as e:
            raise UsageError(f"--resume: {e}") from None
        changed = saved.diff(self.cfg, ignore=("name",))
        if changed and self.is_main:
            tqdm.write(f"resuming with changed settings: {changed}")
        if resume["kind"] != args.kind:
            raise UsageError(f"--resume: {self.ckpt_path} is a {resume['kind']!r} run; --kind {args.kind} was given")
        if int(resume["step"]) > args.steps:
            raise UsageError(f"--steps {args.steps}: {self.ckpt_path} is already at step {resume['step']}; pass a "
                             f"larger --steps to train on")
        return resume

    @property
    def finished(self) -> bool:
        """A resumed run already at --steps with its model.pt: a finished stage of a resumable schedule."""
        return (self.resume is not None and int(self.resume["step"]) == self.args.steps
                and self.model_path.is_file())

    def build(self) -> None:
        """The data, the model, its optimiser and moving average, restored where the run resumes."""
        import torch
        from torch.optim.swa_utils import AveragedModel
        from torch.utils.data import DataLoader, RandomSampler
        from tqdm import tqdm

        from ms_imagine.dataset import TrainingSetError

        from .model import make_model

        args, cfg = self.args, self.cfg
        torch.manual_seed(args.seed + self.rank)
        try:
            self.dataset = training_dataset(cfg, args.data, args.kind, args.samples)
            self.val_dataset = training_dataset(cfg, args.val_data, args.kind, args.samples) if args.val_data else None
        except (TrainingSetError, FileNotFoundError) as e:  # not a training set, or no samples of this --kind
            raise UsageError(f"--data / --val-data: {e}") from None
        self.summary = self.dataset.summary()
        self.templates = self._templates()
        self.gripper, self.tcp_in_gripper = None, None
        if args.kind == "pick":
            g_points, g_hold = self.dataset.gripper()
            self.gripper = {"points": torch.from_numpy(g_points), "hold": torch.from_numpy(g_hold)}
            self.tcp_in_gripper = self.dataset.tcp_in_gripper()
        self.model = make_model(cfg, args.kind).to(self.device)
        self.model.frame_templates = self.templates
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.ema = None
        if cfg.ema_power > 0:
            def average(avg, new, updates):
                decay = ema_decay(cfg, int(updates))
                return decay * avg + (1.0 - decay) * new

            self.ema = AveragedModel(self.model, avg_fn=average, use_buffers=True)
        self.schedule = args.steps  # the schedule's length: a resumed run keeps the original one
        if self.resume is not None:
            self._restore(self.resume)
        self.train_model = self.model
        if self.dist:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.train_model = DDP(self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        remaining = max(args.steps - self.step, 0)
        sampler = RandomSampler(self.dataset, replacement=True, num_samples=max(remaining, 1) * cfg.batch_size)
        self.loader = DataLoader(self.dataset, batch_size=cfg.batch_size, sampler=sampler, collate_fn=collate,
                                 num_workers=args.num_workers, persistent_workers=args.num_workers > 0, drop_last=True)
        self.bar = tqdm(total=args.steps, initial=self.step, dynamic_ncols=True,
                        disable=not self.is_main or args.quiet, desc=f"train {args.kind} [{cfg.name}]")

    def _templates(self):
        """frame_source "template": the FrameTemplates (a resumed run's own, else the first demo of each task), set
        on the datasets, with every training cloud's frame computed here, once, before any worker starts."""
        from ms_imagine.template_frames import FrameTemplates

        cfg, kind = self.cfg, self.args.kind
        if cfg.frame_source != "template":
            return None
        parts = ("pb",) if kind == "pick" and cfg.pick_gripper_canonical else ("pa", "pb")
        saved = (self.resume or {}).get("templates")
        templates = FrameTemplates.from_dict(saved) if saved else FrameTemplates.from_samples(self.dataset.samples,
                                                                                                 parts)
        for ds in (self.dataset, self.val_dataset):
            if ds is not None:
                ds.templates = templates
                for i in range(len(ds)):
                    for part in parts:
                        ds.template_frame(i, part)
        return templates

    def _restore(self, resume: dict) -> None:
        import torch
        from tqdm import tqdm

        self.model.load_state_dict(resume["model"])
        if "optimizer" in resume:
            self.opt.load_state_dict(resume["optimizer"])
        extra = resume.get("extra") or {}
        if self.ema is not None:
            if "ema" in extra:
                self.ema.load_state_dict(extra["ema"])
            elif self.is_main:  # (a run that began without one: the average starts here)
                tqdm.write("--resume: the checkpoint has no moving average of the weights; it starts now")
        self.step = int(resume["step"])
        self.loss_ema = extra.get("loss")  # the loss it was saved at
        self.schedule = int(extra.get("schedule_steps") or self.args.steps)
        if self.schedule != self.args.steps and self.is_main:
            tqdm.write(f"--resume: the learning-rate schedule stays the original run's ({self.schedule} steps); "
                       f"training stops at --steps {self.args.steps}")
        rng = resume.get("rng") or {}
        if f"cpu_{self.rank}" in rng:
            torch.set_rng_state(rng[f"cpu_{self.rank}"])
        else:  # a rank whose state was not saved: a stream of its own, not the one it began the run with
            torch.manual_seed(self.args.seed + self.rank + self.step * self.world)
        if resume.get("data_summary", {}).get("files") != self.summary["files"] and self.is_main:
            tqdm.write(f"warning: resuming with other data files than {self.ckpt_path} was trained on")

    # --- the steps --------------------------------------------------------------------------------------------------
    def _loss(self, model, batch):
        d = self.device
        frames = (batch["frame_a"].to(d), batch["frame_b"].to(d)) if self.cfg.dense_frames else None
        return model(batch["pa"].to(d), batch["pb"].to(d), batch["target"].to(d), batch["text"], frames=frames)

    def train_step(self, batch) -> tuple[float, float]:
        """One optimisation step (and the average's update); (loss, lr)."""
        import torch

        lr = lr_at(self.cfg, self.step, self.schedule, self.cfg.lr)
        for group in self.opt.param_groups:
            group["lr"] = lr
        loss = self._loss(self.train_model, batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.opt.step()
        if self.ema is not None:
            self.ema.update_parameters(self.model)
        self.step += 1
        value = float(loss.detach())
        if not math.isfinite(value):
            raise FloatingPointError(f"loss became {value} at step {self.step}; lower --lr")
        self.loss_ema = value if self.loss_ema is None else 0.98 * self.loss_ema + 0.02 * value
        return value, lr

    def validate(self) -> dict:
        """The flow loss on --val-batches batches of held-out samples, the same draws (rotations, noise, times)
        every call, for the weights and for their moving average; the training's random stream is untouched."""
        import torch

        n = len(self.val_dataset)
        bs = self.cfg.batch_size
        out = {}
        models = {"val_loss": self.model, **({"val_loss_ema": self.ema.module} if self.ema is not None else {})}
        for key, model in models.items():
            model.eval()
            with torch.random.fork_rng(devices=[]), torch.no_grad():
                torch.manual_seed(12345)
                losses = [float(self._loss(model, collate([self.val_dataset[(b * bs + j) % n] for j in range(bs)])))
                          for b in range(self.args.val_batches)]
            model.train()
            out[key] = sum(losses) / len(losses)
        return out

    # --- saving -----------------------------------------------------------------------------------------------------
    def _rng_states(self, gather: bool) -> dict:
        """Each rank's RNG state, so that a resume restores every rank's stream (not rank 0's alone)."""
        import torch

        if not self.dist or not gather:
            return {f"cpu_{self.rank}": torch.get_rng_state()}
        import torch.distributed as tdist

        states = [None] * self.world
        tdist.all_gather_object(states, torch.get_rng_state())  # a collective: every rank calls save()
        return {f"cpu_{r}": state for r, state in enumerate(states)}

    def save(self, final: bool = False, gather: bool = True) -> None:
        """checkpoint.pt (for --resume: the last weights, and the moving average in extra["ema"]); with ``final``
        also model.pt (the moving average where there is one, else the last weights)."""
        from .checkpoint import save_checkpoint

        rng = self._rng_states(gather)
        if not self.is_main:
            return
        args = self.args
        extra = {"schedule_steps": self.schedule,
                 "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                          if k not in ("data", "val_data")},
                 "data": [str(p) for p in args.data], "world_size": self.world, "loss": float(self.loss_ema or 0.0)}
        common = dict(step=self.step, data_summary=self.summary, gripper=self.gripper,
                      tcp_in_gripper=self.tcp_in_gripper,
                      templates=self.templates.to_dict() if self.templates is not None else None)
        ema = {"ema": self.ema.state_dict()} if self.ema is not None else {}
        save_checkpoint(self.ckpt_path, self.model, optimizer=self.opt, rng=rng, extra={**extra, **ema}, **common)
        if final:
            weights = self.ema.module if self.ema is not None else self.model
            save_checkpoint(self.model_path, weights, extra={**extra, "weights": "ema" if ema else "last"}, **common)

    # --- the run ----------------------------------------------------------------------------------------------------
    def result(self, seconds: float = 0.0, step_seconds: float = 0.0) -> dict:
        return {"checkpoint": str(self.ckpt_path), "model": str(self.model_path), "step": self.step,
                "loss": self.loss_ema, "seconds": seconds, "step_seconds": step_seconds}

    def run(self) -> dict:
        """Train to --steps (or --max-minutes); returns {"checkpoint", "model", "step", "loss", "seconds",
        "step_seconds"}."""
        from tqdm import tqdm

        args = self.args
        if self.finished:
            self.step = int(self.resume["step"])
            self.loss_ema = (self.resume.get("extra") or {}).get("loss")
            if self.is_main:
                tqdm.write(f"{self.model_path} is already at step {self.step} (--steps {args.steps}): nothing to do")
            return self.result()
        self.build()
        t_start = time.perf_counter()
        t_steps, n_timed = 0.0, 0
        self.train_model.train()
        stopped_early = False
        metrics = open(self.out / "metrics.jsonl", "a") if self.is_main else None

        def log(**line) -> None:
            if metrics is not None:
                metrics.write(json.dumps(dict(step=self.step, **line)) + "\n")
                metrics.flush()

        try:
            for batch in self.loader:
                if self.step >= args.steps:
                    break
                t0 = time.perf_counter()
                value, lr = self.train_step(batch)
                if self.step > 5:  # skip warm-up iterations in the timing
                    t_steps += time.perf_counter() - t0
                    n_timed += 1
                self.bar.update(1)
                if self.step % 10 == 0 or self.step == args.steps:
                    self.bar.set_postfix(loss=f"{self.loss_ema:.4g}", lr=f"{lr:.2e}")
                    log(loss=value, loss_ema=self.loss_ema, lr=lr, step_s=round(time.perf_counter() - t0, 4))
                if self.val_dataset is not None and self.is_main and (self.step % args.val_every == 0
                                                                      or self.step == args.steps):
                    log(**self.validate())
                if self.step % args.checkpoint_every == 0:
                    self.save()
                if args.max_minutes is not None and time.perf_counter() - t_start > 60 * args.max_minutes:
                    stopped_early = True
                    break
        except KeyboardInterrupt:
            self.bar.close()
            self.save(gather=False)  # no collective here: another rank may be gone (its stream restarts from the seed)
            if self.is_main:
                tqdm.write(f"interrupted at step {self.step}: {self.ckpt_path} holds it; continue with --resume",
                           file=sys.stderr)
            raise
        finally:
            if metrics is not None:
                metrics.close()
        self.bar.close()
        self.save(final=True)
        if self.is_main:
            if stopped_early:
                tqdm.write(f"stopped after {args.max_minutes} min at step {self.step}")
            tqdm.write(f"wrote {self.model_path} (step {self.step}, loss {self.loss_ema:.4g}), {self.ckpt_path} and "
                       f"{self.out / 'metrics.jsonl'}")
        if self.dist:
            import torch.distributed as tdist

            tdist.destroy_process_group()
        return self.result(time.perf_counter() - t_start, t_steps / max(n_timed, 1))


def main(args: Args) -> dict:
    """Train; returns {"checkpoint", "model", "step", "loss", "seconds", "step_seconds"}."""
    return Trainer(args).run()


if __name__ == "__main__":
    from ms_imagine.usage import run

    sys.exit(run(Args, main))
