"""The skills figure: LDM samples next to play data, and a rendered hand motion of one sample.

    python -m dcubed_ros.skills.figure --profile quick --out docs/skills.png

Top: joint angles (change from the start pose) and base translation over the 150 steps of a skill
trajectory, for held-out play-data windows (grey) and unguided LDM samples decoded by the VAE (colour).
Bottom: one sample played on the simulator's kinematic hand rig from the relaxed pose, drawn by the
simulator's renderer every 30 steps.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from ..config import profile as sim_profile
from ..hand import JOINT_NAMES
from .play_data import RELAXED, integrate_joints
from .pretrained import load_skills
from .settings import skills_profile
from .train import load_play_data, split_data

PANEL_JOINTS = [1, 2, 5, 0, 12, 13]


def hand_strip(actions: np.ndarray, frames=(0, 30, 60, 90, 120, 150), size=(220, 220)) -> np.ndarray:
    """Render the kinematic hand following `actions` (T, 22) from the relaxed pose: RGB (h, w * k, 3)."""
    import cv2

    from ..sim.demos import HAND_SCALE, PALM_DOWN
    from ..sim.hand_rig import HandPlacement, HandRig
    from ..sim.render import Camera, render

    act = sim_profile("quick")["action"]
    rig = HandRig(1, [HandPlacement("right", (0.5, 0.35, 0.42), PALM_DOWN, RELAXED)], HAND_SCALE, False, 1,
                  act["joint_delta_rad"], act["base_translation"], act["base_rotation_rad"])
    cam = Camera((0.85, 0.62, 0.12), (0.5, 0.32, 0.5), size=size, fov_deg=42)
    out = []
    for t in range(len(actions) + 1):
        if t in frames:
            R, tr = rig.current_poses()
            img = render(np.zeros((0, 3)), cam, (R[0], tr[0], rig.prim_kind, rig.prim_size), title=f"step {t}")
            out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        if t < len(actions):
            rig.step(actions[t][None])
    return np.concatenate(out, axis=1)


def make_figure(profile: str, out: Path, n: int = 8, seed: int = 0, directory=None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = skills_profile(profile)
    skills = load_skills(profile, directory)
    data = load_play_data(cfg)
    _, held = split_data(cfg, data)
    T = skills.horizon
    delta = sim_profile(profile)["action"]["joint_delta_rad"]
    g = torch.Generator().manual_seed(seed)
    samples = skills.decode(skills.sample(n, generator=g)).numpy()
    rng = np.random.default_rng(seed)
    starts = rng.choice(held.window_starts(T, stride=10), n, replace=False)
    play = held.actions[starts[:, None] + np.arange(T)]
    # start pose of each play window: integrate its episode up to the window
    q_play = []
    for s in starts:
        e = int(np.searchsorted(held.starts, s, side="right") - 1)
        q_play.append(held.joints(e)[s - held.starts[e]:s - held.starts[e] + T + 1])
    q_play = np.array(q_play)
    q_samp = integrate_joints(samples[..., :16], RELAXED, delta)
    base_play = np.cumsum(play[..., 16:19], 1) * sim_profile(profile)["action"]["base_translation"]
    base_samp = np.cumsum(samples[..., 16:19], 1) * sim_profile(profile)["action"]["base_translation"]

    fig = plt.figure(figsize=(15, 9.2))
    gs = fig.add_gridspec(3, 4, height_ratios=[1, 1, 1.25], hspace=0.45, wspace=0.28)
    panels = [(j, JOINT_NAMES[j]) for j in PANEL_JOINTS] + [("base", "base x translation"),
                                                            ("base_y", "base y translation")]
    t = np.arange(T + 1)
    colours = plt.cm.tab10(np.arange(n) % 10)
    for k, (j, name) in enumerate(panels):
        ax = fig.add_subplot(gs[k // 4, k % 4])
        if isinstance(j, int):
            yp, ys = q_play[..., j] - q_play[:, :1, j], q_samp[..., j] - q_samp[:, :1, j]
            ax.set_ylabel("rad from start", fontsize=8)
        else:
            c = 0 if j == "base" else 1
            yp = np.concatenate([np.zeros((n, 1)), base_play[..., c]], 1)
            ys = np.concatenate([np.zeros((n, 1)), base_samp[..., c]], 1)
            ax.set_ylabel("sim units from start", fontsize=8)
        for i in range(n):
            ax.plot(t, yp[i], color="0.6", lw=1.0, label="play data (held out)" if i == 0 else None)
        for i in range(n):
            ax.plot(t, ys[i], color=colours[i], lw=1.2, label="LDM sample" if i == 0 else None)
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
        if k == 0:
            ax.legend(fontsize=7, loc="upper left")
        if k >= 4:
            ax.set_xlabel("env step", fontsize=8)
    ax = fig.add_subplot(gs[2, :])
    k = int(np.argmax(np.abs(np.diff(q_samp, axis=1)).sum((1, 2))))  # the sample that moves its fingers most
    ax.imshow(hand_strip(samples[k]))
    ax.set_axis_off()
    ax.set_title(f"LDM sample {k + 1} on the kinematic LEAP hand (palm down, from the relaxed pose; the base moves "
                 "too)", fontsize=9)
    fig.suptitle(f"Skill trajectories ({profile} profile): {n} unguided LDM samples (200 DDPM steps, decoded by "
                 f"the skill VAE) vs {n} held-out play windows of {T} steps", fontsize=11)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90, bbox_inches="tight")
    plt.close(fig)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m dcubed_ros.skills.figure", description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="quick", choices=["quick", "paper"])
    p.add_argument("--dir", help="checkpoint folder (default: the shipped checkpoints of the profile)")
    p.add_argument("--out", default="docs/skills.png")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    print(f"wrote {make_figure(args.profile, Path(args.out), seed=args.seed, directory=args.dir)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
