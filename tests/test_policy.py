"""Tests of the Imagination Policy model, its data set and its training entry point (CPU, small, fast).

Tolerances:
- exact algebra (actions from a perfect generation, equivariance with an invariant-by-design encoder on the same
  points): 1e-3 deg and 1e-3 mm (float32 networks, float64 fits);
- overfitting one sample: < 2 mm mean point error (the issue's target);
- a toy model under the full inference pipeline (voxel downsampling picks other points when the input rotates):
  see test_trained_toy_model_rotations.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import tyro

from ms_imagine.dataset import (ImagineDataset, TrainingSetError, conditioning_text, make_toy_set,
                                merge_training_sets, read_training_set, write_training_set)
from ms_imagine.geometry import invert_transform, random_rotations, rotation_angle_deg, transform_points
from ms_imagine.policy import (CheckpointError, ClipUnavailableError, ConfigMismatchError, ImaginationModel,
                               ImagineConfig, Policy, get_config, load_checkpoint, model_from_checkpoint,
                               save_checkpoint)
from ms_imagine.policy.actions import fit_parts, pick_pose_world, place_motion_world, translation
from ms_imagine.policy.encoders import PointEncoder
from ms_imagine.frames import pca_frame
from ms_imagine.policy.language import ClipTextEncoder, HashedTextEncoder, LanguageEncoder
from ms_imagine.policy.pvcnn import devoxelize, voxelize
from ms_imagine.policy.train import Args, main as train_main
from ms_imagine.usage import UsageError

torch.set_num_threads(1)  # the machine's 2 cores are shared; small ops are faster on one thread anyway

TINY_PVCNN = dict(num_points=64, encoder="pvcnn", encoder_channels=(16, 16), encoder_resolutions=(8, 4),
                  encoder_global=32, generator="pvcnn", gen_channels=(16, 16), gen_resolutions=(8, 4), dropout=0.0)
TINY_POINTNET = dict(num_points=64, encoder_channels=(32, 32), encoder_global=32, gen_channels=(32, 32))


def tiny(name: str = "cpu", **kw) -> ImagineConfig:
    return get_config(name, **{**(TINY_PVCNN if name == "paper" else TINY_POINTNET), **kw})


def random_rigid(gen: torch.Generator) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = random_rotations(1, generator=gen, dtype=torch.float64)[0]
    T[:3, 3] = torch.rand(3, generator=gen, dtype=torch.float64) - 0.5
    return T


def pose_err(A, B) -> tuple[float, float]:
    A, B = np.asarray(A, np.float64), np.asarray(B, np.float64)
    return float(rotation_angle_deg(A[:3, :3] @ B[:3, :3].T)), float(np.linalg.norm(A[:3, 3] - B[:3, 3]))


@pytest.fixture(scope="module")
def toy_pick(tmp_path_factory) -> Path:
    return make_toy_set(tmp_path_factory.mktemp("toy") / "pick.h5", samples_per_task=3, objects=["hammer", "wrench"],
                        num_object_points=400)


@pytest.fixture(scope="module")
def toy_place(tmp_path_factory) -> Path:
    return make_toy_set(tmp_path_factory.mktemp("toy") / "place.h5", samples_per_task=3,
                        objects=["hammer", "wrench"], kinds=("preplace", "place"), num_object_points=400)


# ---------------------------------------------------------------------------------------------------------------
# config


def test_config_presets_and_validation():
    paper, cpu = get_config("paper"), get_config("cpu")
    assert paper.num_points == 2048 and paper.encoder == "pvcnn" and paper.sample_steps == 1000
    assert cpu.encoder_frame == "pca" and cpu.sample_steps <= 50
    assert paper.feat_dim + paper.lang_dim + paper.time_dim + paper.mask_dim + 3 == 163
    assert ImagineConfig.from_dict(cpu.to_dict()) == cpu
    for field, value in [("num_points", 0), ("encoder", "dgcnn"), ("encoder_frame", "so3"), ("noise_std", -1.0),
                         ("gen_channels", ()), ("time_dim", 31), ("lr_schedule", "step")]:
        with pytest.raises(ValueError, match=field):
            cpu.replace(**{field: value})
    with pytest.raises(ValueError, match="clip_path"):
        cpu.replace(language="clip")
    with pytest.raises(ValueError, match="gen_resolutions"):
        paper.replace(gen_resolutions=(8,))
    with pytest.raises(ValueError, match="encoder_align"):
        paper.replace(encoder_align=True)  # raw xyz: nothing to align
    with pytest.raises(ValueError, match="dense_frames"):
        cpu.replace(encoder_frame="vn")  # a learned frame: no PCA frames to compute
    assert cpu.replace(encoder_frame="vn", dense_frames=False).place_frame == "placement"
    with pytest.raises(ValueError, match="unknown config"):
        get_config("gpu")


# ---------------------------------------------------------------------------------------------------------------
# PVCNN primitives and encoders


def test_voxelize_average_and_trilinear_devoxelize():
    gen = torch.Generator().manual_seed(0)
    coords = torch.rand(2, 500, 3, generator=gen) - 0.5
    ones = torch.ones(2, 4, 500)
    grid, norm = voxelize(ones, coords, 8)
    occupied = grid[:, 0] > 0
    assert torch.allclose(grid[:, :, occupied[0]][0], torch.ones(1)) and norm.min() >= 0 and norm.max() <= 7
    # a grid holding a linear function of the voxel index is read back exactly by trilinear interpolation,
    # which pins down the (x, y, z) axis order of grid_sample
    r = 6
    idx = torch.arange(r, dtype=torch.float32)
    lin = torch.stack(torch.meshgrid(idx, idx * 2, idx * 3, indexing="ij"))[None]  # channels: x, 2y, 3z
    pts = torch.rand(1, 100, 3, generator=gen) * (r - 1)
    out = devoxelize(lin, pts)
    assert torch.allclose(out[0].T, pts[0] * torch.tensor([1.0, 2.0, 3.0]), atol=1e-4)


@pytest.mark.parametrize("preset,frame", [("paper", "none"), ("paper", "pca"), ("cpu", "pca"), ("cpu", "none"),
                                          ("cpu", "vn")])
def test_encoder_shapes_permutation_and_invariance(preset, frame):
    cfg = tiny(preset, encoder_frame=frame, **({"place_frame": "world"} if frame == "none" else {}),
               **({"dense_frames": False} if frame == "vn" else {}))
    torch.manual_seed(0)
    enc = PointEncoder(cfg).eval()
    x = make_toy_cloud(2, 64)
    out = enc(x)
    assert out.shape == (2, 64, cfg.feat_dim)
    perm = torch.randperm(64)
    assert torch.allclose(enc(x[:, perm]), out[:, perm], atol=1e-5)  # permutation-equivariant
    R = random_rotations(1, generator=torch.Generator().manual_seed(1))[0]
    xr = x.clone()
    xr[..., :3] = x[..., :3] @ R.T + 0.3
    diff = (enc(xr) - out).abs().max()
    if frame in ("pca", "vn"):
        assert diff < 1e-4  # rotation/translation invariant by construction
    else:
        assert diff > 1e-3  # raw xyz: only augmentation can teach invariance


def test_learned_alignment_is_a_rotation_and_keeps_invariance():
    """encoder_align: the T-Net's output is a proper rotation (the identity at initialisation, something else once its
    head has weights), and the encoder stays invariant to rotating and translating the input."""
    from ms_imagine.frames import to_canonical

    cfg = tiny("cpu", encoder_frame="pca", encoder_align=True)
    torch.manual_seed(0)
    enc = PointEncoder(cfg).eval()
    x = make_toy_cloud(2, 64)
    feats = torch.cat([to_canonical(x[..., :3]) * 10.0, x[..., 3:]], -1)
    assert torch.allclose(enc.align(feats), torch.eye(3).expand(2, 3, 3), atol=1e-6)
    torch.nn.init.normal_(enc.align.head[-1].weight, std=0.5)
    R = enc.align(feats)
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3).expand(2, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(2), atol=1e-5)
    assert (R - torch.eye(3)).abs().max() > 0.05
    g = random_rotations(1, generator=torch.Generator().manual_seed(1))[0]
    xr = x.clone()
    xr[..., :3] = x[..., :3] @ g.T - 0.2
    assert (enc(xr) - enc(x)).abs().max() < 1e-4


def test_vn_frame_is_an_equivariant_rotation():
    """The learned frame of a rotated cloud is the rotation times the frame of the cloud (so the canonical
    coordinates x @ R do not change), and it is a proper rotation, for random weights."""
    from ms_imagine.policy.vn import VNFrame

    torch.manual_seed(0)
    net = VNFrame(16)
    x = make_toy_cloud(3, 128)[..., :3].double()
    x = x - x.mean(1, keepdim=True)
    net = net.double()
    R = net(x)
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-9)
    assert torch.allclose(torch.linalg.det(R), torch.ones(3, dtype=torch.float64), atol=1e-9)
    Q = random_rotations(3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    assert torch.allclose(net(x @ Q.transpose(-1, -2)), Q @ R, atol=1e-8)
    assert (R[0] - R[1]).abs().max() > 1e-3  # not a constant: each cloud gets its own frame


def make_toy_cloud(batch: int, n: int, seed: int = 0) -> torch.Tensor:
    """Clouds of the toy hammer (asymmetric: a well-defined PCA frame) with colours."""
    from ms_imagine.dataset import toy_object_cloud

    rng = np.random.default_rng(seed)
    return torch.from_numpy(np.stack([toy_object_cloud("hammer", n, rng) for _ in range(batch)])).float()


def test_pca_frame_turns_with_the_cloud():
    x = make_toy_cloud(1, 400)[..., :3].double()
    R = random_rotations(1, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    c, E = pca_frame(x)
    c2, E2 = pca_frame(x @ R.transpose(-1, -2))
    assert torch.allclose(E2, R @ E, atol=1e-8) and torch.allclose(torch.linalg.det(E), torch.ones(1, dtype=E.dtype))


def test_pca_frame_ignores_a_mirror_symmetric_axis():
    """A box with a bump on +y and a step on +z is mirror-symmetric in x: its x third moment is ~0.  The frame's
    signs are read on y and z and x follows from handedness, so random draws of its points rarely flip the frame;
    reading the signs of the two largest axes (x and y) instead flips it in a large share of the draws."""
    g = torch.Generator().manual_seed(0)
    dense = torch.rand(20000, 3, generator=g, dtype=torch.float64) * torch.tensor([0.30, 0.12, 0.03], dtype=torch.float64)
    dense = dense - dense.mean(0)
    keep = ((dense[:, 1] < 0.02) | (dense[:, 2] < 0.0)) & ~((dense[:, 1] < -0.04) & (dense[:, 2] > 0.008))
    cloud = dense[keep]
    draws = [cloud[torch.randperm(len(cloud), generator=g)[:256]] for _ in range(30)]

    def largest_two_axes_rule(x):  # signs of e1, e2 from their third moments, e3 = e1 x e2
        d = x - x.mean(0)
        vecs = torch.linalg.eigh(d.T @ d)[1].flip(-1)
        e = vecs * torch.sign(((d @ vecs) ** 3).sum(0))
        return torch.stack([e[:, 0], e[:, 1], torch.linalg.cross(e[:, 0], e[:, 1])], -1)

    def flips(frames):
        return sum(bool((torch.diagonal(frames[0].T @ E) < 0).any()) for E in frames[1:])

    ours = flips([pca_frame(x[None])[1][0] for x in draws])
    naive = flips([largest_two_axes_rule(x) for x in draws])
    assert ours <= 2 and naive >= 6, f"flipped draws out of 29: ours {ours}, largest-two-axes rule {naive}"


def test_dense_frames_turn_with_the_rotation(toy_place):
    """The dataset's frames come from the whole voxelised cloud: for a rotated draw, the frame is the rotation times
    the frame of the unrotated cloud, whatever points were drawn."""
    from ms_imagine.dataset import dense_frame

    ds = ImagineDataset(toy_place, "place", 32)
    item = ds[0]
    s = ds.samples[0]
    for part, rot, frame in (("pb", item["rot_b"], item["frame_b"]), ("pa", item["rot_a"], item["frame_a"])):
        cloud = torch.from_numpy(getattr(s, part)[:, :3]).double()
        rows = ds._rows(0, part)
        E0 = dense_frame(cloud[rows] - cloud.mean(0))
        assert torch.allclose(frame, rot @ E0, atol=1e-4), part


# ---------------------------------------------------------------------------------------------------------------
# language


TASK_INSTRUCTIONS = [
    "put the phone on the base", "stack the wine bottle", "put the plate in the dish rack",
    "put the toilet roll on the stand", "plug the charger into the socket", "insert the knife into the block",
    "grasp the mug by the handle", "grasp the mug by its body", "grasp the banana by the crown",
    "grasp the banana by the body", "grasp the spoon by the neck", "grasp the spoon by the tail",
    "grasp the fork by the handle", "grasp the fork by the head", "hang the mug on the tree",
    "put the flower in the pot", "pour the ball into the cup", "stack the green chair on the red chair",
    "stack the blue chair on the green chair", "open the microwave door",
]


def test_hashed_language_is_deterministic_and_tells_instructions_apart():
    enc = HashedTextEncoder(1024)
    texts = TASK_INSTRUCTIONS + [conditioning_text(k, t) for k in ("pick", "preplace", "place")
                                 for t in TASK_INSTRUCTIONS[:6]]
    a, b = enc(texts), HashedTextEncoder(1024)(texts)
    assert torch.equal(a, b)
    cos = a @ a.T
    off = cos[~torch.eye(len(texts), dtype=torch.bool)]
    assert off.max() < 0.97, f"two instructions look alike: cos {off.max():.3f}"
    cfg = tiny()
    lang = LanguageEncoder(cfg)
    assert lang(texts[:3]).shape == (3, cfg.lang_dim)


def test_clip_errors_are_clear(tmp_path):
    with pytest.raises(ClipUnavailableError, match="not found"):
        ClipTextEncoder(str(tmp_path / "ViT-B-32.pt"))
    fake = tmp_path / "ViT-B-32.pt"
    fake.write_bytes(b"not weights")
    try:
        import clip  # noqa: F401
        pytest.skip("the clip package is installed")
    except ImportError:
        pass
    try:
        import open_clip  # noqa: F401
        pytest.skip("the open_clip package is installed")
    except ImportError:
        pass
    with pytest.raises(ClipUnavailableError, match="package"):
        ImaginationModel(tiny(language="clip", clip_path=str(fake)), "pick")


# ---------------------------------------------------------------------------------------------------------------
# generator and sampler


@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_sampler_one_and_n_steps_and_features_once(preset):
    cfg = tiny(preset)
    torch.manual_seed(0)
    B, n = 2, cfg.num_points
    for kind in ("pick", "place"):
        model = ImaginationModel(cfg, kind).eval()
        pa, pb = make_toy_cloud(B, n, 1), make_toy_cloud(B, n, 2)
        hold = torch.randn(B, n, 3) * 0.05
        texts = ["pick: a", "pick: b"]
        x0 = torch.randn(B, 2 * n, 3) * cfg.noise_std
        out1 = model.sample(pa, pb, texts, steps=1, x0=x0, a_hold=hold if model.holds_a else None)
        start = x0.clone()
        if model.holds_a:
            start[:, :n] = hold
        ctx = model.condition(pa, pb, texts)
        v = model.velocity(start, torch.zeros(B), ctx)
        expect = start + v
        if model.holds_a:
            expect[:, :n] = hold
        assert torch.allclose(out1, expect, atol=1e-5)
        calls = {"a": 0, "b": 0}
        ha = model.phi_a.register_forward_hook(lambda *_: calls.__setitem__("a", calls["a"] + 1))
        hb = model.phi_b.register_forward_hook(lambda *_: calls.__setitem__("b", calls["b"] + 1))
        outN, traj = model.sample(pa, pb, texts, steps=7, x0=x0, a_hold=hold if model.holds_a else None,
                                  return_trajectory=True)
        ha.remove(), hb.remove()
        assert calls == {"a": 1, "b": 1}  # encoders once per generation, not per step
        assert outN.shape == (B, 2 * n, 3) and len(traj) == 8 and torch.isfinite(outN).all()
        if model.holds_a:
            assert torch.equal(outN[:, :n], hold)  # the gripper / placement is held at its given positions
        loss = model(pa, pb, torch.randn(B, 2 * n, 3) * 0.05, texts)
        assert loss.ndim == 0 and torch.isfinite(loss)


def test_pick_loss_ignores_the_gripper_part():
    cfg = tiny()
    torch.manual_seed(0)
    model = ImaginationModel(cfg, "pick")
    n = cfg.num_points
    pa, pb = make_toy_cloud(2, n, 1), make_toy_cloud(2, n, 2)
    target = torch.randn(2, 2 * n, 3) * 0.05
    x0, t = torch.randn(2, 2 * n, 3) * 0.1, torch.rand(2)
    other = x0.clone()
    other[:, :n] += 1.0  # the gripper's noise is replaced by its held positions anyway
    assert torch.allclose(model(pa, pb, target, ["x", "y"], x0=x0, t=t), model(pa, pb, target, ["x", "y"], x0=other, t=t))


def test_overfit_one_sample_to_2mm(toy_pick):
    """One pick sample, fixed input clouds: the generated object points end < 2 mm (mean) from the target.

    A small member of the cpu family (32 points, width 64) so that it runs in about a minute; it typically gets there
    after 1000-1500 steps. The budget is CPU time of one thread, not wall time, so other jobs on the machine slow
    the test down without failing it."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _overfit_one_sample(toy_pick)
    finally:
        torch.set_num_threads(threads)


