"""Frames registered to a template (ImagineConfig.frame_source "template") and the colour cue (colour_cue)."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from ms_imagine.dataset import ImagineDataset, make_toy_set, toy_object_cloud
from ms_imagine.frames import pca_frame
from ms_imagine.geometry import random_rotations, rotation_angle_deg, transform_points
from ms_imagine.template_frames import FrameTemplates, word_overlap


def _pose(rng) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = random_rotations(1, torch.Generator().manual_seed(int(rng.integers(1 << 30))),
                                 dtype=torch.float64)[0].numpy()
    T[:3, 3] = rng.uniform(-0.3, 0.3, 3)
    return T


def _view(obj: str, pose: np.ndarray, rng) -> np.ndarray:
    """Fresh surface points of a toy object at a world pose (another episode's view of it)."""
    return transform_points(pose, toy_object_cloud(obj, 600, rng)[:, :3].astype(np.float64))


def _sample(env: str, instruction: str, pb: np.ndarray):
    return SimpleNamespace(env_id=env, instruction=instruction, pb=pb)


def _two_tasks(rng):
    poses = {"hammer": _pose(rng), "wrench": _pose(rng)}
    samples = [_sample("Hammer-v1", "put the hammer in the box", _view("hammer", poses["hammer"], rng)),
               _sample("Mug-v1", "hang the mug on the tree", _view("wrench", poses["wrench"], rng))]
    return FrameTemplates.from_samples(samples, parts=("pb",)), poses


def test_a_template_frame_is_the_turn_from_the_template_so_every_episode_gets_the_same_canonical_pose():
    rng = np.random.default_rng(0)
    templates, poses = _two_tasks(rng)
    for obj, text in (("hammer", "put the hammer in the box"), ("wrench", "hang the red mug on the tree")):
        for _ in range(3):
            W = _pose(rng)
            xyz = _view(obj, W, rng)
            frame = templates.frame(xyz - xyz.mean(0), "pb", text).double()
            expected = torch.from_numpy(W[:3, :3] @ poses[obj][:3, :3].T)  # template -> this view
            assert float(rotation_angle_deg(frame.T @ expected)) < 3.0
            assert abs(float(torch.linalg.det(frame)) - 1.0) < 1e-4


def test_a_cloud_framed_again_is_registered_once_and_its_frame_is_the_same(monkeypatch):
    """A policy frames the same observed cloud at the preplace and at the place: the second is the first's result."""
    rng = np.random.default_rng(3)
    templates, _ = _two_tasks(rng)
    calls = []
    register = templates._register
    monkeypatch.setattr(templates, "_register", lambda *a: calls.append(a[1:]) or register(*a))
    xyz = _view("hammer", _pose(rng), rng)
    xyz -= xyz.mean(0)
    first, fit = templates.registered(xyz, "pb", "put the hammer in the box")
    kept = first.clone()
    first[0, 0] = 7.0  # a caller's change to its rotation does not reach the next caller
    again, fit_again = templates.registered(xyz.copy(), "pb", "put the hammer in the box")
    other = templates.frame(xyz[:-1], "pb", "put the hammer in the box")
    assert calls == [("pb", "Hammer-v1"), ("pb", "Hammer-v1")]  # the cloud, then another cloud
    assert torch.equal(again, kept) and fit_again == fit
    assert float(rotation_angle_deg(again.T @ other.double())) < 3.0


def test_a_symmetric_object_keeps_the_templates_own_pose_among_the_turns_that_fit_it_alike():
    """A flat disc fits itself at any spin about its axis: the frame is then the turn nearest the template's own pose
    (here none), whatever spin the view has, where a best fit would pick any of them; a disc turned on its edge is
    no such tie and gets its turn."""
    rng = np.random.default_rng(4)

    def disc(n=1500):
        r, a = np.sqrt(rng.uniform(0, 1, n)) * 0.1, rng.uniform(0, 2 * np.pi, n)
        return np.stack([r * np.cos(a), r * np.sin(a), rng.normal(0, 0.001, n)], 1)

    templates = FrameTemplates.from_samples([_sample("Plate-v1", "put the plate in the rack", disc())], ("pb",))
    for yaw in (0.4, 1.3, 2.5):
        spin = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        frame = templates.frame(disc() @ spin.T, "pb", "put the plate in the rack").double()
        assert float(rotation_angle_deg(frame)) < 3.0
    on_edge = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # 90 deg about x: no spin of the template fits it
    frame = templates.frame(disc() @ on_edge.T, "pb", "put the plate in the rack").double().numpy()
    assert abs(abs(frame[:, 2] @ on_edge[:, 2]) - 1.0) < 0.01  # the disc's axis found where it now points


def test_a_cloud_its_template_does_not_fit_gets_its_pca_frame():
    rng = np.random.default_rng(1)
    templates, _ = _two_tasks(rng)
    blob = rng.normal(size=(2000, 3))
    blob = 0.15 * blob / np.linalg.norm(blob, axis=1, keepdims=True) * np.array([1.0, 0.8, 0.6])  # an ellipsoid shell
    rotation, fit = templates.registered(blob, "pb", "put the hammer in the box")
    assert rotation is None and fit < 0.5
    frame = templates.frame(blob, "pb", "put the hammer in the box")
    assert torch.allclose(frame, pca_frame(torch.from_numpy(blob)[None])[1][0].float(), atol=1e-5)


def test_the_instruction_picks_the_task_whose_words_it_shares():
    rng = np.random.default_rng(2)
    templates, _ = _two_tasks(rng)
    assert templates.task_of("hang the green mug on the tree") == "Mug-v1"
    assert templates.task_of("put a hammer in the box") == "Hammer-v1"
    assert word_overlap("a b c", "a b d") == pytest.approx(0.5)
    with pytest.raises(ValueError, match="no templates of part 'pa'"):
        templates.registered(np.zeros((20, 3)), "pa", "put the hammer in the box")


def test_templates_ride_in_a_weights_only_checkpoint_and_are_required_there(tmp_path):
    from ms_imagine.policy.checkpoint import CheckpointError, model_from_checkpoint, save_checkpoint
    from ms_imagine.policy.config import get_config
    from ms_imagine.policy.model import make_model

    rng = np.random.default_rng(3)
    templates, _ = _two_tasks(rng)
    cfg = get_config("cpu", num_points=32, frame_source="template")
    model = make_model(cfg, "place")
    path = save_checkpoint(tmp_path / "m.pt", model, step=1, data_summary={}, templates=templates.to_dict())
    loaded = model_from_checkpoint(path)
    assert sorted(loaded.frame_templates.clouds["pb"]) == ["Hammer-v1", "Mug-v1"]
    assert np.allclose(loaded.frame_templates.clouds["pb"]["Mug-v1"], templates.clouds["pb"]["Mug-v1"], atol=1e-6)
    assert loaded.frame_templates.texts == templates.texts
    bare = save_checkpoint(tmp_path / "bare.pt", model, step=1, data_summary={})
    with pytest.raises(CheckpointError, match="templates"):
        model_from_checkpoint(bare)


def test_an_evaluation_of_models_trained_with_template_frames_and_the_cue_says_so_in_its_title(tmp_path):
    """Report's rows are titled by the policy: models trained otherwise than the shipped ones get their own title."""
    from ms_imagine.policies.imagine import ImagineOptions, ImaginePolicy
    from ms_imagine.policy.checkpoint import save_checkpoint
    from ms_imagine.policy.config import get_config
    from ms_imagine.policy.model import make_model

    templates, _ = _two_tasks(np.random.default_rng(4))
    for name, overrides in (("plain", {}), ("both", dict(frame_source="template", colour_cue=True))):
        for kind in ("pick", "place"):
            cfg = get_config("cpu", num_points=32, **overrides)
            save_checkpoint(tmp_path / name / f"{kind}.pt", make_model(cfg, kind), step=1, data_summary={},
                            templates=templates.to_dict() if overrides else None)
    title = {name: ImaginePolicy.title(ImagineOptions(checkpoint=str(tmp_path / name), refine="none"))
             for name in ("plain", "both")}
    assert title == {"plain": "Imagination Policy (ms-imagine)",
                     "both": "Imagination Policy with template frames and a colour cue (ms-imagine)"}


def test_template_frames_make_a_training_draw_exactly_invariant_to_its_rotation(tmp_path):
    path = make_toy_set(tmp_path / "place.h5", samples_per_task=2, objects=["hammer", "wrench"],
                        kinds=("place",), num_object_points=300)
    ds = ImagineDataset(path, "place", 2048, place_frame="placement")  # more points than voxels: every voxel drawn
    ds.templates = FrameTemplates.from_samples(ds.samples, ("pa", "pb"))
    torch.manual_seed(0)
    a, b = ds[1], ds[1]
    assert not torch.allclose(a["rot_a"], b["rot_a"])
    for part in ("pa", "pb"):
        ca = (a[part][:, :3].double() @ a[f"frame_{part[1]}"].double()).numpy()
        cb = (b[part][:, :3].double() @ b[f"frame_{part[1]}"].double()).numpy()
        assert np.allclose(np.unique(ca.round(5), axis=0), np.unique(cb.round(5), axis=0), atol=2e-5)
    assert torch.allclose(torch.unique(a["target"].double().round(decimals=4), dim=0),
                          torch.unique(b["target"].double().round(decimals=4), dim=0), atol=2e-4)


def test_frame_source_template_needs_pca_frames():
    from ms_imagine.policy.config import get_config

    with pytest.raises(ValueError, match="frame_source"):
        get_config("cpu", frame_source="template", dense_frames=False, place_frame="world")
    with pytest.raises(ValueError, match="frame_source"):
        get_config("cpu", frame_source="registered")
    with pytest.raises(ValueError, match="frame_flips"):
        get_config("cpu", frame_source="template", frame_flips=True)


# --- the colour cue ---------------------------------------------------------------------------------------------

def test_the_colour_cue_marks_the_named_colour_whatever_the_colour():
    from ms_imagine.policy.config import get_config
    from ms_imagine.policy.encoders import colour_cues

    cfg = get_config("cpu", colour_cue=True)
    rgb = torch.tensor([[0.0, 0.5, 1.0], [1.0, 1.0, 0.0], [0.0, 0.5, 1.0], [0.7, 0.7, 0.7]])  # azure yellow azure
    points = torch.cat([torch.zeros(4, 3), rgb], 1)[None].expand(3, 4, 6)
    cue = colour_cues(cfg, points, ["place: put the plate between the azure pillars",
                                    "place: put the plate between the yellow pillars",
                                    "place: put the phone on the base"])
    assert cue.shape == (3, 4, 1)
    assert cue[0, :, 0].tolist() == [1.0, 0.0, 1.0, 0.0]
    assert cue[1, :, 0].tolist() == [0.0, 1.0, 0.0, 0.0]
    assert cue[2].sum() == 0
    assert colour_cues(get_config("cpu"), points, ["x"] * 3) is None


def test_a_model_with_the_colour_cue_reads_it_and_an_encoder_refuses_to_go_without_it():
    from ms_imagine.policy.config import get_config
    from ms_imagine.policy.encoders import colour_cues
    from ms_imagine.policy.model import make_model

    torch.manual_seed(0)
    cfg = get_config("cpu", num_points=16, colour_cue=True)
    model = make_model(cfg, "place").eval()
    pa = torch.cat([torch.randn(1, 16, 3) * 0.05, torch.rand(1, 16, 3)], -1)
    pa[0, :8, 3:] = torch.tensor([0.0, 0.5, 1.0])  # half azure, half yellow
    pa[0, 8:, 3:] = torch.tensor([1.0, 1.0, 0.0])
    pb = torch.cat([torch.randn(1, 16, 3) * 0.05, torch.rand(1, 16, 3)], -1)
    text = ["place: put the plate between the azure pillars"]
    cue = colour_cues(cfg, pa, text)
    assert cue[0, :8].all() and not cue[0, 8:].any()
    with torch.no_grad():
        assert not torch.allclose(model.phi_a(pa, cue=cue), model.phi_a(pa, cue=1 - cue))
        out = model.sample(pa, pb, text, steps=2)
    assert out.shape == (1, 32, 3) and torch.isfinite(out).all()
    with pytest.raises(ValueError, match="colour cue"):
        model.phi_a(pa)
    with pytest.raises(ValueError, match="colour_cue"):
        get_config("cpu", colour_cue=True, use_color=False)


@pytest.mark.parametrize("env_id, kind, part", [("PhoneOnBase-v1", "pick", "pb"), ("PhoneOnBase-v1", "preplace", "pa"),
                                                ("PutPlateInColoredDishRack-v1", "preplace", "pa")])
def test_on_the_shipped_demos_every_views_vertical_lands_on_one_canonical_axis(env_id, kind, part):
    """The shipped RLBench demos: the world's vertical, in each of the 10 views' template frames, stays within 2 deg
    of the first view's (the PCA frames of the same views swing it by more than 10 deg)."""
    from pathlib import Path

    from ms_imagine.dataset import read_training_set

    demos = Path(__file__).resolve().parents[1] / "ms_imagine" / "checkpoints" / "rlbench" / "demos.h5"
    samples = [s for s in read_training_set(demos)[0] if s.env_id == env_id and s.kind == kind]
    templates = FrameTemplates.from_samples(samples, ("pa", "pb"))
    up = {"template": [], "pca": []}
    for s in samples:
        xyz = getattr(s, part)[:, :3].astype(np.float64)
        xyz = xyz - xyz.mean(0)
        up["template"].append(templates.frame(xyz, part, s.instruction).double().numpy().T @ [0.0, 0.0, 1.0])
        up["pca"].append(pca_frame(torch.from_numpy(xyz)[None])[1][0].numpy().T @ [0.0, 0.0, 1.0])
    spread = {k: max(np.degrees(np.arccos(np.clip(u @ v[0], -1.0, 1.0))) for u in v) for k, v in up.items()}
    assert len(samples) == 10 and spread["template"] < 2.0 and spread["pca"] > 10.0, spread


def test_the_shipped_rlbench_pair_is_the_template_frame_pair_with_the_colour_cue():
    """BENCHMARKS reports the shipped RLBench models as trained with frame_source "template" and colour_cue: both
    checkpoints say so, and their templates frame every one of the six tasks they were trained on."""
    from ms_imagine.policies.loading import CHECKPOINT_DIR
    from ms_imagine.policy.checkpoint import load_checkpoint

    for kind, parts in (("pick", ["pb"]), ("place", ["pa", "pb"])):
        ckpt = load_checkpoint(CHECKPOINT_DIR / "rlbench" / f"{kind}.pt")
        assert ckpt["config"]["frame_source"] == "template" and ckpt["config"]["colour_cue"], kind
        templates = FrameTemplates.from_dict(ckpt["templates"])
        assert sorted(templates.clouds) == parts
        assert all(sorted(by_env) == sorted(ckpt["data_summary"]["env_ids"]) and len(by_env) == 6
                   for by_env in templates.clouds.values()), kind
