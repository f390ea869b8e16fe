"""Bad input, table-driven, over every command: each case runs the command in a subprocess (in a sandbox folder that
is also its home, so ``~`` lands there) and checks the exit status, one line of message with its phrase, no
traceback, an answer before any work (well under a minute), and the sandbox unchanged afterwards: every input file
byte for byte, and no new file or folder.

The classes (each for every command that has such a flag):
- an output that is also an input, by any spelling or link (refused whatever --overwrite says);
- a required input missing, or given twice;
- seeds, devices, camera names and file names the simulator or torch would refuse;
- ``~`` in a path (expanded, also after ``--flag=``);
- a closed stdout (quiet, status 141 or 0 when the output fitted in the pipe before the reader left);
- a resume that cannot go on (changes nothing);
- a rejected run leaves nothing behind;
- parse errors and unknown names: one line, the nearest valid name where one is close, no box.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

CLI = str(Path(sys.executable).parent / "ms-imagine")
SHIPPED = Path(__file__).resolve().parent.parent / "ms_imagine" / "checkpoints"
QUICK_S = 60  # "before any work": every case answers well within this (the slowest imports take ~5 s)


@pytest.fixture(scope="module")
def box(tmp_path_factory, phone_demos, phone_training_set):
    """The sandbox: the inputs every case may name (relative to it), and a home folder for ``~``."""
    from ms_imagine.policy import train as T

    root = tmp_path_factory.mktemp("bad_input")
    h5, js = phone_demos
    shutil.copy(h5, root / "traj.h5")
    shutil.copy(js, root / "traj.json")
    (root / "traj_link.h5").symlink_to(root / "traj.h5")
    (root / "traj_link.json").symlink_to(root / "traj.json")
    os.link(root / "traj.h5", root / "traj_hard.h5")
    shutil.copy(phone_training_set, root / "train.h5")
    (root / "garbage.h5").write_bytes(b"\x00not hdf5")
    (root / "plain.txt").write_text("a file, not a folder")
    (root / "ck").mkdir()
    for kind in ("pick", "place"):
        shutil.copy(SHIPPED / "rlbench" / f"{kind}.pt", root / "ck" / f"{kind}.pt")
    # a training run that is at its --steps: a resume of it has nothing to do
    T.main(T.Args(data=[root / "train.h5"], steps=2, batch_size=2, num_points=64, out=root / "run_done", quiet=True))
    (root / "run_in").mkdir()  # a --data file where a training would write its checkpoint
    shutil.copy(phone_training_set, root / "run_in" / "checkpoint.pt")
    task = dict(env_id="PhoneOnBase-v1", policy="expert", episodes=[dict(success_once=True, wall_s=1.0)],
                success_once=1.0, std_err=0.0, success_at_end=1.0, episode_len=200.0)
    (root / "r.json").write_text(json.dumps(task))
    (root / "results").mkdir()
    (root / "results" / "r2.json").write_text(json.dumps({**task, "env_id": "StackWine-v1"}))
    (root / "doc.md").write_text("# results\n<!-- report main -->\n<!-- /report -->\n")
    home = root / "home"
    (home / "r.json").mkdir(parents=True)  # a folder where a file is expected: proves where ~ went
    (home / "pp.json").mkdir()
    shutil.copy(root / "traj.h5", home / "traj.h5")
    shutil.copy(root / "traj.json", home / "traj.json")
    shutil.copy(root / "train.h5", home / "train.h5")
    demo_dir = home / "demos" / "PhoneOnBase-v1" / "motionplanning"
    demo_dir.mkdir(parents=True)
    shutil.copy(root / "traj.h5", demo_dir / "trajectory.h5")
    shutil.copy(root / "traj.json", demo_dir / "trajectory.json")
    return root


def snapshot(root: Path) -> dict[str, str]:
    """Every path under root: a file's sha256, a link's target, or "dir"."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "-> " + os.readlink(p)
            elif p.is_dir():
                out[rel] = "dir"
            else:
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def env_for(box: Path) -> dict:
    real_home = os.path.expanduser("~")
    return {**os.environ, "CI": "true", "HOME": str(box / "home"),
            # what the libraries keep under a home stays in the real one, so the sandbox sees only the commands' files
            "MS_ASSET_DIR": os.environ.get("MS_ASSET_DIR", os.path.join(real_home, ".maniskill")),
            "XDG_CACHE_HOME": os.environ.get("XDG_CACHE_HOME", os.path.join(real_home, ".cache")),
            "XDG_CONFIG_HOME": os.environ.get("XDG_CONFIG_HOME", os.path.join(real_home, ".config")),
            "MPLCONFIGDIR": os.environ.get("MPLCONFIGDIR", os.path.join(real_home, ".config", "matplotlib"))}


