"""The evaluation loop: the key-frame expert on two tasks, the JSON layout, planner failures and exceptions counted
rather than raised, and the Imagination Policy agent end to end with a tiny checkpoint."""

import json
from pathlib import Path

import pytest

from ms_imagine.eval import run as R
from ms_imagine.policies import loading as L
from ms_imagine.usage import UsageError

JSON_KEYS = {"env_id", "policy", "policy_label", "policy_options", "paper_row", "ms_imagine_version", "files",
             "num_episodes", "runs", "seed", "policy_seed", "camera_size", "success_once", "success_at_end", "std_err",
             "std_err_episodes", "episodes", "episode_len"}


def _args(tmp_path, **kw):
    base = dict(policy="expert", num_episodes=1, camera_size=48, quiet=True, json=str(tmp_path / "out.json"))
    base.update(kw)
    return R.make_args(**base)


# (every task's eval expert against its demo expert: tests/test_execution.py)
@pytest.mark.parametrize("env_id", ["PhoneOnBase-v1"])
def test_expert_evaluation_one_episode(env_id, tmp_path, capsys):
    assert R.main(_args(tmp_path, env_id=env_id)) == 0
    data = json.loads((tmp_path / "out.json").read_text())
    assert JSON_KEYS <= set(data)
    assert data["env_id"] == env_id and data["policy"] == "expert" and data["num_episodes"] == 1
    assert data["policy_options"] == {"aim_error_mm": 0.0, "aim_error_deg": 0.0}
    assert data["paper_row"] == "expert" and data["files"] == {}
    assert isinstance(data["success_once"], float) and data["success_once"] == 1.0 and data["std_err_episodes"] == 0.0
    (ep,) = data["episodes"]
    assert ep["seed"] == R.TEST_SEED and ep["success_once"] and ep["failed_stage"] is None
    assert ep["held_after_pick"] == {"pick": True}  # the pick completion the real-robot table counts
    (shift,) = ep["grasp_shift"].values()  # the fingers move the phone in the hand by millimetres as they close
    assert list(ep["grasp_shift"]) == ["pick"] and 0 < shift["mm"] < 10 and 0 <= shift["deg"] < 5
    (aim,) = ep["preplace_error"].values()  # the expert aims its place within a few millimetres (the arm's tracking)
    assert list(ep["preplace_error"]) == ["preplace"] and 0 < aim["mm"] < 5 and 0 <= aim["deg"] < 2
    assert ep["fallbacks"] == []  # (the expert predicts nothing)
    import gymnasium as gym

    assert 0 < ep["episode_len"] <= gym.spec(env_id).max_episode_steps  # within the task's time limit
    assert 0 < ep["success_step"] <= ep["episode_len"]
    assert "success_once: 1.0000" in capsys.readouterr().out


LATE = '''
from ms_imagine.eval.episodes import _hold_action, time_limit
from ms_imagine.policies.expert import ExpertPolicy


class LateExpert(ExpertPolicy):
    """The expert, after holding still for the task's whole time limit: it succeeds too late."""
    name = "late-expert"

    def run_episode(self, env):
        for _ in range(time_limit("PhoneOnBase-v1")):
            env.step(_hold_action(env))
        return super().run_episode(env)
'''


def test_a_success_after_the_time_limit_does_not_count(tmp_path):
    """An episode has the task's max_episode_steps to succeed in (PhoneOnBase-v1: 400): the expert started after
    them places the phone, but too late; the episode is recorded at the limit."""
    from ms_imagine.eval.episodes import time_limit

    policy = tmp_path / "late.py"
    policy.write_text(LATE)
    assert R.main(_args(tmp_path, env_id="PhoneOnBase-v1", policy=f"{policy}:LateExpert")) == 0
    (ep,) = json.loads((tmp_path / "out.json").read_text())["episodes"]
    assert time_limit("PhoneOnBase-v1") == 400
    assert not ep["success_once"] and ep["success_step"] is None and ep["episode_len"] == 400
    assert ep["keyframe_steps"]["place"] > 400  # (it did place the phone, after the limit)


