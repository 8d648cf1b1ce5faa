"""Rounds for the baselines: a budget of several run budgets spent as independent runs, the best one returned.

D-Cubed spends a budget of 60 or more in rounds of 30 (DCubedConfig.run_budget, measured in docs/eval/README.md,
eighth part). Its rounds pool: each one draws a fresh first batch and then refines the lowest-cost latents of
all rounds so far, which is part of its sampler. A baseline gets the same split of its budget, with the
method-agnostic form of a round: the baseline's own algorithm unchanged, run on budget // rounds rollouts from
a seed of its own, and the lowest in-loop cost of all rounds returned. Round 0 is the run of the cell's seed
at that smaller budget; round r > 0 takes the seed D-Cubed's round r takes (round_seed).

A config takes part through a `run_budget` field (0: one run, as before); rounds_of() says how many it makes.
With SecondPriorRounds' fields, the rounds it names run with a second LDM's skills instead (D-Cubed's
second_ldm_rounds, given the baselines that read the LDM alike).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from ..dcubed import Result, restarts_for, round_seed


@dataclass
class SecondPriorRounds:
    """A baseline config's rounds (0-based) that run with a second LDM's skills -- the same VAE, the second LDM's
    prior and normalised units -- and that LDM's checkpoint in the skills' folder (planning.second_ldm_of)."""

    second_ldm_rounds: tuple = ()
    second_ldm: str = ""

    def uses_second_ldm(self) -> bool:
        return bool(self.second_ldm_rounds)


def rounds_of(cfg) -> int:
    """How many rounds a baseline's config spends its budget in (1 without a run_budget)."""
    run_budget = int(getattr(cfg, "run_budget", 0) or 0)
    if run_budget < 0:
        raise ValueError(f"{type(cfg).__name__}: run_budget must be 0 (one run) or a budget of rollouts, not {run_budget}")
    return restarts_for(cfg.budget, run_budget) if run_budget else 1


def run_in_rounds(make, cfg, progress=None, should_stop=None, second_skills=None) -> Result:
    """Run `make(cfg).run(...)` in rounds_of(cfg) rounds and return the best; the cfg's second_ldm_rounds are
    `make(cfg, second_skills).run(...)`. The records go on through the rounds as one run's would: steps and
    rollouts counted from the start, the best cost the best of all rounds so far, total_steps that of all
    rounds; `should_stop()` ends the run after the current iteration."""
    n, second_rounds = rounds_of(cfg), tuple(getattr(cfg, "second_ldm_rounds", ()))
    if second_rounds and second_skills is None:
        raise ValueError(f"{type(cfg).__name__}: second_ldm_rounds run with a second LDM's skills; none was given")

    def made(c, r):
        return make(c, second_skills) if r in second_rounds else make(c)

    if n == 1:
        return made(cfg, 0).run(progress, should_stop)
    start, history = time.perf_counter(), []
    best: Result | None = None
    spent, gradient_rollouts, cancelled = 0.0, 0, False
    for r in range(n):
        if r and should_stop is not None and should_stop():
            cancelled = True
            break
        steps_before, best_cost = len(history), (np.inf if best is None else best.cost)
        improvement = max((h.improvement for h in history), default=0.0)

        def on_record(rec, steps_before=steps_before, best_cost=best_cost, improvement=improvement, spent=spent):
            rec = replace(rec, step=steps_before + rec.step, evaluations=spent + rec.evaluations,
                          best_cost=min(best_cost, rec.best_cost), elapsed_s=time.perf_counter() - start,
                          total_steps=rec.total_steps * n, improvement=max(improvement, rec.improvement))
            history.append(rec)
            if progress is not None:
                progress(rec)

        res = made(replace(cfg, budget=cfg.budget // n, seed=round_seed(cfg.seed, r), run_budget=0), r).run(
            on_record, should_stop)
        spent += res.evaluations
        gradient_rollouts += res.gradient_rollouts
        if best is None or res.cost < best.cost:
            best = res
        if res.cancelled:
            cancelled = True
            break
    return Result(best.actions, best.cost, spent, history, cancelled, gradient_rollouts, best.gradient_cost)
