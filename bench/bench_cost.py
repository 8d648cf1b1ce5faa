"""Cost evaluation time beside rollout time, and the gap between the in-loop cost and the paper metric.

For B = 8 candidates of one task (default folding, goal 0): the rollout time of the batch, the in-loop
cost's time (fixed point subset, coarse blur) and the paper metric's time (all particles, blur 1e-4), and
how well the in-loop cost ranks the candidates like the metric does (Spearman rank correlation) with
their mean relative difference. Candidates are the task's demonstrations plus noise, so they differ.

    .venv/bin/python bench/bench_cost.py [--task folding] [--profile quick] [--arch cpu]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from dcubed_ros.optim.problem import Problem
from dcubed_ros.sim import goals


def spearman(a, b) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="folding")
    ap.add_argument("--goal", type=int, default=0)
    ap.add_argument("--profile", default="quick")
    ap.add_argument("--arch", default="auto")
    ap.add_argument("-B", type=int, default=8)
    args = ap.parse_args()
    prob = Problem(args.task, args.goal, args.profile, n_envs=args.B, arch=args.arch)
    demos = goals.load(args.task, args.profile)["actions"]
    rng = np.random.default_rng(0)
    actions = demos[rng.integers(0, len(demos), args.B)] + rng.normal(0, 0.5, (args.B,) + demos.shape[1:])
    actions = np.clip(actions, -1, 1)
    prob.rollout(actions[:, :5])  # compile
    t0 = time.perf_counter()
    final = prob.rollout(actions)
    t_roll = time.perf_counter() - t0
    t0 = time.perf_counter()
    loop = prob.cost.in_loop(final)
    t_loop = time.perf_counter() - t0
    t0 = time.perf_counter()
    metric = prob.cost.metric(final)
    t_metric = time.perf_counter() - t0
    n, k = prob.sim.N, len(prob.cost.particle_subset)
    print(f"task {args.task} goal {args.goal}, profile {args.profile} ({prob.sim.arch}), B = {args.B}, "
          f"{n} particles, horizon {actions.shape[1]}")
    print(f"  rollout of the batch            {t_roll:8.2f} s")
    print(f"  in-loop cost ({k} points, blur {prob.cost.loop_blur:g})  {t_loop:8.2f} s  "
          f"({100 * t_loop / (t_roll + t_loop):.1f}% of an evaluation)")
    print(f"  paper metric ({n} points, blur {prob.cost.metric_blur:g}) {t_metric:8.2f} s")
    rel = np.abs(loop - metric) / np.maximum(metric, 1e-12)
    print(f"  gap: Spearman rank correlation {spearman(loop, metric):.3f}, mean |in-loop - metric| / metric "
          f"{rel.mean():.3f}")
    print("  metric  ", np.round(metric, 4))
    print("  in-loop ", np.round(loop, 4))
    prob.close()


if __name__ == "__main__":
    main()
