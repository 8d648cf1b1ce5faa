"""The results sheet: per task, the start, the goal, D-Cubed's final shape and the best baseline's, side by side
in one image a person can judge at a glance (docs/eval/sheet.png).

    dcubed eval --sheet --out docs/eval [--budget 90]

Which runs: at the budget (default: the largest in the results), for each task the baseline with the highest mean
normalised improvement over the (goal, seed) runs it shares with D-Cubed; the picture is of the shared run where
D-Cubed scored its median, so it is neither its best nor its worst and both final shapes aim at the same goal.
Each final shape is the run's saved plan (plans/*.npy beside results.jsonl) rolled out once more; its tile says
the improvement the evaluation recorded and the one of this rollout (they agree but for float noise).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .evaluate import PAPER_TASK_ORDER

NOT_COMPARED = ("hold_still",)  # the table's floor: no motion, not a method to beat


def pick_runs(rows: list[dict], budget: int | None = None) -> dict[str, dict]:
    """{task: {"dcubed": row, "baseline": row, "baseline_mean": m, "dcubed_mean": m, "n": shared runs}} for every
    task with D-Cubed and at least one baseline run on a shared (goal, seed) with a saved plan."""
    rows = [r for r in rows if r.get("plan_file")]
    if budget is None:
        budget = max((r["budget"] for r in rows), default=None)
    rows = [r for r in rows if r["budget"] == budget]
    picks = {}
    for task in PAPER_TASK_ORDER:
        cells = {}
        for r in rows:
            if r["task"] == task and r["method"] not in NOT_COMPARED:
                cells.setdefault(r["method"], {})[(r["goal"], r["seed"])] = r
        ours = cells.pop("dcubed", {})
        best = None
        for method, theirs in cells.items():
            if method.startswith("dcubed"):  # its ablations are not baselines
                continue
            shared = sorted(set(ours) & set(theirs))
            if not shared:
                continue
            mean = float(np.mean([theirs[c]["normalised_improvement"] for c in shared]))
            if best is None or mean > best[0]:
                best = (mean, method, shared, theirs)
        if best is None:
            continue
        mean, method, shared, theirs = best
        scores = [ours[c]["normalised_improvement"] for c in shared]
        median_cell = shared[int(np.argsort(scores)[(len(scores) - 1) // 2])]
        picks[task] = {"dcubed": ours[median_cell], "baseline": theirs[median_cell], "baseline_mean": mean,
                       "dcubed_mean": float(np.mean(scores)), "n": len(shared), "budget": budget}
    return picks


def final_shapes(task: str, goal: int, profile: str, actions: list[np.ndarray], arch: str | None = "cpu"):
    """Roll the plans out side by side; returns their final particles and normalised improvements."""
    from .problem import Problem

    prob = Problem(task, goal, profile, n_envs=len(actions), arch=arch)
    try:
        final = prob.rollout(np.stack([np.asarray(a, dtype=np.float64) for a in actions]))
        return final, [float(prob.improvement(f)) for f in final]
    finally:
        prob.close()


def write_sheet(rows: list[dict], out_dir, budget: int | None = None, tile=(240, 200), arch: str | None = "cpu",
                log=print) -> Path | None:
    """Draw sheet.png (and sheet.md, the runs it shows) into out_dir from the rows whose plans were saved there;
    None when no task has both a D-Cubed run and a baseline run of the same goal and seed."""
    import cv2

    from ..sim.goals import load_goal
    from ..sim.render import VIEWS, Camera, render
    from ..sim.tasks import build_scene, get_task

    out_dir = Path(out_dir)
    picks = pick_runs(rows, budget)
    if not picks:
        return None
    cam = Camera(*VIEWS["front"], size=tile, fov_deg=44.0)
    lines = []
    for task, pick in picks.items():
        ours, theirs = pick["dcubed"], pick["baseline"]
        profile, goal = ours["profile"], ours["goal"]
        plans = [np.load(out_dir / r["plan_file"]) for r in (ours, theirs)]
        final, rolled = final_shapes(task, goal, profile, plans, arch)
        start = build_scene(get_task(task), profile).particles
        tiles = [(start, f"{task}: start"), (load_goal(task, goal, profile), f"goal {goal} (seed {ours['seed']})")]
        for r, f, imp in zip((ours, theirs), final, rolled):
            tiles.append((f, f"{r['method']} {r['normalised_improvement']:.2f}"))
            log(f"  {task}: {r['method']} goal {goal} seed {r['seed']}: recorded {r['normalised_improvement']:.3f}, "
                f"rolled out again {imp:.3f}")
        lines.append(np.concatenate([render(c, cam, None, particle_radius=0.007, title=t) for c, t in tiles], axis=1))
    sheet = np.concatenate(lines, axis=0)
    path = out_dir / "sheet.png"
    cv2.imwrite(str(path), sheet)
    budget = next(iter(picks.values()))["budget"]
    (out_dir / "sheet.md").write_text(f"Results sheet (`sheet.png`), budget {budget} rollouts: per task the start, "
                                      f"the goal, D-Cubed's final shape and the best baseline's (highest mean over "
                                      f"the runs it shares with D-Cubed), on the run where D-Cubed scored its "
                                      f"median.\n\n" + sheet_markdown(picks))
    return path


def sheet_markdown(picks: dict[str, dict]) -> str:
    """The runs the sheet shows, and the means they stand for."""
    out = ["| task | run shown (goal, seed) | D-Cubed | best baseline | D-Cubed mean | baseline mean | shared runs |",
           "|---|---|---|---|---|---|---|"]
    for task, p in picks.items():
        d, b = p["dcubed"], p["baseline"]
        out.append(f"| {task} | {d['goal']}, {d['seed']} | {d['normalised_improvement']:.3f} | {b['method']} "
                   f"{b['normalised_improvement']:.3f} | {p['dcubed_mean']:.3f} | {p['baseline_mean']:.3f} | {p['n']} |")
    return "\n".join(out) + "\n"
