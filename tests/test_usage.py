"""How the commands treat a user: bad arguments fail at once with one line and exit 2, output locations are checked
before any work, Ctrl-C keeps finished work and exits 130, nothing is overwritten silently, and the names fit
ManiSkill's. Each command runs in a subprocess, as a user would run it."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

CLI = str(Path(sys.executable).parent / "ms-imagine")


def _default_sigint():
    """pytest-xdist workers ignore SIGINT, and an ignored signal stays ignored in their children: give the command
    under test the terminal's default, as a user's shell does."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _stop(proc) -> tuple[str, str]:
    """Ctrl-C ``proc`` and collect its output; kill it if it does not end (so a failed test leaks no process)."""
    proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def run(*args, timeout=300):
    return subprocess.run([CLI, *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "CI": "true"})


def assert_usage_error(out, *words):
    """Exit 2, one line on stderr naming the flag, no traceback."""
    assert out.returncode == 2, (out.returncode, out.stdout[-800:], out.stderr[-800:])
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), out.stderr
    assert "Traceback" not in out.stderr
    for w in words:
        assert w in lines[0], lines[0]


def test_a_policy_without_options_is_named_so_when_given_another_policys_flag():
    from ms_imagine.eval.run import check_policy_flags
    from ms_imagine.policies import EpisodePolicy
    from ms_imagine.usage import UsageError

    class Plain(EpisodePolicy):
        def run_episode(self, env):
            raise AssertionError("not run")

    with pytest.raises(UsageError, match=r"not of --policy Plain \(its options: none\)"):
        check_policy_flags(["--candidates", "2"], Plain, [])


def test_eval_flags_of_another_policy_are_refused():
    assert_usage_error(run("eval", "--policy", "expert", "--demos", "x.h5"), "--demos", "--policy imagine / match",
                       "of --policy expert (its options: --aim-error-mm, --aim-error-deg)")
    assert_usage_error(run("eval", "--policy", "match", "--refine", "demos"), "--refine", "--policy imagine",
                       "its options: --demos, --candidates, --shortlist, --grasp-settle")
    assert_usage_error(run("eval", "--policy", "match", "--checkpoint", "ck"), "--checkpoint",
                       "--policy imagine / pose")
    # a task without shipped models needs --checkpoint (MugTree-v1 declares no MODELS)
    assert_usage_error(run("eval", "-e", "MugTree-v1", "--policy", "pose"), "--checkpoint",
                       "no shipped --policy pose models for MugTree-v1")
    assert_usage_error(run("eval", "-e", "all", "--policy", "pose"), "--checkpoint", "no shipped --policy pose models")
    # the shipped RLBench models are imagination models: not a pose baseline
    shipped = Path(__file__).resolve().parent.parent / "ms_imagine" / "checkpoints" / "rlbench"
    assert_usage_error(run("eval", "--policy", "pose", "--checkpoint", shipped, "-n", "1"),
                       "--policy pose needs 'pose'")


def test_every_declared_model_folder_is_shipped():
    """A task's MODELS names a folder of ms_imagine/checkpoints with both models, which load as its eval default."""
    from ms_imagine.policies.loading import CHECKPOINT_DIR, shipped_models
    from ms_imagine.tasks.registry import task_class, task_ids

    declared = {e: task_class(e).MODELS for e in task_ids() if task_class(e).MODELS}
    assert set(declared) == set(task_ids())  # so `ms-imagine eval -e all` runs without --checkpoint
    for env_id, name in declared.items():
        assert (CHECKPOINT_DIR / name / "pick.pt").is_file() and (CHECKPOINT_DIR / name / "place.pt").is_file(), name
        assert shipped_models(env_id) == CHECKPOINT_DIR / name


