"""How every command treats its user: arguments checked before any work, one line and exit 2 for a mistake, exit
130 for Ctrl-C and 143 for SIGTERM (after the command has kept what it finished), nothing left behind by a run that
did not succeed.

    def main(args: Args) -> int:
        usage.at_least("--num-demos", args.num_demos, 1)
        usage.seed_range("--seed", args.seed)
        data = usage.input_files("--data", args.data)
        out = usage.output_file("--json", args.json, inputs=data)
        ...

    if __name__ == "__main__":
        sys.exit(usage.run(Args, main))

A command raises :class:`UsageError` for a user mistake (a bad number, a missing or unreadable input, an output
location that cannot be written or that is one of the inputs); ``run`` (and the ``ms-imagine`` dispatcher) prints
``error: <message>`` and returns 2. tyro's own parse errors (an unknown flag, a bad choice, a missing value) become
the same one line, with the nearest valid name where one is close. Any other exception is a bug and keeps its
traceback. A long loop calls :func:`raise_if_interrupted` once per episode: a Ctrl-C whose KeyboardInterrupt a
finaliser swallowed is raised there.

Paths: ``~`` is expanded in every path a command is given (also where the shell did not, as in ``--json=~/r.json``).
Folders the checks create are removed again, when still empty, if the run does not succeed. A closed stdout (``|
head -1``) stops the command as Ctrl-C would, quietly, with the shell's status for it (141).
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import json
import os
import re
import signal
import sys
import threading
from pathlib import Path
from typing import Callable, Iterable, Optional

__all__ = ["UsageError", "INTERRUPTED", "STDOUT_CLOSED", "SEED_MAX", "at_least", "seed_range", "choice",
           "did_you_mean", "flags", "torch_device", "file_name", "input_file", "input_files", "file_key", "output_file",
           "output_dir", "not_an_input", "write_json", "run", "cli_args", "catch_interrupts", "raise_if_interrupted",
           "interrupted_status", "terminated"]

INTERRUPTED = 130  # the shell's exit status for SIGINT (143 for SIGTERM: interrupted_status)
STDOUT_CLOSED = 141  # the shell's for SIGPIPE: the reader of stdout went away
SEED_MAX = 2**32 - 1  # numpy's RandomState (ManiSkill's episode seeding) takes 0 .. 2**32 - 1


_interrupted = threading.Event()
_stdout_closed = threading.Event()
_created: list[Path] = []  # folders the checks created (the top-most new one each time)


_signal_received = [signal.SIGINT]  # the signal that interrupted the command (the exit status says which)


def _on_interrupt(signum, frame):
    if signum == signal.SIGTERM and _interrupted.is_set():
        return  # (one termination: sent to the process group and passed on to the workers as well)
    _signal_received[0] = signum
    _interrupted.set()
    raise KeyboardInterrupt


def catch_interrupts() -> None:
    """Make Ctrl-C impossible to lose in this process (main thread; where SIGINT is not ignored): it is recorded
    before its KeyboardInterrupt is raised. Python drops an exception raised inside a finaliser, and SAPIEN's
    Scene.__del__ runs on every reconfiguring reset, so without the record a Ctrl-C landing there does nothing.
    SIGTERM (``kill``, ``timeout``, a batch scheduler's end of a job) is handled the same way, where it is not
    handled already: the command keeps what it finished and exits 143 (:func:`interrupted_status`)."""
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _on_interrupt)
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, _on_interrupt)


def terminated() -> bool:
    """Whether SIGTERM, not Ctrl-C, interrupted the command: then only this process had it (the workers did not)."""
    return _interrupted.is_set() and _signal_received[0] == signal.SIGTERM


def interrupted_status() -> int:
    """The exit status of an interrupted command, the shell's for the signal: 130 for Ctrl-C, 143 for SIGTERM."""
    return 128 + int(_signal_received[0])


def raise_if_interrupted() -> None:
    """Raise KeyboardInterrupt if Ctrl-C was pressed (see catch_interrupts), even where its own was swallowed."""
    if _interrupted.is_set():
        raise KeyboardInterrupt


class UsageError(Exception):
    """A user mistake: reported as one line, exit status 2."""


# ---------------------------------------------------------------------------------------------------- values
def at_least(flag: str, value, minimum) -> None:
    """``flag``'s value must be >= ``minimum`` (None passes: the default applies; NaN does not)."""
    if value is not None and not value >= minimum:
        raise UsageError(f"{flag} must be >= {minimum}; got {value}")


def seed_range(flag: str, value: Optional[int], count: int = 1) -> None:
    """A seed, or the first of ``count`` consecutive ones: all within what the simulator and numpy accept."""
    if value is None:
        return
    top = SEED_MAX - max(count - 1, 0)
    if not 0 <= value <= top:
        span = f" (the {count} consecutive seeds from it must stay <= {SEED_MAX})" if count > 1 else ""
        raise UsageError(f"{flag} must be an integer in [0, {top}]{span}; got {value}")


def did_you_mean(value: str, choices: Iterable[str]) -> str:
    """" (did you mean 'x'?)" for the nearest of ``choices``, or "" where none is close."""
    close = difflib.get_close_matches(value, list(choices), n=1, cutoff=0.6)
    if not close:  # case, or a prefix: StackWine -> StackWine-v1
        low = value.lower()
        close = [c for c in choices if c.lower() == low or (len(value) >= 3 and c.lower().startswith(low))][:1]
    return f" (did you mean {close[0]!r}?)" if close else ""


def choice(flag: str, value: str, choices: Iterable[str], what: str = "value") -> str:
    """``value`` if it is one of ``choices``; else a UsageError naming the nearest one, or all of them."""
    choices = list(choices)
    if value in choices:
        return value
    hint = did_you_mean(value, choices)
    listed = f"; one of {', '.join(choices)}" if not hint or len(choices) <= 6 else ""  # a long list: the hint only
    raise UsageError(f"{flag}: unknown {what} {value!r}{hint}{listed}")


def torch_device(flag: str, value: str) -> str:
    """``auto``, ``cpu``, ``cuda`` or ``cuda:N``, and present on this machine."""
    m = re.fullmatch(r"cuda(?::(\d+))?", value)
    if value not in ("auto", "cpu") and m is None:
        hint = " (did you mean 'cuda'?)" if value.lower() == "gpu" else did_you_mean(value, ("auto", "cpu", "cuda"))
        raise UsageError(f"{flag}: unknown device {value!r}{hint}; one of auto, cpu, cuda, cuda:N")
    if m is not None:
        import torch

        if not torch.cuda.is_available():
            raise UsageError(f"{flag} {value}: this machine has no CUDA device (torch {torch.__version__}); use "
                             f"--device cpu or auto")
        if m.group(1) is not None and int(m.group(1)) >= torch.cuda.device_count():
            raise UsageError(f"{flag} {value}: this machine has {torch.cuda.device_count()} CUDA device(s), "
                             f"cuda:0 .. cuda:{torch.cuda.device_count() - 1}")
    return value


def file_name(flag: str, value: str) -> str:
    """A plain file name (no folder part): it names a file inside the command's output folder."""
    if not value or value in (".", "..") or "/" in value or "\\" in value or "\0" in value:
        raise UsageError(f"{flag} {value!r}: give a plain file name, without '/' (the folder is --output-dir)")
    return value


# ---------------------------------------------------------------------------------------------------- paths
def _path(path) -> Path:
    return Path(os.path.expanduser(str(path)))


def input_file(flag: str, path) -> Path:
    p = _path(path)
    if not p.exists():
        raise UsageError(f"{flag} {p}: no such file")
    if not p.is_file():
        raise UsageError(f"{flag} {p}: not a file")
    return p


def input_files(flag: str, paths: Iterable, required: bool = True) -> list[Path]:
    """Every path an existing file, none given twice (by any spelling or link); at least one if ``required``."""
    files = [input_file(flag, p) for p in paths]
    if required and not files:
        raise UsageError(f"{flag} is required (give it once per file)")
    seen: dict[tuple, Path] = {}
    for f in files:
        key = file_key(f)
        if key in seen:
            same = "" if str(seen[key]) == str(f) else f" (as {seen[key]})"
            raise UsageError(f"{flag} {f}: given twice{same}; give each file once")
        seen[key] = f
    return files


def file_key(path) -> tuple:
    """What names one file whatever its spelling, symlink or hard link: (device, inode) where it exists, else its
    resolved path."""
    try:
        st = os.stat(path)
        return (st.st_dev, st.st_ino)
    except OSError:
        return (os.path.realpath(path),)


def not_an_input(flag: str, out, inputs: Iterable) -> None:
    """An output that is one of the command's inputs (by any spelling or link) is refused, whatever --overwrite
    says: writing it would destroy the input."""
    out = _path(out)
    for p in inputs:
        if p is not None and file_key(out) == file_key(_path(p)):
            raise UsageError(f"{flag} {out} is also an input ({p}); writing it would destroy that input, so choose "
                             f"another {flag}")


def _writable_dir(flag: str, d: Path) -> None:
    """Create folder ``d`` (and its parents), or say in one line why it cannot be."""
    probe = d
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise UsageError(f"{flag} {d}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {d}: {probe} is not writable")
    top = d
    while not top.parent.exists():
        top = top.parent
    new = not d.exists()
    d.mkdir(parents=True, exist_ok=True)
    if new:
        _created.append(top)


def output_file(flag: str, path, overwrite: bool = True, inputs: Iterable = ()) -> Path:
    """An output file: its folder is created now; an existing file is refused unless ``overwrite``, and one of the
    command's ``inputs`` always."""
    p = _path(path)
    if p.is_dir():
        raise UsageError(f"{flag} {p}: is a folder; give a file name")
    not_an_input(flag, p, inputs)
    if p.exists() and not overwrite:
        raise UsageError(f"{flag} {p} exists; pass --overwrite to replace it")
    _writable_dir(flag, p.parent)
    return p


def output_dir(flag: str, path) -> Path:
    """An output folder, created now."""
    p = _path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{flag} {p}: is a file, not a folder")
    _writable_dir(flag, p)
    return p


def write_json(path, data) -> None:
    """Write ``data`` as JSON, atomically (a reader sees the old file or the new one, never half of one)."""
    p = _path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2, default=str))
    os.replace(tmp, p)


