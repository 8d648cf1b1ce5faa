"""Do the skills move like the play data? Held-out play windows, their VAE reconstructions and unguided LDM
samples, side by side in the numbers a planner feels: how large the latents are, how fast the joints and the
wrist move, and how far the wrist gets in 150 steps.

Every skill-based planner draws from the LDM, so an LDM whose samples move the wrist half as far as the play
data it was trained on (what the brisk play's LDM did, docs/skills.md) caps how far any plan reaches.

    python -m dcubed_ros.skills.fidelity [--checkpoints DIR] [--data FILE] [--samples 256]   # a Markdown table
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from .pretrained import load_skills
from .settings import skills_profile
from .train import load_play_data, split_data, trajectory_latents


def motion_stats(actions: np.ndarray) -> dict:
    """Motion of skill trajectories (B, T, 22): mean |a| of the joints and of the wrist's translation, and the
    wrist's net translation over the T steps per axis (action units), its median and 90th percentile."""
    net = np.abs(actions[:, :, 16:19].sum(1))
    return {"joint_abs": float(np.abs(actions[:, :, :16]).mean()),
            "wrist_abs": float(np.abs(actions[:, :, 16:19]).mean()),
            "travel_p50": float(np.median(net)), "travel_p90": float(np.percentile(net, 90))}


@torch.no_grad()
def fidelity(skills, data, profile: str = "quick", samples: int = 256, seed: int = 0) -> dict:
    """{"play", "reconstruction", "ldm"}: motion_stats plus latent RMS (normalised units) of the held-out play
    windows (every 150-step window at a stride of one skill), the VAE's reconstruction of them and `samples`
    unguided LDM samples (200 ancestral steps, x0 clipped at 3 as the planners do)."""
    cfg = skills_profile(profile)
    _, held = split_data(cfg, data)
    n_tok, H = cfg["trajectory_steps"] // cfg["skill_horizon"], cfg["skill_horizon"]
    z_play = skills.ldm.normalise(trajectory_latents(skills.vae, held, n_tok, stride=H)[0])
    play = held.windows(n_tok * H, stride=H)
    recon = skills.decode(z_play).numpy()
    z_ldm = skills.sample(samples, torch.Generator().manual_seed(seed), clip=3.0)
    ldm = skills.decode(z_ldm).numpy()
    rms = lambda z: float(z.pow(2).mean().sqrt())
    return {"play": {"latent_rms": rms(z_play), **motion_stats(play)},
            "reconstruction": {"latent_rms": rms(z_play), **motion_stats(recon)},
            "ldm": {"latent_rms": rms(z_ldm), **motion_stats(ldm)}}


def table(result: dict) -> str:
    rows = ["| | latent RMS | joint mean abs a | wrist mean abs a | wrist net travel p50 / p90 (action units) |",
            "|---|---|---|---|---|"]
    for name, s in result.items():
        rows.append(f"| {name} | {s['latent_rms']:.2f} | {s['joint_abs']:.3f} | {s['wrist_abs']:.3f} | "
                    f"{s['travel_p50']:.1f} / {s['travel_p90']:.1f} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoints", help="folder of vae.pt and ldm.pt (default: the shipped quick ones)")
    p.add_argument("--data", help="play .npz whose held-out episodes to compare with (default: the shipped file; "
                                  "give the one the checkpoints were trained on)")
    p.add_argument("--samples", type=int, default=256, help="unguided LDM samples (default: 256)")
    p.add_argument("--profile", default="quick", choices=["quick", "paper"])
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    skills = load_skills(args.profile, args.checkpoints)
    data = load_play_data(skills_profile(args.profile), [args.data] if args.data else None)
    print(table(fidelity(skills, data, args.profile, args.samples)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