# ---------------------------------------------------------------------------------------------------- inputs
def test_missing_and_unreadable_inputs_are_one_line(tmp_path, phone_training_set):
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"\x00not hdf5")
    assert_usage_error(run("train", "--data", tmp_path / "none.h5", "--out", tmp_path / "a"), "--data", "no such file")
    assert_usage_error(run("train", "--data", garbage, "--out", tmp_path / "b"), "--data", "HDF5")
    assert_usage_error(run("eval", "--checkpoint", tmp_path / "no_such_dir"), "--checkpoint", "no pick or place checkpoint")
    ck = tmp_path / "bad_ck"
    ck.mkdir()
    (ck / "pick.pt").write_bytes(b"garbage")
    (ck / "place.pt").write_bytes(b"garbage")
    out = run("eval", "--checkpoint", ck)
    assert_usage_error(out, "--checkpoint", "not a loadable checkpoint")
    assert "weights_only" not in out.stderr


def test_pick_and_place_checkpoints_swapped(tmp_path):
    from ms_imagine.policies.loading import CHECKPOINT_DIR

    ck = tmp_path / "swapped"
    ck.mkdir()
    (ck / "pick.pt").symlink_to(CHECKPOINT_DIR / "rlbench" / "place.pt")
    (ck / "place.pt").symlink_to(CHECKPOINT_DIR / "rlbench" / "pick.pt")
    assert_usage_error(run("eval", "--checkpoint", ck), "--checkpoint", "place")


# ---------------------------------------------------------------------------------------------------- finished work
def _sigint_after_first_demo(cmd: list, partial_glob: str, root: Path, timeout: float = 240):
    """Start ``cmd``, wait until a demo is finished (its json record written), then Ctrl-C it."""
    proc = subprocess.Popen([CLI, *map(str, cmd)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "CI": "true"}, preexec_fn=_default_sigint)
    t0 = time.time()
    while time.time() - t0 < timeout and proc.poll() is None:
        parts = list(root.rglob(partial_glob))
        if parts and json.loads(parts[0].read_text() or "{}").get("episodes"):
            break
        time.sleep(0.5)
    out, err = _stop(proc)
    return proc.returncode, out, err


def _episodes(root: Path, env_id: str) -> list:
    import h5py

    base = root / env_id / "motionplanning" / "trajectory"
    episodes = json.loads(base.with_suffix(".json").read_text())["episodes"]
    with h5py.File(base.with_suffix(".h5"), "r") as f:
        assert sorted(f.keys()) == sorted(f"traj_{e['episode_id']}" for e in episodes)  # a valid pair
    return episodes


def test_generate_keeps_the_demos_finished_before_ctrl_c_and_never_overwrites_silently(tmp_path):
    env_id, root = "PickPart-v1", tmp_path / "demos"
    rc, _, err = _sigint_after_first_demo(["demos", "generate", "-e", env_id, "-n", "50", "--output-dir", root,
                                           "--quiet"], "part0.json", root)
    assert rc == 130, err
    kept = _episodes(root, env_id)
    assert 1 <= len(kept) < 50 and all("keyframes" in e for e in kept)
    assert not list(root.rglob(".trajectory.partial-*"))  # no leftovers
    # an existing output needs --append or --overwrite
    assert_usage_error(run("demos", "generate", "-e", env_id, "-n", "1", "--output-dir", root), "--append",
                       "--overwrite")
    out = run("demos", "generate", "-e", f"ms_imagine:{env_id}", "-n", "1", "--output-dir", root, "--append",
              "--quiet")
    assert out.returncode == 0, out.stderr
    appended = _episodes(root, env_id)
    assert len(appended) == len(kept) + 1
    assert len({e["episode_seed"] for e in appended}) == len(appended)  # a seed it had is not recorded again
    out = run("demos", "generate", "-e", env_id, "-n", "1", "--output-dir", root, "--overwrite", "--quiet")
    assert out.returncode == 0, out.stderr
    assert len(_episodes(root, env_id)) == 1


