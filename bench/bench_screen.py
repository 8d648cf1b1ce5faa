"""The screening simulator against the quick one: what a screening rollout costs, and whether it ranks
candidates as the real rollouts do (D-Cubed's `screen`: the first batch is screened there, its two best
rolled out for real).

    .venv/bin/python bench/bench_screen.py [--tasks folding,bun] [--samples 16] [--out rows.jsonl]

Per task: `--samples` clean LDM samples (half of them with coupled hands on the two-hand tasks, as the
profile's D-Cubed draws them) and the task's demonstrations, rolled out in one batch on each simulator,
scored against each of the three goals by the in-loop cost. Prints, per goal, the Spearman correlation of the
two simulators' costs (of the samples, and of samples and demonstrations together) and where the quick
simulator's best sample ranks on the screening one (0 = first); and the ratio of the batch's wall time on the
screening simulator to the quick one's (what profiles.yaml charges, optim.screen_rollout_cost).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from scipy.stats import spearmanr

from dcubed_ros.optim.cost import ShapeCost
from dcubed_ros.optim.latents import coupled_indices, latents_to_actions, mirrors_second_hand
from dcubed_ros.optim.problem import Problem
from dcubed_ros.sim.goals import load_goal
from dcubed_ros.sim.tasks import get_task
from dcubed_ros.skills.pretrained import load_skills

TASKS = ("folding", "rope", "bun", "dumpling", "wrap", "flip")


def candidates(task: str, n: int, skills, seed: int) -> np.ndarray:
    """n clean LDM samples as the task's actions (half coupled on a two-hand task), then its demonstrations."""
    spec = get_task(task)
    gen = torch.Generator().manual_seed(seed)
    z = torch.stack([skills.sample(n, generator=gen, clip=3.0) for _ in range(spec.n_hands)], dim=1)
    mirror = mirrors_second_hand(0.5, spec.n_hands, spec.fixed_base)
    if mirror:
        idx = coupled_indices(n, 0.5)
        z[idx, 1] = z[idx, 0]
    demos = [np.asarray(d(), dtype=np.float64)[None] for d in spec.demos]
    return np.concatenate([latents_to_actions(skills, z, spec.fixed_base, mirror)] + demos)


def timed_costs(task: str, actions: np.ndarray, screen: bool) -> tuple[np.ndarray, float]:
    """In-loop costs (goals, candidates) of the actions on one simulator, and the batch's rollout time."""
    prob = Problem(task, 0, "quick", n_envs=len(actions), arch="cpu", screen=screen)
    try:
        prob.rollout(actions[:1, :5])  # compile the kernels outside the timing
        start = time.perf_counter()
        final = prob.rollout(actions)
        seconds = time.perf_counter() - start
        costs = [ShapeCost(load_goal(task, g, "quick"), prob.sim.N, "quick") for g in range(3)]
        return np.stack([c.in_loop(final) for c in costs]), seconds
    finally:
        prob.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--samples", type=int, default=16, help="LDM samples per task (default: 16)")
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--out", help="append every row to this JSON-lines file too")
    args = ap.parse_args()
    skills = load_skills("quick")
    n = args.samples
    for task in args.tasks.split(","):
        actions = candidates(task, n, skills, args.seed)
        fine, t_fine = timed_costs(task, actions, screen=False)
        coarse, t_coarse = timed_costs(task, actions, screen=True)
        row = {"task": task, "candidates": len(actions), "samples": n, "quick_s": t_fine, "screen_s": t_coarse,
               "time_ratio": t_coarse / t_fine, "goals": []}
        for g in range(3):
            best = int(np.argmin(fine[g, :n]))
            row["goals"].append({
                "goal": g, "spearman_samples": float(spearmanr(fine[g, :n], coarse[g, :n])[0]),
                "spearman_all": float(spearmanr(fine[g], coarse[g])[0]),
                "best_rank_on_screen": int(np.argsort(np.argsort(coarse[g, :n], kind="stable"))[best]),
                "cost_spread": float(np.ptp(fine[g, :n]))})
        print(f"{task}: {len(actions)} candidates, quick {t_fine:.1f} s, screening {t_coarse:.1f} s, "
              f"ratio {row['time_ratio']:.3f}")
        for r in row["goals"]:
            print(f"  goal {r['goal']}: Spearman {r['spearman_samples']:.2f} (with demos {r['spearman_all']:.2f}), "
                  f"quick's best sample is screening's #{r['best_rank_on_screen']}", flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
