"""Time this tree against an older commit side by side (bench_sim.py and bench_plan.py `--compare REV`).

This machine's absolute timings drift from minute to minute, so the two trees run alternately, each in a fresh
process that imports its own package and config, in ABBA order over the rounds: drift hits both alike, and
the ratio of the medians is the figure to report.
"""
from __future__ import annotations

import os
import subprocess
import tempfile
from contextlib import contextmanager
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent


@contextmanager
def old_tree(rev: str):
    """(short name of REV, a temporary git worktree of it); the worktree is removed afterwards."""
    short = subprocess.run(["git", "-C", str(HERE), "rev-parse", "--short", rev], check=True,
                           capture_output=True, text=True).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="bench-compare-") as tmp:
        old = Path(tmp) / short
        subprocess.run(["git", "-C", str(HERE), "worktree", "add", "--detach", str(old), short], check=True,
                       capture_output=True)
        try:
            yield short, old
        finally:
            subprocess.run(["git", "-C", str(HERE), "worktree", "remove", "--force", str(old)], check=False)


def tree_env(tree: Path) -> dict:
    """The environment of a process that imports `tree`'s dcubed_ros and reads its config/."""
    return dict(os.environ, PYTHONPATH=str(tree), DCUBED_CONFIG_DIR=str(tree / "config"))


def alternated(old: Path, rounds: int):
    """(round, 'old' or 'new', tree) in ABBA order: old new, new old, old new, ..."""
    trees = [("old", old), ("new", HERE)]
    for r in range(rounds):
        for label, tree in trees if r % 2 == 0 else trees[::-1]:
            yield r, label, tree
