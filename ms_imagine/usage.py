"""How every command treats its user: arguments checked before any work, one line and exit 2 for a mistake, exit
130 for Ctrl-C (after the command has kept what it finished).

    def main(args: Args) -> int:
        usage.at_least("--num-demos", args.num_demos, 1)
        out = usage.output_dir("--output-dir", args.output_dir)
        ...

    if __name__ == "__main__":
        sys.exit(usage.run(Args, main))

A command raises :class:`UsageError` for a user mistake (a bad number, a missing or unreadable input, an output
location that cannot be written); ``run`` (and the ``ms-imagine`` dispatcher) prints ``error: <message>`` and returns
2. Any other exception is a bug and keeps its traceback. A long loop calls :func:`raise_if_interrupted` once per
episode: a Ctrl-C whose KeyboardInterrupt a finaliser swallowed is raised there.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from pathlib import Path
from typing import Callable, Optional

__all__ = ["UsageError", "INTERRUPTED", "at_least", "input_file", "output_file", "output_dir", "run", "cli_args",
           "catch_interrupts", "raise_if_interrupted"]

INTERRUPTED = 130  # the shell's exit status for SIGINT


_interrupted = threading.Event()


def _on_sigint(signum, frame):
    _interrupted.set()
    raise KeyboardInterrupt


def catch_interrupts() -> None:
    """Make Ctrl-C impossible to lose in this process (main thread; where SIGINT is not ignored): it is recorded
    before its KeyboardInterrupt is raised. Python drops an exception raised inside a finaliser, and SAPIEN's
    Scene.__del__ runs on every reconfiguring reset, so without the record a Ctrl-C landing there does nothing."""
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _on_sigint)


def raise_if_interrupted() -> None:
    """Raise KeyboardInterrupt if Ctrl-C was pressed (see catch_interrupts), even where its own was swallowed."""
    if _interrupted.is_set():
        raise KeyboardInterrupt


class UsageError(Exception):
    """A user mistake: reported as one line, exit status 2."""


def at_least(flag: str, value, minimum) -> None:
    """``flag``'s value must be >= ``minimum`` (None passes: the default applies)."""
    if value is not None and value < minimum:
        raise UsageError(f"{flag} must be >= {minimum}; got {value}")


def input_file(flag: str, path) -> Path:
    p = Path(path)
    if not p.exists():
        raise UsageError(f"{flag} {p}: no such file")
    if not p.is_file():
        raise UsageError(f"{flag} {p}: not a file")
    return p


def _writable_dir(flag: str, d: Path) -> None:
    """Create folder ``d`` (and its parents), or say in one line why it cannot be."""
    probe = d
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise UsageError(f"{flag} {d}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {d}: {probe} is not writable")
    d.mkdir(parents=True, exist_ok=True)


def output_file(flag: str, path, overwrite: bool = True) -> Path:
    """An output file: its folder is created now; an existing file is refused unless ``overwrite``."""
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{flag} {p}: is a folder; give a file name")
    if p.exists() and not overwrite:
        raise UsageError(f"{flag} {p} exists; pass --overwrite to replace it")
    _writable_dir(flag, p.parent)
    return p


def output_dir(flag: str, path) -> Path:
    """An output folder, created now."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{flag} {p}: is a file, not a folder")
    _writable_dir(flag, p)
    return p


def cli_args(args_cls, argv: Optional[list[str]] = None, prog: Optional[str] = None):
    import tyro

    return tyro.cli(args_cls, args=argv, prog=prog)


def run(args_cls, main: Callable, argv: Optional[list[str]] = None, prog: Optional[str] = None) -> int:
    """Parse ``args_cls`` (tyro), call ``main(args)``; an int result is the exit status (anything else: 0). A
    UsageError is one line on stderr and status 2; Ctrl-C that ``main`` did not handle is status 130."""
    args = cli_args(args_cls, argv, prog)
    catch_interrupts()
    try:
        result = main(args)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return INTERRUPTED
    return result if isinstance(result, int) else 0
