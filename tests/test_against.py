"""benchmarks/against.py: this checkout against a revision, in turns, from a worktree it removes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = 'name = "tiny"\nrpm = 5000\ncycles = 3\n[identification]\ncycles = 1\n[[reference]]\ncycle = 1\nlift_mm = 8.0\n'


def _worktrees() -> str:
    return subprocess.run(["git", "-C", str(ROOT), "worktree", "list", "--porcelain"], check=True,
                          capture_output=True, text=True).stdout


def _against(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "benchmarks" / "against.py"), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=900)


@pytest.mark.parametrize("what", ["inproc", "mainjob"])
def test_both_sides_take_their_turns_and_the_worktree_goes(tmp_path, what):
    scenario = tmp_path / "tiny.toml"
    scenario.write_text(TINY)
    before = _worktrees()
    done = _against("HEAD", "--what", what, "--runs", "2", "--scenario", str(scenario))
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    for side in ("this", "revision"):
        times = result[side]["each_s"]
        assert len(times) == 2 and all(0 < t < 300 for t in times)
        assert result[side]["best_s"] == min(times)
    assert result["ratio_median"] == pytest.approx(result["this"]["median_s"] / result["revision"]["median_s"])
    assert _worktrees() == before


def test_a_revision_that_does_not_exist_is_an_error_and_leaves_nothing(tmp_path):
    before = _worktrees()
    done = _against("no-such-revision-anywhere", "--runs", "1")
    assert done.returncode == 2 and "error: git worktree add" in done.stderr and "Traceback" not in done.stderr
    assert _worktrees() == before
    assert _against("HEAD", "--runs", "0").returncode == 2
