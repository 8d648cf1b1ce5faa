"""The evaluation runner: methods x tasks x goals x seeds at equal simulator budgets, resumable.

Every finished run is one JSON line in `results.jsonl` (flushed as it completes), keyed by method, task,
goal, seed, budget, samples and profile; running again skips the keys already there, so an evaluation can be
accumulated over several sittings or machines. `table()` turns the lines into the paper's table layout
(mean +- std of the normalised improvement per method and task).

    dcubed eval --methods dcubed,mppi,skill_mppi,diffusion_es --goals 0,1 --seeds 0,1 --budget 90 --out docs/eval
"""
from __future__ import annotations

import json
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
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


def run_one(key: RunKey, arch: str | None = None) -> dict:
    """One optimisation, scored with the paper's metric."""
    from .planning import PlanRequest, make_plan

    start = time.perf_counter()
    plan = make_plan(PlanRequest(key.task, key.goal, key.method, key.profile, key.seed, key.budget, arch,
                                 key.samples or None))
    return {**asdict(key), "normalised_improvement": plan.improvement, "d0": plan.d0,
            "final_distance": plan.final_distance, "in_loop_cost": plan.cost, "evaluations": plan.evaluations,
            "curve": [(h["evaluations"], h["best_cost"]) for h in plan.history],
            "wall_s": time.perf_counter() - start}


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


def key_of(row: dict) -> RunKey:
    return RunKey(*(row[f] for f in RunKey.__dataclass_fields__))


def evaluate(methods, tasks, goals, seeds, budget: int, profile: str = "quick", samples: int = 0,
             out="docs/eval", workers: int = 1, arch: str | None = None, log=print) -> list[dict]:
    """Run every missing combination; returns all result rows (old and new)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "results.jsonl"
    rows = load_results(results_path)
    done = {key_of(r) for r in rows}
    # seeds and goals outermost: an evaluation stopped part way has covered every method and task evenly
    todo = [RunKey(m, t, g, s, budget, samples, profile) for s in seeds for g in goals for t in tasks for m in methods]
    todo = [k for k in todo if k not in done]
    log(f"{len(done)} runs already in {results_path}; {len(todo)} to go")
    with open(results_path, "a") as f:
        if results_path.stat().st_size and not results_path.read_bytes().endswith(b"\n"):
            f.write("\n")  # end a line cut short by a crash, so the next result starts a line of its own

        def record(row):
            f.write(json.dumps(row) + "\n")
            f.flush()
            rows.append(row)
            log(f"  {row['method']:>12s} {row['task']:>8s} goal {row['goal']} seed {row['seed']}: improvement "
                f"{row['normalised_improvement']:.3f} ({row['evaluations']} rollouts, {row['wall_s']:.0f} s)")

        if workers <= 1:
            for k in todo:
                record(run_one(k, arch))
        else:  # separate processes: each owns its own Taichi runtime
            with ProcessPoolExecutor(max_workers=workers) as pool:
                for fut in as_completed([pool.submit(run_one, k, arch) for k in todo]):
                    record(fut.result())
    (out / "table.md").write_text(table(rows))
    return rows


def table(rows: list[dict]) -> str:
    """Markdown: one row per method, one column per task, mean +- std of the normalised improvement."""
    methods = sorted({r["method"] for r in rows})
    tasks = [t for t in PAPER_TASK_ORDER if any(r["task"] == t for r in rows)]
    lines = ["| method | " + " | ".join(t.capitalize() for t in tasks) + " |",
             "|---|" + "---|" * len(tasks)]
    for m in methods:
        cells = []
        for t in tasks:
            v = [r["normalised_improvement"] for r in rows if r["method"] == m and r["task"] == t]
            cells.append(f"{np.mean(v):.3f} ± {np.std(v):.3f} (n={len(v)})" if v else "–")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    budgets = sorted({(r["profile"], r["budget"], r["samples"]) for r in rows})
    lines.append("")
    lines.append("Normalised improvement max(0, (d0 - dT) / d0) of the Sinkhorn metric (p = 1, blur 1e-4), mean ± std "
                 "over goals x seeds; (profile, budget in rollouts, samples): "
                 + ", ".join(f"({p}, {b}, {s or 'default'})" for p, b, s in budgets) + ".")
    return "\n".join(lines) + "\n"
