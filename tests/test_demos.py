"""Demos: generate with the expert inside RecordEpisode, replay with ManiSkill's own tool, convert to a training
set, and refuse bad input with errors that name the file and the episode."""

import json
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

from ms_imagine.dataset import read_training_set
from ms_imagine.demos import convert as C
from ms_imagine.demos import generate as G
from ms_imagine.usage import UsageError

from .conftest import CAMERA_SIZE, DEMO_ENV as ENV_ID


@pytest.fixture
def demos(phone_demos):
    return phone_demos


def test_generate_layout_and_json(demos):
    h5, js = demos
    assert h5.parent.name == "motionplanning" and h5.parent.parent.name == ENV_ID
    meta = json.loads(js.read_text())
    assert meta["source_type"] == "motionplanning"
    assert meta["env_info"]["env_id"] == ENV_ID
    assert meta["env_info"]["env_kwargs"]["camera_size"] == CAMERA_SIZE
    assert len(meta["episodes"]) == 2
    assert not list(h5.parent.glob(".*partial*")), "temporary folder left behind"
    for ep in meta["episodes"]:
        assert ep["success"] and ep["control_mode"] == "pd_joint_pos"
        assert isinstance(ep["episode_seed"], int) and ep["instruction"]
        kinds = [k["kind"] for k in ep["keyframes"]]
        assert kinds == ["pick", "preplace", "place"]
        steps = [k["step"] for k in ep["keyframes"]]
        assert steps == sorted(steps) and steps[-1] <= ep["elapsed_steps"]
        for k in ep["keyframes"]:
            assert len(k["tcp_pose"]) == 7 and k["instruction"] and len(k["roles"]) == 2
    with h5py.File(h5) as f:
        assert {f"traj_{ep['episode_id']}" for ep in meta["episodes"]} <= set(f.keys())


def test_recorded_actions_reproduce_keyframe_poses(demos):
    """Open-loop replay of the recorded pd_joint_pos actions reaches every key-frame TCP pose to 1 mm."""
    import gymnasium as gym

    h5, js = demos
    meta = json.loads(js.read_text())
    ep = meta["episodes"][0]
    env = gym.make(ENV_ID, obs_mode="none", control_mode="pd_joint_pos", camera_size=CAMERA_SIZE)
    try:
        env.reset(seed=ep["episode_seed"])
        with h5py.File(h5) as f:
            actions = f[f"traj_{ep['episode_id']}"]["actions"][()]
        tcp = [env.unwrapped.agent.tcp.pose.p[0].numpy().copy()]
        for a in actions:
            env.step(a)
            tcp.append(env.unwrapped.agent.tcp.pose.p[0].numpy().copy())
        for k in ep["keyframes"]:
            np.testing.assert_allclose(tcp[k["step"]], k["tcp_pose"][:3], atol=1e-3, err_msg=k["kind"])
        assert bool(env.unwrapped.evaluate()["success"][0])
    finally:
        env.close()


