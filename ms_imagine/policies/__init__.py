"""The policies `ms-imagine eval` runs, by name, as the tasks' registry has the tasks by env id.

    policy_names()                      this package's policies: one file each in this folder, named after it
    policy_class("match")               a policy's class (its Options, resolve, create: ms_imagine.policies.base)
    policy_class("my_pkg.mod:MyPolicy") another project's policy (gymnasium's entry-point form)
    policy_class("path/to/file.py:MyPolicy")

Nothing heavy is imported until a policy is built: listing them, or reading their options for --help, is instant.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import sys
from pathlib import Path

from .base import EpisodePolicy, EvalPolicy, Keyframe, KeyframePolicy, NoOptions

__all__ = ["policy_names", "policy_class", "EvalPolicy", "KeyframePolicy", "EpisodePolicy", "Keyframe", "NoOptions"]

_NOT_POLICIES = {"__init__", "base", "loading"}  # the modules of this folder that hold no policy


def policy_names() -> list[str]:
    """This package's policies, in the order eval's help lists them."""
    found = {p.stem for p in Path(__file__).parent.glob("*.py")} - _NOT_POLICIES
    first = ["imagine", "pose", "match", "expert"]
    return [n for n in first if n in found] + sorted(found - set(first))


def _usage_error(message: str):
    from ms_imagine.usage import UsageError

    return UsageError(f"--policy: {message}")


def _from_entry_point(spec: str) -> type:
    """MODULE:CLASS or path/to/file.py:CLASS -> the class (a user mistake is a UsageError)."""
    where, _, attr = spec.rpartition(":")
    if not where or not attr:
        raise _usage_error(f"{spec!r} is neither a policy of this package ({', '.join(policy_names())}) nor "
                           f"MODULE:CLASS or path/to/file.py:CLASS")
    if where.endswith(".py"):
        path = Path(where).expanduser()
        if not path.is_file():
            raise _usage_error(f"{spec}: no such file {where}")
        name = f"ms_imagine_user_policy_{path.stem}"
        module_spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[name] = module  # (dataclasses and pickling look modules up by name)
        module_spec.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(where)
        except ModuleNotFoundError as e:
            if e.name is not None and where.startswith(e.name):  # the module itself, not one it imports
                raise _usage_error(f"{spec}: no module named {where!r} (is it installed, or on PYTHONPATH?)") from None
            raise
    cls = getattr(module, attr, None)
    if cls is None:
        raise _usage_error(f"{spec}: {where} has no {attr!r}")
    if not (isinstance(cls, type) and issubclass(cls, (KeyframePolicy, EpisodePolicy))):
        raise _usage_error(f"{spec}: {attr} is not a policy (a subclass of ms_imagine.policies.KeyframePolicy or "
                           f"EpisodePolicy)")
    return cls


@functools.lru_cache(maxsize=None)
def policy_class(spec: str) -> type:
    """The class of a policy name of this package, or of MODULE:CLASS / path/to/file.py:CLASS (a file is run once:
    its classes stay the same objects for the whole command)."""
    if ":" not in spec:
        from ms_imagine.usage import choice

        name = choice("--policy", spec, policy_names(), "policy (or MODULE:CLASS, path/to/file.py:CLASS)")
        module = importlib.import_module(f"{__name__}.{name}")
        return next(v for v in vars(module).values()
                    if isinstance(v, type) and issubclass(v, EvalPolicy) and v.__module__ == module.__name__
                    and v.name == name)
    return _from_entry_point(spec)
