"""The README's commands run as written: "From demos to an evaluated policy" (with small sizes, in a fresh folder),
and "Evaluate your own policy" (the example policy, from the repository root)."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"
SIZES = "N=1 STEPS=2 EPISODES=1"


def readme_flow() -> str:
    text = README.read_text()
    m = re.search(r"<!-- readme-flow[^>]*-->\s*```bash\n(.*?)```", text, re.S)
    assert m, "README.md lost its readme-flow block"
    return m.group(1)


@pytest.mark.end_to_end
def test_readme_flow_runs_as_written(tmp_path):
    block = readme_flow()
    first, rest = block.split("\n", 1)
    assert first.startswith("N=10 STEPS=12000 EPISODES=25"), first
    script = "set -euo pipefail\n" + SIZES + "\n" + rest
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}", "CI": "true"}
    out = subprocess.run(["bash", "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=900, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    flow = tmp_path / "runs" / "flow"
    assert (flow / "ckpt" / "pick" / "model.pt").is_file() and (flow / "ckpt" / "place" / "metrics.jsonl").is_file()
    for name, policy in (("imagine.json", "imagine"), ("refined.json", "imagine"), ("match.json", "match")):
        data = json.loads((flow / name).read_text())
        assert data["policy"] == policy and len(data["episodes"]) == 1
    assert json.loads((flow / "refined.json").read_text())["policy_label"] == "imagine+demos"
    assert "success_once" in out.stdout


def test_readme_own_policy_command_runs_as_written(tmp_path):
    """The example policy from outside the package, through `ms-imagine eval`, one episode: the same loop and JSON
    (its options and its file's label recorded), run from the repository root as the README says."""
    text = README.read_text()
    m = re.search(r"<!-- readme-own-policy[^>]*-->\s*```bash\n(.*?)\n```", text, re.S)
    assert m, "README.md lost its readme-own-policy block"
    command = m.group(1).strip()
    assert command == "ms-imagine eval -e PhoneOnBase-v1 --policy examples/centroid_policy.py:CentroidPolicy -n 1"
    out_json = tmp_path / "own.json"
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    out = subprocess.run(["bash", "-c", f"{command} --quiet --json {out_json}"], cwd=README.parent,
                         capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    data = json.loads(out_json.read_text())
    assert data["policy"] == "examples/centroid_policy.py:CentroidPolicy" and data["policy_label"] == "centroid"
    assert data["policy_options"] == {"grasp_depth": 0.02, "preplace_height": 0.05}
    (ep,) = data["episodes"]
    assert ep["error"] is None, ep["error"]  # it ran: grasp, preplace, place
    assert set(ep["keyframe_steps"]) == {"pick", "preplace", "place"}, ep
