"""A plan in a process of its own: the same plan as in-process, progress and files carried back, a
cancel honoured, errors raised with their type, and a child that dies reported without taking the
caller down (the planner node keeps serving); the other way round, a plan process ends with its caller,
and a save cut short leaves no run folder that looks complete."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dcubed_ros.optim.plan_process import PlanningCrashed, plan_in_subprocess
from dcubed_ros.optim.planning import PlanRequest

REQ = PlanRequest("flip", 2, "dcubed", "quick", seed=0, budget=2, arch="cpu", samples=2)


def test_a_child_that_dies_is_reported_and_the_next_plan_in_a_child_is_the_plan_in_process(tmp_path):
    """A child that dies (as from a native crash of the simulator) is an error for the caller, not its end; the
    next plan in a child returns progress, files and the same plan as in-process. (One test: every child costs
    a process start and a simulator compile.)"""
    from dcubed_ros.optim.planning import make_plan

    crashed = []

    def kill_it(rec):  # a native crash of the simulator, as seen from the parent
        os.kill(crashed[0], signal.SIGKILL)

    with pytest.raises(PlanningCrashed, match="killed by SIGKILL without a result"):
        plan_in_subprocess(REQ, progress=kill_it, on_start=crashed.append)

    records, pids = [], []
    plan, files = plan_in_subprocess(REQ, tmp_path / "run", render=False, progress=records.append,
                                     on_start=pids.append)
    assert pids and pids[0] != os.getpid()
    assert records and records[-1].evaluations == plan.evaluations == 2
    assert {"actions", "trajectory", "summary"} <= set(files) and all(p.exists() for p in files.values())
    here = make_plan(REQ)
    np.testing.assert_allclose(plan.actions, here.actions, atol=1e-6)
    assert plan.final_distance == pytest.approx(here.final_distance, rel=1e-5)


def test_a_cancelled_plan_still_comes_back():
    plan, files = plan_in_subprocess(PlanRequest("flip", 2, "dcubed", "quick", budget=9, arch="cpu", samples=2),
                                     should_stop=lambda: True)
    assert plan.cancelled and plan.evaluations < 9 and files == {}


def test_an_error_in_the_child_is_raised_with_its_type():
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        plan_in_subprocess(PlanRequest("flip", 2, "nope", "quick", arch="cpu"))


SAVER = """
import sys
from dcubed_ros.optim.plan_process import plan_in_subprocess
from dcubed_ros.optim.planning import PlanRequest
plan_in_subprocess(PlanRequest("flip", 2, "hold_still", "quick", arch="cpu"), sys.argv[1], render=True,
                   on_start=lambda pid: print("pid", pid, flush=True))
"""


def _gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


def test_a_plan_process_whose_caller_is_killed_while_saving_ends_and_leaves_no_run_that_looks_complete(tmp_path):
    out = tmp_path / "run"
    caller = subprocess.Popen([sys.executable, "-c", SAVER, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        pid = int(next(line for line in caller.stdout if line.startswith("pid ")).split()[1])
        partial = out.with_name("run.partial")
        deadline = time.monotonic() + 300
        while not (partial / "curve.png").exists():  # saving: the video is being rendered next
            assert caller.poll() is None and time.monotonic() < deadline, "the plan was never saved"
            time.sleep(0.01)
        caller.kill()
        killed = time.monotonic()
        while not _gone(pid) and time.monotonic() - killed < 10:
            time.sleep(0.05)
        assert _gone(pid), "the plan process outlived its caller"
        print(f"plan process gone {time.monotonic() - killed:.2f} s after its caller's SIGKILL")
    finally:
        caller.kill()
        caller.wait()
    assert not out.exists() and not (partial / "summary.json").exists()
    assert {p.name for p in partial.iterdir()} <= {"actions.npy", "trajectory.json", "curve.png", "rollout.mp4"}