def test_an_aimed_expert_holds_the_object_as_far_off_as_asked(tmp_path):
    """--aim-error-mm / --aim-error-deg: the charger's expert aims within 0.1 mm and 0.05 deg on its own, so the
    preplace error recorded is the one asked for."""
    args = _args(tmp_path, env_id="PlugChargerInPowerSupply-v1", aim_error_mm=0.8, aim_error_deg=1.0)
    assert R.main(args) == 0
    data = json.loads((tmp_path / "out.json").read_text())
    assert data["policy_label"] == "expert+aim0.8mm1deg" and "aimed 0.8 mm / 1 deg off" in data["policy_title"]
    (aim,) = data["episodes"][0]["preplace_error"].values()
    assert abs(aim["mm"] - 0.8) < 0.15 and abs(aim["deg"] - 1.0) < 0.1


def test_planner_failure_is_counted_not_raised(tmp_path, monkeypatch):
    """A key-frame that cannot be planned fails that episode; an exception in the agent fails the next one;
    the evaluation goes on and writes both."""
    from ms_imagine.execution import runner
    from ms_imagine.execution.config import ExecResult

    calls = {"n": 0}

    def flaky(env, *a, **k):
        calls["n"] += 1
        if calls["n"] == 1:
            return ExecResult(success=False, failed_stage="pick: no IK solution")
        raise RuntimeError("boom")

    monkeypatch.setattr(runner, "expert_episode", flaky)
    assert R.main(_args(tmp_path, env_id="PhoneOnBase-v1", num_episodes=2)) == 0
    data = json.loads((tmp_path / "out.json").read_text())
    a, b = data["episodes"]
    assert a["failed_stage"] == "pick: no IK solution" and not a["success_once"]
    assert "RuntimeError: boom" in b["error"] and not b["success_once"]
    assert data["success_once"] == 0.0


def test_unknown_env_id_is_a_clear_error(tmp_path):
    with pytest.raises(UsageError, match="unknown env id or group 'Nope-v1'"):
        R.main(_args(tmp_path, env_id="Nope-v1"))


def test_the_json_names_the_shipped_models_from_the_package_folder_on(tmp_path):
    """A result JSON names no machine's folders for the shipped models and demos (two machines' JSONs agree); a
    user's own path is recorded as given."""
    from ms_imagine.policies.base import recorded_path
    from ms_imagine.policies.imagine import ImagineOptions, ImaginePolicy

    options = ImaginePolicy.resolve(ImagineOptions(), "PhoneOnBase-v1")
    files = ImaginePolicy.files(options)
    record = R.policy_record(ImaginePolicy, "imagine", options, {p: R.sha256(p) for p in files})
    shipped = "ms_imagine/checkpoints/rlbench"
    assert (record["policy_options"]["checkpoint"], record["policy_options"]["demos"]) == (shipped,
                                                                                          f"{shipped}/demos.h5")
    assert sorted(record["files"]) == [f"{shipped}/{name}" for name in ("demos.h5", "pick.pt", "place.pt")]
    assert recorded_path(tmp_path / "mine") == str(tmp_path / "mine") and recorded_path("runs/x") == "runs/x"


