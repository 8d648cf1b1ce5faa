"""The evaluation runner: methods x tasks x goals x seeds at equal simulator budgets, resumable.

Every finished run is one JSON line in `results.jsonl` (flushed as it completes), keyed by method, task,
goal, seed, budget, samples, profile, the goal file's version and a digest of the method's settings; running
again skips the keys already there, so an evaluation can be accumulated over several sittings or machines,
and a cell whose goals or settings changed since is run again (its old row stays, as the record). `table()`
turns the lines into the paper's table layout (mean +- std of the normalised improvement per method and
task); `report.write_report()` draws the figures (IQM with bootstrap CIs, ablations, improvement over the
diffusion steps).

Runs go to local processes (`workers`) or, with `ray=ADDRESS`, to Ray remote tasks on a cluster; either way
each result is recorded the moment it arrives.

    dcubed eval --methods dcubed,mppi,skill_mppi,diffusion_es --goals 0,1 --seeds 0,1 --budget 90 --out docs/eval
    dcubed eval ... --ray auto        # on the Ray cluster this machine belongs to (`ray start` first)
"""
from __future__ import annotations

import json
import subprocess
import time
import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

PAPER_TASK_ORDER = ("folding", "rope", "bun", "dumpling", "wrap", "flip")


@dataclass(frozen=True)
class RunKey:
    method: str
    task: str
    goal: int
    seed: int
    budget: int
    samples: int
    profile: str
    goals: str = ""  # the goal file's version (sim.goals.version); rows from before it was recorded have ""
    settings: str = ""  # planning.settings_digest of the method's settings; "" in rows from before it was recorded


def run_one(key: RunKey, arch: str | None = None) -> dict:
    """One optimisation, scored with the paper's metric."""
    from .planning import PlanRequest, make_plan

    start = time.perf_counter()
    plan = make_plan(PlanRequest(key.task, key.goal, key.method, key.profile, key.seed, key.budget, arch,
                                 key.samples or None))
    return {**asdict(key), "normalised_improvement": plan.improvement, "d0": plan.d0,
            "final_distance": plan.final_distance, "in_loop_cost": plan.cost, "evaluations": plan.evaluations,
            "gradient_rollouts": plan.gradient_rollouts, "gradient_cost": plan.gradient_cost,
            "curve": [(h["evaluations"], h["best_cost"]) for h in plan.history],
            "wall_s": time.perf_counter() - start, "actions": plan.actions}


# methods whose cells of one task can share one batched simulation (their run_lanes)
LANE_METHODS = ("grad_opt", "ldm_guidance")


def group_state_path(state_dir, keys) -> Path:
    """Where a group of cells (run_cells) keeps its state between iterations: one file per group, named by
    what the group shares and its goals x seeds."""
    k = keys[0]
    cells = "_".join(f"g{key.goal}s{key.seed}" for key in keys)
    return Path(state_dir) / f"{k.method}-{k.task}-budget{k.budget}-samples{k.samples}-{k.profile}-{cells}.pt"


