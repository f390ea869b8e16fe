"""The `ms-imagine` console script: one subcommand per module, each a tyro `Args` dataclass plus `main(args)`.

Every subcommand also runs on its own as `python -m <module>`; this file only dispatches, importing the chosen
module lazily so `ms-imagine --help` stays fast.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys

# subcommand -> module with `Args` and `main(args)`. Commands whose module is not built yet are hidden.
COMMANDS: dict[str, str] = {
    "tasks": "ms_imagine.list_tasks",
    "demos generate": "ms_imagine.demos.generate",
    "demos convert": "ms_imagine.demos.convert",
    "train": "ms_imagine.policy.train",
    "eval": "ms_imagine.eval.run",
    "eval-pickpart": "ms_imagine.eval.pickpart",
    "quickstart": "ms_imagine.eval.quickstart",
}


def available_commands() -> dict[str, str]:
    out = {}
    for name, module in COMMANDS.items():
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:
            found = False
        if found:
            out[name] = module
    return out


def _usage(commands: dict[str, str]) -> str:
    lines = ["usage: ms-imagine <command> [--help] [args...]", "", "commands:"]
    for name, module in commands.items():
        lines.append(f"  {name:<16} (python -m {module})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = available_commands()
    # longest match first, so "demos generate" wins over a hypothetical "demos"
    for name in sorted(commands, key=lambda n: -len(n.split())):
        words = name.split()
        if argv[: len(words)] == words:
            module = importlib.import_module(commands[name])
            import tyro

            args = tyro.cli(module.Args, args=argv[len(words):], prog=f"ms-imagine {name}")
            result = module.main(args)
            return int(result) if isinstance(result, int) else 0
    if argv and argv[0] not in ("-h", "--help"):
        print(f"ms-imagine: unknown command {' '.join(argv[:2])!r}\n", file=sys.stderr)
        print(_usage(commands), file=sys.stderr)
        return 2
    print(_usage(commands))
    return 0


if __name__ == "__main__":
    sys.exit(main())