def _overfit_one_sample(toy_pick):
    torch.manual_seed(0)
    cfg = get_config("cpu", num_points=32, batch_size=16, lr=3e-3, gen_channels=(64, 64, 64),
                     encoder_channels=(32, 64), encoder_global=64)
    ds = ImagineDataset(toy_pick, "pick", cfg.num_points, augment=False)
    item = ds[0]
    model = ImaginationModel(cfg, "pick")
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=0.0)
    B, n = cfg.batch_size, cfg.num_points
    pa, pb = item["pa"].expand(B, -1, -1), item["pb"].expand(B, -1, -1)
    target = item["target"].expand(B, -1, -1)
    texts = [item["text"]] * B
    total, budget = 2400, 150.0  # steps, CPU seconds
    t0, err, step = time.process_time(), float("inf"), 0
    while step < total and time.process_time() - t0 < budget:
        for _ in range(150):
            lr = cfg.lr * min(1.0, (step + 1) / 20) * max(0.02, 0.5 * (1 + math.cos(math.pi * step / 2000)))
            for g in opt.param_groups:
                g["lr"] = lr
            loss = model(pa, pb, target, texts)
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
        model.eval()
        gen = model.sample(pa[:4], pb[:4], texts[:4], steps=10, a_hold=target[:4, :n],
                           generator=torch.Generator().manual_seed(1))
        model.train()
        err = float((gen[:, n:] - target[:4, n:]).norm(dim=-1).mean())
        if err < 0.002:
            break
    assert err < 0.002, f"mean point error {err * 1000:.2f} mm after {step} steps, {time.process_time() - t0:.0f} CPU s"