# (id, arguments, exit status, a phrase of the one-line message). "{box}" is the sandbox; relative paths are in it.
CASES = [
    # ---------------------------------------------------------------- an output that is also an input
    ("convert-out-is-traj", "demos convert --traj-path traj.h5 --out traj.h5 --overwrite", 2, "also an input"),
    ("convert-out-is-traj-json", "demos convert --traj-path traj.h5 --out traj.json --overwrite", 2, "also an input"),
    ("convert-out-other-spelling", "demos convert --traj-path traj.h5 --out ../{name}/./traj.h5 --overwrite", 2,
     "also an input"),
    ("convert-out-symlink", "demos convert --traj-path traj.h5 --out traj_link.h5 --overwrite", 2, "also an input"),
    ("convert-out-hardlink", "demos convert --traj-path traj.h5 --out traj_hard.h5 --overwrite", 2, "also an input"),
    ("convert-out-via-home", "demos convert --traj-path home/traj.h5 --out=~/traj.h5 --overwrite", 2, "also an input"),
    ("train-out-holds-data", "train --data run_in/checkpoint.pt --out run_in --steps 1", 2, "also an input"),
    ("eval-json-is-data", "eval -e PhoneOnBase-v1 --policy match --demos train.h5 --json train.h5", 2, "also an input"),
    ("eval-json-is-checkpoint", "eval -e PhoneOnBase-v1 --checkpoint ck --json ck/pick.pt", 2, "also an input"),
    ("eval-video-dir-is-json", "eval -e PhoneOnBase-v1 --policy expert --json out.json --video-dir out.json", 2,
     "--video-dir"),
    ("poses-json-is-data", "eval-poses --data train.h5 --policy match --demos train.h5 --json train.h5", 2,
     "also an input"),
    ("poses-json-is-checkpoint", "eval-poses --data train.h5 --checkpoint ck --json ck/place.pt", 2, "also an input"),
    ("pickpart-json-is-data", "eval-pickpart --data train.h5 --json train.h5", 2, "also an input"),
    ("pickpart-json-is-checkpoint", "eval-pickpart --checkpoint ck --json ck/pick.pt", 2, "also an input"),
    ("report-chart-is-result", "report r.json --chart r.json", 2, "also an input"),
    ("report-chart-in-results-folder", "report results --chart results/r2.json", 2, "also an input"),
    ("report-chart-is-doc", "report r.json --update doc.md --chart doc.md", 2, "also an input"),
    # ---------------------------------------------------------------- required inputs missing, or given twice
    ("convert-no-traj", "demos convert --out new.h5", 2, "--traj-path is required"),
    ("convert-no-out", "demos convert --traj-path traj.h5", 2, "--out is required"),
    ("convert-traj-twice", "demos convert --traj-path traj.h5 --traj-path traj.h5 --out new.h5", 2, "given twice"),
    ("convert-traj-twice-by-link", "demos convert --traj-path traj.h5 --traj-path traj_link.h5 --out new.h5", 2,
     "given twice"),
    ("convert-traj-twice-by-hardlink", "demos convert --traj-path traj.h5 --traj-path traj_hard.h5 --out new.h5", 2,
     "given twice"),
    ("convert-traj-missing", "demos convert --traj-path none.h5 --out new.h5", 2, "no such file"),
    ("convert-traj-not-hdf5", "demos convert --traj-path garbage.h5 --out new.h5", 2, "missing"),
    ("train-no-data", "train --out new_run", 2, "--data is required"),
    ("train-data-twice", "train --data train.h5 --data ./train.h5 --out new_run", 2, "given twice"),
    ("train-data-missing", "train --data none.h5 --out new_run", 2, "no such file"),
    ("train-data-not-hdf5", "train --data garbage.h5 --out new_run --steps 1", 2, "HDF5"),
    ("eval-poses-no-data", "eval-poses", 2, "--data is required"),
    ("eval-poses-data-missing", "eval-poses --data none.h5", 2, "no such file"),
    ("eval-demos-missing", "eval -e PhoneOnBase-v1 --policy match --demos none.h5", 2, "no such file"),
    ("eval-match-without-demos", "eval -e PickPart-v1 --policy match", 2, "needs --demos"),
    ("eval-match-demos-of-other-tasks", "eval -e MugTree-v1 --policy match --demos train.h5", 2,
     "has no demos of MugTree-v1"),
    ("eval-all-match-demos-of-one-task", "eval -e all --policy match --demos train.h5", 2, "has no demos of"),
    ("eval-refine-demos-of-other-tasks", "eval -e StackWine-v1 --refine demos --demos train.h5", 2,
     "has no demos of StackWine-v1"),
    ("eval-checkpoint-missing", "eval -e PhoneOnBase-v1 --checkpoint none", 2, "no pick or place checkpoint"),
    ("pickpart-data-missing", "eval-pickpart --data none.h5", 2, "no such file"),
    ("report-no-results", "report", 2, "RESULTS is required"),
    ("report-result-twice", "report r.json ./r.json", 2, "given twice"),
    ("report-result-in-folder-twice", "report results results/r2.json", 2, "given twice"),
    ("report-result-missing", "report none.json", 2, "no such file"),
    ("report-check-missing", "report r.json --check none.md", 2, "no such file"),
    # ---------------------------------------------------------------- seeds, devices, cameras, file names
    ("eval-seed-negative", "eval -e PhoneOnBase-v1 --policy expert --seed -1", 2, "--seed must be an integer in [0,"),
    ("eval-ray-nobody-there", "eval -e PhoneOnBase-v1 --policy expert --ray 127.0.0.1:1", 2,
     "--ray 127.0.0.1:1: no Ray cluster there"),
    ("eval-ray-auto-none", "eval -e PhoneOnBase-v1 --policy expert --ray auto", 2, "--ray auto: no Ray cluster there"),
    ("eval-aim-error-negative", "eval -e PhoneOnBase-v1 --policy expert --aim-error-mm -1", 2,
     "--aim-error-mm must be >= 0"),
    ("eval-aim-error-nan", "eval -e PhoneOnBase-v1 --policy expert --aim-error-deg nan", 2,
     "--aim-error-deg must be >= 0; got nan"),
    ("eval-aim-error-inf", "eval -e PhoneOnBase-v1 --policy expert --aim-error-mm inf", 2,
     "--aim-error-mm must be <= 1000; got inf"),
    ("eval-num-procs-zero", "eval -e PhoneOnBase-v1 --policy expert --num-procs 0", 2, "--num-procs must be >= 1"),
    ("generate-ray-nobody-there", "demos generate -e PhoneOnBase-v1 --ray 127.0.0.1:1 --output-dir gen", 2,
     "--ray 127.0.0.1:1: no Ray cluster there"),
    ("eval-seed-too-large", "eval -e PhoneOnBase-v1 --policy expert --seed 4294967290 -n 10", 2, "--seed"),
    ("eval-policy-seed-negative", "eval -e PhoneOnBase-v1 --policy-seed -1", 2, "--policy-seed"),
    ("eval-seed-not-a-number", "eval --seed x", 2, "--seed"),
    ("generate-seed-negative", "demos generate -e PhoneOnBase-v1 --seed -1 --output-dir gen", 2, "--seed"),
    ("pickpart-seed-negative", "eval-pickpart --seed -1", 2, "--seed"),
    ("poses-seed-negative", "eval-poses --data train.h5 --seed -1", 2, "--seed"),
    ("train-seed-negative", "train --data train.h5 --seed -1 --out new_run", 2, "--seed"),
    ("train-device-gpu", "train --data train.h5 --device gpu --out new_run", 2, "did you mean 'cuda'"),
    ("train-device-bad-index", "train --data train.h5 --device cuda:99 --out new_run", 2, "cuda"),
    ("train-device-cuda-without-cuda", "train --data train.h5 --device cuda --out new_run", 2, "no CUDA device"),
    ("pickpart-device-cuda-without-cuda", "eval-pickpart --device cuda", 2, "no CUDA device"),
    ("pickpart-device-typo", "eval-pickpart --device cpuu", 2, "did you mean 'cpu'"),
    ("convert-camera-unknown", "demos convert --traj-path traj.h5 --out new.h5 --cameras bogus_cam", 2,
     "front, left_shoulder, right_shoulder, wrist"),
    ("convert-camera-typo", "demos convert --traj-path traj.h5 --out new.h5 --cameras frnt", 2,
     "did you mean 'front'"),
    ("generate-traj-name-escapes", "demos generate -e PhoneOnBase-v1 --traj-name ../../escape --output-dir gen", 2,
     "plain file name"),
    ("generate-traj-name-empty", "demos generate -e PhoneOnBase-v1 --traj-name= --output-dir gen", 2,
     "plain file name"),
    # ---------------------------------------------------------------- ~ in paths
    ("eval-json-home", "eval -e PhoneOnBase-v1 --policy expert --json=~/r.json", 2, "{box}/home/r.json: is a folder"),
    ("pickpart-json-home", "eval-pickpart --json=~/pp.json", 2, "{box}/home/pp.json: is a folder"),
    ("train-data-home", "train --data=~/train.h5 --out run_done", 2, "already holds a checkpoint.pt"),
    ("convert-traj-home", "demos convert --traj-path=~/traj.h5 --out train.h5", 2, "--overwrite"),
    ("generate-output-dir-home", "demos generate -e PhoneOnBase-v1 -n 1 --output-dir=~/demos", 2, "--append"),
    ("report-results-home", "report ~/none.json", 2, "{box}/home/none.json: no such file"),
    # ---------------------------------------------------------------- resume
    ("train-resume-at-its-steps", "train --data train.h5 --out run_done --resume --steps 2 --batch-size 2 "
                                  "--num-points 64", 0, "nothing to do"),
    ("train-resume-below-its-steps", "train --data train.h5 --out run_done --resume --steps 1 --batch-size 2 "
                                     "--num-points 64", 2, "already at step 2"),
    ("train-resume-other-kind", "train --data train.h5 --out run_done --resume --kind place --steps 5 "
                                "--batch-size 2 --num-points 64", 2, "'pick' run"),
    ("train-resume-other-architecture", "train --data train.h5 --out run_done --resume --steps 5 --batch-size 2 "
                                        "--num-points 64 --encoder-frame none", 2, "--resume"),
    ("train-no-resume", "train --data train.h5 --out run_done --steps 5", 2, "--resume"),
    # ---------------------------------------------------------------- rejected runs leave nothing behind
    ("train-rejected-after-out", "train --data garbage.h5 --out new/deeper/run --steps 1", 2, "HDF5"),
    ("eval-rejected-after-json", "eval -e PhoneOnBase-v1 --checkpoint none --json new/r.json", 2,
     "no pick or place checkpoint"),
    ("eval-rejected-after-video-dir", "eval -e PhoneOnBase-v1 --policy match --demos garbage.h5 --video-dir new/v "
                                      "--json new/r.json", 2, "--demos"),
    ("generate-rejected", "demos generate -e PhoneOnBase-v1 --output-dir gen --append --overwrite", 2,
     "one of them"),
    ("convert-rejected-after-out", "demos convert --traj-path traj.h5 --out new/deeper/t.h5 --cameras bogus", 2,
     "--cameras"),
    ("report-rejected-after-chart", "report garbage.h5 --chart new/c.png", 2, "garbage.h5"),
    ("quickstart-out-is-a-file", "quickstart --out plain.txt", 2, "--out"),
    # ---------------------------------------------------------------- parse errors and unknown names
    ("train-kind-typo", "train --data train.h5 --kind pik", 2, "did you mean 'pick'"),
    ("eval-policy-typo", "eval --policy matc", 2, "did you mean 'match'"),
    ("eval-refine-typo", "eval --refine dmos", 2, "did you mean 'demos'"),
    ("eval-shortlist-without-demos", "eval -e PhoneOnBase-v1 --refine none --shortlist 5", 2,
     "--shortlist is for --refine demos"),
    ("eval-shortlist-negative", "eval -e PhoneOnBase-v1 --policy match --shortlist -1", 2, "--shortlist must be >= 0"),
    ("pickpart-kinds-typo", "eval-pickpart --kinds plac", 2, "did you mean 'place'"),
    ("eval-env-typo", "eval -e StackWin-v1", 2, "did you mean 'StackWine-v1'"),
    ("eval-group-typo", "eval -e rlbenh", 2, "did you mean 'rlbench'"),
    ("eval-env-unknown", "eval -e Nope-v1 --policy expert", 2, "PhoneOnBase-v1"),
    ("generate-env-typo", "demos generate -e phoneonbase-v1", 2, "did you mean 'PhoneOnBase-v1'"),
    ("generate-env-missing", "demos generate", 2, "--env-id is required"),
    ("tasks-group-typo", "tasks --group rlbnch", 2, "did you mean 'rlbench'"),
    ("quickstart-env-typo", "quickstart -e StackWin-v1", 2, "did you mean 'StackWine-v1'"),
    ("eval-option-typo", "eval --flow-step 3", 2, "did you mean '--flow-steps'"),
    ("eval-stray-argument", "eval -n 1 2", 2, "unexpected argument '2'"),
    ("eval-value-missing", "eval --refine", 2, "--refine needs a value"),
    ("eval-not-an-int", "eval -n abc", 2, "--num-episodes"),
    ("eval-count-zero", "eval -e PhoneOnBase-v1 -n 0", 2, ">= 1"),
    ("eval-runs-zero", "eval -e PhoneOnBase-v1 --runs 0", 2, ">= 1"),
    ("eval-candidates-zero", "eval -e PhoneOnBase-v1 --candidates 0", 2, ">= 1"),
    ("eval-flow-steps-zero", "eval -e PhoneOnBase-v1 --flow-steps 0", 2, ">= 1"),
    ("train-steps-zero", "train --data train.h5 --steps 0 --out new_run", 2, ">= 1"),
    ("train-out-under-a-file", "train --data train.h5 --steps 100000 --out plain.txt/ck", 2, "is a file"),
    ("convert-out-under-a-file", "demos convert --traj-path traj.h5 --out plain.txt/t.h5", 2, "is a file"),
    ("convert-out-exists", "demos convert --traj-path traj.h5 --out train.h5", 2, "--overwrite"),
    ("eval-json-under-a-file", "eval -e PhoneOnBase-v1 --policy expert --json plain.txt/r.json", 2, "is a file"),
    ("unknown-command", "evl", 2, "did you mean 'eval'"),
    ("unknown-subcommand", "demos bogus", 2, "unknown command 'demos bogus'"),
    ("report-not-an-evaluation", "report traj.json", 2, "not an evaluation JSON"),
    # ---------------------------------------------------------------- a policy's options, other projects' policies
    ("eval-option-of-another-policy", "eval --policy match --refine demos", 2, "an option of --policy imagine"),
    ("eval-option-of-another-policy-for-the-expert", "eval --policy expert --candidates 2", 2,
     "not of --policy expert (its options: --aim-error-mm, --aim-error-deg)"),
    ("poses-option-of-another-policy", "eval-poses --data train.h5 --policy match --flow-steps 3", 2,
     "an option of --policy imagine / pose"),
    ("poses-expert-is-not-key-frames", "eval-poses --data train.h5 --policy expert", 2, "key-frame policies"),
    ("eval-policy-file-missing", "eval --policy none.py:Mine", 2, "no such file none.py"),
    ("eval-policy-module-missing", "eval --policy no_such_module:Mine", 2, "no module named 'no_such_module'"),
    ("eval-policy-class-missing", "eval --policy json:Mine", 2, "json has no 'Mine'"),
    ("eval-policy-not-a-policy", "eval --policy json:JSONDecoder", 2, "is not a policy"),
    ("eval-policy-no-class", "eval --policy mine.py:", 2, "MODULE:CLASS"),
]