def test_refine_auto_snaps_the_shipped_models_to_their_demos(tmp_path):
    """--refine auto (the default), for each task: models with their training demos beside them (demos.h5: the
    shipped ones) are refined by them, so `-e all` runs every task as `-e ID` would; models without, or --refine
    none, are not; --demos chooses the demos. No "auto" is left, and the flow steps are the checkpoints'."""
    from ms_imagine.policies.imagine import ImagineOptions, ImaginePolicy

    shipped = str(L.CHECKPOINT_DIR / "rlbench" / L.SHIPPED_DEMOS)
    mine = tmp_path / "mine"  # the shipped models without their demos
    mine.mkdir()
    for kind in ("pick", "place"):
        (mine / f"{kind}.pt").symlink_to(L.CHECKPOINT_DIR / "rlbench" / f"{kind}.pt")

    def resolved(env_id="StackWine-v1", **kw):
        out = {}
        for e in R.resolve_env_ids(env_id):
            o = ImaginePolicy.resolve(ImagineOptions(**kw), e)
            assert o.flow_steps == 20 and "auto" not in vars(o).values(), o
            out[e] = (o.refine, o.demos)
        return out

    assert resolved() == {"StackWine-v1": ("demos", shipped)}  # the quickstart's task
    assert set(resolved(env_id="rlbench").values()) == {("demos", shipped)}
    every = resolved(env_id="all")
    for env_id, (refine, demos) in every.items():
        beside = L.shipped_models(env_id) / L.SHIPPED_DEMOS
        assert (refine, demos) == (("demos", str(beside)) if beside.is_file() else ("none", None)), env_id
        assert every[env_id] == resolved(env_id=env_id)[env_id]  # a task set does not change a task's policy
    assert resolved(env_id="PickPart-v1") == {"PickPart-v1": ("none", None)}  # its models ship no demos
    assert resolved(checkpoint=str(mine)) == {"StackWine-v1": ("none", None)}
    assert resolved(refine="none") == {"StackWine-v1": ("none", None)}
    assert resolved(checkpoint=str(mine), demos=shipped) == {"StackWine-v1": ("demos", shipped)}
    with pytest.raises(UsageError, match="--refine demos needs --demos"):
        resolved(checkpoint=str(mine), refine="demos")
    with pytest.raises(UsageError, match="--demos is for --refine demos; this is --refine none"):
        resolved(refine="none", demos=shipped)


def test_the_shipped_demos_are_the_shipped_models_training_set():
    """Every demos.h5 beside a shipped model pair holds the instructions (with their counts) and the episodes per task
    that each model's checkpoint records of its training set."""
    from collections import Counter

    from ms_imagine.dataset import KIND_GROUPS, read_training_set
    from ms_imagine.policy.policy import Policy

    folders = [f for f in sorted(L.CHECKPOINT_DIR.iterdir()) if (f / L.SHIPPED_DEMOS).is_file()]
    assert L.CHECKPOINT_DIR / "rlbench" in folders
    for folder in folders:
        samples, _ = read_training_set(folder / L.SHIPPED_DEMOS)
        models = Policy.from_checkpoints(pick=folder / "pick.pt", place=folder / "place.pt")
        for kind, info in models.info.items():
            ours = [s for s in samples if s.kind in KIND_GROUPS[kind]]
            summary = info["data_summary"]
            assert dict(Counter(s.instruction for s in ours)) == summary["instructions"], (folder.name, kind)
            assert dict(Counter(s.env_id for s in ours)) == summary["env_ids"], (folder.name, kind)
            assert len({(s.env_id, s.episode_id) for s in ours}) == summary["episodes"], (folder.name, kind)


def test_runs_give_std_err(tmp_path):
    assert R.std_err([1.0, 0.0]) == pytest.approx(0.5)
    assert R.std_err([0.5]) == 0.0


def test_imagine_policy_end_to_end_with_tiny_checkpoint(phone_training_set, tmp_path):
    """Train pick and place for a few steps with `ms-imagine train`, then evaluate with `--policy imagine`: the
    loop runs, writes its JSON and an imagination PNG. (Success is not expected from 10 steps of training.)"""
    from ms_imagine.policy import train as T

    ckpt = tmp_path / "ckpt"
    for kind in ("pick", "place"):
        T.main(T.Args(data=[phone_training_set], kind=kind, config="cpu", steps=10, out=ckpt / kind, quiet=True,
                      checkpoint_every=10))
    args = _args(tmp_path, env_id="PhoneOnBase-v1", policy="imagine", checkpoint=str(ckpt), flow_steps=5,
                 image_dir=str(tmp_path / "img"))
    assert R.main(args) == 0
    data = json.loads((tmp_path / "out.json").read_text())
    assert JSON_KEYS <= set(data) and data["policy"] == "imagine" and data["policy_label"] == "imagine"
    options = data["policy_options"]
    assert options["checkpoint"] == str(ckpt) and options["refine"] == "none" and options["flow_steps"] == 5
    assert {Path(p).parent.name for p in data["files"]} == {"pick", "place"}  # the training folders' files
    assert all(len(h) == 64 for h in data["files"].values())  # sha256
    assert data["demos"] == 2  # the phone training set's two demos, read from the checkpoints' data summary
    (ep,) = data["episodes"]
    assert ep["error"] is None, ep["error"]
    assert (tmp_path / "img" / "PhoneOnBase-v1").glob("*.png")
    assert ep.get("image") and (tmp_path / "img" / "PhoneOnBase-v1" / f"run0_seed{R.TEST_SEED}.png").is_file()