# ---------------------------------------------------------------------------------------------------------------
# actions: perfect generations give the ground-truth poses


def test_actions_from_a_perfect_generation():
    gen = torch.Generator().manual_seed(0)
    obj = make_toy_cloud(1, 200)[0, :, :3].double()
    grip = make_toy_cloud(1, 150, seed=5)[0, :, :3].double() * 0.5
    # pick: object observed at world pose W; the grasp G (TCP in the object frame); target = (W G)^-1 P_b
    W, G = random_rigid(gen), random_rigid(gen)
    pb_world = transform_points(W, obj)
    pb_c, c_b = pb_world - pb_world.mean(0), pb_world.mean(0)
    generated = torch.cat([grip, transform_points(invert_transform(W @ G), pb_world)])
    _, T_b = fit_parts(grip, pb_c, generated)
    pose = pick_pose_world(T_b, c_b)
    r, t = pose_err(pose, W @ G)
    assert r < 1e-6 and t < 1e-9
    # place: a at Wa, b at Wb, goal: b at Wa H; the target frame is a's canonical frame
    Wa, Wb, H = random_rigid(gen), random_rigid(gen), random_rigid(gen)
    pa_world, pb_world = transform_points(Wa, grip), transform_points(Wb, obj)
    c_a, c_b = pa_world.mean(0), pb_world.mean(0)
    shift = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)  # any common shift of the target
    generated = torch.cat([grip, transform_points(H, obj)]) + shift
    T_a, T_b = fit_parts(pa_world - c_a, pb_world - c_b, generated)
    motion = place_motion_world(T_a, T_b, c_a, c_b)
    r, t = pose_err(motion, Wa @ H @ invert_transform(Wb))
    assert r < 1e-6 and t < 1e-9
    assert torch.allclose(translation(c_a)[:3, 3], c_a)


