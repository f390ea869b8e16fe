"""The execution layer: one expert path, imports that point one way, one task registry.

- For every task, `ms-imagine eval --policy expert` and `ms-imagine demos generate` run the same expert on the same
  seed with the same result (success, key-frame steps, episode length), and the expert solves seed 0 or seed 1.
- `import ms_imagine.policy` and the training-set reader load no simulator; tasks load no planner, agent or eval code;
  `import ms_imagine` and `gym.make("ms_imagine:Id-v1")` register every task.
- Each task file declares its metadata and execution config, and the lazy registration finds every task file.
"""

import json
import subprocess
import sys

import pytest

from ms_imagine.tasks import ALL_TASKS

SIM = ("sapien", "mani_skill", "mplib")


def _fresh(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def _demo(env_id: str, seed: int, tmp_path) -> dict | None:
    """The demo expert: one episode recorded by `ms-imagine demos generate`'s recorder; its json episode, or None when
    the expert failed (generate keeps successful episodes only)."""
    from ms_imagine.demos.generate import _record

    out = tmp_path / f"demo{seed}"
    counts = _record(env_id, [seed], 1, str(out), "trajectory", max_failures=0, quiet=True)
    if not counts["kept"]:
        return None
    (ep,) = json.loads((out / "trajectory.json").read_text())["episodes"]
    return ep


def _eval(env_id: str, seed: int, tmp_path) -> dict:
    from ms_imagine.eval import run as R

    path = tmp_path / f"eval{seed}.json"
    args = R.make_args(env_id=env_id, policy="expert", num_episodes=1, seed=seed, camera_size=48, quiet=True,
                       json=str(path))
    assert R.main(args) == 0
    (ep,) = json.loads(path.read_text())["episodes"]
    return ep


@pytest.mark.parametrize("env_id", ALL_TASKS)
def test_eval_expert_and_demo_expert_agree(env_id, tmp_path):
    """Seed 1 (and seed 0 where the expert fails seed 1: it fails up to 2% of seeds, BENCHMARKS.md): the same
    outcome, the same key-frame steps and the same number of env steps from both commands; one of the two seeds is
    solved. (Seed 1 first: every task solves it, and the charger's seed 0 plans for a minute.)"""
    from ms_imagine.eval.episodes import FINAL_HOLD_STEPS

    for seed in (1, 0):
        demo, ev = _demo(env_id, seed, tmp_path), _eval(env_id, seed, tmp_path)
        assert ev["success_at_end"] == (demo is not None), (seed, ev)
        if demo is not None:
            assert ev["failed_stage"] is None and ev["error"] is None
            recorded = {kf["key"]: kf["step"] for kf in demo["keyframes"]}
            assert ev["keyframe_steps"] == recorded
            assert ev["episode_len"] == demo["elapsed_steps"] + FINAL_HOLD_STEPS
            return
    pytest.fail(f"{env_id}: the expert solved neither seed 1 nor seed 0 ({ev['failed_stage']})")


def test_policy_and_dataset_import_no_simulator():
    out = _fresh(f"import sys, ms_imagine.policy, ms_imagine.dataset; print([m for m in {SIM!r} if m in sys.modules])")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_tasks_import_no_planner_agent_or_eval():
    code = ("import sys, ms_imagine.tasks; print(sorted(m for m in sys.modules if m == 'mplib' or m.startswith(("
            "'ms_imagine.eval', 'ms_imagine.demos', 'ms_imagine.policy', 'ms_imagine.execution.backend', "
            "'ms_imagine.execution.executor', 'ms_imagine.execution.runner'))))")
    out = _fresh(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_import_ms_imagine_registers_every_task_lazily():
    code = ("import sys, gymnasium as gym, ms_imagine; "
            f"ids = {ALL_TASKS!r}; assert all(i in gym.registry for i in ids); "
            f"assert not any(m in sys.modules for m in {SIM!r}); "
            "env = gym.make('StackWine-v1', obs_mode='none'); env.reset(seed=0); "
            "from mani_skill.utils.registration import REGISTERED_ENVS; assert all(i in REGISTERED_ENVS for i in ids); "
            "print(type(env.unwrapped).__name__)")
    out = _fresh(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "StackWineEnv"
    assert "Overriding environment" not in out.stderr  # the lazy specs were dropped before the real ones came


def test_gym_make_with_the_package_prefix():
    out = _fresh("import gymnasium as gym; env = gym.make('ms_imagine:PhoneOnBase-v1', obs_mode='none'); "
                 "print(env.unwrapped.spec.id)")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "PhoneOnBase-v1"


def test_every_task_declares_its_metadata_and_execution():
    from ms_imagine.execution.config import ExecConfig
    from ms_imagine.registration import declared_tasks
    from ms_imagine.tasks.registry import TASK_GROUPS, task_class, task_ids

    assert set(declared_tasks()) == set(ALL_TASKS)  # the lazy registration sees every task file
    names = set()
    for env_id in ALL_TASKS:
        cls = task_class(env_id)
        assert cls.GROUP in TASK_GROUPS and cls.SHORT_NAME and cls.SHORT_NAME not in names
        names.add(cls.SHORT_NAME)
        assert isinstance(cls.EXEC_CONFIG, ExecConfig)
    assert len(task_ids("rlbench")) == 6


def test_the_metadata_read_from_the_task_files_is_what_the_classes_hold():
    """`-e`, the shipped models and the paper's figures come from the task files read without importing them; the
    registry refuses, on import, a class whose metadata the reading missed."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    from ms_imagine.registration import METADATA, declared_tasks
    from ms_imagine.tasks.registry import _check_declared, task_class

    classes = {env_id: task_class(env_id) for env_id in declared_tasks()}
    for env_id, declared in declared_tasks().items():
        assert declared.max_episode_steps == REGISTERED_ENVS[env_id].max_episode_steps, env_id
        assert {n: getattr(declared, n) for n in METADATA} == {n: getattr(classes[env_id], n) for n in METADATA}
    # a value set otherwise than by a literal in the class body (here: by a subclass the files do not declare)
    renamed = type("Renamed", (classes["StackWine-v1"],), {"SHORT_NAME": "renamed"})
    with pytest.raises(ValueError, match="SHORT_NAME is 'renamed'.*assign it a literal"):
        _check_declared({**classes, "StackWine-v1": renamed})
    with pytest.raises(ValueError, match="the task files declare"):
        _check_declared({e: c for e, c in classes.items() if e != "StackWine-v1"})


def test_paper_figures_come_from_the_task_files():
    from ms_imagine.eval.paper import paper_success, rlbench_order, short_name

    assert rlbench_order()[:2] == ["PhoneOnBase-v1", "StackWine-v1"]
    assert paper_success("PhoneOnBase-v1", "imagine", 10) == 90.67
    assert paper_success("PutKnifeInKnifeBlock-v1", "expert") == 90.6
    assert paper_success("MugTree-v1", "imagine", 10) == 80.0
    assert paper_success("MugTree-v1", "imagine", 1) is None
    assert short_name("OpenMicrowave-v1") == "open-microwave" and short_name("Nope-v1") == "Nope-v1"


def test_exec_config_rejects_unknown_options():
    from ms_imagine.execution.config import ExecConfig

    with pytest.raises(ValueError, match="attach"):
        ExecConfig(attach="sphere")
    with pytest.raises(ValueError, match="place_motion"):
        ExecConfig(place_motion="teleport")


def test_a_preplace_candidate_is_followed_by_the_place_candidate_that_continues_it():
    """The first preplace candidate cannot be planned; the second is a half-turn of the first (the other side of a
    near-symmetric placement): the place executed with it is its own half-turned place, not the first place. A
    preplace reached from which the place cannot be planned gives way to the next one as well."""
    import numpy as np
    import sapien

    from ms_imagine.execution.config import ExecConfig
    from ms_imagine.execution.executor import StageFailed
    from ms_imagine.execution.runner import Choices, _place_first_reachable

    half_turn = [0.0, 0.0, 0.0, 1.0]  # 180 deg about z
    pre_a, place_a = sapien.Pose([0.0, 0.0, 0.1]), sapien.Pose([0.0, 0.0, 0.0])
    pre_b, place_b = sapien.Pose([0.002, 0.0, 0.1], half_turn), sapien.Pose([0.002, 0.0, 0.0], half_turn)

    class Executor:
        ran = None
        cfg = ExecConfig()

        def place(self, preplace, place):
            pre, pl = preplace(), place()  # the executor resolves its callables
            if pre is pre_a:
                raise StageFailed("preplace")
            self.ran = (pre, pl)

    ex, chosen = Executor(), {}
    _place_first_reachable(ex, Choices([pre_a, pre_b]), Choices([place_a, place_b]), chosen)
    assert ex.ran == (pre_b, place_b) and chosen == {"preplace": 1}  # the second preplace candidate was planned
    # the place candidates' order, not the preplace's index, decides: the continuing place is found where it is
    ex = Executor()
    _place_first_reachable(ex, Choices([pre_a, pre_b]), Choices([place_b, place_a]))
    assert ex.ran == (pre_b, place_b)
    assert np.allclose(ex.ran[1].q, half_turn)
    # a first preplace that can be planned keeps the place ranked first, unless the task's execution says the place
    # follows the preplace (cfg.place_follows_preplace): then the one that continues it
    ex = Executor()
    _place_first_reachable(ex, Choices([pre_b, pre_a]), Choices([place_a, place_b]))
    assert ex.ran == (pre_b, place_a)
    ex = Executor()
    ex.cfg = ExecConfig(place_follows_preplace=True)
    _place_first_reachable(ex, Choices([pre_b, pre_a]), Choices([place_a, place_b]))
    assert ex.ran == (pre_b, place_b)

    class PlaceFails(Executor):  # pre_a is reached, but the place cannot be planned from it
        def place(self, preplace, place):
            pre, pl = preplace(), place()
            self.tried = getattr(self, "tried", []) + [pre]
            if pre is pre_a or pl is place_a:
                raise StageFailed("place")
            self.ran = (pre, pl)

    ex, chosen = PlaceFails(), {}
    _place_first_reachable(ex, Choices([pre_a, pre_b]), Choices([place_a, place_b]), chosen)
    assert ex.tried == [pre_a, pre_b] and ex.ran == (pre_b, place_b) and chosen == {"preplace": 1}
    # none left: the place's failure is the one raised (not the later preplace's), at the last planned index

    class ThenPreplaceFails(PlaceFails):
        def place(self, preplace, place):
            if preplace() is pre_b:
                raise StageFailed("preplace")
            super().place(preplace, place)

    ex, chosen = ThenPreplaceFails(), {}
    with pytest.raises(StageFailed) as failed:
        _place_first_reachable(ex, Choices([pre_a, pre_b]), Choices([place_a, place_b]), chosen)
    assert failed.value.stage == "place" and chosen == {"preplace": 0}


def test_a_grasp_whose_preplace_cannot_be_reached_gives_way_before_the_arm_moves():
    """Three grasp candidates; the preplace each would lead to (for_grasp: the same object motion, so the TCP moves
    with the grasp) is reachable only from the third, or only from the second's twin: that one is put first, nothing
    else is reordered, and chosen records which it was. Without for_grasp (the expert) nothing is checked."""
    import numpy as np
    import sapien

    from ms_imagine.execution.config import ExecConfig
    from ms_imagine.execution.runner import _TWIN, Choices, _rank_by_reach

    grasps = [sapien.Pose([x, 0.0, 0.0]) for x in (0.0, 0.1, 0.2)]
    lift = sapien.Pose([0.0, 0.0, 0.3])  # the object motion of the preplace: up 30 cm

    class Executor:
        def __init__(self, cfg, ok):
            self.cfg, self.ok, self.checked, self.obstacles = cfg, ok, [], None

        def set_obstacles(self, include_moved):
            self.obstacles = include_moved

        def reachable(self, pose):
            self.checked.append(pose)
            return self.ok(pose)

    preplace = Choices([lift])
    preplace.for_grasp = lambda grasp: [lift * grasp]
    ex, pick, chosen = Executor(ExecConfig(), lambda p: p.p[0] > 0.15), Choices(list(grasps)), {}
    _rank_by_reach(ex, pick, preplace, chosen, "reach_pick")
    assert pick.poses == [grasps[2], grasps[0], grasps[1]] and chosen == {"reach_pick": 2}
    assert ex.obstacles is False and len(ex.checked) == 3 and np.allclose(ex.checked[-1].p, [0.2, 0.0, 0.3])

    def from_twin_of_second(p):  # reachable only with the TCP turned about its approach axis, at x = 0.1
        return abs(p.p[0] - 0.1) < 1e-6 and abs(abs(p.q[3]) - 1.0) < 1e-6

    ex, pick, chosen = Executor(ExecConfig(grasp_twins=True), from_twin_of_second), Choices(list(grasps)), {}
    _rank_by_reach(ex, pick, preplace, chosen, "reach_pick")
    assert chosen == {"reach_pick": 1} and len(ex.checked) == 4
    assert np.allclose(pick.poses[0].p, grasps[1].p) and np.allclose(pick.poses[0].q, (grasps[1] * _TWIN).q)
    assert pick.poses[1:] == [grasps[0], grasps[2]]

    # none reachable within reach_checks: the order stays, and chosen says so
    ex, pick, chosen = Executor(ExecConfig(reach_checks=2), lambda p: False), Choices(list(grasps)), {}
    _rank_by_reach(ex, pick, preplace, chosen, "reach_pick")
    assert pick.poses == grasps and chosen == {"reach_pick": None} and len(ex.checked) == 2
    # the first is reachable: nothing moves; switched off, or no for_grasp: nothing is checked
    ex, pick, chosen = Executor(ExecConfig(), lambda p: True), Choices(list(grasps)), {}
    _rank_by_reach(ex, pick, preplace, chosen, "reach_pick")
    assert pick.poses == grasps and chosen == {"reach_pick": 0}
    for cfg, stage in ((ExecConfig(rank_by_reach=False), preplace), (ExecConfig(), Choices([lift]))):
        ex, pick, chosen = Executor(cfg, lambda p: True), Choices(list(grasps)), {}
        _rank_by_reach(ex, pick, stage, chosen, "reach_pick")
        assert chosen == {} and ex.checked == []