def _remove_empty_created() -> None:
    """Remove the folders the checks created, where nothing was written into them."""
    for top in reversed(_created):
        if not top.is_dir():
            continue
        for root, dirs, files in os.walk(top, topdown=False):
            try:
                os.rmdir(root)  # fails where something is left: then it and its parents stay
            except OSError:
                pass
    _created.clear()


def _expand_home(args):
    """``args`` with ``~`` expanded in every str / Path value (and lists of them) that starts with it."""
    if not dataclasses.is_dataclass(args):
        return args

    def expand(v):
        if isinstance(v, (str, Path)) and str(v).startswith("~"):
            return type(v)(os.path.expanduser(str(v)))
        if isinstance(v, (list, tuple)):
            return type(v)(expand(x) for x in v)
        return v

    def value(v):
        return _expand_home(v) if dataclasses.is_dataclass(v) else expand(v)

    changes = {f.name: value(getattr(args, f.name)) for f in dataclasses.fields(args) if f.init}
    return dataclasses.replace(args, **changes)


# ---------------------------------------------------------------------------------------------------- parsing
def flags(args_cls) -> list[str]:
    """Every flag of a tyro Args dataclass, aliases included (and those of a nested dataclass whose prefix tyro
    omits: a policy's options)."""
    import typing

    out = []
    hints = typing.get_type_hints(typing.get_origin(args_cls) or args_cls, include_extras=True)
    nested = dict(zip(getattr(typing.get_origin(args_cls), "__parameters__", ()), typing.get_args(args_cls)))
    for f in dataclasses.fields(typing.get_origin(args_cls) or args_cls):
        hint = hints.get(f.name)
        inner = nested.get(typing.get_args(hint)[0] if typing.get_origin(hint) is typing.Annotated else hint)
        if inner is not None and dataclasses.is_dataclass(inner):
            out += flags(inner)
            continue
        out.append("--" + f.name.replace("_", "-"))
        for meta in getattr(hint, "__metadata__", ()):
            out += list(getattr(meta, "aliases", None) or ())
    return out


