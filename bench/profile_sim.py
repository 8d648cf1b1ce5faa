"""Where a rollout's time goes: Taichi's kernel profiler over B = 8 rollouts of the fold scene and each task.

For every scene: wall time per env step, the share of it inside each Taichi kernel (launch counts, mean and
total ms), and the rest (Python, the hands' forward kinematics in numpy, copies to the fields). Figures,
not pass/fail.

    .venv/bin/python bench/profile_sim.py [--tasks fold,folding,wrap,flip,bun,dumpling,rope] [--steps 20]

Another commit's simulator: check it out (`git worktree add /tmp/old REV`) and run this script with
PYTHONPATH=/tmp/old DCUBED_CONFIG_DIR=/tmp/old/config.
"""
from __future__ import annotations

import argparse
import re
import time

import numpy as np
import taichi as ti

_init = ti.init
ti.init = lambda *a, **kw: _init(*a, **{**kw, "kernel_profiler": True})  # however the simulator starts Taichi

from dcubed_ros.sim import Simulator  # noqa: E402
from dcubed_ros.sim.demos import fold_disc_actions, fold_disc_scene  # noqa: E402
from dcubed_ros.sim.tasks import TASKS, make_simulator  # noqa: E402


def scene_and_actions(name: str, profile: str, B: int):
    """A B-env simulator of `name` ('fold' is bench_sim's scene) and its first demonstration's actions."""
    if name == "fold":
        from dcubed_ros import config

        sim = Simulator(fold_disc_scene(int(config.profile(profile)["sim"]["particles"])), n_envs=B, profile=profile)
        actions = fold_disc_actions(150, sim.action_dim)
    else:
        sim = make_simulator(name, profile, n_envs=B)
        actions = TASKS[name].demos[0]()
    return sim, np.ascontiguousarray(np.broadcast_to(actions[None], (B,) + actions.shape))


def profile_scene(name: str, profile: str, B: int, start: int, steps: int) -> dict:
    sim, actions = scene_and_actions(name, profile, B)
    sim.rollout(actions[:, :start])  # compile, and bring the hand into contact
    ti.profiler.clear_kernel_profiler_info()
    t0 = time.perf_counter()
    sim.rollout(actions[:, start:start + steps])
    wall = (time.perf_counter() - t0) / steps
    kernels = {}
    # Taichi 1.7.4 has no public accessor for the per-kernel statistics, only print_kernel_profiler_info()
    from taichi.profiler.kernel_profiler import get_default_kernel_profiler

    prof = get_default_kernel_profiler()
    prof._update_records()
    prof._count_statistics()
    for rec in prof._statistical_results.values():
        short = re.sub(r"_c\d+_\d+$", "", rec.name)  # Taichi's kernel names end in _c<id>_<n>
        k = kernels.setdefault(short, [0, 0.0])
        k[0] += rec.counter
        k[1] += rec.total_time  # ms
    sim.close()
    return dict(name=name, B=B, N=sim.N, substeps=sim.substeps, wall_ms=wall * 1e3,
                kernels={k: (c / steps, t / steps) for k, (c, t) in kernels.items()})


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default="fold," + ",".join(TASKS))
    ap.add_argument("--profile", default="quick")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--start", type=int, default=20, help="env steps before the timed ones (compilation, contact)")
    ap.add_argument("--steps", type=int, default=10, help="timed env steps")
    args = ap.parse_args()
    for name in args.tasks.split(","):
        r = profile_scene(name, args.profile, args.batch, args.start, args.steps)
        in_kernels = sum(t for _, t in r["kernels"].values())
        print(f"\n{name}: B={r['B']} N={r['N']} substeps={r['substeps']}: {r['wall_ms']:.1f} ms per env step, "
              f"{in_kernels / r['wall_ms']:.0%} in kernels")
        for k, (count, ms) in sorted(r["kernels"].items(), key=lambda kv: -kv[1][1]):
            print(f"  {k:40s} {count:6.1f} launches/step  {ms:8.2f} ms/step  {ms / r['wall_ms']:6.1%}")
        other = r["wall_ms"] - in_kernels
        print(f"  {'(outside kernels)':40s} {'':21s} {other:8.2f} ms/step  {other / r['wall_ms']:6.1%}")


if __name__ == "__main__":
    main()
