"""Finding a plug-in class by name: a built-in, an entry point, or ``package.module:Class``.

A plug-in is named in a scenario (``[control] law = "paper"``, ``[identification] estimator =
"fast"``) or on the command line (``--law my_pkg.laws:MyLaw``). ``load_class`` resolves the
name in this order:

1. ``module:Class`` (a colon): the module is imported (the working directory is on
   the search path, as for ``python -m``) and the class taken from it;
2. a built-in name (the bench's own implementations);
3. an entry point of the plug-in kind's group (``valvebench.laws``, ``valvebench.estimators``),
   so that an installed package registers its own under a short name.

Every failure is a :class:`PluginError` whose message names the plug-in and says what
went wrong (no traceback): the programs exit 2 on it before anything runs. What the
class must look like is the plug-in kind's business (``services.cpu1_event.law``,
``services.cpu2_fast.estimator``).
Imports nothing of the bench.
"""

from __future__ import annotations

import importlib
import inspect
import os
import re
import sys
from dataclasses import dataclass
from collections.abc import Mapping
from importlib import metadata
from typing import Any, ClassVar

SPEC_PATTERN = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_][\w.]*")
"""``package.module:Class`` (the class part may be dotted: ``module:Outer.Inner``)."""


_IMPORTLIB_DIR = os.path.dirname(importlib.__file__)


class PluginError(ValueError):
    """A plug-in that cannot be used: not found, not importable, or not of the right shape."""


def entry_points(group: str) -> dict[str, metadata.EntryPoint]:
    """The entry points of ``group`` by name (the first one found, for a name given twice)."""
    found: dict[str, metadata.EntryPoint] = {}
    for point in metadata.entry_points(group=group):
        found.setdefault(point.name, point)
    return found


def available(group: str, builtins: Mapping[str, str]) -> list[str]:
    """The names a plug-in of this kind may be given: the built-ins, then the entry points."""
    return [*builtins, *sorted(set(entry_points(group)) - set(builtins))]


def find_target(spec: str, group: str, builtins: Mapping[str, str], kind: str) -> tuple[str, str]:
    """The ``module:Class`` that ``spec`` names, without importing it, and a label of the
    plug-in for messages. ``builtins`` maps the built-in names to their ``module:Class``;
    ``kind`` ("law") words the messages. Raises :class:`PluginError` for a name that names nothing.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise PluginError(f"{kind} {spec!r}: give a name ({', '.join(available(group, builtins))})"
                          " or package.module:Class")
    if ":" in spec:
        return spec, f"{kind} {spec!r}"
    if spec in builtins:
        return builtins[spec], f"{kind} {spec!r} ({builtins[spec]})"
    points = entry_points(group)
    if spec not in points:
        raise PluginError(f"unknown {kind} {spec!r}: not a built-in ({', '.join(builtins)}), no installed package"
                          f" registers it in the entry-point group {group!r}"
                          + (f" (registered: {', '.join(sorted(points))})" if points else "")
                          + ", and it is not package.module:Class")
    point = points[spec]
    return point.value.replace(" ", ""), f"{kind} {spec!r} (entry point {point.value!r} of {_distribution(point)})"


def load_class(spec: str, group: str, builtins: Mapping[str, str], kind: str) -> tuple[type, str]:
    """The class ``spec`` names (`find_target`, then imported) and its ``module:Class``.

    Raises :class:`PluginError`.
    """
    target, label = find_target(spec, group, builtins, kind)
    return _import_target(label, target), target


def load_checked(spec: str, group: str, builtins: Mapping[str, str], kind: str, base: type,
                 methods: tuple[tuple[str, bool], ...], argument: str, what: str, doc: str) -> tuple[type, str]:
    """`load_class`, then the interface checked: each of ``methods`` (``(name, required)``) must
    take one argument besides self; a required one must be the plug-in's own, not ``base``'s.

    Raises :class:`PluginError`, naming ``what`` the class is not and the ``doc`` that says."""
    cls, target = load_class(spec, group, builtins, kind)
    problems = [problem for method, required in methods
                if (problem := _method_problem(cls, base, method, required, argument))]
    if problems:
        raise PluginError(f"{kind} {spec!r}{f' ({target})' if target != spec else ''} is not {what}:"
                          f" {'; '.join(problems)} (see {doc})")
    return cls, target


def target_or_none(spec: str, group: str, builtins: Mapping[str, str], kind: str) -> str | None:
    """The ``package.module:Class`` ``spec`` names, found without importing it; None where it
    names nothing (here, now: an entry point of a package not installed)."""
    try:
        return find_target(spec, group, builtins, kind)[0]
    except PluginError:
        return None


def _method_problem(cls: type, base: type, method: str, required: bool, argument: str) -> str | None:
    """Why ``cls.method(self, argument)`` cannot be called, or None."""
    function = getattr(cls, method, None)
    if function is None or (required and function is getattr(base, method)):
        return f"it has no {method}(self, {argument}) method" if required else None
    if not callable(function):
        return f"its {method!r} is not a method"
    try:
        inspect.signature(function).bind(None, None)
    except TypeError:
        return f"{method}{inspect.signature(function)} does not take one argument besides self"
    except ValueError:  # no signature to read (a builtin): let the call tell
        return None
    return None


def _import_target(label: str, target: str) -> type:
    """Import ``module:Class``; ``label`` names the plug-in in messages."""
    if not SPEC_PATTERN.fullmatch(target):
        raise PluginError(f"{label}: not of the form package.module:Class")
    module_name, _, qualname = target.partition(":")
    if os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())  # a module next to the user, as `python -m` finds it
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # noqa: BLE001 - whatever the plug-in's import raises is its error
        raise PluginError(f"{label}: cannot import module {module_name!r}: {describe_exception(exc)}") from None
    obj: Any = module
    for part in qualname.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise PluginError(f"{label}: module {module_name!r} has no {qualname!r}") from None
    if not isinstance(obj, type):
        raise PluginError(f"{label}: {qualname!r} is a {type(obj).__name__}, not a class")
    return obj


@dataclass(frozen=True)
class LoadedPlugin:
    """A plug-in class found and checked, with the name it was asked by and where it lives
    (each kind subclasses it and sets `kind`, the word its messages use)."""

    kind: ClassVar[str] = "plug-in"
    name: str
    target: str
    """``package.module:Class``."""
    cls: type

    def build(self, setup: Any):
        """A new instance for a run; a constructor that raises is a `PluginError`."""
        try:
            return self.cls(setup)
        except Exception as exc:  # noqa: BLE001 - the plug-in's own failure, reported as such
            raise PluginError(f"{self.kind} {self.name!r}: {self.cls.__name__}(setup) failed: "
                              f"{describe_exception(exc)}") from None


def describe_exception(exc: BaseException) -> str:
    """An exception in one line, for a message: its type and text, and the file and line of the
    plug-in's code it came from (import machinery and this module left out)."""
    where = ""
    tb = exc.__traceback__
    while tb is not None:
        filename = tb.tb_frame.f_code.co_filename
        if not filename.startswith(("<frozen", _IMPORTLIB_DIR)) and filename != __file__:
            where = f" ({os.path.basename(filename)}, line {tb.tb_lineno})"
        tb = tb.tb_next
    if isinstance(exc, SyntaxError) and exc.filename:
        where = f" ({os.path.basename(exc.filename)}, line {exc.lineno})"
    return f"{type(exc).__name__}: {exc}{where}"


def _distribution(point: metadata.EntryPoint) -> str:
    dist = getattr(point, "dist", None)
    return f"package {dist.name!r}" if dist is not None and getattr(dist, "name", None) else "an installed package"

