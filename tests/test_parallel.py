"""`ms-imagine eval --num-procs`, `--ray` and `--resume`: the episodes of an evaluation dealt to worker processes, or
to Ray tasks on a cluster, give the serial JSON episode by episode; an interrupted evaluation continues from its JSON
to the uninterrupted one's, running only the episodes it lacks; a worker killed mid-episode has its episodes tried
again, and an episode that kills its worker twice is recorded as errored."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

CLI = str(Path(sys.executable).parent / "ms-imagine")
EXPERT = ["eval", "-e", "PhoneOnBase-v1", "--policy", "expert", "-n", "2", "--runs", "2", "--camera-size", "48"]

DIES = '''
import os, signal
from pathlib import Path

from ms_imagine.policies.expert import ExpertPolicy


class DiesInRunOne(ExpertPolicy):
    """The expert, but run 1's first episode kills its process: once (MODE once), or every time (MODE always)."""
    name = "dies-in-run-one"

    @classmethod
    def create(cls, options, env_id, seed):
        policy = cls()
        policy.run = seed
        return policy

    def run_episode(self, env):
        mark = Path(os.environ["DIES_MARK"])
        first = int(env.unwrapped._episode_seed[0]) == 10000
        if self.run == 1 and first and (os.environ["DIES_MODE"] == "always" or not mark.exists()):
            mark.write_text("died")
            os.kill(os.getpid(), signal.SIGKILL)
        return super().run_episode(env)
'''


def _run(*argv, **kw):
    return subprocess.run([CLI, *map(str, argv)], capture_output=True, text=True, timeout=600, **kw)


def _episodes(path: Path) -> list[tuple]:
    return [(e["run"], e["seed"], e["success_once"], e["failed_stage"], json.dumps(e.get("keyframe_steps")))
            for e in json.loads(path.read_text())["episodes"]]


@pytest.fixture(scope="module")
def serial(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("serial") / "serial.json"
    out = _run(*EXPERT, "--quiet", "--json", path)
    assert out.returncode == 0, out.stderr[-2000:]
    return path


def test_parallel_equals_serial(serial, tmp_path):
    path = tmp_path / "parallel.json"
    out = _run(*EXPERT, "--num-procs", "2", "--json", path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "4/4" in out.stderr  # one progress bar over all the episodes
    assert _episodes(path) == _episodes(serial)
    check = _run("report", path, "--same-as", serial)
    assert check.returncode == 0 and "4 episodes compared" in check.stdout, check.stdout


def test_resume_after_ctrl_c_ends_with_the_uninterrupted_json(serial, tmp_path):
    from tests.conftest import interrupt_when

    path = tmp_path / "resumed.json"  # interrupt once the first seed's two runs are done
    status, err = interrupt_when([CLI, *EXPERT, "--json", path], "| 2/4")
    assert status == 130, err[-2000:]
    cut = json.loads(path.read_text())
    done = len(cut["episodes"])
    assert cut["interrupted"] and 2 <= done < 4
    other = _run(*EXPERT[:-2], "--runs", "3", "--resume", "--json", path)  # another protocol: refused
    assert other.returncode == 2 and "--resume" in other.stderr and "runs" in other.stderr, other.stderr
    out = _run(*EXPERT, "--resume", "--quiet", "--json", path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"{done} of 4 episodes were done; running {4 - done}" in out.stdout
    assert _episodes(path) == _episodes(serial) and not json.loads(path.read_text())["interrupted"]


@pytest.mark.parametrize("mode", ["once", "always"])
def test_a_killed_worker_has_its_run_tried_again_and_nothing_is_lost(mode, serial, tmp_path):
    policy = tmp_path / "dies.py"
    policy.write_text(DIES)
    path = tmp_path / "killed.json"
    env = {**os.environ, "DIES_MARK": str(tmp_path / "mark"), "DIES_MODE": mode}
    argv = [*EXPERT, "--num-procs", "2", "--quiet", "--json", path]
    out = _run(*[str(policy) + ":DiesInRunOne" if a == "expert" else a for a in argv], env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert (tmp_path / "mark").is_file()  # a worker did die
    episodes = json.loads(path.read_text())["episodes"]
    assert len(episodes) == 4
    if mode == "once":  # tried again elsewhere: the serial expert's episodes
        assert _episodes(path) == _episodes(serial)
    else:  # twice: run 1's first episode is errored, with the reason, not a success; the others are the serial ones
        errored = [e for e in episodes if e["error"]]
        assert [(e["run"], e["episode"]) for e in errored] == [(1, 0)], errored
        assert not errored[0]["success_once"] and "again when it was tried once more" in errored[0]["error"]
        assert [e for e in _episodes(path) if e[:2] != (1, 10000)] == [e for e in _episodes(serial)
                                                                       if e[:2] != (1, 10000)]
