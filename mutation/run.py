"""Mutation testing of one target of mutation/targets.toml with cosmic-ray (docs/mutation.md).

    .venv/bin/python mutation/run.py NAME        # one target, e.g. physics: every mutant
    .venv/bin/python mutation/run.py NAME --sample 30   # 30 of its mutants, drawn with seed 0
    .venv/bin/python mutation/run.py --list      # the targets
    .venv/bin/python mutation/run.py --report NAME   # the last run's score and survivors again
    .venv/bin/python mutation/run.py --survivors NAME  # test the last run's survivors again

Writes the cosmic-ray configuration and session to runs/mutation/NAME/, mutates the
target's module in place one mutant at a time (cosmic-ray restores it after each) and runs
the target's tests with the numba kernels interpreted (NUMBA_DISABLE_JIT=1: the same
source, and no compilation per mutant). Prints the score and every surviving mutant.
One run at a time: it rewrites a source file of this checkout while it runs.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import shlex
import sqlite3
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TARGETS = Path(__file__).resolve().parent / "targets.toml"
OUT = ROOT / "runs" / "mutation"
BIN = Path(sys.executable).parent

# Operators kept: the swaps a slip of the pen makes. Excluded: bitwise and shift operators
# (this code has none to speak of), floor division, modulo and powers as replacements
# (they crash or blow up at once and cost a test run each), removing decorators (numba's
# njit: the same code interpreted; dataclass: fails at import), and the variable
# replacers (a combinatorial number of mostly nonsensical mutants). Unary minus is only
# deleted (replacing it by unary plus is the same mutant). Targets with ``numbers = false``
# skip the number replacer too: their literals are array indices and integration
# coefficients, which the other operators and the reference comparison already cover.
EXCLUDE_OPERATORS = [
    r"core/ReplaceBinaryOperator_\w+_(BitAnd|BitOr|BitXor|LShift|RShift|FloorDiv|Mod|Pow)$",
    r"core/ReplaceBinaryOperator_(BitAnd|BitOr|BitXor|LShift|RShift|FloorDiv|Mod)_\w+$",
    r"core/ReplaceBinaryOperator_(Add_Mul|Add_Div|Sub_Mul|Sub_Div|Mul_Add|Mul_Sub|Div_Add|Div_Sub|Pow_Add|Pow_Sub|Pow_Div)$",
    r"core/ReplaceComparisonOperator_\w+_(Is|IsNot)$",
    r"core/ReplaceComparisonOperator_(Is|IsNot)_(Lt|LtE|Gt|GtE|Eq|NotEq)$",
    r"core/ReplaceComparisonOperator_(Lt_Eq|Lt_NotEq|Lt_Gt|LtE_Eq|LtE_NotEq|LtE_GtE|Gt_Eq|Gt_NotEq|Gt_Lt|GtE_Eq|GtE_NotEq|GtE_LtE)$",
    r"core/ReplaceComparisonOperator_(Eq_Lt|Eq_LtE|Eq_Gt|Eq_GtE|NotEq_Lt|NotEq_LtE|NotEq_Gt|NotEq_GtE)$",
    r"core/ReplaceUnaryOperator_\w+_(Invert|Not)$",
    r"core/ReplaceUnaryOperator_(UAdd_USub|USub_UAdd)$",
    r"core/ReplaceUnaryOperator_(Invert_\w+|Delete_Invert)$",
    r"core/RemoveDecorator$",
    r"core/Variable(Replacer|Inserter)$",
]


def _targets() -> dict:
    with TARGETS.open("rb") as handle:
        return tomllib.load(handle)


def _function_lines(module: Path, names: list[str]) -> list[tuple[int, int]]:
    """Line ranges of the named functions ('f', 'Class.method' or a whole 'Class')."""
    tree = ast.parse(module.read_text())
    found: dict[str, tuple[int, int]] = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.ClassDef)):
                name = prefix + child.name
                found[name] = (child.lineno, child.end_lineno)
                visit(child, name + ".")

    visit(tree, "")
    missing = [n for n in names if n not in found]
    if missing:
        raise SystemExit(f"{module}: no function or class {', '.join(missing)}")
    return [found[n] for n in names]


def _config(name: str, target: dict) -> str:
    module = target["module"]
    excluded = EXCLUDE_OPERATORS + ([] if target.get("numbers", True) else [r"core/NumberReplacer$"])
    pytest = [str(BIN / "python"), "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "--hypothesis-seed=0",
              *target["tests"]]
    config = {
        "module-path": module,
        "timeout": float(target["timeout"]),
        "excluded-modules": [],
        "test-command": "env NUMBA_DISABLE_JIT=1 " + shlex.join(pytest),
        "distributor": {"name": "local"},
        "filters": {"operators-filter": {"exclude-operators": excluded}},
    }
    if "functions" in target:
        ranges = _function_lines(ROOT / module, target["functions"])
        config["filters"]["line-filter"] = {"lines": {module: [f"{a}-{b}" for a, b in ranges]}}
    lines = ["[cosmic-ray]"]
    for key in ("module-path", "timeout", "excluded-modules", "test-command"):
        lines.append(f"{key} = {json.dumps(config[key])}")
    lines += ["", "[cosmic-ray.distributor]", 'name = "local"', "", "[cosmic-ray.filters.operators-filter]",
              f"exclude-operators = {json.dumps(excluded)}"]
    if "line-filter" in config["filters"]:
        lines += ["", "[cosmic-ray.filters.line-filter.lines]",
                  f"{json.dumps(module)} = {json.dumps(config['filters']['line-filter']['lines'][module])}"]
    return "\n".join(lines) + "\n"


def _sample(session: Path, n: int) -> None:
    """Skip all but ``n`` of the pending mutants, drawn with a fixed seed (same code: same draw)."""
    import random

    db = sqlite3.connect(session)
    pending = [row[0] for row in db.execute(
        "SELECT job_id FROM mutation_specs WHERE job_id NOT IN (SELECT job_id FROM work_results)"
        " ORDER BY start_pos_row, start_pos_col, operator_name, occurrence")]
    keep = set(random.Random(0).sample(pending, min(n, len(pending))))
    db.executemany("INSERT INTO work_results (job_id, worker_outcome, output) VALUES (?, 'SKIPPED', 'not sampled')",
                   [(job,) for job in pending if job not in keep])
    db.commit()
    db.close()


def _run(*args: str) -> None:
    subprocess.run([str(a) for a in args], cwd=ROOT, check=True)


def report(name: str) -> dict | None:
    """Score of the last run of ``name``: killed / (killed + survived), and the survivors."""
    session = OUT / name / "session.sqlite"
    if not session.exists():
        print(f"no run of {name} yet: {session} is missing", file=sys.stderr)
        return None
    db = sqlite3.connect(session)
    rows = db.execute(
        "SELECT m.job_id, m.operator_name, m.occurrence, m.start_pos_row, m.start_pos_col, r.worker_outcome,"
        " r.test_outcome, r.diff FROM mutation_specs m JOIN work_results r ON m.job_id = r.job_id").fetchall()
    rows = [(*r[:5], (r[5] or "").lower(), (r[6] or "").lower(), r[7]) for r in rows]  # enum names as stored
    killed = [r for r in rows if r[5] == "normal" and r[6] in ("killed", "incompetent")]
    survived = [r for r in rows if r[5] == "normal" and r[6] == "survived"]
    other = [r for r in rows if r[5] not in ("normal", "skipped")]
    pending = db.execute("SELECT COUNT(*) FROM mutation_specs WHERE job_id NOT IN (SELECT job_id FROM work_results)"
                         ).fetchone()[0]
    total = len(killed) + len(survived)
    score = len(killed) / total if total else float("nan")
    sampled = db.execute("SELECT COUNT(*) FROM work_results WHERE output = 'not sampled'").fetchone()[0]
    print(f"{name}: {len(killed)} killed, {len(survived)} survived, {len(other)} not run ({pending} pending):"
          f" score {score:.1%}" + (f" (a sample: {sampled} more mutants not drawn)" if sampled else ""))
    for job_id, operator, occurrence, row, col, _, _, diff in sorted(survived, key=lambda r: (r[3], r[4])):
        change = [line for line in (diff or "").splitlines() if line[:1] in "+-" and line[:3] not in ("+++", "---")]
        print(f"  survived line {row}: {operator} #{occurrence} [{job_id[:8]}]")
        for line in change:
            print(f"      {line.strip()}")
    return {"killed": len(killed), "survived": len(survived), "score": score}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("name", nargs="?")
    parser.add_argument("--list", action="store_true")
    parser.add_argument("--report", action="store_true", help="print the last run's result only")
    parser.add_argument("--sample", type=int, default=None, metavar="N",
                        help="test N of the target's mutants, drawn at random with seed 0 (the rest are skipped)")
    parser.add_argument("--survivors", action="store_true",
                        help="run the last run's surviving mutants again (after adding tests), keep the rest")
    args = parser.parse_args(argv)
    targets = _targets()
    if args.list or not args.name:
        for name, target in targets.items():
            print(f"{name:18} {target['module']}" + (f" ({', '.join(target['functions'])})" if "functions" in target else ""))
        return 0
    if args.name not in targets:
        print(f"unknown target {args.name!r}; known: {', '.join(targets)}", file=sys.stderr)
        return 2
    if args.report:
        return 0 if report(args.name) is not None else 2
    work = OUT / args.name
    work.mkdir(parents=True, exist_ok=True)
    config, session = work / "cosmic-ray.toml", work / "session.sqlite"
    os.environ["NUMBA_DISABLE_JIT"] = "1"
    module = ROOT / targets[args.name]["module"]
    original = module.read_bytes()
    try:
        if args.survivors:
            if not session.exists():
                print(f"no run of {args.name} yet: {session} is missing", file=sys.stderr)
                return 2
            config.write_text(_config(args.name, targets[args.name]))  # the selection as it is now
            db = sqlite3.connect(session)
            db.execute("DELETE FROM work_results WHERE test_outcome = 'SURVIVED'")
            db.commit()
            db.close()
        else:
            config.write_text(_config(args.name, targets[args.name]))
            session.unlink(missing_ok=True)
            _run(BIN / "cosmic-ray", "init", config, session)
            _run(BIN / "cr-filter-operators", session, config)
            if "functions" in targets[args.name]:
                _run(BIN / "cr-filter-lines", "--config", config, session)
            if args.sample is not None:
                _sample(session, args.sample)
            _run(BIN / "cosmic-ray", "baseline", config)
        _run(BIN / "cosmic-ray", "exec", config, session)
    except (subprocess.CalledProcessError, KeyboardInterrupt) as exc:
        print(f"{args.name}: stopped ({exc.__class__.__name__}); rerun to start again", file=sys.stderr)
        return 1
    finally:
        if module.read_bytes() != original:  # a run cut short leaves its mutant in place
            module.write_bytes(original)
    report(args.name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
