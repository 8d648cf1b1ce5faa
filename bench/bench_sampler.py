"""D-Cubed's sampler variants side by side at one budget: the same cells, seeds and skills for each, so the
normalised improvement of each variant is an A/B (rollouts are the unit of the budget).

    .venv/bin/python bench/bench_sampler.py --cells flip:0,folding:0 --budget 30 \
        --variants strided,full,samples100 [--samples 8] [--seeds 0] [--checkpoints DIR] [--out rows.jsonl]

Variants: strided (the old sampler: K jumps between K of the 200 steps), full (all 200 steps, evaluations spread
from step 199, the paper's start), samplesN (all 200 steps, the first evaluation of B clean samples, the best
re-noised to step N), prior (no selection inside the reverse process: the budget's worth of clean LDM samples, the
best returned -- what the guidance adds to plain sampling); a variant may add `-bM` (B = M for it), `-lM` (B = M
for the evaluations after the first, DCubedConfig.later_samples), `-fill` (the rollouts K whole evaluations leave
over go to the first batch) and `-x0` (evaluations at steps > 0 roll out the candidates' predicted clean latents)
and `-iidN` (N of the first batch are iid N(0, I) skill latents, the VAE's prior, instead of LDM samples) and
`-secN` (N of the first batch are samples of --second-ldm, DCubedConfig.first_second_ldm; `-follow` with it: the
refinement carried by the LDM whose sample is the best so far, DCubedConfig.follow_best_prior; `-secrRR` the
rounds R, R, ... draw their whole first batch from --second-ldm, DCubedConfig.second_ldm_rounds) and `-shareP`
(with -fill: the first batch takes at least P% of the budget, K fewer evaluations) and `-cpP` (two-hand tasks: P%
of every batch move both hands by one mirrored skill trajectory, DCubedConfig.coupled_hands) and `-rN` (the budget
split into N rounds, DCubedConfig.restarts) and `-refine` (with -rN: the rounds after the first refine the best so
far, no first batch of their own, DCubedConfig.fresh_rounds false) and `-scr` (with -fill: the first batch
screened on the profile's screening simulator, DCubedConfig.screen; `-scrN` keeps its N best, default 2) and
`-every` (with -scr: every later evaluation screened too, DCubedConfig.screen_every) and `-clipN` (predicted x0
clamped at N normalised units, DCubedConfig.clip_x0; clip0: not clamped), e.g. samples100-b7-fill-x0.
Each prints one JSON line per run (and appends it to --out).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from dcubed_ros import config
from dcubed_ros.optim.dcubed import DCubed, DCubedConfig
from dcubed_ros.optim.problem import Problem
from dcubed_ros.skills.pretrained import load_second_ldm, load_skills


def variant(name: str, samples: int) -> dict:
    """DCubedConfig settings of a variant name (see the module doc)."""
    base, *extras = name.split("-")
    if base == "strided":
        out = {"schedule": "strided"}
    elif base == "full":
        out = {}
    elif base == "prior":
        out = {"start": "samples"}
    elif base.startswith("samples"):
        out = {"start": "samples", "restart_step": int(base[len("samples"):] or 100)}
    else:
        raise ValueError(f"unknown variant {name!r} (strided, full, samplesN or prior, then -bM, -fill)")
    out["samples"] = samples
    for extra in extras:
        if extra == "fill":
            out["fill_budget"] = True
        elif extra == "x0":
            out["score"] = "x0"
        elif extra.startswith("share") and extra[5:].isdigit():
            out["first_share"] = int(extra[5:]) / 100
        elif extra.startswith("iid") and extra[3:].isdigit():
            out["first_iid"] = int(extra[3:])
        elif extra.startswith("secr") and extra[4:].isdigit():
            out["second_ldm_rounds"] = tuple(int(c) for c in extra[4:])
        elif extra.startswith("sec") and extra[3:].isdigit():
            out["first_second_ldm"] = int(extra[3:])
        elif extra == "follow":
            out["follow_best_prior"] = True
        elif extra.startswith("cp") and extra[2:].isdigit():
            out["coupled_hands"] = int(extra[2:]) / 100
        elif extra.startswith("scr") and (extra[3:].isdigit() or not extra[3:]):
            out["screen"] = True
            if extra[3:]:
                out["screen_keep"] = int(extra[3:])
        elif extra == "every":
            out["screen_every"] = True
        elif extra == "refine":
            out["fresh_rounds"] = False
        elif extra.startswith("r") and extra[1:].isdigit():
            out["restarts"] = int(extra[1:])
        elif extra.startswith("clip") and extra[4:].isdigit():
            out["clip_x0"] = float(extra[4:]) or None  # clip0: predicted x0 not clamped
        elif extra.startswith("b") and extra[1:].isdigit():
            out["samples"] = int(extra[1:])
        elif extra.startswith("l") and extra[1:].isdigit():
            out["later_samples"] = int(extra[1:])
        else:
            raise ValueError(f"unknown variant option {extra!r} in {name!r} (bM, lM, fill, shareP, x0, iidN, secN, "
                             "secrRR, follow, cpP, rN, refine, scrN, every or clipN)")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cells", default="flip:0,folding:0", help="task:goal,... (default: flip:0,folding:0)")
    ap.add_argument("--budget", type=int, default=30)
    ap.add_argument("--variants", default="strided,full,samples100")
    ap.add_argument("--samples", type=int, default=8, help="B (default: 8)")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--checkpoints", help="folder of vae.pt and ldm.pt (default: the shipped quick skills)")
    ap.add_argument("--second-ldm", help="an LDM over the same VAE's latents that -secN variants draw from")
    ap.add_argument("--out", help="append every row to this JSON-lines file too")
    args = ap.parse_args()
    torch.set_num_threads(1)
    skills = load_skills("quick", args.checkpoints)
    second = load_second_ldm(args.second_ldm, skills) if args.second_ldm else None
    screen_cost = float(config.profile("quick")["optim"]["screen_rollout_cost"])
    configs = {name: DCubedConfig(**variant(name, args.samples), screen_cost=screen_cost).fit_budget(args.budget)
               for name in args.variants.split(",")}
    for name, cfg in configs.items():
        if name.split("-")[0] == "prior":  # one evaluation: the whole budget as clean samples
            cfg.eval_steps, cfg.first_samples = 1, max(args.budget, cfg.samples)
    n_envs = max(max(c.samples + 1, c.first_batch()) for c in configs.values())  # B and a mean in one batch
    for cell in args.cells.split(","):
        task, goal = cell.split(":")
        prob = Problem(task, int(goal), "quick", n_envs=n_envs, arch="cpu")  # smaller batches step fewer envs
        n_screen = max(c.screen_envs() for c in configs.values())
        screen = Problem(task, int(goal), "quick", n_envs=n_screen, arch="cpu", screen=True) if n_screen else None
        for seed in [int(s) for s in args.seeds.split(",")]:
            for name, cfg in configs.items():
                cfg.seed = seed
                start = time.perf_counter()
                res = DCubed(skills, prob, None, cfg, screen_problem=screen, second_ldm=second).run()
                final = prob.rollout(res.actions[None])[0]
                row = {"task": task, "goal": int(goal), "seed": seed, "variant": name, "B": cfg.samples,
                       "first_batch": cfg.first_batch(), "screened": cfg.screen_samples if cfg.screening() else 0,
                       "K": cfg.eval_steps, "budget": args.budget, "rollouts": res.evaluations,
                       "improvement": float(prob.improvement(final)), "in_loop_cost": res.cost,
                       "first_batch_best": res.history[0].batch_best, "wall_s": time.perf_counter() - start,
                       "checkpoints": args.checkpoints or "shipped", "second_ldm": args.second_ldm}
                print(json.dumps(row), flush=True)
                if args.out:
                    with open(args.out, "a") as f:
                        f.write(json.dumps(row) + "\n")
        prob.close()
        if screen is not None:
            screen.close()


if __name__ == "__main__":
    main()
