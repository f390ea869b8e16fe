"""The `ms-imagine` console script: one subcommand per module, each a tyro `Args` dataclass plus `main(args)`.

Every subcommand also runs on its own as `python -m <module>`; this file only dispatches, importing the chosen
module lazily so `ms-imagine --help` stays fast. User mistakes print one line and exit 2 (ms_imagine.usage).
"""

from __future__ import annotations

import importlib
import sys

# subcommand -> (module with `Args` and `main(args)`, what it does)
COMMANDS: dict[str, tuple[str, str]] = {
    "tasks": ("ms_imagine.list_tasks", "list the env ids this package registers"),
    "demos generate": ("ms_imagine.demos.generate", "record motion-planned expert demos (ManiSkill .h5 + .json)"),
    "demos convert": ("ms_imagine.demos.convert", "turn demo trajectories into a training set (one sample per key-frame)"),
    "train": ("ms_imagine.policy.train", "train a pick or a place model on a training set"),
    "eval": ("ms_imagine.eval.run", "evaluate a policy (imagine, pose, match, expert or your own) on held-out episodes"),
    "eval-poses": ("ms_imagine.eval.poses", "the fast proxy: predicted key-frame poses against held-out demos"),
    "eval-pickpart": ("ms_imagine.eval.pickpart", "the paper's pick-part ablation: rotation and translation errors"),
    "report": ("ms_imagine.eval.report", "evaluation JSONs -> markdown tables beside the paper's figures"),
    "quickstart": ("ms_imagine.eval.quickstart", "evaluate the shipped policy on a few StackWine-v1 episodes"),
}


def _usage(prefix: str = "") -> str:
    names = [n for n in COMMANDS if n.startswith(prefix)]
    head = f"ms-imagine {prefix}".rstrip()
    lines = [f"usage: {head} <command> [--help] [args...]", "", "commands:"]
    lines += [f"  {n:<16} {COMMANDS[n][1]}" for n in names]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from ms_imagine import usage

    usage.guard_stdout()
    try:
        status = _dispatch(list(sys.argv[1:] if argv is None else argv))
        sys.stdout.flush()  # a closed stdout shows here, not at exit
        return status
    except KeyboardInterrupt:  # only a closed stdout reaches here: usage.run handles the commands' own
        if not usage.stdout_closed():
            raise
        return usage.STDOUT_CLOSED


def _dispatch(argv: list[str]) -> int:
    from ms_imagine import usage

    # longest match first, so "demos generate" wins over a hypothetical "demos"
    for name in sorted(COMMANDS, key=lambda n: -len(n.split())):
        words = name.split()
        if argv[: len(words)] == words:
            module = importlib.import_module(COMMANDS[name][0])
            args = getattr(module, "args_class", module.Args)  # (eval: the flags depend on --policy)
            return usage.run(args, module.main, argv=argv[len(words):], prog=f"ms-imagine {name}")
    groups = {n.split()[0] for n in COMMANDS if " " in n}
    if argv and argv[0] in groups and (argv[1:2] == [] or argv[1] in ("-h", "--help")):  # "ms-imagine demos"
        print(_usage(argv[0] + " "))
        return 0
    if argv and argv[0] not in ("-h", "--help"):
        given = " ".join(argv[:2]) if argv[0] in groups else argv[0]
        print(f"error: unknown command {given!r}{usage.did_you_mean(given, COMMANDS)}; commands: "
              f"{', '.join(COMMANDS)} (ms-imagine --help)", file=sys.stderr)
        return 2
    print(_usage())
    return 0


if __name__ == "__main__":
    sys.exit(main())
