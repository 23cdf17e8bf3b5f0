"""The walls of the layout (docs/architecture.md, "Layout"), read from the source's own imports.

Every ``import`` and ``from … import`` anywhere in a module counts, those inside functions too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SERVICES = ("plant_bench", "cpu2_fast", "cpu1_event")
NUMERIC = ("services/plant_bench/physics.py", "services/plant_bench/oil.py", "services/plant_bench/coils.py",
           "services/plant_bench/variation.py", "services/plant_bench/crank.py", "services/plant_bench/core.py",
           "services/cpu2_fast/mras.py", "services/cpu2_fast/delays.py", "services/cpu2_fast/windows.py",
           "services/cpu2_fast/core.py", "services/cpu1_event/control.py", "services/cpu1_event/core.py",
           "common/com.py")
"""The numeric modules: no transport, no viewer, no scenario file."""


def imports_of(path: Path, package: str | None = None) -> set[str]:
    """Every module ``path`` imports, as dotted names (relative imports resolved in ``package``,
    by default the one ``path`` is in)."""
    tree = ast.parse(path.read_text(), str(path))
    package = package or ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parts, base] if base else parts)
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return found


def _modules(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


def _within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def test_the_import_reader_sees_imports_inside_functions(tmp_path) -> None:
    module = tmp_path / "probe.py"
    module.write_text("import os\n\ndef f():\n    from services.plant_bench import core\n    from . import mras\n")
    assert {"os", "services.plant_bench", "services.cpu2_fast.mras"} <= imports_of(module, "services.cpu2_fast")


@pytest.mark.parametrize("service", SERVICES)
def test_no_service_imports_another(service: str) -> None:
    others = [f"services.{other}" for other in SERVICES if other != service]
    for path in _modules(f"services/{service}"):
        bad = {name for name in imports_of(path) if any(_within(name, o) for o in others) or _within(name, "valvebench")}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_common_imports_no_service_and_not_the_cli() -> None:
    for path in _modules("common"):
        bad = {name for name in imports_of(path) if _within(name, "services") or _within(name, "valvebench")}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


@pytest.mark.parametrize("module", NUMERIC)
def test_the_numerics_import_neither_zenoh_nor_rerun_nor_the_scenario_file(module: str) -> None:
    bad = {name for name in imports_of(ROOT / module)
           if any(_within(name, p) for p in ("zenoh", "rerun", "common.scenario", "common.bus"))}
    assert not bad, f"{module} imports {sorted(bad)}"


def test_only_the_bus_touches_zenoh_and_only_the_adapter_touches_rerun() -> None:
    for path in [*_modules("common"), *_modules("services"), *_modules("valvebench")]:
        where = str(path.relative_to(ROOT))
        names = imports_of(path)
        if any(_within(name, "zenoh") for name in names):
            assert where in ("common/bus.py", "common/zenoh_conf.py"), where
        if any(_within(name, "rerun") for name in names):
            assert where == "valvebench/rerun_adapter.py", where
