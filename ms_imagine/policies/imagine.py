"""`--policy imagine`: the Imagination Policy (ms_imagine.policy.Policy), refined by its demos where they ship.

Each task resolves its own defaults: the models are the task's shipped ones (ms_imagine/checkpoints/MODELS, the
task's MODELS) unless --checkpoint names others, and --refine auto refines each key-frame by the demos
(ms_imagine.policy.demo_refine) where a demo set is given (--demos) or lies beside the models (demos.h5), else not
at all. So `-e all` runs every task as `-e ID` would.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Optional

import numpy as np
import tyro

from ms_imagine.usage import UsageError, at_least

from .base import Keyframe, KeyframePolicy
from .loading import SHORTLIST, task_defaults

__all__ = ["ImagineOptions", "ImaginePolicy", "ModelPolicy", "model_folder", "model_files", "flow_steps_of"]


@dataclass
class ImagineOptions:
    checkpoint: Optional[str] = None
    """folder holding the pick and place checkpoints (pick.pt / place.pt, or training folders pick/ and place/);
    default: each task's shipped models"""
    refine: Literal["auto", "none", "icp", "demos"] = "auto"
    """demos: snap each key-frame to the nearest of those registered from the demos of --demos; icp: refine each
    Kabsch fit by registering the observed cloud onto the imagined one; auto, for each task: demos where --demos
    is given or the models have their demos beside them (demos.h5), else none"""
    demos: Optional[str] = None
    """--refine demos: the training set (`ms-imagine demos convert`) whose demos it registers to (default: demos.h5
    beside the models)"""
    refine_metric: Literal["pose", "chamfer"] = "pose"
    """--refine demos: the distance to the imagined key-frame: pose (centroid + 5 cm per radian) or chamfer (blind
    to turns about an axis of symmetry)"""
    refine_average: Literal["auto", "on", "off"] = "auto"
    """--refine demos: on: each place key-frame the mean of the demos that agree with the snapped one (an averaged
    frame); auto: on for the tasks whose place leaves under a millimetre of clearance (a plug's prongs: the task's
    TIGHT_PLACE)"""
    refine_contact: Literal["auto", "on", "off"] = "auto"
    """--refine demos: on: register each demo's placement by its contact region (its points near where its object
    went), started where the imagination puts the object, not as a whole; auto: on for the tasks whose placement's
    parts move between episodes (a mug tree's branches: the task's PLACEMENT_VARIES)"""
    shortlist: int = SHORTLIST
    """--refine demos: register only the K demos (of the key-frame's kind and text) whose clouds' shapes are nearest
    the observed ones (their distributions of point distances), so a decision costs K registrations however many
    demos there are; 0: every demo"""
    flow_steps: Annotated[Optional[int], tyro.conf.arg(aliases=["--steps"])] = None
    """Euler steps per generation (default: the checkpoints' config; --steps is a deprecated alias)"""
    candidates: int = 8
    """generations per key-frame (one batch): the consensus one is executed, the others tried where it cannot be
    planned"""
    reobserve: bool = False
    """render again after the grasp and plan the place from the object as held"""
    grasp_settle: Literal["auto", "on", "off"] = "auto"
    """--refine demos (without --reobserve): on: plan the place for the object settled in the hand as the grasp's
    demos' objects did when their fingers closed (where they settled differently, one render after the lift tells
    which way); off: for the object held rigidly as it lay; auto: on for the tasks whose objects turn in the hand
    (the mug tree and the charger: the task's GRASP_SETTLES) where the demo set records how its grasps settled"""


def model_folder(checkpoint: Optional[str], env_id: str, policy: str) -> str:
    """--checkpoint, else the task's shipped models of ``policy`` (a UsageError where there are none)."""
    from .loading import model_folders

    return model_folders(checkpoint, [env_id], policy)[env_id]


def model_configs(folder: str) -> dict[str, dict]:
    """{kind: its ImagineConfig as a dict} of the checkpoints in ``folder``; a UsageError where there are none or one
    cannot be read."""
    from .loading import checkpoint_paths

    try:
        paths = checkpoint_paths(folder, required=False)
    except FileNotFoundError as e:  # (before torch is imported: this answer takes a second)
        raise UsageError(f"--checkpoint: {e}") from None
    return _configs(tuple((kind, str(p), p.stat().st_mtime_ns) for kind, p in paths.items()))


