"""The execution layer: key-frame TCP poses -> a motion-planned Panda episode, one path for the expert and for every
learned agent.

- ``config``: ``ExecConfig``, the options a task declares as ``EXEC_CONFIG`` (plain data, no simulator import);
  ``ExecResult``;
- ``backend``: the mplib planner (ManiSkill's Panda solver, seeded, silenced, in the robot-base frame);
- ``executor``: ``KeyframeExecutor``, the stages (pick, place, screw place, retreat, the wait for rest);
- ``runner``: ``run_keyframes`` (every cycle, candidates, twins, failures as results), the expert.

This package's ``__init__`` imports only the config, so tasks can declare theirs without loading the planner.
"""

from .config import ExecConfig, ExecResult  # noqa: F401
