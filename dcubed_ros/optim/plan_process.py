"""A plan in a process of its own: make_plan and save_plan in a fresh spawned child, with progress,
cancellation and the result carried back.

Why: every plan builds and frees Taichi simulators, and Taichi 1.7.4 corrupts its heap after many of them
in one process (an evaluation in one process died of it after ~8 runs). A long-lived planner node would
die the same way, taking the latched trajectory and the action server with it. In a child per plan the
native state starts fresh each time, and a crash of the simulator costs that plan only: the caller gets
a PlanningCrashed error that says how the process ended, and goes on serving. The other way round, a plan
process never outlives its caller: it ends within a second of it, however that one ended.

    plan, files = plan_in_subprocess(PlanRequest("folding", 0), out_dir="runs/x", progress=print)
"""
from __future__ import annotations

import ctypes
import multiprocessing
import os
import queue
import signal
import threading
import time
from dataclasses import asdict
from pathlib import Path

PARENT_GONE = 75  # the exit status of a plan process whose parent went first


class PlanningCrashed(RuntimeError):
    """The planning process ended without a result (a native crash, a kill, running out of memory)."""


def _die_with_parent(parent_pid: int, period_s: float = 0.5):
    """End this process as soon as the process that started it is gone, whatever ended that one (a SIGKILL
    of the planner runs no clean-up there). A plan nobody waits for would otherwise hold a core until its
    end. Linux ends it at once (PR_SET_PDEATHSIG: the calling thread of plan_in_subprocess waits until the
    plan ends, so it never goes first); elsewhere, and as a fallback, a thread sees the new parent within
    `period_s`. A save cut short leaves only a `.partial` folder (see save_plan)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(period_s)
        os._exit(PARENT_GONE)

    if os.getppid() != parent_pid:  # gone before the watch began
        os._exit(PARENT_GONE)
    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _child(request: dict, out_dir, step_duration_s: float, render: bool, events, stop, parent_pid=None):
    # First the watch, then the heavy imports (torch, Taichi: seconds). This module imports nothing heavy
    # and the request comes as a plain dict, so that the child is watched from its first ~0.1 s.
    if parent_pid is not None:
        _die_with_parent(parent_pid)
    from .planning import PlanRequest, make_plan, save_plan

    req = PlanRequest(**request)
    try:
        plan = make_plan(req, progress=lambda rec: events.put(("progress", rec)), should_stop=stop.is_set)
        files = save_plan(plan, out_dir, step_duration_s, render) if out_dir is not None else {}
        events.put(("done", (plan, files)))
    except BaseException as e:  # carried to the parent with its type, where that pickles
        try:
            events.put(("error", e))
        except Exception:
            events.put(("error", RuntimeError(f"{type(e).__name__}: {e}")))


def plan_in_subprocess(req: PlanRequest, out_dir=None, step_duration_s: float = 0.05, render: bool = True,
                       progress=None, should_stop=None, on_start=None, poll_s: float = 0.1,
                       grace_s: float = 30.0) -> tuple[Plan, dict]:
    """Run make_plan(req) (and save_plan into `out_dir` when given) in a fresh process; returns (plan, files).

    `progress(record)` is called here for every optimisation step, `should_stop()` is polled and cancels
    the optimisation after its current step (the cancelled plan still comes back), `on_start(pid)` is told
    the child's pid. An error raised in the child is raised here; a child that dies raises PlanningCrashed.
    """
    ctx = multiprocessing.get_context("spawn")
    events, stop = ctx.Queue(), ctx.Event()
    out_dir = None if out_dir is None else str(Path(out_dir))
    proc = ctx.Process(target=_child, args=(asdict(req), out_dir, step_duration_s, render, events, stop, os.getpid()),
                       name=f"plan-{req.task}-{req.goal_index}", daemon=True)
    proc.start()
    if on_start is not None:
        on_start(proc.pid)
    try:
        while True:
            if should_stop is not None and not stop.is_set() and should_stop():
                stop.set()
            try:
                kind, payload = events.get(timeout=poll_s)
            except queue.Empty:
                if proc.is_alive():
                    continue
                try:  # it may have put its last message just before it ended
                    kind, payload = events.get(timeout=1.0)
                except queue.Empty:
                    raise PlanningCrashed(_how_it_ended(req, proc.exitcode)) from None
            if kind == "progress":
                if progress is not None:
                    progress(payload)
            elif kind == "done":
                return payload
            elif isinstance(payload, Exception):
                raise payload
            else:  # KeyboardInterrupt (a Ctrl-C of the process group) or SystemExit: not the caller's to raise
                raise PlanningCrashed(f"{_what(req)} was interrupted ({type(payload).__name__})")
    finally:
        stop.set()
        proc.join(timeout=grace_s)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=5)


def _what(req: PlanRequest) -> str:
    return f"the planning process of {req.method} on {req.task} goal {req.goal_index}"


def _how_it_ended(req: PlanRequest, exitcode) -> str:
    what = _what(req)
    if exitcode is not None and exitcode < 0:
        import signal

        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"{what} was killed by {name} without a result"
    return f"{what} ended (exit code {exitcode}) without a result"
