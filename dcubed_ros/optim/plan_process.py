"""A plan in a process of its own: make_plan and save_plan in a fresh spawned child, with progress,
cancellation and the result carried back.

Why: every plan builds and frees Taichi simulators, and Taichi 1.7.4 corrupts its heap after many of them
in one process (an evaluation in one process died of it after ~8 runs). A long-lived planner node would
die the same way, taking the latched trajectory and the action server with it. In a child per plan the
native state starts fresh each time, and a crash of the simulator costs that plan only: the caller gets
a PlanningCrashed error that says how the process ended, and goes on serving.

    plan, files = plan_in_subprocess(PlanRequest("folding", 0), out_dir="runs/x", progress=print)
"""
from __future__ import annotations

import multiprocessing
import queue
from pathlib import Path

from .planning import Plan, PlanRequest


class PlanningCrashed(RuntimeError):
    """The planning process ended without a result (a native crash, a kill, running out of memory)."""


def _child(req: PlanRequest, out_dir, step_duration_s: float, render: bool, events, stop):
    from .planning import make_plan, save_plan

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
    proc = ctx.Process(target=_child, args=(req, out_dir, step_duration_s, render, events, stop),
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
            else:
                raise payload
    finally:
        stop.set()
        proc.join(timeout=grace_s)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=5)


def _how_it_ended(req: PlanRequest, exitcode) -> str:
    what = f"the planning process of {req.method} on {req.task} goal {req.goal_index}"
    if exitcode is not None and exitcode < 0:
        import signal

        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"{what} was killed by {name} without a result"
    return f"{what} ended (exit code {exitcode}) without a result"
