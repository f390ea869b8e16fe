"""`ms-imagine report`: evaluation JSONs -> the paper's tables. Synthetic JSONs with known counts, so each figure can
be checked by hand; and BENCHMARKS.md's result tables against the JSONs they were made from."""

import json
from pathlib import Path

import pytest

from ms_imagine.eval.report import load_results, markdown_table, tables, update_blocks
from ms_imagine.usage import UsageError

ROOT = Path(__file__).resolve().parent.parent


def _episodes(flags: list[dict], runs: int = 1) -> list[dict]:
    n = len(flags) // runs
    return [{**dict(success_once=f.get("success", False), success_at_end=f.get("success", False), episode_len=100,
                    wall_s=1.0, failed_stage=None if f.get("success") else "preplace", error=None, run=i // n,
                    episode=i % n, seed=1000 + i % n), **{k: v for k, v in f.items() if k != "success"}}
            for i, f in enumerate(flags)]


def _task(env_id: str, flags: list[dict], policy: str = "imagine", demos=10, runs: int = 1) -> dict:
    eps = _episodes(flags, runs)
    per_run = [sum(e["success_once"] for e in eps if e["run"] == r) / (len(eps) // runs) for r in range(runs)]
    return dict(env_id=env_id, policy=policy, demos=demos, episodes=eps, success_once=sum(per_run) / runs,
                std_err=0.0, success_at_end=sum(per_run) / runs, episode_len=100.0)


@pytest.fixture
def results(tmp_path):
    root = tmp_path / "results"
    (root / "imagine_10").mkdir(parents=True)
    # an evaluation split over two processes: one JSON per task, in one folder
    (root / "imagine_10" / "PhoneOnBase-v1.json").write_text(json.dumps(
        _task("PhoneOnBase-v1", [dict(success=True, held_after_pick={"pick": True})] * 3
              + [dict(held_after_pick={"pick": True})])))
    (root / "imagine_10" / "StackWine-v1.json").write_text(json.dumps(_task("StackWine-v1", [dict(success=True)] * 4)))
    # mug-tree: 3 of 4 picks held, 2 of those 3 placed
    mug = [dict(success=True, held_after_pick={"pick": True}), dict(success=True, held_after_pick={"pick": True}),
           dict(held_after_pick={"pick": True}), dict(held_after_pick={"pick": False})]
    (root / "imagine_10" / "MugTree-v1.json").write_text(json.dumps(_task("MugTree-v1", mug)))
    # chairs, 2 runs of 2: run 0 both first cycles, one second; run 1 one first cycle, no second
    chairs = [dict(success=True, cycle1_success=True, cycle2_success=True), dict(cycle1_success=True),
              dict(cycle1_success=True), dict()]
    (root / "imagine_10" / "StackThreeChairs-v1.json").write_text(json.dumps(
        _task("StackThreeChairs-v1", chairs, runs=2)))
    micro = [dict(success=True, held_after_pick={"pick": True}), dict(held_after_pick={"pick": True}),
             dict(held_after_pick={"pick": False}), dict(held_after_pick={"pick": False})]
    (root / "imagine_10" / "OpenMicrowave-v1.json").write_text(json.dumps(_task("OpenMicrowave-v1", micro)))
    (root / "imagine_5").mkdir()
    (root / "imagine_5" / "all.json").write_text(json.dumps(dict(policy="imagine", tasks=[
        _task("PhoneOnBase-v1", [dict(success=True), dict()], demos=5)])))
    (root / "experts").mkdir()
    (root / "experts" / "experts.json").write_text(json.dumps(dict(policy="expert", tasks=[
        _task("StackThreeChairs-v1", [dict(success=True)] * 4, policy="expert", demos=None)])))
    rot = dict(min=0.1, mean=2.5, max=9.0)
    tr = dict(min=0.1, mean=0.4, max=1.2)
    (root / "pickpart").mkdir()
    (root / "pickpart" / "seeds_10000.json").write_text(json.dumps(dict(
        pick=dict(rot_err_deg=rot, trans_err_cm=tr), place=dict(rot_err_deg=rot, trans_err_cm=tr),
        paper=dict(pick=dict(rot_err_deg=rot, trans_err_cm=tr), place=dict(rot_err_deg=rot, trans_err_cm=tr)),
        protocol=dict(env_id="PickPart-v1", runs=100, seed=10000, data=None))))
    (root / "imagine_10" / "poses.json").write_text(json.dumps(dict(summary={})))  # not an evaluation: skipped
    return root


def test_report_groups_json_files_into_evaluations_and_builds_the_paper_tables(results):
    evals, pickpart = load_results([str(results)])
    assert [(e.name, e.policy, e.demos, len(e.tasks)) for e in evals] == [
        ("imagine_5", "imagine", 5, 1), ("imagine_10", "imagine", 10, 5), ("experts", "expert", None, 1)]
    made = tables(evals, pickpart)
    assert set(made) == {"main", "real-robot", "long-horizon", "articulated", "pick-part",
                         "detail imagine_5", "detail imagine_10", "detail experts", "causes imagine_5",
                         "causes imagine_10", "causes experts"}
    main = made["main"].splitlines()
    # phone 3/4, wine 4/4, the other four RLBench tasks not evaluated: no mean
    assert "| Imagination Policy (ms-imagine) | 10 | 75.0 +- 0.0 | 100.0 +- 0.0 | - | - | - | - | - |" in main
    assert "| Imagination Policy (ms-imagine) | 5 | 50.0 +- 0.0 | - |" in made["main"]
    assert "| paper: Imagination Policy | 10 | 90.67 | 97.33 | 34.67 | 23.61 | 26.67 | 42.67 | 52.60 |" in main
    # pick completions 3/4, place completions of the picks 2/3; the paper's 100 / 80 / 80
    assert "| mug-tree | Imagination Policy (ms-imagine) | 10 | 3/4 (75.0) | 2/3 (66.7) | 50.0 +- 0.0 | 100.00 / 80.00 / 80.00 |" in made["real-robot"]
    # first cycle: runs 2/2 and 1/2 -> 75.0 +- 25.0; second of the first's: 1/2 and 0/1 -> 25.0 +- 25.0; the oracle
    # is the expert evaluation's
    assert ("| stack-three-chairs | Imagination Policy (ms-imagine) | 10 | 75.0 +- 25.0 | 25.0 +- 25.0 | 25.0 +- 0.0 "
            "| 100.0 +- 0.0 | 70.66 / 68.00 / 48.05 / 88.00 |") in made["long-horizon"]
    assert "| open-microwave | Imagination Policy (ms-imagine) | 10 | 50.0 | 25.0 +- 0.0 | - | 69.33 / 90.66 |" in made["articulated"]
    assert "| pickpart/seeds_10000 | 100 runs, seeds 10000+ | 0.10 / 2.50 / 9.00 | 0.10 / 0.40 / 1.20 |" in made["pick-part"]
    assert made["detail imagine_10"] == markdown_table(dict(policy="imagine", tasks=evals[1].tasks), 10)
    # beside the error over runs, the binomial one over the distinct episodes: phone 3 of 4, sqrt(3/4 * 1/4 / 4)
    assert "| phone-on-base | 3/4 | 75.0 +- 0.0 | 21.7 | 75.0 |" in made["detail imagine_10"]


def test_report_blocks_are_rewritten_and_unknown_ones_named(results):
    made = tables(*load_results([str(results)]))
    text = "intro\n<!-- report main -->\nstale\n<!-- /report -->\nmiddle\n<!-- report detail experts -->\n" \
           + made["detail experts"] + "\n<!-- /report -->\n"
    new, changed = update_blocks(text, made)
    assert changed == ["main"] and made["main"] in new and "stale" not in new and new.startswith("intro\n")
    assert update_blocks(new, made) == (new, [])
    with pytest.raises(UsageError, match="'detail nowhere'.*'main'"):
        update_blocks("<!-- report detail nowhere -->\n<!-- /report -->\n", made)


def test_benchmarks_tables_match_their_results():
    """Every result table of BENCHMARKS.md is generated from docs/results, and still says what those JSONs say."""
    text = (ROOT / "BENCHMARKS.md").read_text()
    made = tables(*load_results([str(ROOT / "docs" / "results")]))
    _, changed = update_blocks(text, made)
    assert "<!-- report main -->" in text and not changed, f"stale blocks {changed}: make bench SECTIONS=report"


def test_demo_counts_come_from_the_data_summary_and_older_summaries_give_their_mean():
    from ms_imagine.dataset import Sample, demos_of_task, episodes_per_env

    samples = [Sample(pa=None, pb=None, Ta=None, Tb=None, pab=None, kind=k, instruction="", env_id=e, episode_id=i)
               for e, n in (("A-v1", 3), ("B-v1", 1)) for i in range(n) for k in ("pick", "place")]
    counts = episodes_per_env(samples)
    assert counts == {"A-v1": 3, "B-v1": 1}
    assert demos_of_task({"episodes_per_env": counts}, "B-v1") == 1
    assert demos_of_task({"episodes_per_env": counts}, "C-v1") is None
    old = {"env_ids": {"A-v1": 20, "B-v1": 20}, "episodes": 20}  # a checkpoint from before episodes_per_env
    assert demos_of_task(old, "A-v1") == 10 and demos_of_task(old, "C-v1") is None and demos_of_task(None, "A-v1") is None


def test_a_refined_evaluation_is_its_own_row(tmp_path):
    """An evaluation with `--refine` is another policy in the tables, not merged with the unrefined one."""
    root = tmp_path / "results"
    for name, refine in (("imagine_10", None), ("imagine_demos_10", "demos"), ("precise", "demos")):
        (root / name).mkdir(parents=True)
        task = _task("PhoneOnBase-v1", [dict(success=True)] * (3 if refine else 1) + [dict()])
        if refine:
            task["refine"] = refine
        if name == "precise":  # its precision options on
            task.update(refine_average=True, grasp_settle=True)
        (root / name / "PhoneOnBase-v1.json").write_text(json.dumps(task))
    evals, _ = load_results([str(root)])
    assert [(e.name, e.policy) for e in evals] == [("imagine_10", "imagine"), ("imagine_demos_10", "imagine+demos"),
                                                  ("precise", "imagine+demos+average+settle")]
    main = tables(evals, {})["main"]
    assert "| Imagination Policy, refined by the demos (ms-imagine) | 10 | 75.0" in main
    assert "| Imagination Policy, refined by the demos, averaged and settled (ms-imagine) | 10 | 75.0" in main


def test_same_as_compares_the_episodes_of_the_same_task_run_and_seed(tmp_path):
    """--same-as: 0 where every shared episode repeats its success, failed stage and key-frame steps; 1 with a line
    per difference where one does not; a usage error where no episode is shared."""
    import subprocess
    import sys

    def write(name: str, flags: list[dict]) -> Path:
        eps = _episodes(flags)
        for i, e in enumerate(eps):
            e.update(seed=10000 + i, keyframe_steps={"pick": 50 + i})
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({**_task("PhoneOnBase-v1", flags), "episodes": eps, "seed": 10000}))
        return path

    ref = write("ref", [{"success": True}, {"success": False}])
    same = write("same", [{"success": True}, {"success": False}])
    other = write("other", [{"success": True}, {"success": True}])

    def report(*argv):
        return subprocess.run([sys.executable, "-m", "ms_imagine.eval.report", *map(str, argv)], capture_output=True,
                              text=True)

    out = report(same, "--same-as", ref)
    assert out.returncode == 0 and "2 episodes compared" in out.stdout and "all the same" in out.stdout, out
    out = report(other, "--same-as", ref)
    assert out.returncode == 1 and "seed 10001: success_once True here, False there" in out.stdout, out
    assert "note:" not in out.stdout
    reset = tmp_path / "reset.json"  # one written since policies are reset per episode, against an older one
    reset.write_text(json.dumps({**json.loads(other.read_text()), "policy_reset": "episode"}))
    out = report(reset, "--same-as", ref)
    assert out.returncode == 1 and "seeded per episode here, per run there" in out.stdout, out
    elsewhere = tmp_path / "elsewhere.json"
    elsewhere.write_text(json.dumps({**json.loads(ref.read_text()), "env_id": "StackWine-v1"}))
    out = report(other, "--same-as", elsewhere)
    assert out.returncode == 2 and "no episode of the same task, run and seed" in out.stderr, out


def test_the_causes_table_sorts_failures_by_how_they_ended():
    """One failure of each kind, two executed misses and two successes: each counted once, the medians of each
    group's preplace error and grasp shift beside (the first record of each episode; a cycle's suffix ignored)."""
    from ms_imagine.eval.report import causes_table

    def gap(mm, deg):
        return {"preplace": {"mm": mm, "deg": deg}}

    flags = [dict(success=True, preplace_error=gap(2.0, 1.0), grasp_shift={"pick": {"mm": 1.0, "deg": 0.5}}),
             dict(success=True, preplace_error=gap(4.0, 3.0), grasp_shift={"pick": {"mm": 3.0, "deg": 1.5}}),
             dict(failed_stage="pre_pick"), dict(failed_stage="preplace_1"), dict(failed_stage="place"),
             dict(failed_stage=None, error="error: RuntimeError: x"),
             dict(failed_stage=None, held_after_pick={"pick": False}),
             dict(failed_stage=None, preplace_error=gap(50.0, 40.0), held_after_pick={"pick": True}),
             dict(failed_stage=None, preplace_error=gap(70.0, 20.0), held_after_pick={"pick": True})]
    table = causes_table(_task("StackWine-v1", flags))
    assert table.splitlines()[2] == ("| stack-wine | 7/9 | 1 / 1 / 1 | 1 | 1 | 2 | 70.0 / 40.0 (2) | 4.0 / 3.0 (2) | - | "
                                     "3.0 / 1.5 (2) |")


def test_successes_past_the_time_limit_are_told_apart(tmp_path):
    """Older JSONs counted a success at any step: the late table lists, per evaluation and task, the successes after
    the task's limit (PhoneOnBase-v1: 400 steps; a key-frame reached after it) and those that may be (the episode
    ran past it), and the rate without the first; an evaluation whose successes all came in time is not listed."""
    root = tmp_path / "results"
    (root / "old").mkdir(parents=True)
    phone = _task("PhoneOnBase-v1", [dict(success=True)] * 4)
    for ep, (length, place) in zip(phone["episodes"], [(300, 250), (450, 420), (450, 380), (390, 300)]):
        ep.update(episode_len=length, keyframe_steps={"pick": 100, "place": place})
    (root / "old" / "PhoneOnBase-v1.json").write_text(json.dumps(phone))
    wine = _task("StackWine-v1", [dict(success=True)] * 2)
    for ep in wine["episodes"]:
        ep.update(episode_len=300, keyframe_steps={"place": 250})
    (root / "old" / "StackWine-v1.json").write_text(json.dumps(wine))
    evals, _ = load_results([str(root)])
    table = tables(evals, {})["late"]
    assert table.splitlines()[2:] == ["| old | phone-on-base | 400 | 4/4 | 1 | 1 | 100.0 | 75.0 |"]
    for ep in phone["episodes"]:
        ep["episode_len"] = min(ep["episode_len"], 400)  # (as eval records them now: capped at the limit)
    (root / "old" / "PhoneOnBase-v1.json").write_text(json.dumps(phone))
    assert "late" not in tables(load_results([str(root)])[0], {})
