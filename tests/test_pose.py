"""The direct relative-pose baseline (ms_imagine.policy.pose): its action math and its place in the loop.

- the SO(3) exponential and logarithm invert each other, up to the half-turn;
- the model always outputs a proper rigid transform: the P_b part of its goal cloud is a rotation (det +1) and a
  translation of the input, whatever the weights and the number of steps;
- its training targets are the imagination model's (the same items, the pose fitted exactly);
- trained by `ms-imagine train --predicts pose`, it loads into the same Policy and is told apart from an imagination
  checkpoint by `ms-imagine eval --policy`.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ms_imagine.dataset import ImagineDataset, make_toy_set
from ms_imagine.geometry import random_rotations, rigid_fit, rotation_angle_deg, so3_exp, so3_log
from ms_imagine.policy import Policy, get_config
from ms_imagine.policy.model import make_model
from ms_imagine.policy.pose import PoseModel
from ms_imagine.policy.train import Args as TrainArgs, main as train_main
from ms_imagine.usage import UsageError

torch.set_num_threads(1)

TINY = dict(num_points=64, encoder_channels=(32, 32), encoder_global=32, gen_channels=(32, 32), predicts="pose")


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("pose")
    pick = make_toy_set(root / "pick.h5", samples_per_task=3, objects=["hammer", "wrench"], num_object_points=300)
    place = make_toy_set(root / "place.h5", samples_per_task=3, objects=["hammer", "wrench"],
                         kinds=("preplace", "place"), num_object_points=300)
    return pick, place


def test_so3_exp_and_log_invert_each_other():
    R = random_rotations(500, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    w = so3_log(R)
    assert w.shape == (500, 3) and float(w.norm(dim=-1).max()) <= np.pi + 1e-9
    assert (so3_exp(w) - R).abs().max() < 1e-9
    half = so3_exp(torch.tensor([[0.0, 0.0, np.pi]], dtype=torch.float64))  # the ill-conditioned end
    assert (so3_exp(so3_log(half)) - half).abs().max() < 1e-9
    assert np.allclose(so3_exp(np.zeros((2, 3))), np.eye(3))  # numpy in, numpy out


@pytest.mark.parametrize("kind", ["pick", "place"])
def test_pose_model_outputs_a_proper_rigid_transform(toy, kind):
    torch.manual_seed(0)
    cfg = get_config("cpu", **TINY)
    model = make_model(cfg, kind).eval()
    assert isinstance(model, PoseModel) and model.holds_a
    ds = ImagineDataset(toy[0] if kind == "pick" else toy[1], kind, cfg.num_points, place_frame=cfg.place_frame,
                        rotate_a=kind != "pick")
    batch = [ds[i] for i in range(3)]
    pa, pb = torch.stack([b["pa"] for b in batch]), torch.stack([b["pb"] for b in batch])
    frames = (torch.stack([b["frame_a"] for b in batch]), torch.stack([b["frame_b"] for b in batch]))
    hold = torch.stack([b["target"][:64] for b in batch]) if kind == "pick" else None
    for steps in (1, 7):
        out, (R, p) = model.sample(pa, pb, ["t"] * 3, steps=steps, a_hold=hold, frames=frames, return_pose=True,
                                   generator=torch.Generator().manual_seed(steps))
        eye = torch.eye(3).expand(3, 3, 3)
        assert torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-5)
        assert torch.allclose(torch.linalg.det(R), torch.ones(3), atol=1e-5)
        fit = rigid_fit(pb[..., :3].double(), out[:, 64:].double())
        assert float(fit.rmse.max()) < 1e-5  # the object's part is exactly a rigid image of the input
        held = hold if kind == "pick" else pa[..., :3] @ frames[0]
        assert torch.allclose(out[:, :64], held, atol=1e-6)


def test_pose_loss_is_zero_only_for_the_true_velocity(toy):
    """The loss is the squared error against the geodesic path's velocity: an oracle network that returns that
    velocity scores 0."""
    torch.manual_seed(1)
    cfg = get_config("cpu", **TINY)
    model = PoseModel(cfg, "place")
    ds = ImagineDataset(toy[1], "place", 64, place_frame="placement")
    b = [ds[0], ds[1]]
    pa, pb, target = (torch.stack([x[k] for x in b]) for k in ("pa", "pb", "target"))
    frames = (torch.stack([x["frame_a"] for x in b]), torch.stack([x["frame_b"] for x in b]))
    goal = rigid_fit(pb[..., :3].double(), target[:, 64:].double())

    def oracle(R, p, t, ctx):
        # the constant-velocity path from (R, p) at time t reaches the goal at t = 1
        body = so3_log(R.double().transpose(1, 2) @ goal.R)
        omega = (R.double() @ body[..., None])[..., 0] / (1 - t.double())[:, None]
        return omega.float(), ((goal.t - p.double()) / (1 - t.double())[:, None]).float()

    model.velocity = oracle
    loss = model(pa, pb, target, ["t", "t"], t=torch.tensor([0.3, 0.6]), frames=frames)
    assert float(loss) < 1e-6
    out, (R, p) = model.sample(pa, pb, ["t", "t"], steps=5, frames=frames, return_pose=True)
    assert float(rotation_angle_deg(R.double() @ goal.R.transpose(1, 2)).max()) < 0.05  # float32 steps
    assert float((p.double() - goal.t).norm(dim=-1).max()) < 1e-5


def test_pose_model_trains_loads_and_is_its_own_policy(tmp_path, toy):
    from ms_imagine.policies.loading import load_policy

    pick_pt = train_main(TrainArgs(data=[toy[0]], kind="pick", steps=3, out=tmp_path / "pick", batch_size=2,
                                   num_points=64, predicts="pose", quiet=True))["model"]
    place_pt = train_main(TrainArgs(data=[toy[1]], kind="place", steps=3, out=tmp_path / "place", batch_size=2,
                                    num_points=64, predicts="pose", quiet=True))["model"]
    policy = Policy.from_checkpoints(pick=pick_pt, place=place_pt, steps=3)
    assert isinstance(policy.pick_model, PoseModel) and isinstance(policy.place_model, PoseModel)
    rng = np.random.default_rng(0)
    from ms_imagine.dataset import toy_object_cloud

    obj, placement = toy_object_cloud("hammer", 300, rng), toy_object_cloud("wrench", 300, rng)
    placement[:, 0] += 0.3
    grasp = policy.predict_pick(obj, "pick up the hammer", candidates=3)
    place = policy.predict_place(placement, obj, "put the hammer down", np.eye(4), candidates=3)
    for T in (grasp.pose, place.motion):
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) and np.linalg.det(T[:3, :3]) > 0.999
    assert load_policy(str(tmp_path), 0, 3, policy="pose").place_model.kind == "place"
    with pytest.raises(UsageError, match="--policy imagine needs 'points' models"):
        load_policy(str(tmp_path), 0, 3, policy="imagine")


def test_the_shipped_pose_models_are_the_rlbench_tasks_default():
    """`ms-imagine eval --policy pose` on an RLBench task loads ms_imagine/checkpoints/rlbench_pose (the task's
    MODELS + "_pose"), trained on the six tasks' demos; the imagination default is a different folder."""
    from ms_imagine.policies.loading import load_policy, shipped_models

    folder = shipped_models("StackWine-v1", "pose")
    assert folder is not None and folder.name == "rlbench_pose"
    assert shipped_models("StackWine-v1", "imagine").name == "rlbench"
    assert shipped_models("MugTree-v1", "pose") is None
    policy = load_policy(folder, 0, None, policy="pose")
    assert isinstance(policy.pick_model, PoseModel) and isinstance(policy.place_model, PoseModel)
    assert "StackWine-v1" in policy.info["place"]["data_summary"]["env_ids"]
