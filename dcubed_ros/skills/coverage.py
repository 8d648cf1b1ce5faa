"""Do the skills cover the tasks? Each task demonstration, encoded by the skill VAE and decoded again, rolled
out: the share of the demonstration's own normalised improvement its reconstruction reaches.

The play data is task-agnostic (it never contains the demonstrations), so this measures whether what the VAE
learned from play can express the motions the tasks need -- every skill-based planner is capped by it.

    python -m dcubed_ros.skills.coverage --tasks folding,flip [--checkpoints DIR]   # prints a Markdown table
    python -m dcubed_ros.skills.coverage --vae runs/skills/quick/vae.pt            # a VAE before its LDM exists

Reconstruction is the VAE's alone (the LDM only normalises the latents, which encoding and decoding undo), so a
VAE is measured before an LDM is trained on its latents.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from ..hand import NUM_JOINTS
from ..optim.cost import ShapeCost, normalised_improvement
from ..sim import goals as goal_store
from ..sim.tasks import TASKS, get_task, make_simulator
from . import checkpoint as ckpt
from .pretrained import load_skills, load_vae
from .vae import SkillVAE


def reconstruct(vae: SkillVAE, actions: np.ndarray, n_hands: int, fixed_base: bool) -> np.ndarray:
    """Task actions (B, T, hands * A) -> the VAE's reconstruction in the same contract (each hand's 22-number
    actions encoded to 15 skill latents and decoded; a fixed-base task's 16 joints padded with zero base)."""
    B, T, _ = actions.shape
    per = actions.reshape(B, T, n_hands, -1).transpose(0, 2, 1, 3).reshape(B * n_hands, T, -1)
    if fixed_base:
        per = np.concatenate([per, np.zeros(per.shape[:2] + (6,))], axis=-1)
    with torch.no_grad():
        rec = vae.decode_trajectory(vae.encode_trajectory(torch.as_tensor(per, dtype=torch.float32))).numpy()
    if fixed_base:
        rec = rec[..., :NUM_JOINTS]
    return rec.reshape(B, n_hands, T, -1).transpose(0, 2, 1, 3).reshape(B, T, -1).astype(np.float64)


def task_coverage(task: str, vae: SkillVAE, profile: str = "quick", arch: str | None = "cpu", demos=None) -> list[dict]:
    """For each demonstration (default all five): its improvement, its reconstruction's, their ratio and the
    reconstruction's action MSE."""
    spec = get_task(task)
    data = goal_store.load(task, profile)
    n = len(data["actions"])
    idx = list(range(n)) if demos is None else [int(d) for d in demos]
    if not idx or any(not 0 <= d < n for d in idx):
        raise ValueError(f"{task} has demonstrations 0..{n - 1}; asked for {idx}")
    demo = data["actions"][idx].astype(np.float64)
    rec = reconstruct(vae, demo, spec.n_hands, spec.fixed_base)
    sim = make_simulator(task, profile, n_envs=2 * len(idx), arch=arch)
    try:
        final = sim.rollout(np.concatenate([demo, rec]))
    finally:
        sim.close()
    rows = []
    for j, g in enumerate(idx):
        cost = ShapeCost(data["goals"][g], final.shape[1], profile)
        d0 = float(data["meta"]["d0"][g])
        ours, theirs = (float(normalised_improvement(d0, cost.metric(final[k]))) for k in (len(idx) + j, j))
        rows.append({"task": task, "demo": g, "demo_improvement": theirs, "reconstruction_improvement": ours,
                     "share": ours / max(theirs, 1e-9), "action_mse": float(np.mean((rec[j] - demo[j]) ** 2))})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="all", help="comma-separated tasks (default: all six)")
    p.add_argument("--checkpoints", help="folder of vae.pt and ldm.pt (default: the shipped quick ones)")
    p.add_argument("--vae", help="a vae.pt to measure on its own (instead of --checkpoints)")
    p.add_argument("--demos", help="comma-separated demonstration indices (default: all five)")
    p.add_argument("--profile", default="quick", choices=["quick", "paper"])
    args = p.parse_args(argv)
    try:
        demos = None if args.demos is None else [int(d) for d in args.demos.split(",")]
    except ValueError:
        p.error(f"--demos takes comma-separated indices, e.g. 0,3; got {args.demos!r}")
    if args.vae and args.checkpoints:
        p.error("--vae and --checkpoints: give one")
    try:
        vae = load_vae(args.vae, args.profile) if args.vae else load_skills(args.profile, args.checkpoints).vae
    except ckpt.CheckpointError as e:
        print(f"coverage: {e}", file=sys.stderr)
        return 2
    tasks = list(TASKS) if args.tasks == "all" else args.tasks.split(",")
    print("| task | demo | demo improvement | reconstruction | share | action MSE |\n|---|---|---|---|---|---|")
    for task in tasks:
        try:
            rows = task_coverage(task, vae, args.profile, demos=demos)
        except ValueError as e:  # an unknown task, or demonstrations it does not have
            print(f"coverage: {e}", file=sys.stderr)
            return 2
        for r in rows:
            print(f"| {task} | {r['demo']} | {r['demo_improvement']:.3f} | {r['reconstruction_improvement']:.3f} | "
                  f"{r['share']:.2f} | {r['action_mse']:.4f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
