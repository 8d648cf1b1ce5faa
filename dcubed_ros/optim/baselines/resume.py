"""A group of runs (run_lanes) saved after every iteration, so that one cut off part way (a sitting that
ends, a killed process) carries on from its last iteration instead of starting again.

The gradient baselines' groups take hours on a CPU. The evaluation runner gives each group a file
(docs/eval/partial/...) and deletes it once the group's rows are in results.jsonl. The file names the run it
belongs to (its fingerprint: optimiser, configuration, seeds, task, goals, batch); the state of another run is
refused, so a changed configuration never carries on an old optimisation. The file is written whole or not
at all (a temporary file renamed over it), and holds only tensors and plain values (loaded weights_only).
"""
from __future__ import annotations

import fcntl
import os
import warnings
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

import torch


def fingerprint(optimiser, seeds) -> dict:
    """What a saved state must match to be carried on by `optimiser.run_lanes(seeds)`."""
    prob = optimiser.problem
    config = {k: v for k, v in asdict(optimiser.cfg).items() if k != "seed"}  # the seeds are the lanes'
    return {"optimiser": type(optimiser).__name__, "config": config, "seeds": [int(s) for s in seeds],
            "task": getattr(prob, "task", None), "profile": getattr(prob, "profile", None),
            "goals": list(getattr(prob, "lane_goals", [])), "n_envs": int(prob.n_envs)}


class GroupState:
    """`load()` the saved state of this run (None: start from the beginning), `save(state)` after an iteration.
    With path None it keeps nothing (a run that is not to be resumed)."""

    def __init__(self, path, fingerprint: dict):
        self.path = None if path is None else Path(path)
        self.fingerprint = fingerprint

    def load(self) -> dict | None:
        if self.path is None or not self.path.is_file():
            return None
        try:
            saved = torch.load(self.path, weights_only=True)
        except Exception as e:  # not one of ours, or damaged: the group is simply run again
            warnings.warn(f"{self.path}: unreadable saved state ({type(e).__name__}: {e}); starting from the beginning")
            return None
        theirs = saved.get("fingerprint", {})
        if theirs != self.fingerprint:
            differ = sorted(k for k in set(theirs) | set(self.fingerprint) if theirs.get(k) != self.fingerprint.get(k))
            raise ValueError(f"{self.path} holds the state of another run (it differs in {', '.join(differ)}); "
                             f"delete the file to start this one from the beginning")
        return saved["state"]

    def save(self, state: dict):
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        torch.save({"fingerprint": self.fingerprint, "state": state}, tmp)
        os.replace(tmp, self.path)


def saved_elapsed_s(path) -> float:
    """The optimisation time a group's saved state already holds (its earlier sittings); 0 when none."""
    try:
        budgets = torch.load(path, weights_only=True)["state"]["budgets"]
        return max(float(b["elapsed_s"]) for b in budgets)
    except Exception:  # no file, or one load() will refuse or start afresh from
        return 0.0


@contextmanager
def held(path):
    """Hold the group at `path` for this process while it runs: a second process on the same group (the same
    evaluation started twice, or a worker left behind by a killed one) is refused instead of running it again
    beside the first. The lock goes with the process, however it ends."""
    if path is None:
        yield
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path(path), "a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            raise RuntimeError(f"{path} is being run by another process (pid {lock.read().strip() or '?'}); "
                               f"stop that one first") from None
        lock.seek(0)
        lock.truncate()
        lock.write(str(os.getpid()))
        lock.flush()
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def lock_path(path) -> Path:
    """The lock file `held` keeps beside a group's state file."""
    path = Path(path)
    return path.with_name(path.name + ".lock")


def discard(path):
    """Delete a group's state file and its lock: the group is finished and its rows are recorded."""
    for done_with in (Path(path), lock_path(path)):
        done_with.unlink(missing_ok=True)