# ---------------------------------------------------------------------------------------------------------------
# data set


def test_dataset_roundtrip_augmentation_and_kinds(toy_pick, toy_place, tmp_path):
    samples, attrs = read_training_set(toy_pick, rigid_tol=1e-4)
    assert attrs["source"] == "ms_imagine.dataset.make_toy_set" and all(s.kind == "pick" for s in samples)
    out = write_training_set(tmp_path / "copy.h5", samples[:2], {"cameras": ["a", "b"], "voxel_size": 0.004})
    again, attrs2 = read_training_set(out)
    assert np.array_equal(again[1].pb, samples[1].pb) and again[1].instruction == samples[1].instruction
    assert attrs2["cameras"] == '["a", "b"]' and not list(tmp_path.glob(".*tmp*"))
    tcp = np.eye(4)
    tcp[2, 3] = 0.1
    write_training_set(tmp_path / "tcp.h5", samples[:1], {"tcp_in_gripper": tcp.tolist()})
    assert np.allclose(ImagineDataset(tmp_path / "tcp.h5", "pick", 32).tcp_in_gripper().numpy(), tcp)
    merged = merge_training_sets([out, tmp_path / "tcp.h5"], tmp_path / "merged.h5")
    assert len(read_training_set(merged)[0]) == 3
    torch.manual_seed(0)
    for path, kind in ((toy_pick, "pick"), (toy_place, "place")):
        ds = ImagineDataset(path, kind, 128)
        item = ds[1]
        s = ds.samples[1]
        assert item["pa"].shape == (128, 6) and item["pb"].shape == (128, 6) and item["target"].shape == (256, 3)
        assert item["text"] == conditioning_text(s.kind, s.instruction)
        # undo the augmentation: R^T x + c is an observed point; T applied to it is its target row
        for part, T, rot, cloud, rows in (("a", s.Ta, item["rot_a"], s.pa, item["target"][:128]),
                                          ("b", s.Tb, item["rot_b"], s.pb, item["target"][128:])):
            x = item["p" + part][:, :3].double() @ rot.double() + torch.from_numpy(cloud[:, :3]).double().mean(0)
            tgt = transform_points(torch.from_numpy(T).double(), x)
            if kind == "place":
                tgt = tgt - torch.from_numpy(s.pab).double().mean(0)
            assert (tgt - rows.double()).abs().max() < 1e-4, part
            assert not torch.allclose(rot, torch.eye(3))  # inputs rotated, target not
        assert set(it.kind for it in ds.samples) <= ({"pick"} if kind == "pick" else {"preplace", "place"})
    with pytest.raises(TrainingSetError, match="no preplace/place samples"):
        ImagineDataset(toy_pick, "place", 64)


