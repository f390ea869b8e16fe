"""The pick-part ablation (`ms-imagine eval-pickpart`): its error metric, the pose composition behind it, and the CLI
end to end on tiny checkpoints (a few training steps on a toy pick set)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ms_imagine.dataset import make_toy_set
from ms_imagine.eval import pickpart as P
from ms_imagine.geometry import make_transform, random_rotations

CLI = str(Path(sys.executable).parent / "ms-imagine")


def _pose(gen: torch.Generator) -> torch.Tensor:
    R = random_rotations(1, generator=gen, dtype=torch.float64)[0]
    return make_transform(R, 0.1 * torch.randn(3, generator=gen, dtype=torch.float64))


def _axis_angle(axis, deg) -> torch.Tensor:
    a = torch.as_tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    K = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=torch.float64)
    t = np.radians(deg)
    return torch.eye(3, dtype=torch.float64) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def test_metric_zero_for_a_perfect_prediction_and_known_perturbations():
    gen = torch.Generator().manual_seed(0)
    X = _pose(gen)
    assert P.rigid_error(X, X) == pytest.approx((0.0, 0.0), abs=1e-6)
    # turn the object 7 deg about its centroid (object frame): 7 deg, no translation
    turned = X @ make_transform(_axis_angle([1, 2, 3], 7.0), torch.zeros(3, dtype=torch.float64))
    rot, trans = P.rigid_error(turned, X)
    assert rot == pytest.approx(7.0, abs=1e-6) and trans == pytest.approx(0.0, abs=1e-9)
    # shift it 1.2 cm in the gripper frame: 0 deg, 1.2 cm
    shifted = make_transform(torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.012, 0.0], dtype=torch.float64)) @ X
    rot, trans = P.rigid_error(shifted, X)
    assert rot == pytest.approx(0.0, abs=1e-6) and trans == pytest.approx(0.012, abs=1e-9)
    # the symmetric gripper's twin (180 deg about the approach axis) is the same grasp only when asked
    twin = torch.diag(torch.tensor(P._TWIN_DIAG, dtype=X.dtype)) @ X
    assert P.rigid_error(twin, X)[0] == pytest.approx(180.0, abs=1e-4)
    assert P.rigid_error(twin, X, symmetric=True) == pytest.approx((0.0, 0.0), abs=1e-6)


def test_pick_and_place_compositions_recover_the_truth():
    """Exact generations (the target clouds themselves) give zero error through the fits and the compositions."""
    from ms_imagine.geometry import rigid_fit, transform_points

    gen = torch.Generator().manual_seed(1)
    Tb = _pose(gen)  # world -> gripper
    x = 0.05 * torch.randn(300, 3, generator=gen, dtype=torch.float64) + torch.tensor([0.1, -0.2, 0.05])
    g = 0.04 * torch.randn(200, 3, generator=gen, dtype=torch.float64)  # the gripper cloud, gripper frame
    R_a, R_b = random_rotations(2, generator=gen, dtype=torch.float64)
    c_b, c_a = x.mean(0), g.mean(0)
    u = (x - c_b) @ R_b.T  # what the model sees
    v = (g - c_a) @ R_a.T
    X_true = P.true_object_in_gripper(Tb, c_b)
    target_b = transform_points(Tb, x)
    X_pick = P.pick_object_in_gripper(rigid_fit(u, target_b).T, R_b)
    assert P.rigid_error(X_pick, X_true) == pytest.approx((0.0, 0.0), abs=1e-6)
    shift = torch.tensor([0.3, 0.1, -0.2], dtype=torch.float64)  # place targets are centred: any common shift
    T_a = rigid_fit(v, g - shift).T
    T_b = rigid_fit(u, target_b - shift).T
    X_place = P.place_object_in_gripper(T_a, T_b, R_a, R_b, c_a)
    assert P.rigid_error(X_place, X_true) == pytest.approx((0.0, 0.0), abs=1e-6)


# ---------------------------------------------------------------------------------------------------------------
# CLI end to end


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A toy pick set and a checkpoint folder with a pick model and a place-mode model on the pick samples, each
    trained for 2 steps."""
    from ms_imagine.policy.checkpoint import load_checkpoint
    from ms_imagine.policy.train import Args, main

    root = tmp_path_factory.mktemp("pickpart")
    data = make_toy_set(root / "toy_pick.h5", samples_per_task=2, objects=["hammer", "wrench"], num_object_points=300)
    ck = root / "ckpt"
    main(Args(data=[data], kind="pick", steps=2, out=ck / "pick", batch_size=2, quiet=True))
    r = main(Args(data=[data], kind="place", samples=["pick"], steps=2, out=ck / "place", batch_size=2, quiet=True))
    summary = load_checkpoint(r["model"])["data_summary"]
    assert summary["kind"] == "place" and summary["kinds"] == {"pick": 8}  # a place-mode model of pick samples
    return data, ck


def _check_keys(out: dict, runs: int):
    for kind in ("pick", "place"):
        for metric in ("rot_err_deg", "trans_err_cm"):
            s = out[kind][metric]
            assert set(s) == {"min", "mean", "max"} and s["min"] <= s["mean"] <= s["max"]
            assert all(np.isfinite(v) and v >= 0 for v in s.values())
        assert out[kind]["runs"] == runs and len(out[kind]["per_run"]) == runs
    assert out["paper"]["pick"]["rot_err_deg"]["mean"] == 2.02


def test_cli_end_to_end_on_a_training_set(tiny, tmp_path):
    data, ck = tiny
    out = tmp_path / "res.json"
    r = subprocess.run([CLI, "eval-pickpart", "--checkpoint", str(ck), "--runs", "3", "--seed", "5", "--data",
                        str(data), "--json", str(out), "--quiet"], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "CI": "true"})
    assert r.returncode == 0, r.stderr
    assert "pick  paper" in r.stdout and "place  paper" in r.stdout and "2.02" in r.stdout
    assert "is a training file" in r.stderr  # the toy file is not held out, and the CLI says so
    _check_keys(json.loads(out.read_text()), 3)


def test_cli_on_held_out_episodes(tiny, tmp_path):
    _, ck = tiny
    out = tmp_path / "res.json"
    rc = P.main(P.Args(checkpoint=str(ck), runs=2, json=str(out), camera_size=48, flow_steps=2, quiet=True))
    assert rc == 0
    res = json.loads(out.read_text())
    _check_keys(res, 2)
    assert [e["source"] for e in res["pick"]["per_run"]] == ["seed 10000", "seed 10001"]
    assert all(e["instruction"].startswith("grasp the ") for e in res["place"]["per_run"])


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    from ms_imagine.usage import UsageError

    with pytest.raises(UsageError, match="no pick-part checkpoint folder"):
        P.main(P.Args(checkpoint=str(tmp_path / "nothing"), runs=1))
    (tmp_path / "only_pick").mkdir()
    (tmp_path / "only_pick" / "pick.pt").write_bytes(b"")
    with pytest.raises(UsageError, match="no place checkpoint"):
        P.main(P.Args(checkpoint=str(tmp_path / "only_pick"), runs=1))