def run_cells(keys, arch: str | None = None, state_dir=None) -> list[dict]:
    """Several grad_opt or ldm_guidance runs of one task (its goals x seeds) side by side in one batched
    differentiable simulation: each row is the run of its key alone (run_lanes), but the cells share the
    simulator's fixed costs, so 4 grad_opt cells take ~2x one cell's time here instead of 4x
    (bench/bench_gradients.py: B = 4 against B = 1). `wall_s` is the time of the whole group (with the
    optimisation time of earlier sittings when it was carried on); `cells_together` says how many shared it.

    `state_dir`: the group is saved there after every iteration (group_state_path) and carried on from there
    when it was cut off, so an hours-long group is not lost to the end of a sitting; evaluate deletes the file
    once the rows are recorded."""
    from ..skills.pretrained import load_skills
    from .baselines import BASELINES
    from .baselines.resume import held, saved_elapsed_s
    from .planning import PlanRequest, baseline_batch, baseline_config
    from .problem import DifferentiableProblem, Problem

    first = keys[0]
    if any((k.method, k.task, k.budget, k.samples, k.profile) != (first.method, first.task, first.budget,
                                                                   first.samples, first.profile) for k in keys):
        raise ValueError("cells run together must share method, task, budget, samples and profile")
    if first.method not in LANE_METHODS:
        raise ValueError(f"{first.method} cannot run cells side by side (only {', '.join(LANE_METHODS)})")
    start = time.perf_counter()
    state = None if state_dir is None else group_state_path(state_dir, keys)
    with held(state):  # before the simulator is built: a group another process is running is refused at once
        earlier = 0.0 if state is None else saved_elapsed_s(state)
        if earlier:
            print(f"  {state}: carrying on from its saved state ({earlier:.0f} s of optimisation done)", flush=True)
        cfg = baseline_config(PlanRequest(first.task, first.goal, first.method, first.profile, first.seed,
                                          first.budget, arch, first.samples or None))
        _, opt_cls, needs_skills = BASELINES[first.method]
        skills = load_skills(first.profile) if needs_skills else None
        problem = DifferentiableProblem(first.task, profile=first.profile, n_envs=baseline_batch(cfg), arch=arch,
                                        lane_goals=[k.goal for k in keys])
        records = []

        def progress(rec):  # a line per iteration of the group: hours go by between its rows otherwise
            records.append(rec)
            if len(records) % len(keys) == 0:
                best = ", ".join(f"{r.best_cost:.4g}" for r in records[-len(keys):])
                print(f"  {first.method} {first.task} x{len(keys)}: iteration {rec.step}/{rec.total_steps}, "
                      f"best in-loop cost per cell {best} ({rec.elapsed_s:.0f} s)", flush=True)

        try:
            results = opt_cls(problem, cfg, skills=skills).run_lanes([k.seed for k in keys], progress,
                                                                     state_path=state)
        finally:
            problem.close()
    rows = []
    for key, res in zip(keys, results):  # each scored as run_one scores it: the metric of the final state
        scorer = Problem(key.task, key.goal, key.profile, n_envs=1, arch=arch)
        try:
            d0, dT = scorer.d0, float(scorer.metric(scorer.rollout(res.actions[None])[0]))
        finally:
            scorer.close()
        rows.append({**asdict(key), "normalised_improvement": float(max(0.0, (d0 - dT) / max(d0, 1e-12))),
                     "d0": d0, "final_distance": dT, "in_loop_cost": res.cost, "evaluations": res.evaluations,
                     "gradient_rollouts": res.gradient_rollouts, "gradient_cost": res.gradient_cost,
                     "curve": [(h.evaluations, h.best_cost) for h in res.history], "actions": res.actions})
    wall = time.perf_counter() - start + earlier
    return [{**row, "wall_s": wall, "cells_together": len(keys)} for row in rows]


def work_units(todo, together: int = 4) -> list[tuple]:
    """The runs as units of work: the cells of a LANE_METHODS method on one task (same budget, samples and
    profile) in groups of up to `together`, every other run alone."""
    units, groups = [], {}
    for key in todo:
        if key.method in LANE_METHODS and together > 1:
            group = groups.setdefault((key.method, key.task, key.budget, key.samples, key.profile), [])
            if not group:
                units.append(group)
            group.append(key)
            if len(group) == together:
                del groups[(key.method, key.task, key.budget, key.samples, key.profile)]
        else:
            units.append([key])
    return [tuple(u) for u in units]


def run_unit(unit, run, arch, state_dir=None, run_group=None):
    """The rows of one unit of work: run(key, arch) for a run alone, run_group (run_cells) for cells together."""
    return [run(unit[0], arch)] if len(unit) == 1 else (run_group or run_cells)(unit, arch, state_dir)


def code_version() -> str | None:
    """The commit of the code that makes the rows ('+changes' when dcubed_ros/ or config/ differ from it), so a
    row can be traced to the simulator it ran on; the package version when this is no git checkout."""
    root = Path(__file__).resolve().parents[2]

    def git(*args):
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=30)

    try:
        top = git("rev-parse", "--show-toplevel")
        if top.returncode == 0 and Path(top.stdout.strip()).resolve() == root:
            changed = git("status", "--porcelain", "--", "dcubed_ros", "config").stdout.strip()
            return git("rev-parse", "--short=12", "HEAD").stdout.strip() + ("+changes" if changed else "")
    except (OSError, subprocess.TimeoutExpired):
        pass
    from importlib.metadata import PackageNotFoundError, version

    try:
        return "dcubed_ros " + version("dcubed_ros")
    except PackageNotFoundError:
        return None


def plan_file_name(key: RunKey) -> str:
    """plans/<method>-<task>-g<goal>-s<seed>-budget<b>-samples<s>-<profile>-<goals>[-<settings>].npy: a run
    of other settings keeps its own file."""
    return (f"plans/{key.method}-{key.task}-g{key.goal}-s{key.seed}-budget{key.budget}-samples{key.samples}-"
            f"{key.profile}-{key.goals or 'nogoals'}{'-' + key.settings if key.settings else ''}.npy")