@functools.lru_cache(maxsize=16)
def _configs(files: tuple) -> dict[str, dict]:
    from ms_imagine.policy.checkpoint import CheckpointError, load_checkpoint

    try:
        return {kind: load_checkpoint(path)["config"] for kind, path, _ in files}
    except (FileNotFoundError, CheckpointError, ValueError) as e:
        raise UsageError(f"--checkpoint: {e}") from None


def flow_steps_of(folder: str) -> Optional[int]:
    """The Euler steps the models of ``folder`` generate with by default (their configs' sample_steps), where the
    pick and place models agree."""
    steps = {config.get("sample_steps") for config in model_configs(folder).values()}
    return steps.pop() if len(steps) == 1 else None


# model inputs a folder's models were trained with beyond the cpu preset, as report's titles name them
DESIGNS = (("frame_source", "template", "template frames"), ("colour_cue", True, "a colour cue"))


def design_of(folder: str) -> list[str]:
    """The DESIGNS both models of ``folder`` were trained with, in words (rows of models trained otherwise then have
    their own titles)."""
    configs = list(model_configs(folder).values())
    return [words for key, value, words in DESIGNS if configs and all(c.get(key) == value for c in configs)]


def model_files(folder: str) -> list[Path]:
    """The checkpoint files of a model folder."""
    from .loading import input_paths

    return [p for p in input_paths([folder]) if p.is_file() and p.suffix != ".h5"]


class ModelPolicy(KeyframePolicy):
    """A policy of trained pick and place models (ms_imagine.policy.Policy, or one that wraps it)."""

    def __init__(self, model, options):
        self.model, self.options = model, options
        self.reobserve = options.reobserve
        self.grasp_settle = getattr(options, "grasp_settle", "off") == "on"
        self.kinds = model.kinds

    @classmethod
    def resolve_models(cls, options, env_id: str) -> tuple[str, Optional[int]]:
        """(the model folder, the Euler steps) these options give for ``env_id``, the counts checked."""
        at_least("--candidates", options.candidates, 1)
        at_least("--flow-steps", options.flow_steps, 1)
        folder = model_folder(options.checkpoint, env_id, cls.name)
        return folder, options.flow_steps if options.flow_steps is not None else flow_steps_of(folder)

    def reset(self, seed: int) -> None:
        self.model.reseed(seed)

    def predict_pick(self, P_b, instruction: str) -> Keyframe:
        return self.model.predict_pick(P_b, instruction, candidates=self.options.candidates)

    def predict_place(self, P_a, P_b, instruction: str, tcp: np.ndarray, stage: str) -> Keyframe:
        return self.model.predict_place(P_a, P_b, instruction, tcp, stage=stage, candidates=self.options.candidates)

    def warnings(self, env) -> list[str]:
        """Key-frame texts of this task that the models were not trained on, or a task they never saw."""
        from ms_imagine.dataset import conditioning_text

        out = []
        base = env.unwrapped
        for kf in base.keyframes(0):
            kind = "pick" if kf.kind == "pick" else "place"
            known = self.model.instructions(kind)
            text = conditioning_text(kf.kind, kf.instruction)
            if known and text not in known:
                out.append(f"{base.spec.id}: the {kind} checkpoint was not trained on {text!r}")
        envs = {k for info in self.model.info.values() for k in ((info or {}).get("data_summary") or {}).get("env_ids", {})}
        if envs and base.spec.id not in envs:
            out.append(f"{base.spec.id}: the checkpoint was trained on {sorted(envs)} only")
        return out

    def demo_count(self, env_id: str) -> Optional[int]:
        """The demos of env_id the models learned from (every model the same), None where unknown."""
        from ms_imagine.dataset import demos_of_task

        counts = {demos_of_task(v.get("data_summary"), env_id) for v in self.model.info.values()}
        return counts.pop() if len(counts) == 1 else None