def test_interrupted_eval_keeps_its_episodes_and_exits_130(tmp_path):
    from tests.conftest import interrupt_when

    js = tmp_path / "r.json"  # the progress bar counts finished episodes: interrupt after the first
    status, err = interrupt_when([CLI, "eval", "-e", "PhoneOnBase-v1", "--policy", "expert", "-n", "20", "--json", js],
                                 "| 1/20", timeout=240)
    assert status == 130, err[-2000:]
    data = json.loads(js.read_text())
    assert data["interrupted"] and 1 <= len(data["episodes"]) < 20


def test_a_killed_eval_keeps_the_episodes_it_finished(tmp_path):
    """The JSON is written (atomically) as episodes finish: a process killed outright (SIGKILL: nothing of it runs
    after) leaves every episode it had finished, marked as not finished."""
    js = tmp_path / "r.json"
    proc = subprocess.Popen([CLI, "eval", "-e", "PhoneOnBase-v1", "--policy", "expert", "-n", "20", "--json", str(js)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.time()
        while time.time() - t0 < 240 and not js.is_file():
            time.sleep(0.2)
        assert js.is_file(), "no episode finished in 240 s"
        proc.kill()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    data = json.loads(js.read_text())
    assert data["interrupted"] and 1 <= len(data["episodes"]) < 20
    assert data["episodes"][0]["seed"] == 10000 and data["episodes"][0]["success_once"]


def test_a_ctrl_c_swallowed_by_a_finaliser_is_raised_at_the_next_check():
    # Python drops an exception raised in __del__ (SAPIEN's Scene.__del__ runs on every reconfiguring reset)
    script = """if True:
        import gc, os, signal, sys, time
        from ms_imagine.usage import catch_interrupts, raise_if_interrupted
        catch_interrupts()
        class Scene:
            def __del__(self):
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.2)  # the handler runs here, inside the finaliser
        Scene()
        gc.collect()
        print("survived the finaliser", flush=True)
        try:
            raise_if_interrupted()
        except KeyboardInterrupt:
            sys.exit(130)
    """
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                         preexec_fn=_default_sigint)
    assert "survived the finaliser" in out.stdout and "Exception ignored" in out.stderr, out.stderr
    assert out.returncode == 130, out.stderr


# ---------------------------------------------------------------------------------------------------- names, help
HEAVY = ("torch", "sapien", "mani_skill", "mplib", "h5py", "matplotlib")  # what would make --help slow to start


def heavy_imports_of(*argv: str) -> list[str]:
    """The heavy modules ``ms-imagine ARGV`` imports (in a fresh interpreter; its stdout is discarded). Help stays
    fast because it imports none of them: a property, where a wall-clock limit would fail on a busy machine."""
    script = ("import sys\nfrom ms_imagine.cli import main\nsys.stdout = open('/dev/null', 'w')\n"
              f"status = main({list(argv)!r})\n"
              f"print(status, *[m for m in {HEAVY!r} if m in sys.modules], file=sys.stderr)")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    status, *heavy = out.stderr.split()
    assert status == "0", out.stderr
    return heavy


def test_help_is_one_line_per_command_and_fast():
    out = run("--help")
    from ms_imagine.cli import COMMANDS

    lines = [line for line in out.stdout.splitlines() if line.startswith("  ")]
    assert len(lines) == len(COMMANDS) and all(len(line.split()) > 3 for line in lines)
    assert heavy_imports_of("--help") == []


@pytest.mark.parametrize("command", ["train", "eval", "demos generate", "demos convert", "eval-pickpart", "tasks",
                                     "eval-poses", "report", "quickstart"])
def test_subcommand_help_starts_fast(command):
    out = run(*command.split(), "--help")
    assert out.returncode == 0, out.stderr
    assert heavy_imports_of(*command.split(), "--help") == []


def test_demos_lists_its_subcommands():
    out = run("demos")
    assert out.returncode == 0 and "demos generate" in out.stdout and "demos convert" in out.stdout


def test_output_flags_and_obs_mode_flag():
    gen, conv, ev = (run(*c.split(), "--help").stdout for c in ("demos generate", "demos convert", "eval"))
    assert "--output-dir" in gen and "--out" in conv and "--flow-steps" in ev
    assert " -o " not in gen and " -o " not in conv  # -o is the obs mode, as in ManiSkill's tools


def test_no_cpu_only_warnings():
    out = run("tasks")
    assert out.returncode == 0
    assert "sapien_cuda" not in out.stderr and "not installed with git" not in out.stderr


def test_report_turns_evaluation_jsons_into_markdown(tmp_path):
    from ms_imagine.eval.report import markdown_table

    eps = [dict(success_once=True, wall_s=2.0), dict(success_once=False, failed_stage="preplace", wall_s=4.0)]
    task = dict(env_id="PhoneOnBase-v1", policy="expert", episodes=eps, success_once=0.5, std_err=0.35,
                success_at_end=0.5, episode_len=250.0)
    table = markdown_table(dict(policy="expert", tasks=[task, {**task, "env_id": "StackWine-v1"}]))
    assert "| phone-on-base | 1/2 | 50.0 +- 35.0 | 35.4 | 50.0 | 250 | 3.0 | preplace 1 | 98.67 |" in table
    assert "| stack-wine |" in table and "| mean | | 50.0 |" in table
    path = tmp_path / "r.json"
    path.write_text(json.dumps(task))
    out = run("report", path)
    assert out.returncode == 0 and "detail r:" in out.stdout and "phone-on-base" in out.stdout
    (tmp_path / "halves").mkdir()
    for name, env_id in (("a.json", "PhoneOnBase-v1"), ("b.json", "StackWine-v1")):
        (tmp_path / "halves" / name).write_text(json.dumps({**task, "env_id": env_id}))
    out = run("report", tmp_path / "halves", "--chart", tmp_path / "chart.png")  # an evaluation split in two
    assert out.returncode == 0 and out.stdout.count("| mean | |") == 1 and "detail halves:" in out.stdout
    assert (tmp_path / "chart.png").stat().st_size > 1000
    doc = tmp_path / "doc.md"
    doc.write_text("# results\n<!-- report main -->\n<!-- /report -->\n")
    check = run("report", tmp_path / "halves", "--check", doc)
    assert check.returncode == 1 and "main" in check.stderr and "--update" in check.stderr
    assert run("report", tmp_path / "halves", "--update", doc).returncode == 0
    assert "| key-frame expert (ms-imagine) |  | 50.0 +- 35.0 | 50.0 +- 35.0 | - |" in doc.read_text()
    assert run("report", tmp_path / "halves", "--check", doc).returncode == 0
    assert_usage_error(run("report", tmp_path / "halves", "--check", doc, "--update", doc), "--update", "--check")
    assert_usage_error(run("report", tmp_path / "halves", "--check", tmp_path / "none.md"), "--check")
    (tmp_path / "plain.md").write_text("no blocks\n")
    assert_usage_error(run("report", tmp_path / "halves", "--update", tmp_path / "plain.md"), "no report blocks")
    (tmp_path / "bad.json").write_text("{}")
    assert_usage_error(run("report", tmp_path / "bad.json"), "not an evaluation JSON")


def test_interrupted_training_saves_the_steps_done_and_exits_130(phone_training_set, tmp_path):
    out = tmp_path / "ck"
    proc = subprocess.Popen([CLI, "train", "--data", str(phone_training_set), "--steps", "100000", "--batch-size", "2",
                             "--num-points", "64", "--out", str(out), "--quiet"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint)
    t0 = time.time()
    while time.time() - t0 < 120 and not ((out / "metrics.jsonl").is_file() and (out / "metrics.jsonl").read_text()):
        time.sleep(0.5)
    _, err = _stop(proc)
    assert proc.returncode == 130, err
    assert "continue with --resume" in err
    from ms_imagine.policy.checkpoint import load_checkpoint

    assert load_checkpoint(out / "checkpoint.pt")["step"] >= 10  # the steps done are kept
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps and steps == sorted(steps)
