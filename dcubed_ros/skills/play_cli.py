"""`dcubed play`: make the play dataset file, or say what one holds.

    dcubed play generate --out dcubed_ros/data/play/play.npz     # the synthetic generator, settings of skills.yaml
    dcubed play info [FILE]                                      # steps, episodes, sha256, provenance, action stats

The shipped file is data (training reads it, the checkpoints record its hash). Regenerating it runs float
maths through numpy, whose SIMD kernels are chosen per CPU at run time, so the last bits -- and the hash --
may differ from one machine to another; the motion is the same.
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from .play_data import ACTIVE_STYLES, PlayData, generate
from .settings import shipped_play_path, skills_profile


def describe(data: PlayData) -> dict:
    """What a person checks in a play dataset: size, hash, provenance and how far and fast it moves."""
    a = np.abs(data.actions)
    windows = data.windows(150, 50)
    travel = np.abs(windows[:, :, 16:19].sum(1)).max(1) if len(windows) else np.zeros(1)
    return {"steps": data.n_steps, "episodes": data.n_episodes, "sha256": data.hash(), "info": data.info,
            "joint_abs_action_p50_p99": np.percentile(a[:, :16], [50, 99]).round(3).tolist(),
            "base_abs_action_p99": float(np.percentile(a[:, 16:], 99).round(3)),
            "base_travel_150_steps_p50_max": np.percentile(travel, [50, 100]).round(2).tolist()}


def run_args(args) -> int:
    cfg = skills_profile(args.profile)
    if args.action == "generate":
        d = cfg["data"]
        data = generate(steps=args.steps or d["steps"], seed=d["seed"] if args.seed is None else args.seed,
                        episode_steps=args.episode_steps or d["episode_steps"], profile=args.profile,
                        brisk_fraction=d["brisk_fraction"] if args.brisk is None else args.brisk,
                        brisk_style=args.brisk_style or d.get("brisk_style", "brisk"))
        path = data.save(args.out)
        print(f"wrote {path}")
    else:
        data = PlayData.load(args.file or shipped_play_path(cfg))
    print(json.dumps(describe(data), indent=1))
    return 0


def add_arguments(p: argparse.ArgumentParser):
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    g = sub.add_parser("generate", help="run the synthetic play generator and write a dataset file",
                       description="Run the synthetic play generator (dcubed_ros/skills/play_data.py) with the "
                                   "settings of config/skills.yaml unless overridden. The bits (and the hash) may "
                                   "differ from machine to machine: numpy picks its SIMD kernels per CPU.")
    g.add_argument("--out", required=True, help="the .npz to write (the shipped one: dcubed_ros/data/play/play.npz)")
    g.add_argument("--steps", type=int, default=0, help="env steps (default: skills.yaml data.steps)")
    g.add_argument("--seed", type=int, default=None, help="seed (default: skills.yaml data.seed)")
    g.add_argument("--episode-steps", type=int, default=0, help="episode length (default: skills.yaml)")
    g.add_argument("--brisk", type=float, default=None, metavar="FRACTION",
                   help="share of brisk episodes: the wrist sweeps the whole workspace and the fingers close and "
                        "open at up to the action limit (play_data.BRISK; the others: CALM); default: skills.yaml "
                        "data.brisk_fraction")
    g.add_argument("--brisk-style", default=None, choices=list(ACTIVE_STYLES),
                   help="how those episodes move: brisk (fingers and wrist fast), reach (the brisk wrist, calm "
                        "fingers: play_data.REACH) or command (controls held at steady values, as with a gamepad: "
                        "play_data.COMMAND); default: skills.yaml data.brisk_style")
    i = sub.add_parser("info", help="steps, episodes, sha256, provenance and motion statistics of a dataset")
    i.add_argument("file", nargs="?", help="a play .npz (default: the shipped one)")
    for q in (g, i):
        q.add_argument("--profile", default="quick", choices=["quick", "paper"],
                       help="skills profile whose settings apply (default: quick)")
