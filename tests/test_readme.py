"""The README's "From demos to an evaluated policy" block runs as written (with small sizes), in a fresh folder."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"
SIZES = "N=1 STEPS=2 EPISODES=1"


def readme_flow() -> str:
    text = README.read_text()
    m = re.search(r"<!-- readme-flow[^>]*-->\s*```bash\n(.*?)```", text, re.S)
    assert m, "README.md lost its readme-flow block"
    return m.group(1)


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
    assert json.loads((flow / "refined.json").read_text())["refine"] == "demos"
    assert "success_once" in out.stdout
