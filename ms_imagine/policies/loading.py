"""What the policies load, and the checks on it: the model folders (a --checkpoint or each task's shipped models),
the models they hold, and the demo sets a policy registers to. The policies of this folder, and `ms-imagine
eval-pickpart`, import it; user mistakes are UsageErrors, before any work.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Optional

import ms_imagine
from ms_imagine.usage import UsageError, input_file

# the package's own folder, so the path holds in a source checkout and in an installed wheel alike
CHECKPOINT_DIR = Path(ms_imagine.__file__).resolve().parent / "checkpoints"


def checkpoint_paths(checkpoint: str | Path, kinds=("pick", "place"), required: bool = True) -> dict[str, Path]:
    """{kind: its checkpoint} in a folder: KIND.pt or a KIND/ training folder.  A kind that is missing is a
    FileNotFoundError, unless not `required` (then it is left out)."""
    root = Path(checkpoint)
    found = {}
    for kind in kinds:
        for cand in (root / f"{kind}.pt", root / kind):
            if cand.exists():
                found[kind] = cand
                break
        else:
            if required:
                raise FileNotFoundError(f"no {kind} checkpoint in {root} (expected {kind}.pt or a {kind}/ training "
                                        f"folder)")
    if not found:
        raise FileNotFoundError(f"no {' or '.join(kinds)} checkpoint in {root}")
    return found


POLICY_PREDICTS = {"imagine": "points", "pose": "pose"}  # --policy -> the models' ImagineConfig.predicts
SHORTLIST = 10  # demos registered per key-frame (--shortlist; the shipped sets hold 10 of each task: all of them)


def shipped_models(env_id: str, policy: str = "imagine") -> Optional[Path]:
    """The folder of a task's shipped models for --policy imagine or pose (ms_imagine/checkpoints/MODELS, or
    MODELS_pose, the task's MODELS attribute); None where none is shipped."""
    from ms_imagine.registration import declared_tasks

    try:
        name = declared_tasks()[env_id].MODELS
    except KeyError:  # a task this package does not have
        return None
    if name is None:
        return None
    folder = CHECKPOINT_DIR / (name if policy == "imagine" else f"{name}_pose")
    return folder if folder.is_dir() else None


SHIPPED_DEMOS = "demos.h5"  # in a shipped model folder: the training set its models were trained on


def model_folders(checkpoint: Optional[str], env_ids: list[str], policy: str) -> dict[str, str]:
    """{env id: the model folder it is evaluated with}: --checkpoint for every task, else each task's shipped
    models; a task with none is a UsageError (before any work)."""
    if checkpoint is not None:
        return {e: checkpoint for e in env_ids}
    found = {e: shipped_models(e, policy) for e in env_ids}
    missing = [e for e, f in found.items() if f is None]
    if missing:
        raise UsageError(f"--checkpoint: no shipped --policy {policy} models for {', '.join(missing)}; pass "
                         f"--checkpoint DIR (the pick and place models of `ms-imagine train"
                         f"{' --predicts pose' if policy == 'pose' else ''}`)")
    return {e: str(f) for e, f in found.items()}


def load_policy(checkpoint: str | Path, seed: int, steps: Optional[int], refine: str = "none",
                policy: str = "imagine", required: bool = True, demos=None, refine_metric: str = "pose",
                refine_average: bool = False, shortlist: Optional[int] = None, refine_contact: bool = False):
    """The pick + place Policy of a checkpoint folder (not `required`: whichever of the two it holds); an unreadable
    or mismatched checkpoint, or models of another --policy, is a UsageError. refine "demos": the Policy snapped to
    the MatchPolicy ``demos`` (ms_imagine.policy.demo_refine)."""
    from ms_imagine.policy.checkpoint import CheckpointError
    from ms_imagine.policy.policy import Policy

    try:
        paths = checkpoint_paths(checkpoint, required=required)
        loaded = Policy.from_checkpoints(pick=paths.get("pick"), place=paths.get("place"), seed=seed, steps=steps,
                                         refine="none" if refine == "demos" else refine)
    except FileNotFoundError as e:
        raise UsageError(f"--checkpoint: {e}") from None
    except (CheckpointError, ValueError) as e:  # not a checkpoint, a pick model where the place one belongs, ...
        raise UsageError(f"--checkpoint: {e}") from None
    want = POLICY_PREDICTS[policy]
    for kind, info in loaded.info.items():
        predicts = info["config"].get("predicts", "points")
        if predicts != want:
            other = next(k for k, v in POLICY_PREDICTS.items() if v == predicts)
            raise UsageError(f"--checkpoint: {info['path']} is a {other!r} model (it predicts {predicts!r}); "
                             f"--policy {policy} needs {want!r} models")
    if refine == "demos":
        from ms_imagine.policy.demo_refine import DemoRefinedPolicy

        return DemoRefinedPolicy(loaded, demos, metric=refine_metric, average=refine_average, shortlist=shortlist,
                                 contact=refine_contact)
    return loaded