def _flag_name(argument) -> str:
    names = argument.lowered.name_or_flags
    return names[-1] if names else argument.field.extern_name  # tyro lists the aliases first


def _parse_error(args_cls):
    """tyro's parse-error hook: each kind of rejected input as one UsageError line."""
    from tyro import _errors as E

    def hook(event) -> None:
        if isinstance(event, E.InvalidChoice):
            choice(_flag_name(event.argument), event.value, event.choices)
        if isinstance(event, E.UnrecognizedArgs):
            options = [t for t in event.tokens if t.startswith("-")]
            if options:
                word = options[0].split("=")[0]
                raise UsageError(f"unknown option {word}{did_you_mean(word, flags(args_cls))}; see --help")
            raise UsageError(f"unexpected argument {event.tokens[0]!r}; see --help")
        if isinstance(event, E.MissingArgs):
            names = [_flag_name(a.arg) for a in event.missing_arguments]
            raise UsageError(f"{', '.join(names)} {'is' if len(names) == 1 else 'are'} required; see --help")
        if isinstance(event, E.BadValue):
            flag = _flag_name(event.argument)
            if event.offending_value is not None:
                raise UsageError(f"{flag} takes no value; got {event.offending_value!r}")
            raise UsageError(f"{flag} needs a value; see --help")
        if isinstance(event, E.InstantiationFailure):
            where = f"{_flag_name(event.argument)}: " if event.argument is not None else ""
            raise UsageError(f"{where}{event.message}".replace("\n", " "))
        # any other kind of event: tyro's own message

    return hook