@pytest.mark.end_to_end
def test_maniskill_replay_tool_converts_to_pointcloud_ee_delta(demos, tmp_path):
    h5, _ = demos
    work = tmp_path / "replay"
    work.mkdir()
    shutil.copy(h5, work / h5.name)
    shutil.copy(h5.with_suffix(".json"), work / (h5.stem + ".json"))
    out = subprocess.run(
        [sys.executable, "-m", "ms_imagine.demos.replay", "--traj-path", str(work / h5.name), "-o", "pointcloud",
         "-c", "pd_ee_delta_pose", "--save-traj", "--count", "1"],
        capture_output=True, text=True, timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    converted = work / "trajectory.pointcloud.pd_ee_delta_pose.physx_cpu.h5"
    assert converted.is_file()
    meta = json.loads(converted.with_suffix(".json").read_text())
    assert len(meta["episodes"]) == 1 and meta["episodes"][0]["success"]
    with h5py.File(converted) as f:
        traj = f["traj_0"]
        assert traj["actions"].shape[1] == 7  # 6-d ee delta + gripper
        assert "pointcloud" in traj["obs"]


def test_convert_writes_rigid_consistent_samples(phone_training_set):
    out = phone_training_set
    samples, attrs = read_training_set(out, rigid_tol=1e-3)  # pab = Ta pa U Tb pb to 1 mm, every sample
    assert attrs["voxel_size"] == pytest.approx(0.004) and attrs["num_points"] == 2048
    assert [s.kind for s in samples] == ["pick", "preplace", "place"] * 2
    from ms_imagine.gripper import gripper_cloud

    for s in samples:
        assert s.env_id == ENV_ID and s.instruction
        if s.kind == "pick":
            np.testing.assert_array_equal(s.pa, gripper_cloud())
            np.testing.assert_allclose(s.Ta, np.eye(4), atol=1e-7)
            # the object as held: its points straddle the TCP between the fingers
            held = s.pab[len(s.pa):]
            near = (np.abs(held[:, 0]) < 0.03) & (np.abs(held[:, 1]) < 0.04) & (np.abs(held[:, 2]) < 0.03)
            assert near.mean() > 0.05
            # held = TCP^-1 O_k and T_b = TCP^-1 O_k O_0^-1: T_b^-1 held is the object's pose where it lay
            lay = np.linalg.inv(s.Tb.astype(np.float64)) @ s.held
            assert np.linalg.norm(s.held[:3, 3]) < 0.06 and 0.0 < lay[2, 3] < 0.05, (s.held, lay)
        assert np.isin(s.pb[:, 3:], s.pb[:, 3:]).all() and (s.pb[:, 3:] <= 1).all()
    # place targets are in the placement's frame: about the same goal for both episodes whatever the base's yaw
    # (+-180 deg, which without canonicalisation would move it by decimetres); the centroids of the two partial
    # views of the phone differ by a couple of cm
    place = [s for s in samples if s.kind == "place"]
    c0, c1 = (s.pab[len(s.pa):].mean(0) for s in place)
    assert np.linalg.norm(c0 - c1) < 0.03
    # the grasp settles by millimetres as the fingers close (not by centimetres: the object is held, not dropped)
    from ms_imagine.dataset import grasp_settling

    for s, settle in zip(samples, grasp_settling(samples)):
        if s.kind != "pick":
            assert settle is None
        else:
            turn = np.degrees(np.arccos(np.clip((np.trace(settle[:3, :3]) - 1) / 2, -1, 1)))
            assert 1e-5 < np.linalg.norm(settle[:3, 3]) < 0.01 and turn < 5


def _expect_error(tmp_path, traj, match):
    out = tmp_path / "never.h5"
    with pytest.raises(C.DemoError, match=match):
        C.convert([str(traj)], str(out), camera_size=CAMERA_SIZE, quiet=True)
    assert not out.exists() and not list(tmp_path.glob(".never.h5*"))


def _copy(demos, tmp_path):
    h5, js = demos
    dst = tmp_path / "copy"
    dst.mkdir(exist_ok=True)
    shutil.copy(h5, dst / "trajectory.h5")
    shutil.copy(js, dst / "trajectory.json")
    return dst / "trajectory.h5", dst / "trajectory.json"


def test_convert_missing_file(tmp_path):
    _expect_error(tmp_path, tmp_path / "nope" / "trajectory.h5", "no such trajectory file")


def test_convert_corrupt_h5(demos, tmp_path):
    h5, _ = _copy(demos, tmp_path)
    h5.write_bytes(b"not an hdf5 file" * 100)
    _expect_error(tmp_path, h5, "not a readable HDF5")


def test_convert_json_h5_mismatch(demos, tmp_path):
    h5, js = _copy(demos, tmp_path)
    meta = json.loads(js.read_text())
    meta["episodes"].append(dict(meta["episodes"][0], episode_id=999))
    js.write_text(json.dumps(meta))
    _expect_error(tmp_path, h5, "episode 999.*json/h5 mismatch")


def test_convert_unknown_env_id(demos, tmp_path):
    h5, js = _copy(demos, tmp_path)
    meta = json.loads(js.read_text())
    meta["env_info"]["env_id"] = "NoSuchTask-v9"
    js.write_text(json.dumps(meta))
    _expect_error(tmp_path, h5, "unknown env id 'NoSuchTask-v9'")


def test_convert_diverged_episode(demos, tmp_path):
    h5, js = _copy(demos, tmp_path)
    ep = json.loads(js.read_text())["episodes"][0]["episode_id"]
    with h5py.File(h5, "r+") as f:
        actors = f[f"traj_{ep}"]["env_states"]["actors"]
        name = next(n for n in actors if "phone" in n)
        actors[name][0, 0] += 0.05  # the recorded first frame no longer matches the seeded reset
    _expect_error(tmp_path, h5, f"episode {ep}: the reset state diverges")


def test_generate_unknown_env_id():
    with pytest.raises(UsageError, match="unknown env id"):
        G.main(G.Args(env_id="NoSuchTask-v9", num_demos=1))


def test_single_cycle_json_keys(demos):
    """Single-cycle tasks: every key-frame in cycle 0 with key == kind, and the one cycle starts at the reset."""
    _, js = demos
    for ep in json.loads(js.read_text())["episodes"]:
        assert ep["cycle_steps"] == [0]
        assert all(k["cycle"] == 0 and k["key"] == k["kind"] for k in ep["keyframes"])


CHAIRS = "StackThreeChairs-v1"


@pytest.fixture(scope="module")
def chairs(tmp_path_factory):
    """1 recorded StackThreeChairs-v1 demo (two cycles) and its training set."""
    root = tmp_path_factory.mktemp("chairs")
    rc = G.main(G.Args(env_id=CHAIRS, num_demos=1, seed=0, output_dir=str(root), camera_size=CAMERA_SIZE, quiet=True))
    assert rc == 0
    h5, js = G.output_paths(str(root), CHAIRS)
    out = root / "chairs.h5"
    C.convert([str(h5)], str(out), camera_size=CAMERA_SIZE, quiet=True)
    return h5, js, out


def test_multi_cycle_demo_and_samples(chairs):
    """Cycle 1 (blue on green) gets its own key-frame steps, its own render at its start and its own roles."""
    h5, js, out = chairs
    ep = json.loads(js.read_text())["episodes"][0]
    kfs = ep["keyframes"]
    assert [k["key"] for k in kfs] == ["pick", "preplace", "place", "pick_1", "preplace_1", "place_1"]
    assert [k["cycle"] for k in kfs] == [0, 0, 0, 1, 1, 1]
    steps = [k["step"] for k in kfs]
    start1 = ep["cycle_steps"][1]
    assert ep["cycle_steps"][0] == 0 and steps[:3] == sorted(steps[:3]) and steps[3:] == sorted(steps[3:])
    assert steps[2] < start1 <= steps[3], "cycle 1 must start after cycle 0's place, before its own pick"
    assert all("blue" in k["instruction"] for k in kfs[3:]) and all("green" in k["instruction"] for k in kfs[:3])

    samples, _ = read_training_set(out, rigid_tol=1e-3)
    assert [s.keyframe for s in samples] == list(range(6))
    assert [s.kind for s in samples] == ["pick", "preplace", "place"] * 2
    assert [s.instruction for s in samples] == [k["instruction"] for k in kfs]
    c0, c1 = samples[:3], samples[3:]
    with h5py.File(h5) as f:
        actors = f[f"traj_{ep['episode_id']}"]["env_states"]["actors"]
        at_start1 = {n: actors[f"{n}_chair"][start1, :2] for n in ("red", "green", "blue")}
    for cyc, name in ((c0, "green"), (c1, "blue")):
        for s in cyc[1:]:
            np.testing.assert_array_equal(s.pb, cyc[0].pb)  # one render per cycle
        # P_b is the moved chair: nearest chair to its centroid (recorded state at cycle 1's start; only the green
        # chair moved before it), and coloured like it
        xy = cyc[0].pb[:, :2].mean(0)
        d = {n: np.linalg.norm(xy - p) for n, p in at_start1.items()}
        if name == "green":
            d.pop("green")  # at cycle 0 it still stood at its own slot: compare with the recorded first frame
            with h5py.File(h5) as f:
                g0 = f[f"traj_{ep['episode_id']}"]["env_states"]["actors"]["green_chair"][0, :2]
            d["green"] = np.linalg.norm(xy - g0)
        assert min(d, key=d.get) == name and d[name] < 0.04, d
        rgb = cyc[0].pb[:, 3:6].mean(0)
        assert rgb[{"green": 1, "blue": 2}[name]] == rgb.max(), rgb
    assert c1[0].pb.shape != c0[0].pb.shape or not np.allclose(c1[0].pb, c0[0].pb)
    # cycle 1's placement is the stack of red and green: both colours in P_a, more points than the red chair alone
    pa1 = c1[1].pa[:, 3:6]
    assert (pa1.argmax(1) == 0).sum() > 10 and (pa1.argmax(1) == 1).sum() > 10
    assert len(c1[1].pa) > len(c0[1].pa)
    # ... observed at cycle 1's start (not the first frame): the green chair's points are on the red chair
    green_xy = c1[1].pa[pa1.argmax(1) == 1, :2].mean(0)
    assert np.linalg.norm(green_xy - at_start1["red"]) < 0.05


def test_convert_multi_cycle_without_cycle_steps(chairs, tmp_path):
    h5, js, _ = chairs
    h5c, jsc = _copy((h5, js), tmp_path)
    meta = json.loads(jsc.read_text())
    del meta["episodes"][0]["cycle_steps"]
    jsc.write_text(json.dumps(meta))
    _expect_error(tmp_path, h5c, "cycle 1 but no start step")