def demo_policy(flag: str, path: str):
    """The MatchPolicy of the training set at ``path`` (the --policy match baseline, and --refine demos); a missing
    or unreadable file is a UsageError naming ``flag``. One per file and process: it is deterministic, so every task
    and run of an evaluation shares it (and the registrations it has cached)."""
    path = input_file(flag, path)
    stat = Path(path).stat()
    return _demo_policy(flag, str(Path(path).resolve()), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=4)
def _demo_policy(flag: str, path: str, mtime_ns: int, size: int):
    from ms_imagine.dataset import TrainingSetError
    from ms_imagine.policy.match import MatchPolicy

    try:
        return MatchPolicy.from_training_set(path)
    except TrainingSetError as e:
        raise UsageError(f"{flag}: {e}") from None


def check_demos_cover(flag: str, path: str, demos, env_ids) -> None:
    """A demo set that has no demos of a task cannot serve it (a match or refinement would find nothing)."""
    held = demos.env_ids
    missing = [e for e in env_ids if e not in held]
    if missing:
        raise UsageError(f"{flag} {path} has no demos of {', '.join(missing)} (it holds {', '.join(held)}); "
                         f"give a training set with demos of every task evaluated")


def task_defaults(options, env_id: str, demos) -> dict:
    """The options of a policy refined by ``demos`` (a MatchPolicy) that auto leaves to the task, decided for
    ``env_id`` as "on" / "off": the contact registration (the task's PLACEMENT_VARIES), the averaged place
    (TIGHT_PLACE), and the settled grasp where the task's objects turn in the hand (GRASP_SETTLES), the demo set
    records how its grasps settled and the place is planned from the first observation (no --reobserve). Those the
    options lack (the match policy's) are left out."""
    from ms_imagine.tasks.registry import task_class

    task = task_class(env_id)
    auto = {"refine_contact": lambda: getattr(task, "PLACEMENT_VARIES", False),
            "refine_average": lambda: getattr(task, "TIGHT_PLACE", False),
            "grasp_settle": lambda: (not getattr(options, "reobserve", False) and getattr(task, "GRASP_SETTLES", False)
                                     and demos.knows_settling(env_id))}
    return {name: "on" if decide() else "off" for name, decide in auto.items()
            if getattr(options, name, None) == "auto"}


def settling_warnings(demos, env_id: str) -> list[str]:
    """A warning where a place planned for the settled grasp cannot be: the demo set records no settling of the task."""
    if demos.knows_settling(env_id):
        return []
    return [f"{env_id}: the demo set records no grasp settling (converted without held poses): the place is planned "
            f"for the object held rigidly as it lay; reconvert it with `ms-imagine demos convert`"]


def input_paths(folders) -> list[Path]:
    """The files an evaluation reads from model folders: KIND.pt or the files of a KIND/ training folder, and the
    demo set beside them (whether or not it is there yet: an output written there would pass for it)."""
    out = []
    for folder in folders:
        for kind in ("pick", "place"):
            for cand in (Path(folder) / f"{kind}.pt", Path(folder) / kind):
                out += [cand] if cand.is_file() else sorted(q for q in cand.glob("*") if q.is_file())
        out.append(Path(folder) / SHIPPED_DEMOS)
    return out