class ImaginePolicy(ModelPolicy):
    """The Imagination Policy (see the module docstring)."""

    name = "imagine"
    Options = ImagineOptions
    paper_row = "imagine"

    @classmethod
    def resolve(cls, options: ImagineOptions, env_id: str) -> ImagineOptions:
        from .loading import SHIPPED_DEMOS, check_demos_cover, demo_policy

        folder, steps = cls.resolve_models(options, env_id)
        at_least("--shortlist", options.shortlist, 0)
        beside = Path(folder) / SHIPPED_DEMOS
        refine = options.refine
        if refine == "auto":
            refine = "demos" if options.demos is not None or beside.is_file() else "none"
        demos = options.demos
        if refine == "demos":
            demos = demos if demos is not None else (str(beside) if beside.is_file() else None)
            if demos is None:
                raise UsageError(f"--refine demos needs --demos (a training set from `ms-imagine demos convert`): "
                                 f"{folder} has no {SHIPPED_DEMOS} beside its models")
            if options.grasp_settle == "on" and options.reobserve:
                raise UsageError("--grasp-settle is for a place planned from the first observation; --reobserve sees "
                                 "the object as held")
            demo_set = demo_policy("--demos", demos)
            check_demos_cover("--demos", demos, demo_set, [env_id])
            options = dataclasses.replace(options, **task_defaults(options, env_id, demo_set))
        elif options.refine == "auto":  # the refinement's options apply where auto refines; here it does not
            options = dataclasses.replace(options, refine_metric="pose", refine_average="off", grasp_settle="off",
                                          shortlist=SHORTLIST, refine_contact="off")
        else:
            for flag, given in (("--demos", demos is not None), ("--refine-metric", options.refine_metric != "pose"),
                                ("--refine-average", options.refine_average != "auto"),
                                ("--refine-contact", options.refine_contact != "auto"),
                                ("--shortlist", options.shortlist != SHORTLIST),
                                ("--grasp-settle", options.grasp_settle != "auto")):
                if given:
                    raise UsageError(f"{flag} is for --refine demos; this is --refine {refine}")
            options = dataclasses.replace(options, refine_average="off", refine_contact="off", grasp_settle="off")
        return dataclasses.replace(options, checkpoint=folder, refine=refine, demos=demos, flow_steps=steps)

    @classmethod
    def files(cls, options: ImagineOptions) -> list[Path]:
        return model_files(options.checkpoint) + ([Path(options.demos)] if options.refine == "demos" else [])

    @classmethod
    def label(cls, options: ImagineOptions) -> str:
        parts = ["imagine"] + ([options.refine] if options.refine != "none" else [])
        # (the shortlist and the precision options, each a task's own default, are in the JSON's options, not here:
        # so `-e all` is one evaluation)
        parts += [name for name, on in (("chamfer", options.refine_metric != "pose"),
                                        ("reobserve", options.reobserve)) if on]
        return "+".join(parts)

    @classmethod
    def title(cls, options: ImagineOptions) -> str:
        design = design_of(options.checkpoint) if options.checkpoint is not None else []
        trained = (" with " + " and ".join(design)) if design else ""
        how = {"none": "", "icp": ", ICP-refined", "demos": ", refined by the demos"}[options.refine]
        extra = ", re-observed" if options.reobserve else ""
        return f"Imagination Policy{trained}{how}{extra} (ms-imagine)"

    @classmethod
    def create(cls, options: ImagineOptions, env_id: str, seed: int) -> "ImaginePolicy":
        from .loading import demo_policy, load_policy

        demos = demo_policy("--demos", options.demos) if options.refine == "demos" else None
        if demos is not None:  # (options not resolved for env_id: its own defaults)
            options = dataclasses.replace(options, **task_defaults(options, env_id, demos))
        model = load_policy(options.checkpoint, seed, options.flow_steps, options.refine, "imagine", required=False,
                            demos=demos, refine_metric=options.refine_metric,
                            refine_average=options.refine_average == "on", shortlist=options.shortlist,
                            refine_contact=options.refine_contact == "on")
        return cls(model, options)

    def demo_count(self, env_id: str) -> Optional[int]:
        """Refined by demos: the demos of env_id it registers to (the models' own where that set is theirs)."""
        demos = getattr(self.model, "demos", None)
        if demos is None:
            return super().demo_count(env_id)
        from ms_imagine.dataset import demos_of_task

        return demos_of_task(demos.info["pick"].get("data_summary"), env_id)

    def warnings(self, env) -> list[str]:
        from .loading import settling_warnings

        demos = getattr(self.model, "demos", None)  # (the refinement's demo set)
        settle = settling_warnings(demos, env.unwrapped.spec.id) if self.grasp_settle and demos is not None else []
        return super().warnings(env) + settle
