"""valvebench: a software-in-the-loop bench for adaptive camless valve control.

The Python API (docs/api.md)::

    import valvebench

    result = valvebench.run("paper-steps-1200", seed=2, cycles=400, out="runs/s2")
    result.report["levels"][0]["max_ss_abs_error_mm"]; result.cycles  # dict, pandas DataFrame
    base = valvebench.load("runs/s1")
    valvebench.compare(base, result, fail_if_worse={"max_ss_abs_error_mm": 0.05}).passed

Importing the package is cheap: each name loads its module on first use.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from valvebench.api import Comparison, Result, RunFailed, RunFolderError, compare, load, run

__all__ = ["Comparison", "Result", "RunFailed", "RunFolderError", "compare", "load", "run"]

_EXPORTS = dict.fromkeys(__all__, "valvebench.api")
"""Where each public name lives, imported on first use."""


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'valvebench' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