def test_place_target_in_the_placement_frame(toy_place):
    """place_frame "placement": the target's P_a rows are the drawn P_a's canonical coordinates (what the model
    holds), and the action fitted from the target is the same relative motion as from the world-frame target."""
    from ms_imagine.geometry import place_action

    world = ImagineDataset(toy_place, "place", 128)
    placement = ImagineDataset(toy_place, "place", 128, place_frame="placement")
    for i in range(len(world)):
        torch.manual_seed(i)
        w = world[i]
        torch.manual_seed(i)
        p = placement[i]
        assert torch.equal(w["pa"], p["pa"]) and torch.equal(w["pb"], p["pb"])  # the same draws
        held = p["pa"][:, :3].double() @ p["frame_a"].double()
        assert (held - p["target"][:128].double()).abs().max() < 1e-5
        motions = [place_action(*fit_parts(it["pa"], it["pb"], it["target"])) for it in (w, p)]
        r, t = pose_err(*motions)
        assert r < 1e-3 and t < 1e-6
    with pytest.raises(ValueError, match="place_frame"):
        get_config("cpu", place_frame="placement", dense_frames=False)
    model = ImaginationModel(tiny(place_frame="placement"), "place")
    assert model.holds_a and not ImaginationModel(tiny(place_frame="world"), "place").holds_a


def test_frame_flips_draw_proper_flipped_frames_and_targets_follow(toy_place):
    """frame_flips: each draw's PCA frame is the unflipped one times one of the four proper sign flips, all four
    occur, and the placement-frame target is expressed in the flipped frame."""
    from ms_imagine.frames import SIGN_FLIPS

    plain = ImagineDataset(toy_place, "place", 64, place_frame="placement")
    flips = ImagineDataset(toy_place, "place", 64, place_frame="placement", frame_flips=True)
    seen = set()
    for trial in range(24):
        torch.manual_seed(trial)
        a = plain[0]
        torch.manual_seed(trial)
        b = flips[0]
        signs = (a["frame_a"].double().T @ b["frame_a"].double()).diagonal()
        assert torch.allclose((a["frame_a"] * signs.float()), b["frame_a"], atol=1e-6)
        assert torch.linalg.det(b["frame_a"].double()) > 0.999
        seen.add(tuple(signs.round().int().tolist()))
        held = b["pa"][:, :3].double() @ b["frame_a"].double()
        assert (held - b["target"][:64].double()).abs().max() < 1e-5
    assert seen == {tuple(int(v) for v in row) for row in SIGN_FLIPS.tolist()}


def test_dataset_random_downsampling_keeps_a_fraction_of_the_points(toy_pick):
    """keep_min=0.3: draws come from a random subset of the voxelised rows (fewer distinct rows than without), the
    frame is that of the subset, and the targets still match the drawn rows."""
    torch.manual_seed(0)
    full = ImagineDataset(toy_pick, "pick", 256, augment=True)
    thin = ImagineDataset(toy_pick, "pick", 256, augment=True, keep_min=0.3)
    distinct = lambda ds: np.mean([len(set(ds._draw(0, "pb", torch.eye(3, dtype=torch.float64))[1].tolist()))
                                   for _ in range(20)])  # noqa: E731
    assert distinct(thin) < 0.9 * distinct(full)
    frames = torch.stack([thin._draw(0, "pb", torch.eye(3, dtype=torch.float64))[2] for _ in range(10)])
    assert not torch.allclose(frames, frames[:1].expand_as(frames))  # recomputed on each subset
    s, item = thin.samples[1], thin[1]
    x = item["pb"][:, :3].double() @ item["rot_b"].double() + torch.from_numpy(s.pb[:, :3]).double().mean(0)
    assert (transform_points(torch.from_numpy(s.Tb).double(), x) - item["target"][256:].double()).abs().max() < 1e-4
    with pytest.raises(ValueError, match="keep_min"):
        ImagineDataset(toy_pick, "pick", 64, keep_min=0.0)


