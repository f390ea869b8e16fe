"""`ms-imagine eval-pickpart`: the paper's pick-part ablation, the error of the imagined grasp.

    ms-imagine eval-pickpart [--checkpoint DIR] --runs 100 [--seed 10000] --json OUT [--data HELD_OUT.h5]

Protocol (the paper's Table: "random rotation plus random downsampling of the input clouds, 100 runs"). Run i takes
one held-out PickPart-v1 observation: by default the episode of seed S + i, rendered with every camera at its reset
state (what `demos convert` renders; the demos use seeds 0 up, so S = 10000 is disjoint), or, with --data, pick
sample i of a training-set file converted from held-out demos. Its object cloud P_b and the canonical gripper cloud
P_a are each turned by their own uniform SO(3) rotation about their centroid and randomly downsampled (a uniform
fraction in --keep of the points, then the model's voxel-downsampling and resampling). Then

- pick (single generation): the pick model generates P_b in the canonical gripper frame (the gripper held fixed);
- place (pair generation): a place-mode model, trained on the same pick samples (`ms-imagine train --kind place
  --samples pick`), generates P_a and P_b together, and T_a^-1 T_b gives the object in the gripper frame.

The error is the rigid transform between the predicted and the ground-truth object pose in the gripper (TCP) frame,
the object frame being its centroid: the rotation angle (deg) and the distance the object's centroid is displaced
(cm). The Panda gripper (and its canonical cloud) is symmetric under 180 deg about its approach axis, so by default
the ground truth's twin counts as the same grasp (--no-gripper-symmetric for the strict error). Both models see the
same perturbed inputs in a run.

The checkpoint folder holds pick.pt / place.pt or the training folders pick/ and place/ (default
ms_imagine/checkpoints/pickpart/). The JSON has pick.rot_err_deg.{min,mean,max}, pick.trans_err_cm.{min,mean,max}
and the same under place, with the per-run errors and the paper's first row.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Iterator, Literal, Optional

import numpy as np
import tyro

from ms_imagine.usage import UsageError, at_least, input_file, output_file, run, seed_range, torch_device

if TYPE_CHECKING:
    import torch

ENV_ID = "PickPart-v1"
TEST_SEED = 10_000  # demos are generated from seed 0 upwards; held-out episodes start here
KINDS = ("pick", "place")
# The paper's first row (100 runs, random rotation + downsampling): (min, mean, max)
PAPER = {
    "pick": {"rot_err_deg": (0.16, 2.02, 4.82), "trans_err_cm": (0.43, 0.94, 1.72)},
    "place": {"rot_err_deg": (0.36, 2.34, 7.12), "trans_err_cm": (0.55, 1.05, 1.76)},
}
_TWIN_DIAG = (-1.0, -1.0, 1.0, 1.0)  # 180 deg about the TCP z axis


@dataclass
class Args:
    """The pick-part ablation: rotation / translation error of the imagined grasp on held-out PickPart-v1
    observations under random rotation and downsampling (pick: single generation; place: pair generation)."""

    checkpoint: Optional[str] = None
    """folder with pick.pt and place.pt (or training folders pick/ and place/); default
    ms_imagine/checkpoints/pickpart/"""
    runs: int = 100
    """number of runs (each: one held-out observation, a random rotation and a random downsampling)"""
    seed: int = TEST_SEED
    """run i uses the held-out episode of seed seed + i; also seeds the rotations, downsampling and flow noise"""
    json: Optional[str] = None
    """write the results here (atomically)"""
    data: Optional[str] = None
    """take the observations from the pick samples of this training-set file (held-out demos after `demos
    convert`) instead of rendering episodes; run i uses sample i (cycling)"""
    kinds: tuple[Literal["pick", "place"], ...] = KINDS
    """which rows to evaluate"""
    flow_steps: Annotated[Optional[int], tyro.conf.arg(aliases=["--steps"])] = None
    """Euler steps per generation (default: each checkpoint's config; --steps is a deprecated alias)"""
    keep: tuple[float, float] = (0.5, 1.0)
    """random downsampling: each run keeps a uniform fraction in [lo, hi] of the observed points"""
    gripper_symmetric: bool = True
    """count the ground truth turned 180 deg about the approach axis as the same grasp (symmetric parallel gripper)"""
    camera_size: int = 128
    """camera resolution of the rendered episodes (the demo converter's default)"""
    device: str = "auto"
    """"auto" (cuda when present), "cpu" or "cuda\""""
    quiet: bool = False
    """no progress bar"""


# ---------------------------------------------------------------------------------------------------------------
# The metric


def rigid_error(X_pred, X_true, symmetric: bool = False) -> tuple[float, float]:
    """(rotation error deg, translation error m) between two (4, 4) object-in-gripper poses (maps from the centred
    object frame into the gripper frame): the geodesic angle of R_pred R_true^T and the distance between their
    translations (where each puts the object's centroid). symmetric: the better of X_true and its twin turned
    180 deg about the gripper's z (approach) axis, chosen by rotation error."""
    import torch
    from ms_imagine.geometry import rotation_angle_deg

    Xp = torch.as_tensor(np.asarray(X_pred), dtype=torch.float64)
    best = None
    for S in ([np.eye(4), np.diag(_TWIN_DIAG)] if symmetric else [np.eye(4)]):
        Xt = torch.as_tensor(S @ np.asarray(X_true, dtype=np.float64))
        rot = float(rotation_angle_deg(Xp[:3, :3] @ Xt[:3, :3].T))
        trans = float(torch.linalg.norm(Xp[:3, 3] - Xt[:3, 3]))
        if best is None or rot < best[0]:
            best = (rot, trans)
    return best


def _rot4(R: torch.Tensor) -> torch.Tensor:
    import torch
    from ms_imagine.geometry import make_transform

    return make_transform(R.double(), torch.zeros(3, dtype=torch.float64))


def _trans4(t: torch.Tensor) -> torch.Tensor:
    import torch
    from ms_imagine.geometry import make_transform

    return make_transform(torch.eye(3, dtype=torch.float64), t.double())


def true_object_in_gripper(Tb: torch.Tensor, c_b: torch.Tensor) -> torch.Tensor:
    """Ground truth: Tb (world -> gripper frame, a pick sample's T_b) composed with the object's centroid frame."""
    import torch

    return torch.as_tensor(Tb, dtype=torch.float64) @ _trans4(c_b)


def pick_object_in_gripper(T_b_hat: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Pick: the model saw u = R_b (x - c_b) and T_b_hat u is the object in the gripper frame -> T_b_hat [R_b]."""
    return T_b_hat.double() @ _rot4(R_b)


def place_object_in_gripper(T_a_hat: torch.Tensor, T_b_hat: torch.Tensor, R_a: torch.Tensor, R_b: torch.Tensor,
                            c_a: torch.Tensor) -> torch.Tensor:
    """Place (pair generation, P_a = gripper): T_a_hat^-1 T_b_hat maps the object's input frame into the gripper's
    (v = R_a (g - c_a)), so the object in gripper coordinates g is C_a [R_a^T] T_a_hat^-1 T_b_hat [R_b]."""
    from ms_imagine.geometry import invert_transform

    return _trans4(c_a) @ _rot4(R_a.double().T) @ invert_transform(T_a_hat.double()) @ T_b_hat.double() @ _rot4(R_b)


# ---------------------------------------------------------------------------------------------------------------
# Observations


@dataclass
class Observation:
    pb: np.ndarray  # (n, 6) world object cloud
    Tb: np.ndarray  # (4, 4) world -> gripper (TCP) frame at the ground-truth grasp
    instruction: str  # the pick key-frame's instruction
    source: str  # "seed 10003" or "file.h5:samples/7"


def env_observations(seed: int, runs: int, camera_size: int = 128) -> Iterator[Observation]:
    """Held-out PickPart-v1 episodes seed .. seed + runs - 1 at their reset state (every camera)."""
    from ms_imagine.geometry import invert_transform

    import gymnasium as gym

    import ms_imagine  # noqa: F401
    from ms_imagine.geometry import pose_to_matrix
    from ms_imagine.perception import segment_roles_rgbd

    env = gym.make(ENV_ID, obs_mode="rgb+depth+segmentation", camera_size=camera_size)
    try:
        base = env.unwrapped
        for i in range(runs):
            obs, _ = env.reset(seed=seed + i)
            pb = segment_roles_rgbd(obs, env, 0, roles=["b"])["b"]
            grasp = pose_to_matrix(base.keyframe_tcp_poses()["pick"])[0].double()
            kf = next(k for k in base.keyframes(0) if k.kind == "pick")
            yield Observation(pb, invert_transform(grasp).numpy(), kf.instruction, f"seed {seed + i}")
    finally:
        env.close()


def file_observations(path: str, runs: int) -> Iterator[Observation]:
    """Pick samples of a training-set file, cycled to `runs`."""
    from ms_imagine.dataset import read_training_set

    samples = [s for s in read_training_set(path)[0] if s.kind == "pick"]
    if not samples:
        raise ValueError(f"{path}: no pick samples")
    for i in range(runs):
        s = samples[i % len(samples)]
        yield Observation(s.pb, s.Tb.astype(np.float64), s.instruction, s.source)


# ---------------------------------------------------------------------------------------------------------------


def pickpart_checkpoints(root: Optional[str], kinds) -> dict[str, Path]:
    """{kind: checkpoint} of --checkpoint, else of PickPart-v1's shipped models."""
    from ms_imagine.policies.loading import checkpoint_paths as in_folder, shipped_models

    folder = Path(root) if root else shipped_models(ENV_ID)  # PickPart-v1's MODELS
    if folder is None or not folder.is_dir():
        raise FileNotFoundError(
            f"no pick-part checkpoint folder {folder or f'(no shipped models of {ENV_ID})'}; pass --checkpoint DIR holding pick.pt / place.pt or the "
            "training folders pick/ and place/ (BENCHMARKS.md, pick-part, has the commands that train them)")
    try:
        return in_folder(str(folder), kinds)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{e}; --kinds chooses the rows") from None


def _summary(values: list[float], scale: float = 1.0) -> dict:
    a = np.asarray(values, dtype=np.float64) * scale
    return {"min": float(a.min()), "mean": float(a.mean()), "max": float(a.max())}


def evaluate(policy, observations, args: Args, gripper_points: torch.Tensor, gripper_hold: torch.Tensor) -> dict:
    """Run the protocol; returns {kind: {"rot_err_deg", "trans_err_cm", "runs", "per_run"}}."""
    import torch
    from ms_imagine.geometry import rigid_fit

    from tqdm import tqdm

    from ms_imagine.dataset import conditioning_text, preprocess_cloud
    from ms_imagine.geometry import random_rotations

    lo, hi = args.keep
    if not 0 < lo <= hi <= 1:
        raise ValueError(f"--keep {args.keep}: need 0 < lo <= hi <= 1")
    gen = torch.Generator().manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    models = {"pick": policy.pick_model, "place": policy.place_model}
    per_run: dict[str, list] = {k: [] for k in args.kinds}
    bar = tqdm(total=args.runs, desc="eval-pickpart", dynamic_ncols=True, disable=args.quiet)
    for i, ob in enumerate(observations):
        R_a, R_b = random_rotations(2, generator=gen, dtype=torch.float64)
        keep_b = rng.choice(len(ob.pb), size=max(3, int(round(rng.uniform(lo, hi) * len(ob.pb)))), replace=False)
        keep_a = rng.choice(len(gripper_points), size=max(3, int(round(rng.uniform(lo, hi) * len(gripper_points)))),
                            replace=False)
        pb = torch.as_tensor(ob.pb[np.sort(keep_b)], dtype=torch.float64)
        pa = gripper_points[np.sort(keep_a)]
        hold = gripper_hold[np.sort(keep_a)]
        text = conditioning_text("pick", ob.instruction)
        c_b = pb[:, :3].mean(0)
        X_true = true_object_in_gripper(torch.as_tensor(ob.Tb), c_b)
        noise_seed = int(torch.randint(0, 2**31 - 1, (1,), generator=gen))
        for kind in args.kinds:
            m = models[kind]
            g = torch.Generator().manual_seed(noise_seed)  # the same downsampling / noise stream for both rows
            vs = m.cfg.voxel_size
            tf = m.frame_templates
            pa_c, ia, c_a, fr_a = preprocess_cloud(pa, m.cfg.num_points, vs, rotation=R_a, generator=g, with_frame=True,
                                                   frame_of=tf.frame_of("pa", ob.instruction) if tf else None)
            pb_c, _, _, fr_b = preprocess_cloud(pb, m.cfg.num_points, vs, rotation=R_b, generator=g, with_frame=True,
                                                frame_of=tf.frame_of("pb", ob.instruction) if tf else None)
            dev = policy.device
            kw = dict(a_hold=hold[ia][None].to(dev, torch.float32)) if kind == "pick" else {}
            out = m.sample(pa_c[None].to(dev), pb_c[None].to(dev), [text], steps=args.flow_steps, generator=g,
                           frames=(fr_a[None].to(dev), fr_b[None].to(dev)) if m.cfg.dense_frames else None, **kw)
            out = out[0].double().cpu()
            n_a = pa_c.shape[0]
            fb = rigid_fit(pb_c[:, :3].double(), out[n_a:])
            if kind == "pick":
                X = pick_object_in_gripper(fb.T, R_b)
                rmse_a = 0.0
            else:
                fa = rigid_fit(pa_c[:, :3].double(), out[:n_a])
                X = place_object_in_gripper(fa.T, fb.T, R_a, R_b, c_a)
                rmse_a = float(fa.rmse)
            rot, trans = rigid_error(X, X_true, symmetric=args.gripper_symmetric)
            per_run[kind].append({"source": ob.source, "instruction": ob.instruction, "rot_err_deg": rot,
                                  "trans_err_cm": 100 * trans, "fit_rmse_b_mm": 1000 * float(fb.rmse),
                                  "fit_rmse_a_mm": 1000 * rmse_a})
        bar.update(1)
        if per_run[args.kinds[0]]:
            r = per_run[args.kinds[0]]
            bar.set_postfix({f"{args.kinds[0]} rot": f"{np.mean([e['rot_err_deg'] for e in r]):.2f}",
                             "cm": f"{np.mean([e['trans_err_cm'] for e in r]):.2f}"})
    bar.close()
    results = {}
    for kind, runs in per_run.items():
        by_text: dict[str, list] = {}
        for e in runs:
            by_text.setdefault(e["instruction"], []).append(e)
        results[kind] = {
            "rot_err_deg": _summary([e["rot_err_deg"] for e in runs]),
            "trans_err_cm": _summary([e["trans_err_cm"] for e in runs]),
            "runs": len(runs),
            "by_instruction": {t: {"runs": len(v), "rot_err_deg_mean": float(np.mean([e["rot_err_deg"] for e in v])),
                                   "trans_err_cm_mean": float(np.mean([e["trans_err_cm"] for e in v]))}
                               for t, v in sorted(by_text.items())},
            "per_run": runs,
        }
    return results


def format_table(results: dict, header: str = "") -> str:
    def row(label, rot, trans):
        return f"{label:<14}" + "".join(f"{v:>8.2f}" for v in rot) + "     " + "".join(f"{v:>8.2f}" for v in trans)

    lines = [header] if header else []
    lines.append(f"{'':<14}{'rotation error (deg)':^24}     {'translation error (cm)':^24}")
    lines.append(f"{'':<14}" + "".join(f"{h:>8}" for h in ("min", "mean", "max")) + "     "
                 + "".join(f"{h:>8}" for h in ("min", "mean", "max")))
    for kind in KINDS:
        if kind not in results:
            continue
        r = results[kind]
        lines.append(row(f"{kind}  ours", [r["rot_err_deg"][k] for k in ("min", "mean", "max")],
                         [r["trans_err_cm"][k] for k in ("min", "mean", "max")]))
        lines.append(row(f"{kind}  paper", PAPER[kind]["rot_err_deg"], PAPER[kind]["trans_err_cm"]))
    return "\n".join(lines)


def main(args: Args) -> int:
    import torch

    from ms_imagine.gripper import gripper_cloud
    from ms_imagine.policy.policy import Policy

    from ms_imagine.policy.checkpoint import CheckpointError

    for flag, value in (("--runs", args.runs), ("--flow-steps", args.flow_steps), ("--camera-size", args.camera_size)):
        at_least(flag, value, 1)
    if not 0 < args.keep[0] <= args.keep[1] <= 1:
        raise UsageError(f"--keep must be 0 < lo <= hi <= 1; got {args.keep}")
    kinds = tuple(dict.fromkeys(args.kinds))
    if not kinds:
        raise UsageError("--kinds is empty; give pick, place or both")
    args.kinds = kinds
    seed_range("--seed", args.seed, count=args.runs)
    torch_device("--device", args.device)
    if args.data is not None:
        input_file("--data", args.data)
    if args.json is not None:
        from ms_imagine.policies.loading import input_paths, shipped_models

        models = [args.checkpoint or shipped_models(ENV_ID)]
        output_file("--json", args.json, inputs=[args.data, *input_paths(m for m in models if m is not None)])
    try:
        paths = pickpart_checkpoints(args.checkpoint, kinds)
        policy = Policy.from_checkpoints(pick=paths.get("pick"), place=paths.get("place"), seed=args.seed,
                                         device=args.device)
    except (FileNotFoundError, CheckpointError, ValueError) as e:
        raise UsageError(f"--checkpoint: {e}") from None
    if policy.gripper is not None:  # the pick checkpoint's canonical gripper cloud and its held positions
        g_points = torch.as_tensor(policy.gripper["points"]).double()
        g_hold = torch.as_tensor(policy.gripper["hold"]).double()
    else:  # place only: the shipped canonical cloud, which pick samples hold at its own coordinates (T_a = I)
        g_points = torch.as_tensor(gripper_cloud()).double()
        g_hold = g_points[:, :3].clone()
    for kind in kinds:
        trained = set(((policy.info.get(kind) or {}).get("data_summary") or {}).get("kinds", {}))
        if trained and trained != {"pick"}:
            print(f"warning: the {kind} checkpoint was trained on {sorted(trained)} samples, not pick samples",
                  file=sys.stderr)
        files = {str(Path(f).resolve()) for f in ((policy.info.get(kind) or {}).get("data_summary") or {}).get("files", [])}
        if args.data and str(Path(args.data).resolve()) in files:
            print(f"warning: --data {args.data} is a training file of the {kind} checkpoint (not held out)",
                  file=sys.stderr)
    obs = (file_observations(args.data, args.runs) if args.data
           else env_observations(args.seed, args.runs, args.camera_size))
    t0 = time.perf_counter()
    results = evaluate(policy, obs, args, g_points, g_hold)
    wall = time.perf_counter() - t0
    steps = {k: args.flow_steps or getattr(policy, f"{k}_model").cfg.sample_steps for k in kinds}
    where = f"{args.data} (pick samples)" if args.data else f"held-out {ENV_ID} seeds {args.seed}-{args.seed + args.runs - 1}"
    header = (f"{ENV_ID} pick-part ablation: {args.runs} runs on {where}; random SO(3) rotation + random "
              f"downsampling (keep {args.keep[0]:.0%}-{args.keep[1]:.0%}); Euler steps "
              + ", ".join(f"{k} {v}" for k, v in steps.items())
              + ("" if args.gripper_symmetric else "; strict (no gripper symmetry)"))
    print(format_table(results, header))
    print(f"({wall:.1f} s)")
    if args.json:
        payload = {
            **results,
            "paper": {k: {m: dict(zip(("min", "mean", "max"), v)) for m, v in PAPER[k].items()} for k in KINDS},
            "protocol": {"env_id": ENV_ID, "runs": args.runs, "seed": args.seed, "data": args.data,
                         "keep": list(args.keep), "steps": steps, "gripper_symmetric": args.gripper_symmetric,
                         "camera_size": args.camera_size},
            "checkpoints": {k: str(v) for k, v in paths.items()},
            "seconds": wall,
        }
        from ms_imagine.usage import write_json

        write_json(args.json, payload)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(run(Args, main))