def _argv(spec: str, box: Path) -> list[str]:
    return [a.format(box=box, name=box.name) for a in spec.split()]


def _has_cuda() -> bool:
    import torch

    return torch.cuda.is_available()


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input(case, box):
    name, spec, status, phrase = case
    if "without-cuda" in name and _has_cuda():
        pytest.skip("this machine has CUDA")
    before = snapshot(box)
    t0 = time.time()
    out = subprocess.run([CLI, *_argv(spec, box)], cwd=box, capture_output=True, text=True, timeout=300,
                         env=env_for(box))
    took = time.time() - t0
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == status, (out.returncode, out.stdout[-1500:], out.stderr[-1500:])
    assert "Traceback" not in out.stderr and "╭" not in out.stderr, out.stderr
    if status == 2:
        assert len(lines) == 1 and lines[0].startswith("error: "), out.stderr
        assert phrase.format(box=box) in lines[0], lines[0]
    else:
        assert phrase in out.stdout + out.stderr, (out.stdout, out.stderr)
    assert took < QUICK_S, f"{took:.0f} s: not before any work"
    assert snapshot(box) == before, "the command changed its inputs or left files behind"


@pytest.mark.parametrize("command", ["tasks --verbose", "--help", "eval --help", "demos", "report r.json"])
def test_a_closed_stdout_ends_the_command_quietly(command, box):
    """The reader of stdout is gone before the command writes (``| head -1`` that finished): no traceback, no word,
    the shell's status for SIGPIPE."""
    proc = subprocess.Popen([CLI, *command.split()], cwd=box, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env_for(box))
    proc.stdout.close()  # at once: the command has not written yet (its imports take longer than this)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 141, (proc.returncode, err)
    assert err == "", err


def test_head_of_a_listing_is_quiet(box):
    """As a user types it: the first line only, nothing on stderr."""
    out = subprocess.run(f"'{CLI}' tasks --verbose | head -1", shell=True, cwd=box, capture_output=True, text=True,
                         timeout=120, env=env_for(box))
    assert out.stdout.startswith("PhoneOnBase-v1") and out.stdout.count("\n") == 1
    assert out.stderr == "", out.stderr