def test_dataset_bad_files_name_the_file(tmp_path, toy_pick):
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        ImagineDataset(tmp_path / "missing.h5", "pick", 64)
    corrupt = tmp_path / "corrupt.h5"
    corrupt.write_bytes(b"\x89HDF\r\n garbage" * 10)
    with pytest.raises(TrainingSetError, match="corrupt.h5"):
        ImagineDataset(corrupt, "pick", 64)
    wrong = tmp_path / "wrong.h5"
    with h5py.File(wrong, "w") as f:
        g = f.create_group("samples/0")
        g["pa"] = np.zeros((5, 6), np.float32)
    with pytest.raises(TrainingSetError, match=r"wrong.h5:samples/0: missing"):
        read_training_set(wrong)
    s = read_training_set(toy_pick)[0][0]
    bad = dataclasses.replace(s, pab=s.pab + 0.01)
    target = tmp_path / "kept.h5"
    write_training_set(target, [s])
    with pytest.raises(TrainingSetError, match="not Ta pa U Tb pb"):
        write_training_set(target, [s, bad])
    assert len(read_training_set(target)[0]) == 1  # the old file is intact, no temporary left
    assert not list(tmp_path.glob(".kept.h5.tmp*"))


# ---------------------------------------------------------------------------------------------------------------
# checkpoints, training entry point and Policy


def test_checkpoint_roundtrip_and_mismatch(tmp_path):
    cfg = tiny()
    torch.manual_seed(0)
    model = ImaginationModel(cfg, "place").eval()
    path = save_checkpoint(tmp_path / "m.pt", model, step=7, data_summary={"env_ids": {"Toy-v1": 3}, "num_samples": 3})
    raw = torch.load(path, weights_only=True)  # primitives and tensors only
    assert raw["step"] == 7 and raw["config"]["name"] == "cpu"
    loaded = model_from_checkpoint(path, expected_config=cfg, kind="place")
    pa, pb = make_toy_cloud(1, 64, 1), make_toy_cloud(1, 64, 2)
    x0 = torch.randn(1, 128, 3) * 0.1
    assert torch.equal(model.sample(pa, pb, ["t"], steps=3, x0=x0), loaded.sample(pa, pb, ["t"], steps=3, x0=x0))
    with pytest.raises(ConfigMismatchError, match="gen_channels"):
        model_from_checkpoint(path, expected_config=cfg.replace(gen_channels=(64, 64)))
    with pytest.raises(ValueError, match="'place' model"):
        model_from_checkpoint(path, kind="pick")
    # non-architecture fields may differ (e.g. the sampling steps)
    assert model_from_checkpoint(path, expected_config=cfg.replace(sample_steps=5)).cfg.gen_channels == (32, 32)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"nope")
    with pytest.raises(CheckpointError, match="bad.pt"):
        load_checkpoint(bad)
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not an ms-imagine"):
        load_checkpoint(tmp_path / "other.pt")


def test_train_cli_resume_and_policy(tmp_path, toy_pick, toy_place):
    args = tyro.cli(Args, args=["--data", str(toy_pick), "--kind", "pick", "--steps", "3",
                                "--out", str(tmp_path / "run"), "--batch-size", "2", "--num-points", "64",
                                "--quiet"])
    assert args.data == [toy_pick]
    r = train_main(args)
    assert r["step"] == 3 and Path(r["model"]).is_file()
    with pytest.raises(UsageError, match="--resume"):
        train_main(args)
    r = train_main(dataclasses.replace(args, steps=5, resume=True))
    ckpt = load_checkpoint(r["checkpoint"])
    assert ckpt["step"] == 5 and ckpt["data_summary"]["num_samples"] == 12 and "optimizer" in ckpt
    assert ckpt["data_summary"]["env_ids"] == {"Toy-v1": 12}
    with pytest.raises(UsageError, match="--resume: .* differs .* encoder"):  # a user mistake: one line
        train_main(dataclasses.replace(args, steps=6, resume=True, config="paper"))
    rp = train_main(Args(data=[toy_place], kind="place", steps=2, out=tmp_path / "place", batch_size=2, num_points=64,
                         quiet=True))
    policy = Policy.from_checkpoints(pick=tmp_path / "run", place=rp["model"], steps=3)
    s = read_training_set(toy_pick)[0][0]
    pick = policy.predict_pick(s.pb, s.instruction)
    assert pick.pose.shape == (4, 4) and abs(np.linalg.det(pick.pose[:3, :3]) - 1) < 1e-9
    assert pick.generated.shape == (2 * 64, 3) and pick.generated_world.shape == (128, 3)
    sp = read_training_set(toy_place)[0][0]
    place = policy.predict_place(sp.pa, sp.pb, sp.instruction, np.eye(4), stage="preplace")
    assert place.pose.shape == (4, 4) and place.text.startswith("preplace: ")
    with pytest.raises(ValueError, match="colours"):
        policy.predict_pick(s.pb[:, :3], s.instruction)