def cli_args(args_cls, argv: Optional[list[str]] = None, prog: Optional[str] = None):
    import tyro
    from tyro import _errors

    with _errors.on_parse_error(_parse_error(args_cls)):
        return _expand_home(tyro.cli(args_cls, args=argv, prog=prog))


# ---------------------------------------------------------------------------------------------------- stdout
class _GuardedStdout:
    """sys.stdout, but a reader that went away (``| head -1``) stops the command like Ctrl-C, without a traceback:
    the rest of the output goes to /dev/null, so the command can still keep what it finished."""

    def __init__(self, stream):
        self._stream = stream

    def _reader_gone(self):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, self._stream.fileno())
        os.close(devnull)
        _stdout_closed.set()
        _interrupted.set()
        raise KeyboardInterrupt

    def write(self, s):
        try:
            return self._stream.write(s)
        except BrokenPipeError:
            self._reader_gone()

    def flush(self):
        try:
            return self._stream.flush()
        except BrokenPipeError:
            self._reader_gone()

    def __getattr__(self, name):
        return getattr(self._stream, name)


def guard_stdout() -> None:
    if not isinstance(sys.stdout, _GuardedStdout) and sys.stdout is not None:
        sys.stdout = _GuardedStdout(sys.stdout)


def stdout_closed() -> bool:
    return _stdout_closed.is_set()


# ---------------------------------------------------------------------------------------------------- run
def run(args_cls, main: Callable, argv: Optional[list[str]] = None, prog: Optional[str] = None) -> int:
    """Parse ``args_cls`` (tyro; or a function of argv that returns the class, where the flags depend on one of
    them), call ``main(args)``; an int result is the exit status (anything else: 0). A
    UsageError is one line on stderr and status 2; Ctrl-C that ``main`` did not handle is status 130; a closed
    stdout is status 141, quietly. Folders the checks created stay only where something was written to them or the
    run succeeded."""
    guard_stdout()
    _created.clear()
    status = 1
    try:
        if inspect.isfunction(args_cls):
            args_cls = args_cls(list(sys.argv[1:] if argv is None else argv))
        args = cli_args(args_cls, argv, prog)
        catch_interrupts()
        result = main(args)
        status = result if isinstance(result, int) else 0
        sys.stdout.flush()  # a closed stdout shows here, not at exit
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        status = 2
    except KeyboardInterrupt:
        if not stdout_closed():
            print("\ninterrupted", file=sys.stderr)
        status = interrupted_status()
    except SystemExit as e:  # tyro's --help (0) and the parse errors it still reports itself
        status = e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    finally:
        if status != 0:
            _remove_empty_created()
    return STDOUT_CLOSED if stdout_closed() else status
