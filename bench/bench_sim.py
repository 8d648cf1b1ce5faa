"""Simulator throughput: particle-substeps per second for B = 1, 8, 32 on the fold scene with one hand.

Prints, in one run: per profile (quick and paper particle counts and grids) and batch size, the time per
env step and particle-substeps/s with the hand colliding with the dough, and the batch speed-up of one B=8
rollout over eight B=1 rollouts. Figures, not pass/fail.

    .venv/bin/python bench/bench_sim.py [--arch cpu|cuda] [--profiles quick,paper] [--batches 1,8,32]
    .venv/bin/python bench/bench_sim.py --compare c314d64 [--rounds 3] [--profiles quick --batches 8]

`--compare REV` times the simulator of commit REV (checked out in a temporary git worktree) and this tree's
alternately, each run in a fresh process (ABBA order over the rounds), and prints the ratio of the medians:
this machine's absolute timings drift from minute to minute, a ratio measured side by side does not.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from dcubed_ros import config
from dcubed_ros.sim import Simulator
from dcubed_ros.sim.demos import fold_disc_actions, fold_disc_scene
from side_by_side import alternated, old_tree, tree_env  # bench/, beside this script


def timed_rollout(sim: Simulator, actions: np.ndarray, warmup: int) -> float:
    """Seconds per env step, after `warmup` steps (which include Taichi's compilation)."""
    sim.reset()
    sim.rollout(actions[:, :warmup])
    start = time.perf_counter()
    sim.rollout(actions[:, warmup:])
    sim.particles()  # forces completion on asynchronous backends
    return (time.perf_counter() - start) / (actions.shape[1] - warmup)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arch", default="auto")
    ap.add_argument("--profiles", default="quick,paper")
    ap.add_argument("--batches", default="1,8,32")
    ap.add_argument("--steps", type=int, default=0, help="timed env steps per run (default: by profile)")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    ap.add_argument("--compare", metavar="REV", help="time commit REV's simulator against this tree's, alternately")
    ap.add_argument("--rounds", type=int, default=3, help="with --compare: runs of each tree (default 3)")
    args = ap.parse_args()
    if args.compare:
        return compare(args)
    batches = [int(b) for b in args.batches.split(",")]
    results = []
    for profile in args.profiles.split(","):
        cfg = config.profile(profile)["sim"]
        n = int(cfg["particles"])
        steps = args.steps or (6 if profile == "quick" else 2)
        # the fold scene's dough lies on the hand from the start, so contact is immediate: the warm-up only
        # has to cover Taichi's compilation
        warmup = 6 if profile == "quick" else 2
        scene = fold_disc_scene(n)
        per_step = {}
        for B in batches:
            sim = Simulator(scene, n_envs=B, profile=profile, arch=args.arch)
            actions = np.broadcast_to(fold_disc_actions(150, sim.action_dim)[None, 20:20 + warmup + steps],
                                      (B, warmup + steps, sim.action_dim))
            sec = timed_rollout(sim, np.ascontiguousarray(actions), warmup)
            per_step[B] = sec
            rate = B * n * sim.substeps / sec
            row = dict(profile=profile, arch=sim.arch, B=B, particles=n, grid=sim.n_grid, substeps=sim.substeps,
                       s_per_env_step=sec, env_steps_per_s=B / sec, particle_substeps_per_s=rate)
            results.append(row)
            print(f"{profile:5s} {sim.arch:4s} B={B:3d}  N={n:6d}  grid={sim.n_grid}^3  substeps={sim.substeps}: "
                  f"{sec * 1e3:8.1f} ms per env step (all B)  {B / sec:7.1f} env-steps/s  "
                  f"{rate / 1e6:7.2f} M particle-substeps/s", flush=True)
            sim.close()
        if 1 in per_step and 8 in per_step:
            speedup = 8 * per_step[1] / per_step[8]
            results.append(dict(profile=profile, batch_speedup_B8_vs_8xB1=speedup))
            print(f"{profile:5s} batch speed-up: one B=8 rollout is {speedup:.2f}x faster than eight B=1 rollouts")
    print(f"machine: {platform.processor() or platform.machine()}, {platform.python_version()}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


def run_tree(tree: Path, args, out: Path) -> list[dict]:
    """bench_sim.py of `tree` in a fresh process importing that tree's package and config; its JSON rows."""
    cmd = [sys.executable, str(tree / "bench" / "bench_sim.py"), "--arch", args.arch, "--profiles", args.profiles,
           "--batches", args.batches, "--json", str(out)] + (["--steps", str(args.steps)] if args.steps else [])
    subprocess.run(cmd, env=tree_env(tree), check=True, stdout=subprocess.DEVNULL)
    return [r for r in json.loads(out.read_text()) if "B" in r]


def compare(args):
    times: dict[tuple, dict[str, list[float]]] = {}
    with old_tree(args.compare) as (rev, old):
        for r, label, tree in alternated(old, args.rounds):
            for row in run_tree(tree, args, old.parent / "rows.json"):
                cell = times.setdefault((row["profile"], row["B"]), {"old": [], "new": []})
                cell[label].append(row["s_per_env_step"])
                cell.setdefault(label + "_row", row)
            print(f"round {r + 1}/{args.rounds}: {label} ({rev if label == 'old' else 'this tree'}) done", flush=True)
    print(f"\n{rev} (old) against this tree (new), medians of {args.rounds} alternated runs each:")
    print("| profile | B | substeps old / new | ms per env step old | new | speed-up | "
          "M particle-substeps/s old | new |")
    print("|---|---|---|---|---|---|---|---|")
    for (profile, B), cell in times.items():
        o, n = statistics.median(cell["old"]), statistics.median(cell["new"])
        ro, rn = cell["old_row"], cell["new_row"]
        rate = lambda row, sec: B * row["particles"] * row["substeps"] / sec / 1e6  # noqa: E731
        print(f"| {profile} | {B} | {ro['substeps']} / {rn['substeps']} | {o * 1e3:.1f} | {n * 1e3:.1f} | "
              f"{o / n:.2f}x | {rate(ro, o):.2f} | {rate(rn, n):.2f} |")


if __name__ == "__main__":
    main()