# ---------------------------------------------------------------------------------------------------------------
# the paper's propositions on a model trained on an augmented toy set


def _trained_toy(out: Path, toy_pick, toy_place, encoder_frame: str | None = None) -> Policy:
    common = dict(config="cpu", batch_size=8, num_points=64, quiet=True, threads=1, encoder_frame=encoder_frame)
    pick = train_main(Args(data=[toy_pick], kind="pick", steps=60, out=out / "pick", **common))
    place = train_main(Args(data=[toy_place], kind="place", steps=30, out=out / "place", **common))
    return Policy.from_checkpoints(pick=pick["model"], place=place["model"], steps=10)


@pytest.fixture(scope="module")
def trained_toy(tmp_path_factory, toy_pick, toy_place):
    """Picker and placer (cpu config, 64 points) trained briefly on augmented toy sets (the exact propositions hold
    for any weights; a well-trained model is measured by `python -m ms_imagine.policy.bench`)."""
    return _trained_toy(tmp_path_factory.mktemp("trained"), toy_pick, toy_place)


@pytest.mark.parametrize("encoder_frame", ["pca", "vn"])
def test_propositions_exact_on_the_same_points(encoder_frame, trained_toy, toy_pick, toy_place, tmp_path):
    """Invariant encoder + the same noise + the same points (no voxel grid): Prop. 2 (pick) and Prop. 1 (place)
    hold to float precision, for rigid motions (rotation + translation) of the inputs; with the PCA frame (the cpu
    config) and with the learned Vector-Neuron frame, in which the place target is expressed."""
    policy = trained_toy if encoder_frame == "pca" else _trained_toy(tmp_path, toy_pick, toy_place, "vn")
    assert policy.place_model.cfg.encoder_frame == encoder_frame
    # float32 error: the PCA frame is computed in float64, the learned one by float32 layers
    tol_deg, tol_m = (1e-3, 1e-6) if encoder_frame == "pca" else (2e-2, 1e-4)
    policy.voxel_size = 0.0  # the voxel grid is fixed in space, so it would pick other points after a rotation
    gen = torch.Generator().manual_seed(7)
    s = read_training_set(toy_pick)[0][0]
    pb = torch.from_numpy(s.pb).double()
    n = policy.pick_model.cfg.num_points
    pb = pb[:n]  # exactly num_points points: resampling is then a seeded permutation of the same points
    policy.generator.manual_seed(0)
    base = policy.predict_pick(pb, s.instruction)
    for _ in range(3):
        g = random_rigid(gen)
        moved = torch.cat([transform_points(g, pb[:, :3]), pb[:, 3:]], 1)
        policy.generator.manual_seed(0)
        pred = policy.predict_pick(moved, s.instruction)
        r, t = pose_err(pred.pose, g.numpy() @ base.pose)
        assert r < tol_deg and t < tol_m, (r, t)
    sp = read_training_set(toy_place)[0][0]
    pa, pb = torch.from_numpy(sp.pa[:n]).double(), torch.from_numpy(sp.pb[:n]).double()
    policy.generator.manual_seed(0)
    base = policy.predict_place(pa, pb, sp.instruction, np.eye(4))
    for _ in range(3):
        ga, gb = random_rigid(gen), random_rigid(gen)
        pa2 = torch.cat([transform_points(ga, pa[:, :3]), pa[:, 3:]], 1)
        pb2 = torch.cat([transform_points(gb, pb[:, :3]), pb[:, 3:]], 1)
        policy.generator.manual_seed(0)
        pred = policy.predict_place(pa2, pb2, sp.instruction, np.eye(4))
        expect = ga.numpy() @ base.motion @ np.linalg.inv(gb.numpy())
        r, t = pose_err(pred.motion, expect)
        assert r < tol_deg and t < tol_m, (r, t)
    policy.voxel_size = None


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("MS_IMAGINE_DDP_TEST") != "1", reason="set MS_IMAGINE_DDP_TEST=1 (about 30 s)")
def test_torchrun_ddp_two_processes(tmp_path, toy_pick):
    """The same entry point under torchrun runs data-parallel (gloo on CPU) and writes one checkpoint."""
    import subprocess
    import sys

    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [str(torchrun), "--nproc-per-node", "2", "-m", "ms_imagine.policy.train", "--data", str(toy_pick),
           "--kind", "pick", "--steps", "4", "--out", str(tmp_path / "ddp"), "--batch-size", "2",
           "--num-points", "64", "--threads", "1", "--quiet"]
    subprocess.run(cmd, check=True, timeout=300, cwd=Path(__file__).resolve().parents[1])
    ckpt = load_checkpoint(tmp_path / "ddp" / "checkpoint.pt")
    assert ckpt["step"] == 4 and ckpt["extra"]["world_size"] == 2
    assert not any(k.startswith("module.") for k in ckpt["model"])
    # every rank's RNG state is kept, each its own stream, so a resume restores both
    assert set(ckpt["rng"]) == {"cpu_0", "cpu_1"} and not torch.equal(ckpt["rng"]["cpu_0"], ckpt["rng"]["cpu_1"])
    subprocess.run([*cmd[:cmd.index("--steps") + 1], "6", *cmd[cmd.index("--steps") + 2:], "--resume"], check=True,
                   timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert load_checkpoint(tmp_path / "ddp" / "checkpoint.pt")["step"] == 6


def test_resume_keeps_the_original_schedule(tmp_path, toy_pick):
    """A run resumed with another --steps goes on with the learning-rate schedule it started with, and metrics.jsonl
    has every logged step of both parts."""
    import json

    from ms_imagine.policy.train import lr_at

    args = Args(data=[toy_pick], kind="pick", steps=10, out=tmp_path / "run", batch_size=2, num_points=64, quiet=True)
    train_main(args)
    r = train_main(dataclasses.replace(args, steps=20, resume=True))
    assert load_checkpoint(r["checkpoint"])["extra"]["schedule_steps"] == 10
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [row["step"] for row in rows] == [10, 20]
    cfg = get_config("cpu")
    assert rows[1]["lr"] == pytest.approx(lr_at(cfg, 19, 10, cfg.lr))
    assert all(row["step_s"] > 0 and np.isfinite(row["loss"]) for row in rows)


@pytest.mark.parametrize("predicts, autocast", [("points", "none"), ("pose", "bf16")])
def test_step_time_profiles_a_training_step(toy_place, predicts, autocast):
    """The step profiler behind BENCHMARKS' cost table runs both model kinds, fp32 and bf16 autocast, and gives the
    operator table."""
    from ms_imagine.policy.bench import step_time

    r = step_time(tiny(predicts=predicts), "place", toy_place, steps=2, warmup=1, autocast=autocast, profile_rows=5)
    assert r["predicts"] == predicts and r["autocast"] == autocast
    assert r["step_s"]["min"] > 0 and r["data_s"]["min"] > 0
    assert "aten::" in r["profile"] and "Self CPU" in r["profile"]


def test_policy_kinds_name_the_models_it_holds(trained_toy):
    """eval-poses scores the key-frames of the kinds a checkpoint folder has models for (Policy.kinds)."""
    assert trained_toy.kinds == ("pick", "place")
    assert Policy(place=trained_toy.place_model).kinds == ("place",)
    assert Policy(pick=trained_toy.pick_model, gripper=trained_toy.gripper).kinds == ("pick",)


def test_a_moving_average_of_the_weights_is_kept_resumed_and_shipped(tmp_path, toy_pick):
    """ema_power > 0: model.pt holds the moving average (checkpoint.pt the last weights and the average, for
    --resume); the decay warms up as diffusion policy's EMAModel does; a resumed run goes on with its average."""
    import torch

    from ms_imagine.policy.train import ema_decay

    cfg = get_config("cpu", ema_power=2 / 3)
    assert ema_decay(cfg, 0) == 0.0 and 0.99 < ema_decay(cfg, 1500) < 0.993 and ema_decay(cfg, 10**9) == 0.9999
    common = dict(data=[toy_pick], kind="pick", batch_size=2, num_points=64, quiet=True, set=("ema_power=0.6667",))
    whole = train_main(Args(steps=12, out=tmp_path / "whole", **common))
    train_main(Args(steps=6, out=tmp_path / "parts", **common))
    parts = train_main(Args(steps=12, out=tmp_path / "parts", resume=True, **common))
    shipped, last = load_checkpoint(whole["model"]), load_checkpoint(whole["checkpoint"])
    assert shipped["extra"]["weights"] == "ema" and int(last["extra"]["ema"]["n_averaged"]) == 12
    averaged = {k.removeprefix("module."): v for k, v in last["extra"]["ema"].items() if k.startswith("module.")}
    assert averaged.keys() == shipped["model"].keys()
    for k, v in shipped["model"].items():
        torch.testing.assert_close(v, averaged[k])
    assert any(not torch.equal(v, last["model"][k]) for k, v in shipped["model"].items())  # not the last weights
    assert int(load_checkpoint(parts["checkpoint"])["extra"]["ema"]["n_averaged"]) == 12  # 6, then 6 more
    plain = load_checkpoint(train_main(Args(steps=3, out=tmp_path / "plain", **{**common, "set": ()}))["model"])
    assert plain["extra"]["weights"] == "last"


def test_a_validation_loss_on_held_out_samples_goes_to_the_metrics(tmp_path, toy_pick):
    """--val-data: every --val-every steps (and at the end) metrics.jsonl gets the flow loss on the held-out samples,
    the same draws each time (the loss of unchanged weights is the same), for the weights and their average; the
    training's own random stream is not touched by it; a file given as --data too is refused."""
    import json

    held_out = make_toy_set(tmp_path / "val.h5", samples_per_task=1, objects=["hammer", "wrench"],
                            num_object_points=400, seed=7)
    common = dict(data=[toy_pick], kind="pick", steps=12, batch_size=2, num_points=64, quiet=True)
    with_val = train_main(Args(out=tmp_path / "a", val_data=[held_out], val_every=5, set=("ema_power=0.6667",),
                               **common))
    rows = [json.loads(line) for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    val = [r for r in rows if "val_loss" in r]
    assert [r["step"] for r in val] == [5, 10, 12]
    assert all(np.isfinite(r["val_loss"]) and np.isfinite(r["val_loss_ema"]) for r in val)
    without = train_main(Args(out=tmp_path / "b", set=("ema_power=0.6667",), **common))
    a, b = load_checkpoint(with_val["checkpoint"])["model"], load_checkpoint(without["checkpoint"])["model"]
    assert all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)  # validation changed nothing in training
    from ms_imagine.policy.train import Trainer

    trainer = Trainer(Args(out=tmp_path / "c", val_data=[held_out], **common))
    trainer.build()
    assert trainer.validate() == trainer.validate()  # the same draws
    with pytest.raises(UsageError, match="--val-data: a file given as --data too"):
        train_main(Args(out=tmp_path / "d", val_data=[toy_pick], **common))
