"""Do the skills cover the tasks? Each task demonstration, encoded by the skill VAE and decoded again, rolled
out: the share of the demonstration's own normalised improvement its reconstruction reaches.

The play data is task-agnostic (it never contains the demonstrations), so this measures whether what the VAE
learned from play can express the motions the tasks need -- every skill-based planner is capped by it.

    python -m dcubed_ros.skills.coverage --tasks folding,flip [--checkpoints DIR]   # prints a Markdown table
    python -m dcubed_ros.skills.coverage --vae runs/skills/quick/vae.pt            # a VAE before its LDM exists
    python -m dcubed_ros.skills.coverage --tasks wrap --invert 2000                 # ... and the decoder's best

Reconstruction is the VAE's alone (the LDM only normalises the latents, which encoding and decoding undo), so a
VAE is measured before an LDM is trained on its latents.

`--invert STEPS` also rolls out the decoder's best reconstruction: latents fitted by Adam to the whole
demonstration's actions, starting from the encoder's means. A planner searches latents, not encoder outputs, so
this separates the two ways a VAE can cap it: an encoder that maps a demonstration to the wrong latents (the
fitted ones then do much better) or a decoder whose outputs cannot hold the motion at all (they do not).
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


def _per_hand(actions: np.ndarray, n_hands: int, fixed_base: bool) -> np.ndarray:
    """(B, T, hands * A) task actions -> (B * hands, T, 22) one-hand trajectories (a fixed base padded with zeros)."""
    B, T, _ = actions.shape
    per = actions.reshape(B, T, n_hands, -1).transpose(0, 2, 1, 3).reshape(B * n_hands, T, -1)
    return np.concatenate([per, np.zeros(per.shape[:2] + (6,))], axis=-1) if fixed_base else per


def _task_actions(per: np.ndarray, B: int, n_hands: int, fixed_base: bool) -> np.ndarray:
    """The inverse of `_per_hand`."""
    if fixed_base:
        per = per[..., :NUM_JOINTS]
    T = per.shape[1]
    return per.reshape(B, n_hands, T, -1).transpose(0, 2, 1, 3).reshape(B, T, -1).astype(np.float64)


def reconstruct(vae: SkillVAE, actions: np.ndarray, n_hands: int, fixed_base: bool) -> np.ndarray:
    """Task actions (B, T, hands * A) -> the VAE's reconstruction in the same contract (each hand's 22-number
    actions encoded to 15 skill latents and decoded; a fixed-base task's 16 joints padded with zero base)."""
    per = torch.as_tensor(_per_hand(actions, n_hands, fixed_base), dtype=torch.float32)
    with torch.no_grad():
        rec = vae.decode_trajectory(vae.encode_trajectory(per)).numpy()
    return _task_actions(rec, actions.shape[0], n_hands, fixed_base)