def save_actions(out: Path, key: RunKey, actions) -> str:
    """Write a run's returned actions (T, A) next to results.jsonl; returns the path relative to it."""
    name = plan_file_name(key)
    (out / name).parent.mkdir(parents=True, exist_ok=True)
    np.save(out / name, np.asarray(actions, dtype=np.float32))
    return name


def load_results(path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        return []
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut short by a crash: that run is simply done again
            print(f"{path}:{i}: unreadable line skipped (it will be run again)")
    return rows


def key_of(row: dict, digests=None) -> RunKey:
    """The row's key. With `digests` (current_digests), a row from before settings were recorded is taken to
    be of the current settings without the two-hand ones (planning.TWO_HAND_SETTINGS), which came later, and of
    its method's first code revision (planning.CODE_REVISIONS): such a row is current unless its method has
    since turned a two-hand setting on for its (two-hand) task, or its code has a later revision."""
    key = RunKey(*(row.get(f, "") for f in RunKey.__dataclass_fields__))
    if digests is not None and not key.settings:
        key = replace(key, settings=digests(key.method, key.profile, key.task, without_two_hand=True,
                                            budget=key.budget, revision=1))
    return key


def current_digests():
    """settings_digest(method, profile, task), each computed once (None for a method, profile or task that is
    gone)."""
    from .planning import settings_digest

    cache = {}

    def digest(method, profile, task=None, without_two_hand=False, budget=None, revision=None):
        key = (method, profile, task, without_two_hand, budget, revision)
        if key not in cache:
            try:
                cache[key] = settings_digest(method, profile, task, without_two_hand, budget, revision)
            except (ValueError, KeyError, FileNotFoundError):
                cache[key] = None
        return cache[key]

    return digest


def current_rows(rows: list[dict]) -> tuple[list[dict], int]:
    """The rows measured on the goal files shipped now with the methods' settings of now, and how many others
    (older goals or settings) were left out."""
    from ..sim import goals

    versions: dict[tuple, str] = {}
    digests = current_digests()
    kept = []
    for r in rows:
        at = (r["task"], r["profile"])
        if at not in versions:
            try:
                versions[at] = goals.version(*at)
            except FileNotFoundError:
                versions[at] = None
        current = digests(r["method"], r["profile"], r["task"], budget=r["budget"])
        if r.get("goals", "") == versions[at] and key_of(r, digests).settings == current:
            kept.append(r)
    return kept, len(rows) - len(kept)


def ray_results(units, run, arch, address: str, workers: int = 1, gpus: float = 0.0, state_dir=None,
                run_group=None):
    """Each unit of work (`work_units`) as a Ray remote task; yields (unit, its rows) in the order they finish.

    `address` is ray.init's: 'auto' (the cluster this machine is part of), 'local' (a fresh local instance with
    `workers` CPUs, shut down afterwards) or 'ray://host:port' (Ray Client). Every node needs dcubed_ros and
    its data installed, as here. If Ray is already initialised in this process, that connection is used."""
    if not units:  # no Ray instance started for nothing
        return
    try:
        import ray
    except ImportError as e:
        raise RuntimeError("--ray needs Ray: pip install 'dcubed_ros[ray]'") from e
    started = not ray.is_initialized()
    if started:
        local = dict(num_cpus=max(1, workers), include_dashboard=False) if address == "local" else {}
        ray.init(address=address, **local)
    try:
        remote = ray.remote(num_cpus=1, num_gpus=gpus)(run_unit)
        pending = {remote.remote(unit, run, arch, state_dir, run_group): unit for unit in units}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            yield pending.pop(done[0]), ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


def evaluate(methods, tasks, goals, seeds, budget: int, profile: str = "quick", samples: int = 0,
             out="docs/eval", workers: int = 1, arch: str | None = None, log=print, run=run_one,
             ray: str | None = None, ray_gpus: float = 0.0, report: bool = True, together: int = 4,
             run_group=run_cells) -> list[dict]:
    """Run every missing combination; returns all result rows (old and new).

    `run(key, arch) -> row` does one run (run_one; tests pass a quick one), `run_group(keys, arch, state_dir)
    -> rows` a group of cells (run_cells). `ray`: a Ray address to fan the runs
    out to instead of `workers` local processes. `report`: draw report.write_report()'s figures at the end.
    `together`: grad_opt and ldm_guidance cells of one task run side by side in one batched simulation, this
    many at a time (run_cells; 1: each alone)."""
    from .baselines.resume import discard

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results_path, state_dir = out / "results.jsonl", out / "partial"  # partial: groups part way (run_cells)
    rows = load_results(results_path)
    digests = current_digests()
    done = {key_of(r, digests) for r in rows}
    # seeds and goals outermost: an evaluation stopped part way has covered every method and task evenly
    from ..sim.goals import version

    goal_files = {t: version(t, profile) for t in tasks}
    todo = [RunKey(m, t, g, s, budget, samples, profile, goal_files[t], digests(m, profile, t, budget=budget))
            for s in seeds for g in goals for t in tasks for m in methods]
    todo = [k for k in todo if k not in done]
    units = work_units(todo, together)
    commit = code_version()
    log(f"{len(done)} runs already in {results_path}; {len(todo)} to go" + (f" (Ray: {ray})" if ray else ""))
    with open(results_path, "a") as f:
        if results_path.stat().st_size and not results_path.read_bytes().endswith(b"\n"):
            f.write("\n")  # end a line cut short by a crash, so the next result starts a line of its own

        def record(row):
            row = {**row, "commit": row.get("commit", commit)}
            if row.get("actions") is not None:  # the plan itself, for the results sheet (report.results_sheet)
                row["plan_file"] = save_actions(out, key_of(row), row.pop("actions"))
            f.write(json.dumps(row) + "\n")
            f.flush()
            rows.append(row)
            log(f"  {row['method']:>12s} {row['task']:>8s} goal {row['goal']} seed {row['seed']}: improvement "
                f"{row['normalised_improvement']:.3f} ({row['evaluations']} rollouts, {row['wall_s']:.0f} s)")

        finished = (ray_results(units, run, arch, ray, workers, ray_gpus, state_dir, run_group) if ray
                    else isolated_results(units, run, arch, workers, log, state_dir=state_dir, run_group=run_group))
        for unit, unit_rows in finished:
            for row in unit_rows:
                record(row)
            if len(unit) > 1:  # the group's rows are in: its saved state is of no more use
                discard(group_state_path(state_dir, unit))
    current, older = current_rows(rows)
    if older:
        log(f"{older} rows of {results_path} were measured on goal files or method settings other than the shipped "
            f"ones: the table and the report leave them out (they stay in the file)")
    (out / "table.md").write_text(table(current))
    if report:
        from .report import write_report

        write_report(current, out, log=log)
    return rows


def die_with_parent():
    """A worker ends when the evaluation that started it does (Linux): one left behind by a killed evaluation
    would go on burning a core for hours, beside the evaluation started again in its place."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: workers outlive a killed parent, as before
        pass


def isolated_results(units, run, arch, workers: int, log=print, max_crashes: int = 2, state_dir=None,
                     run_group=None):
    """Yield (unit, its rows) for the units of work (`work_units`), each unit in a fresh local process of its
    own (`workers` at a time).

    A process per unit keeps Taichi runtimes from piling up in one process (a long evaluation in one process
    died of a heap corruption in the native library), and a unit whose process crashes costs only that unit:
    the pool is started again for the rest, and a unit that crashed `max_crashes` times is left for the next
    call (the results file does not have it, so it is tried again then)."""
    ctx = multiprocessing.get_context("spawn")
    crashes: dict = {}
    pending = list(units)
    while pending:
        with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx, max_tasks_per_child=1,
                                 initializer=die_with_parent) as pool:
            futures = {pool.submit(run_unit, unit, run, arch, state_dir, run_group): unit for unit in pending}
            pending = []
            for fut in as_completed(futures):
                unit = futures[fut]
                try:
                    rows = fut.result()
                except BrokenProcessPool:
                    crashes[unit] = crashes.get(unit, 0) + 1
                    if crashes[unit] < max_crashes:
                        pending.append(unit)
                    else:
                        key = unit[0]
                        log(f"  {key.method} {key.task} goal {key.goal} seed {key.seed}"
                            + (f" and {len(unit) - 1} more cell(s)" if len(unit) > 1 else "")
                            + f": its process crashed {crashes[unit]} times; left for the next run of the evaluation")
                else:
                    yield unit, rows


def table(rows: list[dict]) -> str:
    """Markdown: per (profile, budget), one row per method, one column per task, mean +- std of the normalised
    improvement. A method run at several sample counts gets a row per count: pooling an ablation's rows
    into the method's own would change its mean."""
    from .report import labelled

    tasks = [t for t in PAPER_TASK_ORDER if any(r["task"] == t for r in rows)]
    lines = []
    for profile, budget in sorted({(r["profile"], r["budget"]) for r in rows}):
        lines += [f"{profile} profile, budget {budget} rollouts:", "",
                  "| method | " + " | ".join(t.capitalize() for t in tasks) + " |", "|---|" + "---|" * len(tasks)]
        here = [r for r in rows if (r["profile"], r["budget"]) == (profile, budget)]
        for label, group in labelled(here).items():
            cells = []
            for t in tasks:
                v = [r["normalised_improvement"] for r in group if r["task"] == t]
                cells.append(f"{np.mean(v):.3f} ± {np.std(v):.3f} (n={len(v)})" if v else "–")
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines += ["", "Wall-clock seconds per run (mean; the same budget in rollouts, so this is the time view):", "",
                  "| method | " + " | ".join(t.capitalize() for t in tasks) + " |", "|---|" + "---|" * len(tasks)]
        for label, group in labelled(here).items():
            cells = []
            for t in tasks:
                v = [r["wall_s"] / r.get("cells_together", 1) for r in group if r["task"] == t and "wall_s" in r]
                cells.append(f"{np.mean(v):.0f}" if v else "–")
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += paper_table(tasks)
    lines.append("Normalised improvement max(0, (d0 - dT) / d0) of the Sinkhorn metric (p = 1, blur 1e-4), mean ± std "
                 "over goals x seeds; samples: each method's profile default unless the row says otherwise. A "
                 "budget is simulator compute in plain rollouts (a gradient rollout is charged its measured cost); "
                 "cells run side by side (grad_opt, ldm_guidance) count their group's time divided among them.")
    if any(r["method"] == "hold_still" for r in rows):
        lines.append("hold_still is no optimiser: the hand does not move, and the row is what the dough's settling "
                     "alone scores, the floor every method has to beat.")
        lines += relative_to_holding_still(rows, "wrap")
    return "\n".join(lines) + "\n"


def paper_table(tasks) -> list[str]:
    """Markdown lines: the paper's Table 1 (dcubed_ros/data/paper_table1.yaml) on `tasks`, to read beside ours --
    its simulator, goals and budget, not ours."""
    import yaml

    from ..skills.settings import DATA_ROOT

    paper = yaml.safe_load((DATA_ROOT / "paper_table1.yaml").read_text())
    cols = [paper["tasks"].index(t) for t in tasks if t in paper["tasks"]]
    if not cols:
        return []
    lines = [f"The paper's figures ({paper['source']}: mean ± std over 3 seeds, on DexDeform's simulator, goals and "
             "budget, not ours; Grad TrajOpt and PPO from DexDeform):", "",
             "| method | " + " | ".join(paper["tasks"][c].capitalize() for c in cols) + " |", "|---|" + "---|" * len(cols)]
    for method, figures in paper["methods"].items():
        lines.append(f"| {method} (paper) | " + " | ".join(f"{figures[c][0]:.3f} ± {figures[c][1]:.3f}" for c in cols)
                     + " |")
    return lines + [""]


def relative_to_holding_still(rows: list[dict], task: str) -> list[str]:
    """Markdown lines: each method's improvement on `task` over what holding still reaches on the same goal,
    max(0, (d_hold - dT) / d_hold) -- on Wrap the dough's settling alone does most of the normalised
    improvement, so this says what the motion added. Empty when no hold_still row of the task is there."""
    from .report import labelled

    hold = {(r["profile"], r["goal"]): r["final_distance"] for r in rows
            if r["method"] == "hold_still" and r["task"] == task}
    if not hold:
        return []
    out = ["", f"{task.capitalize()} relative to holding still, max(0, (d_hold - dT) / d_hold) on the same goal "
               f"(what the motion adds to the settling):", "", "| profile, budget | method | mean ± std (n) |",
           "|---|---|---|"]
    for profile, budget in sorted({(r["profile"], r["budget"]) for r in rows}):
        here = [r for r in rows if (r["profile"], r["budget"]) == (profile, budget) and r["task"] == task
                and r["method"] != "hold_still" and (profile, r["goal"]) in hold]
        for label, group in labelled(here).items():
            v = [max(0.0, (hold[(profile, r["goal"])] - r["final_distance"]) / hold[(profile, r["goal"])])
                 for r in group]
            out.append(f"| {profile}, {budget} | {label} | {np.mean(v):.3f} ± {np.std(v):.3f} (n={len(v)}) |")
    return out
