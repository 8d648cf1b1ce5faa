"""Does this tree's simulator still make the shipped goals? Every task's five demonstrations, rolled out now,
scored against the goal files in dcubed_ros/data/goals (made by whatever simulator made them).

For each demonstration: the normalised improvement of its rollout against its own shipped goal (1 = it lands
on the goal, what a simulator that made the file gives up to float16 storage), and d0 of a goal made now
against the shipped d0. A change of the physics (substeps, contact) that keeps these within a few % keeps the
goals and the evaluation figures measured on them meaningful. Any NaN on the way is an error. Figures, not
pass/fail.

    .venv/bin/python bench/check_goals.py [--tasks folding,flip] [--profile quick] [--save]

`--save` then writes the goals made now over the shipped ones (as `dcubed goals` does, without the sheet).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from dcubed_ros.optim.cost import ShapeCost, normalised_improvement
from dcubed_ros.sim import goals
from dcubed_ros.sim.tasks import TASKS, build_scene, get_task


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--profile", default="quick")
    ap.add_argument("--save", action="store_true", help="write the goals made now over the shipped files")
    args = ap.parse_args()
    print("| task | substeps shipped / now | improvement of each demo against its shipped goal | "
          "d0 now / shipped (worst) | rollout s |")
    print("|---|---|---|---|---|")
    for name in args.tasks.split(","):
        shipped = goals.load(name, args.profile)
        start = build_scene(get_task(name), args.profile).particles
        t0 = time.perf_counter()
        fresh = goals.generate(name, args.profile, arch="cpu")  # raises FloatingPointError on a NaN
        sec = time.perf_counter() - t0
        imp, ratio, d0s = [], [], []
        for goal_old, final_now, d0_old in zip(shipped["goals"], fresh["goals"], shipped["meta"]["d0"]):
            cost = ShapeCost(goal_old, len(start), args.profile)
            imp.append(float(normalised_improvement(d0_old, cost.metric(final_now))))
            d0_now = float(ShapeCost(final_now, len(start), args.profile).metric(start))
            ratio.append(d0_now / d0_old)
            d0s.append(d0_now)
        if args.save:
            goals.save(name, args.profile, fresh, d0s)
        worst = max(ratio, key=lambda r: abs(r - 1.0))
        print(f"| {name} | {shipped['meta']['substeps']} / {fresh['substeps']} | "
              f"{', '.join(f'{v:.3f}' for v in imp)} | {worst:.3f} | {sec:.0f} |", flush=True)


if __name__ == "__main__":
    main()
