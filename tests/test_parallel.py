"""`ms-imagine eval --num-procs`, `--ray` and `--resume`: the episodes of an evaluation dealt to worker processes, or
to Ray tasks on a cluster, give the serial JSON episode by episode; an interrupted evaluation continues from its JSON
to the uninterrupted one's, running only the episodes it lacks; a worker killed mid-episode has its episodes tried
again, and an episode that kills its worker twice is recorded as errored; an evaluation killed outright takes its
worker processes with it. `demos generate --ray` records on the
cluster what --num-procs records here. The Ray tests run against a head they start on 127.0.0.1."""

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

MARK, MODE = Path({mark!r}), {mode!r}  # (written into the file: a Ray worker does not get the test's environment)

from ms_imagine.policies.expert import ExpertPolicy


class DiesInRunOne(ExpertPolicy):
    """The expert, but run 1's first episode kills its process: once (MODE once), or every time (MODE always)."""
    name = "dies-in-run-one"

    @classmethod
    def create(cls, options, env_id, seed):
        policy = cls(options)
        policy.run = seed
        return policy

    def run_episode(self, env):
        first = int(env.unwrapped._episode_seed[0]) == 10000
        if self.run == 1 and first and (MODE == "always" or not MARK.exists()):
            MARK.write_text("died")
            os.kill(os.getpid(), signal.SIGKILL)
        return super().run_episode(env)
'''


def _run(*argv, **kw):
    return subprocess.run([CLI, *map(str, argv)], capture_output=True, text=True, timeout=600, **kw)


def _episodes(path: Path) -> list[tuple]:
    return [(e["run"], e["seed"], e["success_once"], e["failed_stage"], json.dumps(e.get("keyframe_steps")))
            for e in json.loads(path.read_text())["episodes"]]


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory):
    """A Ray head on 127.0.0.1 (a real cluster of one node, 2 CPUs, with its own token): (address, environment)."""
    import secrets
    import signal
    import socket
    import time

    pytest.importorskip("ray")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_USAGE_STATS_ENABLED": "0"}
    ray = str(Path(sys.executable).parent / "ray")
    head = subprocess.Popen([ray, "start", "--head", "--block", "--node-ip-address=127.0.0.1", f"--port={port}",
                             "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats",
                             "--object-store-memory=100000000", f"--temp-dir={tmp_path_factory.mktemp('ray')}"],
                            env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    address = f"127.0.0.1:{port}"
    try:
        t0 = time.time()
        while subprocess.run([ray, "status", f"--address={address}"], env=env, capture_output=True).returncode:
            assert head.poll() is None and time.time() - t0 < 120, "the Ray head did not start"
            time.sleep(0.5)
        yield address, env
    finally:
        os.killpg(head.pid, signal.SIGTERM)  # (its own session: this head alone, not any other Ray on the machine)
        head.wait(timeout=60)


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


@pytest.mark.end_to_end
def test_ray_equals_serial(serial, ray_head, tmp_path):
    address, env = ray_head
    path = tmp_path / "ray.json"
    out = _run(*EXPERT, "--ray", address, "--json", path, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "on Ray" in out.stderr and "4/4" in out.stderr
    assert _episodes(path) == _episodes(serial)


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


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # (one that ended meanwhile)
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _running(pid: int) -> bool:
    try:
        return "zombie" not in Path(f"/proc/{pid}/status").read_text()
    except OSError:  # (gone)
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_a_killed_evaluation_takes_its_worker_processes_with_it(tmp_path):
    """SIGKILL to `eval --num-procs 2` mid-episode: its two workers and the queue's server process end within
    seconds instead of running on orphaned."""
    import signal
    import time

    proc = subprocess.Popen([CLI, *EXPERT, "--num-procs", "2", "--quiet", "--json", str(tmp_path / "killed.json")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while len(children := _children(proc.pid)) < 3 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
    assert len(children) >= 3, children  # the queue's server and two workers
    time.sleep(5)  # (the workers at work: starting their simulators)
    proc.send_signal(signal.SIGKILL)
    proc.wait()

    deadline = time.time() + 30
    while (alive := [p for p in children if _running(p)]) and time.time() < deadline:
        time.sleep(0.5)
    assert not alive, alive


def test_sigterm_keeps_the_finished_episodes_and_ends_the_workers(serial, tmp_path):
    """SIGTERM to `eval --num-procs 2` alone (as `kill`, `timeout` or a batch scheduler sends it), once the first
    seed's two runs are done: the JSON keeps the episodes finished, marked interrupted, the status is 143, the
    workers and the queue's server end with it, and --resume completes it to the uninterrupted JSON."""
    import signal
    import time

    from tests.conftest import interrupt_when

    path = tmp_path / "terminated.json"
    children: list[int] = []
    status, err = interrupt_when([CLI, *EXPERT, "--num-procs", "2", "--json", path], "| 2/4", sig=signal.SIGTERM,
                                 on_signal=lambda pid: children.extend(_children(pid)))
    assert status == 143, err[-2000:]
    assert len(children) >= 3, children  # the queue's server and two workers
    cut = json.loads(path.read_text())
    assert cut["interrupted"] and 2 <= len(cut["episodes"]) < 4
    deadline = time.time() + 30
    while (alive := [p for p in children if _running(p)]) and time.time() < deadline:
        time.sleep(0.5)
    assert not alive, alive
    out = _run(*EXPERT, "--resume", "--quiet", "--json", path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert _episodes(path) == _episodes(serial)


@pytest.mark.parametrize("mode", ["once", "always"])
@pytest.mark.parametrize("where", ["processes", pytest.param("ray", marks=pytest.mark.end_to_end)])
def test_a_killed_worker_has_its_episode_tried_again_and_nothing_is_lost(where, mode, serial, tmp_path, request):
    policy = tmp_path / "dies.py"
    policy.write_text(DIES.format(mark=str(tmp_path / "mark"), mode=mode))
    path = tmp_path / "killed.json"
    env = None
    if where == "ray":
        address, env = request.getfixturevalue("ray_head")
    spread = ["--num-procs", "2"] if where == "processes" else ["--ray", address]
    argv = [*EXPERT, *spread, "--quiet", "--json", path]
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


@pytest.mark.end_to_end
def test_demos_generated_on_ray_are_those_of_as_many_processes(ray_head, tmp_path):
    """`demos generate --ray`: each Ray task records its share of the seeds where it runs and sends it back; the
    merged trajectory is the one --num-procs writes, seed by seed and action by action."""
    import h5py
    import numpy as np

    address, env = ray_head
    files = {}
    for name, spread in (("ray", ["--ray", address, "--num-procs", "2"]), ("procs", ["--num-procs", "2"])):
        out = _run("demos", "generate", "-e", "PhoneOnBase-v1", "-n", "3", "--output-dir", tmp_path / name, *spread,
                   "--quiet", env=env)
        assert out.returncode == 0, out.stderr[-2000:]
        files[name] = tmp_path / name / "PhoneOnBase-v1" / "motionplanning" / "trajectory"
    seeds = {k: [e["episode_seed"] for e in json.loads(p.with_suffix(".json").read_text())["episodes"]]
             for k, p in files.items()}
    assert seeds["ray"] == seeds["procs"] and len(seeds["ray"]) == 3
    with h5py.File(files["ray"].with_suffix(".h5")) as a, h5py.File(files["procs"].with_suffix(".h5")) as b:
        assert sorted(a) == sorted(b)
        assert all(np.array_equal(a[k]["actions"][:], b[k]["actions"][:]) for k in a)
