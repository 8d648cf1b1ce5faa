"""A whole plan's time, as `dcubed plan` and every evaluation run pay it: process start, imports, the
simulator's build and kernel compile, the optimisation's rollouts and the scoring. Figures, not pass/fail.

    .venv/bin/python bench/bench_plan.py --method dcubed --task folding --goal 0 --budget 25 [--seed 0]
    .venv/bin/python bench/bench_plan.py --compare 62e4e19 --rounds 2 --method dcubed --budget 25

`--compare REV` runs REV's planner and this tree's alternately, each in a fresh process (bench/side_by_side.py),
and prints the medians, their ratio and each tree's improvement: where both trees plan the same way (e.g. a
budget that K whole evaluations spend exactly, so fill_budget adds nothing) the improvements must agree.
Run it with the threads an evaluation worker has (DCUBED_CPU_THREADS=1) or a user's (unset).
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from side_by_side import alternated, old_tree, tree_env  # bench/, beside this script

START = time.perf_counter()


def plan_once(args) -> dict:
    from dcubed_ros.optim.planning import PlanRequest, make_plan

    imported = time.perf_counter()
    plan = make_plan(PlanRequest(args.task, args.goal, args.method, "quick", args.seed, args.budget, "cpu"))
    return {"method": args.method, "task": args.task, "goal": args.goal, "budget": args.budget,
            "improvement": plan.improvement, "evaluations": plan.evaluations, "plan_s": plan.elapsed_s,
            "process_s": time.perf_counter() - START, "import_s": imported - START}


def compare(args):
    rows = {"old": [], "new": []}
    with old_tree(args.compare) as (rev, old):
        for r, label, tree in alternated(old, args.rounds):
            # the old tree may predate this script: run this script, importing that tree's package
            cmd = [sys.executable, str(Path(__file__).resolve()), "--method", args.method, "--task", args.task,
                   "--goal", str(args.goal), "--budget", str(args.budget), "--seed", str(args.seed)]
            out = subprocess.run(cmd, env=tree_env(tree), check=True, capture_output=True, text=True).stdout
            rows[label].append(json.loads(out.strip().splitlines()[-1]))
            row = rows[label][-1]
            print(f"round {r + 1}/{args.rounds}: {label} ({rev if label == 'old' else 'this tree'}) "
                  f"{row['process_s']:.1f} s, improvement {row['improvement']:.4f}", flush=True)
    print(f"\n{rev} (old) against this tree (new): {args.method} on {args.task} goal {args.goal}, budget "
          f"{args.budget}, medians of {args.rounds} alternated runs each")
    print("| | old | new | old / new |\n|---|---|---|---|")
    for name in ("process_s", "plan_s"):
        o, n = (statistics.median(r[name] for r in rows[k]) for k in ("old", "new"))
        print(f"| {name} | {o:.1f} | {n:.1f} | {o / n:.2f}x |")
    scores = {k: " / ".join(f"{r['improvement']:.4f}" for r in rows[k]) for k in rows}
    print(f"| improvement | {scores['old']} | {scores['new']} | |")
    print(f"| rollouts | {rows['old'][0]['evaluations']} | {rows['new'][0]['evaluations']} | |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--method", default="dcubed")
    ap.add_argument("--task", default="folding")
    ap.add_argument("--goal", type=int, default=0)
    ap.add_argument("--budget", type=int, default=25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compare", metavar="REV", help="time commit REV's planner against this tree's, alternately")
    ap.add_argument("--rounds", type=int, default=2, help="with --compare: runs of each tree (default 2)")
    args = ap.parse_args()
    if args.compare:
        return compare(args)
    print(json.dumps(plan_once(args)), flush=True)


if __name__ == "__main__":
    main()
