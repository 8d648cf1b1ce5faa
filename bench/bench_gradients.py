"""Cost of a gradient through the simulator: forward and backward time per env step of the differentiable
simulator, beside the batched forward simulator, on a benchmark task. Figures, not pass/fail.

Prints, in one run and per batch size: seconds per env step of the batched simulator's forward pass, of
the differentiable simulator's forward pass (which keeps a checkpoint per env step) and of its backward
pass (which re-simulates each env step from its checkpoint, then runs the gradient kernels), and the
ratio (forward + backward) / batched forward -- how many plain rollouts one gradient rollout costs.

    .venv/bin/python bench/bench_gradients.py [--task folding] [--batches 1,4] [--steps 10] [--arch cpu]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from dcubed_ros.sim.differentiable import make_differentiable_simulator
from dcubed_ros.sim.tasks import make_simulator


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="folding")
    ap.add_argument("--profile", default="quick")
    ap.add_argument("--batches", default="1,4")
    ap.add_argument("--steps", type=int, default=10, help="timed env steps (default: 10)")
    ap.add_argument("--arch", default="cpu")
    args = ap.parse_args()
    print(f"task {args.task}, profile {args.profile}, {args.steps} env steps, arch {args.arch}")
    print(f"{'B':>3} {'batched fwd':>12} {'diff fwd':>10} {'diff bwd':>10} {'(fwd+bwd)/batched':>18}  (s per env step)")
    for B in [int(b) for b in args.batches.split(",")]:
        sim = make_simulator(args.task, args.profile, n_envs=B, arch=args.arch)
        dsim = make_differentiable_simulator(args.task, args.profile, n_envs=B, arch=args.arch)
        a = np.random.default_rng(0).uniform(-1, 1, (B, args.steps, sim.action_dim))
        sim.rollout(a[:, :2])  # compile
        sim.reset()
        start = time.perf_counter()
        sim.rollout(a)
        t_sim = (time.perf_counter() - start) / args.steps
        at = torch.tensor(a[:, :2], requires_grad=True)
        dsim.final_particles(at).sum().backward()  # compile
        at = torch.tensor(a, requires_grad=True)
        start = time.perf_counter()
        x = dsim.final_particles(at)
        t_fwd = (time.perf_counter() - start) / args.steps
        start = time.perf_counter()
        x.sum().backward()
        t_bwd = (time.perf_counter() - start) / args.steps
        print(f"{B:>3} {t_sim:>12.3f} {t_fwd:>10.3f} {t_bwd:>10.3f} {(t_fwd + t_bwd) / t_sim:>18.1f}")
        sim.close()
        dsim.close()


if __name__ == "__main__":
    main()