def test_the_agent_tries_the_next_candidate_when_a_grasp_cannot_be_planned(monkeypatch):
    """The best-ranked grasp is out of reach (2 m away): its pre-pick cannot be planned, so the agent goes on to the
    next candidate, which succeeds; place and preplace come from their first candidates."""
    import gymnasium as gym
    import numpy as np

    from ms_imagine.eval import agents
    from ms_imagine.policies import Keyframe, KeyframePolicy
    from ms_imagine.execution.executor import KeyframeExecutor, to_sapien
    from ms_imagine.geometry import pose_to_matrix

    env = gym.make("PhoneOnBase-v1", obs_mode="none", control_mode="pd_joint_pos", camera_size=48)
    env.reset(seed=R.TEST_SEED)
    base = env.unwrapped

    def truth(stage):
        return pose_to_matrix(base.keyframe_tcp_poses()[stage])[0].numpy().astype(np.float64)

    class TwoGrasps(KeyframePolicy):
        def predict_pick(self, P_b, instruction):
            far = truth("pick")
            far[0, 3] += 2.0
            return Keyframe("pick", far, alternatives=[Keyframe("pick", truth("pick"))])

        def predict_place(self, P_a, P_b, instruction, tcp, stage):
            return Keyframe(stage, truth(stage))

    tried = []
    pick = KeyframeExecutor.pick

    def spy(self, pose):
        tried.append(float(to_sapien(pose).p[0]))
        return pick(self, pose)

    monkeypatch.setattr(KeyframeExecutor, "pick", spy)
    res = agents.KeyframeAgent(TwoGrasps()).run_episode(env)
    env.close()
    assert len(tried) == 2 and tried[0] > tried[1] + 1.9
    assert res.exec.failed_stage is None and res.exec.success, res.exec.message
    # the first grasp was unreachable, the preplace not (nor, by the policy's first imagination, its preplace)
    assert res.exec.pose_chosen == {"reach_pick": 0, "pick": 1, "preplace": 0}


def test_sparse_video_recorder_renders_every_kth_step(tmp_path):
    """--video-every 3 on 7 steps: frames after reset, steps 3 and 6 (3 of 8), at 30 / 3 fps, 64 px."""
    import imageio

    from ms_imagine.wrappers import SparseVideoRecorder

    from ms_imagine.eval.episodes import make_env

    env = make_env("PhoneOnBase-v1", 48, video_size=64)
    rec = SparseVideoRecorder(env, str(tmp_path / "v"), every=3, save_on_reset=True)
    renders = []
    orig = env.render
    env.render = lambda: renders.append(1) or orig()
    rec.reset(seed=0)
    hold = env.unwrapped.agent.robot.get_qpos()[:, :8].cpu().numpy()
    for _ in range(7):
        rec.step(hold)
    rec.close()
    assert len(renders) == 3
    (video,) = (tmp_path / "v").glob("*.mp4")
    with imageio.get_reader(str(video)) as reader:
        fps, count, first = reader.get_meta_data()["fps"], reader.count_frames(), reader.get_data(0)
    assert fps == pytest.approx(10) and count == 3 and first.shape[:2] == (64, 64)


def test_the_eval_table_puts_each_policy_beside_its_paper_row(capsys):
    """The direct-pose baseline beside the paper's RPDiff, the expert beside the paper's expert (each policy's
    declared paper_row); a policy that declares none has no paper column."""
    from ms_imagine.policies import policy_class

    res = dict(env_id="PhoneOnBase-v1", success_once=0.5, std_err=0.1, success_at_end=0.5, episode_len=100.0)
    for policy, paper in (("pose", "62.67"), ("expert", "98.67"), ("imagine", "90.67"), ("match", "-")):
        R.print_table([res], policy_class(policy).paper_row)
        assert capsys.readouterr().out.rstrip().endswith(paper), policy