def invert(vae: SkillVAE, actions: np.ndarray, n_hands: int, fixed_base: bool, steps: int = 2000,
           lr: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The decoder's best reconstruction of task actions (B, T, hands * A): each hand's 15 latents fitted by Adam
    to the squared error of its whole trajectory (a fixed base's joints only), from the encoder's means. Returns
    (actions in the same contract, the fitted and the encoder's latent RMS per demonstration); the lowest-error
    latents seen are kept, so the fit is never worse than the encoder's."""
    B = actions.shape[0]
    target = torch.as_tensor(_per_hand(actions, n_hands, fixed_base), dtype=torch.float32)
    cols = slice(0, NUM_JOINTS) if fixed_base else slice(None)
    with torch.no_grad():
        z = vae.encode_trajectory(target)
    encoder_z = z.clone()
    z = z.clone().requires_grad_(True)
    best_z, best_err = z.detach().clone(), torch.full((len(target),), float("inf"))
    opt = torch.optim.Adam([z], lr=lr)
    frozen = [q.requires_grad for q in vae.parameters()]
    for q in vae.parameters():  # gradients for the latents only
        q.requires_grad_(False)
    try:
        for _ in range(steps + 1):
            with torch.enable_grad():
                err = ((vae.decode_trajectory(z) - target)[..., cols] ** 2).sum(dim=(1, 2))
            better = err.detach() < best_err
            best_err = torch.where(better, err.detach(), best_err)
            best_z[better] = z.detach()[better]
            opt.zero_grad()
            err.sum().backward()
            opt.step()
    finally:
        for q, f in zip(vae.parameters(), frozen):
            q.requires_grad_(f)
    with torch.no_grad():
        rec = vae.decode_trajectory(best_z).numpy()

    def rms(latents):
        return latents.pow(2).mean(dim=(1, 2)).sqrt().reshape(B, n_hands).mean(dim=1).numpy()
    return _task_actions(rec, B, n_hands, fixed_base), rms(best_z), rms(encoder_z)


def task_coverage(task: str, vae: SkillVAE, profile: str = "quick", arch: str | None = "cpu", demos=None,
                  invert_steps: int = 0) -> list[dict]:
    """For each demonstration (default all five): its improvement, its reconstruction's, their ratio and the
    reconstruction's action MSE; with `invert_steps`, the same of the decoder's best reconstruction (`invert`)."""
    spec = get_task(task)
    data = goal_store.load(task, profile)
    n = len(data["actions"])
    idx = list(range(n)) if demos is None else [int(d) for d in demos]
    if not idx or any(not 0 <= d < n for d in idx):
        raise ValueError(f"{task} has demonstrations 0..{n - 1}; asked for {idx}")
    demo = data["actions"][idx].astype(np.float64)
    rolled = [demo, reconstruct(vae, demo, spec.n_hands, spec.fixed_base)]
    if invert_steps:
        fitted, rms, encoder_rms = invert(vae, demo, spec.n_hands, spec.fixed_base, invert_steps)
        rolled.append(fitted)
    per_set = len(idx)  # rolled out set by set: the demonstrations, then each reconstruction of them
    sim = make_simulator(task, profile, n_envs=len(rolled) * per_set, arch=arch)
    try:
        final = sim.rollout(np.concatenate(rolled))
    finally:
        sim.close()
    rows = []
    for j, g in enumerate(idx):
        cost = ShapeCost(data["goals"][g], final.shape[1], profile)
        d0 = float(data["meta"]["d0"][g])
        theirs, ours, *best = (float(normalised_improvement(d0, cost.metric(final[k * per_set + j])))
                               for k in range(len(rolled)))
        row = {"task": task, "demo": g, "demo_improvement": theirs, "reconstruction_improvement": ours,
               "share": ours / max(theirs, 1e-9), "action_mse": float(np.mean((rolled[1][j] - demo[j]) ** 2))}
        if invert_steps:
            row.update({"fitted_improvement": best[0], "fitted_share": best[0] / max(theirs, 1e-9),
                        "fitted_mse": float(np.mean((rolled[2][j] - demo[j]) ** 2)), "fitted_rms": float(rms[j]),
                        "encoder_rms": float(encoder_rms[j])})
        rows.append(row)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="all", help="comma-separated tasks (default: all six)")
    p.add_argument("--checkpoints", help="folder of vae.pt and ldm.pt (default: the shipped quick ones)")
    p.add_argument("--vae", help="a vae.pt to measure on its own (instead of --checkpoints)")
    p.add_argument("--demos", help="comma-separated demonstration indices (default: all five)")
    p.add_argument("--profile", default="quick", choices=["quick", "paper"])
    p.add_argument("--invert", type=int, default=0, metavar="STEPS",
                   help="also roll out the decoder's best reconstruction: latents fitted by this many Adam steps "
                        "to each demonstration's actions (docs/skills.md used 2000; default 0: off)")
    args = p.parse_args(argv)
    if args.invert < 0:
        p.error(f"--invert takes a number of steps >= 0, got {args.invert}")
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
    head = "| task | demo | demo improvement | reconstruction | share | action MSE |"
    if args.invert:
        head += " decoder's best: share | action MSE | latent RMS, fitted / encoder's |"
    print(head + "\n" + "|---" * (head.count("|") - 1) + "|")
    for task in tasks:
        try:
            rows = task_coverage(task, vae, args.profile, demos=demos, invert_steps=args.invert)
        except ValueError as e:  # an unknown task, or demonstrations it does not have
            print(f"coverage: {e}", file=sys.stderr)
            return 2
        for r in rows:
            line = (f"| {task} | {r['demo']} | {r['demo_improvement']:.3f} | {r['reconstruction_improvement']:.3f} | "
                    f"{r['share']:.2f} | {r['action_mse']:.4f} |")
            if args.invert:
                line += (f" {r['fitted_share']:.2f} | {r['fitted_mse']:.4f} | {r['fitted_rms']:.2f} / "
                         f"{r['encoder_rms']:.2f} |")
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
