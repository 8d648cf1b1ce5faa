"""D-Cubed: gradient-free guided sampling -- the cross-entropy method inside the LDM's reverse process.

Algorithm 1 of the paper, over normalised skill latents (one 15-latent trajectory per hand):

    z^b ~ N(0, I), b = 1..B;  C_best = inf
    for each reverse step i = N-1 .. 0:
        if i is an evaluation step:
            z_best  = the lowest-cost z^b (B rollouts, decoded by the VAE, one batched simulation)
            mu_i    = mu_theta(z_best, i)                 the LDM's posterior mean
            if cost(mu_i) < C_best: mu_best, C_best = mu_i, cost(mu_i)     (1 more rollout)
            z^b ~ N(mu_i, Sigma_i)                        (the paper: N(mu_best, Sigma_i); see below)
        else:                                             the LDM's own one-step posteriors carry
            z^b ~ N(mu_theta(z^b, i), Sigma_i)            the samples down
    return the lowest-cost trajectory evaluated

The reverse process always runs through all N trained steps (DESIGN.md, "Sampler"); the budget decides at
how many of them (K) candidates are rolled out and selected. With K = N and B + 1 rollouts per step this is
the paper's Algorithm 1 but for the centre. The deviations, each measured and each switchable but the first:

* the next samples follow this step's best candidate, N(mu_i, Sigma_i). The paper's N(mu_best, Sigma_i)
  falls back, when mu_i is worse, to the mean of an earlier evaluation: with every step evaluated that is the
  step before, but with K of 200 it is a latent of a much noisier step put at step i - 1 with far too little
  noise, and the LDM collapses it (decoded mean |a| 0.008 against 0.097 for its own samples at K = 3).
* the last evaluation, at step 0, rolls out the B candidates' clean latents mu_theta(z^b, 0) (the reverse
  process's output), so the best of them is its own mean: it costs B, not B + 1.
* `start: samples` -- the first evaluation is of B clean LDM samples (the whole reverse process without
  selection); the best is re-noised to `restart_step` and the K - 1 other evaluations spread from there to 0.
  At high noise a selection carries almost nothing over (the posterior's weight on z_best at i = 199 is
  2e-4), so the paper's first evaluations, of nearly pure noise, buy little at a CPU's budget.
* `fill_budget` (with start: samples) -- the rollouts a budget leaves over after K whole evaluations of B
  (at 30 with B = 8: K = 3 spends 25) go to the first batch (13 clean samples), so D-Cubed spends the
  budget the baselines spend. With `first_share` the first batch takes at least that share of the budget
  and K shrinks to fit the rest: at 30 rollouts a third changes nothing (13 is already more), at 90 it gives
  37 + 6 evaluations where the plain fill gives 10 + 10 (measured worse: off).

* `first_iid` (with start: samples) -- that many of the first batch's candidates are iid N(0, I) skill
  latents, the VAE's prior (skill-MPPI's samples), instead of the LDM's: motions the LDM prior rarely makes
  (Bun's squeezes) get a chance in the first evaluation (measured: off, docs/eval/README.md).
* `first_second_ldm` (with start: samples; needs a `second_ldm`) -- that many of the first batch's candidates
  (the last ones before the iid ones) are samples of a second LDM over the same VAE's latents, trained on other
  play (command play: held, vigorous commands), instead of the LDM's: the first evaluation draws from both
  priors, and everything after it refines with the LDM, so the tasks its calm prior suits keep most of it.
  With `follow_best_prior` the refinement is carried by the LDM whose sample is the best so far instead: the
  two LDMs are one mixture prior, and a sample's later steps stay with the component it was drawn from.
  With `second_ldm_in_rounds` all of this applies only where the budget runs in rounds: a run of one round
  has one refinement, which goes to whichever sample won the first batch. (Measured with an LDM of command
  play, 10 of each round's 31 screened candidates with follow_best_prior: at 90 on all 36 cells Rope +0.124,
  the other tasks level; at 30 Rope 0.289 -> 0.250. On in the quick profile for budgets in rounds:
  docs/eval/README.md, nineteenth to twenty-second parts.)
* `second_ldm_rounds` (with rounds; needs a `second_ldm`) -- those rounds are the second LDM's own: their whole
  first batch is its samples, their refinement re-noises the round's own best and is carried by the second LDM,
  and that best joins the pool when the round ends; the other rounds go on as without (with follow_best_prior,
  carried by the LDM of the pool's best). A second LDM's round that refined the pool's best instead never took
  over at 90 (its first batch alone does not beat a refined best); its own round keeps the Dumpling the calm
  LDM refines and gains on Rope, but loses Bun, whose squeeze the calm LDM finds only in its third round's
  refinement (measured with the command LDM: off, docs/eval/README.md, twenty-first part).

* `screen` (with start: samples; on in the quick profile, measured on all 36 cells at 30 and at 90:
  docs/eval/README.md, fourteenth and fifteenth parts) -- the first batch's clean samples are rolled out on the
  profile's screening simulator (a coarser grid, fewer particles: Problem(screen=True)), charged screen_cost
  each, and only the screen_keep best of them are rolled out for real, as the first evaluation. At 30 rollouts
  the 13 real ones become 2 real and 31 screened: the rare sample that squeezes a stiff dough is drawn more
  often, and a first look ranks samples well enough for that (bench/bench_screen.py).

* `screen_every` (with screen; on in the quick profile, measured on all 36 cells at 30 and at 90:
  docs/eval/README.md, sixteenth part) -- every later evaluation is
  screened as the first batch is: it draws as many candidates as its B real rollouts pay for when screen_keep
  of them stay real (B = 8, screen_keep 2, 0.35 a screening rollout: 17 candidates, charged 7.95), rolls them
  all out on the screening simulator and the screen_keep best of them for real; the real costs select. So
  each selection is the best of 17 first looks, not of 8 exact ones, and what is kept as the best evaluated
  is still a real rollout.

* `later_samples` (off: B) -- the B of every evaluation after the first. Fewer candidates each (with
  screen_every: 5 real rollouts' worth, 8 screened, where B = 8 pays for 17) buy more evaluations of the same
  first batch: at 30 four where there are three. Measured at 30 with the first batch held: a deeper, narrower
  refinement loses (Dumpling -0.077, Folding -0.034, Bun -0.010; docs/eval/README.md, twenty-fifth part).

* `score: x0` (off by default; measured in docs/eval/README.md) -- an evaluation at a step i > 0 rolls out
  each candidate's clean prediction x0(z_i) (and the mean's) instead of the noisy latents themselves: the
  selection then compares the trajectories the samples are heading for, and every rollout is a plan that
  can be returned.

* `coupled_hands` (two-hand tasks; off by default, measured in docs/eval/README.md) -- that share of every
  batch's candidates move both hands by one skill trajectory, the second hand's mirrored across the plane
  x = const the tasks place the hands symmetrically about (latents_to_actions, mirror_second); the other
  candidates keep a trajectory per hand, read in the same mirrored frame. A squeeze from both sides (Bun,
  Dumpling) is then one sample's motion, where independent hands need two samples that happen to agree.

* `restarts` / `run_budget` (measured in docs/eval/README.md) -- the budget is split into that many
  rounds (run_budget: as many of at least that budget as fit), each as long as the run budget / restarts
  makes. Every round draws a first batch of its own (round 0 exactly the one that run draws, the others from
  derived seeds, stream_seed), but what it re-noises and refines (start: samples) is the lowest-cost latents
  evaluated so far, of any round: a round whose first batch finds nothing better refines an earlier round's
  best again, with new noise. So the rounds are not independent runs: they pool their first batches and
  keep refining the best of the pool. The lowest-cost trajectory of all is returned. One long run at a
  CPU's budget keeps refining near its first batch's best (at 90 rollouts, K = 10 evaluations 11 steps
  apart leave the samples little room); rounds add fresh candidates between the refinements.
* `fresh_rounds: false` (with start: samples and rounds) -- the rounds after the first draw no first batch:
  each only re-noises the best latents so far to restart_step and refines them (K - 1 evaluations), and the
  rollouts this saves make more of them, what is left over going to the first round's first batch (90 in
  rounds of 30: 22 + 17, then three refinements of 17, where fresh rounds spend 3 x (13 + 17)). Over the
  36 rows at 90 with fresh rounds, their later first batches lowered the cost 7 times in 72, the
  refinements of those rounds 49 times; yet on Dumpling at 90 it measured -0.022 [-0.077, +0.036] against
  fresh rounds, a lower cost on 2 of 6 cells (docs/eval/README.md, tenth part): off.

`schedule: strided` keeps the old sampler for the ablation: K Gaussian jumps between K of the N steps (DDPM
respacing), which at small K collapses the LDM's samples towards the mean (latent RMS 0.27 at K = 3 against
0.84 for all 200 steps).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..skills.pretrained import ReframedLDM
from .latents import coupled_indices, latents_to_actions, latents_to_actions_torch, mirrors_second_hand

SCHEDULES = ("full", "strided")
# random streams of a run besides its own (seed): the first batch's extra samples, its prior samples, restart r
EXTRA_STREAM, IID_STREAM, RESTART_STREAM = 1, 2, 3
SECOND_LDM_STREAM = 0  # the rounds take RESTART_STREAM and up
STARTS = ("noise", "samples")
SCORES = ("noisy", "x0")


def restarts_for(budget: int, run_budget: int) -> int:
    """How many rounds of at least run_budget rollouts a budget makes (at least one): DCubedConfig.run_budget."""
    return max(1, int(budget) // int(run_budget))


def screens_paid_by(rollouts: float, keep: int, cost: float) -> int:
    """Candidates a batch of `rollouts` plain rollouts can screen when `keep` of them are then rolled out for
    real and each screening rollout is charged `cost` (D-Cubed's screen_every, the baselines' screen)."""
    return int((rollouts - keep) / cost + 1e-9)


def round_seed(seed: int, r: int) -> int:
    """The seed of round r of a run of `seed` (DCubedConfig.restarts, and the baselines' rounds): its own for
    round 0, then a derived stream for each later round."""
    return int(seed) if r == 0 else stream_seed(seed, RESTART_STREAM + r - 1)


def stream_seed(seed: int, stream: int) -> int:
    """The seed of one of a run's other random streams. torch's CPU generator keeps only a seed's low 32 bits,
    so seed + 2^32 (what this used to be) gave the run's own stream again: derived seeds must differ there."""
    return int(np.random.SeedSequence([seed, stream]).generate_state(1)[0])


@dataclass
class DCubedConfig:
    samples: int = 8  # B: candidates per evaluation
    eval_steps: int = 10  # K: reverse steps at which the B candidates are rolled out and selected
    schedule: str = "full"  # full: all N steps, K evaluated; strided: K jumps (the old sampler, for the ablation)
    start: str = "noise"  # noise: evaluations spread from N-1 to 0 (the paper); samples: see the module doc
    restart_step: int = 100  # start: samples -- the diffusion step the best first sample is re-noised to
    # what an evaluation at a step i > 0 rolls out: each candidate's latents as they are (noisy: the paper) or
    # the LDM's prediction of their clean latents, x0(z_i) (a clean trajectory near where the sample is going)
    score: str = "noisy"
    first_samples: int = 0  # start: samples -- candidates of the first evaluation; 0 = B
    # start: samples -- of the first evaluation's candidates, this many (the last ones) are iid N(0, I) skill
    # latents, the VAE's prior in normalised units (what skill-MPPI samples), instead of LDM samples
    first_iid: int = 0
    # start: samples -- of the first evaluation's candidates, this many (the last ones before the iid ones) are
    # samples of the second LDM (DCubed's second_ldm: the same VAE, other play), in the LDM's normalised units
    first_second_ldm: int = 0
    # start: samples, with rounds -- the rounds (0-based) that are the second LDM's own: their whole first batch
    # is its samples and they refine their own best (not the pool's), which joins the pool when the round ends
    second_ldm_rounds: tuple = ()
    # the second LDM's checkpoint for plans (`dcubed plan`, the planner node, `dcubed eval`): a file in the skills'
    # folder (or a path); what first_second_ldm and second_ldm_rounds draw from
    second_ldm: str = ""
    # with first_second_ldm -- each round's evaluations after its first are carried by the LDM that drew the lowest-
    # cost latents so far (the second LDM's, or the LDM's), not always by the LDM
    follow_best_prior: bool = False
    # first_second_ldm and second_ldm_rounds only where the budget runs in rounds (restarts > 1): a run of one
    # round draws from the LDM alone (its one refinement goes to whichever sample won the first batch, and at 30 a
    # command sample that wins it took Rope from 0.289 to 0.250: docs/eval/README.md, twenty-second part)
    second_ldm_in_rounds: bool = False
    fill_budget: bool = False  # fit_budget gives the first evaluation what K evaluations of B leave over
    # fill_budget -- the first evaluation's least share of a budget (fit_budget); K evaluations of B take what is
    # left, and what they leave goes to the first batch too. 0: K as many as fit, the first batch what remains
    first_share: float = 0.0
    default_budget: int = 0  # rollouts of a request that names none; 0 = what eval_steps evaluations take
    clip_x0: float | None = 3.0  # clamp predicted clean latents (normalised units)
    seed: int = 0
    # Algorithm 1 returns decode(mu_best); a candidate sample evaluated on the way can be better (its cost is
    # known, it is a rolled-out trajectory), so by default the lowest-cost trajectory evaluated is returned.
    # False = exactly the paper's return value.
    return_best_evaluated: bool = True
    # False: mu_best is always the latest predicted mean, whatever its cost (no selection); with B = 1 the
    # sampler is then plain ancestral sampling of the LDM for any K (a test checks it sample for sample).
    select: bool = True
    # The ablation "with extra gradient guidance" (dcubed_grad): in the last `guide_fraction` of the
    # evaluation steps the centre of the next samples is mu_best - guidance_scale * d cost / d mu_best, through
    # the decoder and the differentiable simulator (one gradient rollout per guided step). 0 = off (the paper).
    guidance_scale: float = 0.0
    guide_fraction: float = 0.5
    gradient_cost: float = 1.0  # plain rollouts a guided step's gradient rollout is charged (optim.gradient_rollout_cost)
    # Two-hand tasks: this share of every batch's candidates move both hands by one skill trajectory, the second
    # hand's mirrored (see the module doc); the others keep a trajectory per hand. 0 = off (the paper).
    coupled_hands: float = 0.0
    restarts: int = 1  # rounds the budget is split into (module doc): fresh first batch, refine the best so far
    run_budget: int = 0  # fit_budget: restarts = budget // run_budget rounds (at least 1); 0 = restarts as given
    fresh_rounds: bool = True  # False: rounds after the first refine the best so far, no first batch (module doc)
    # start: samples -- screen the first batch on the profile's coarser simulator (module doc): screen_samples
    # clean LDM samples rolled out there at screen_cost plain rollouts each, the screen_keep best of them rolled
    # out for real as the first evaluation. With fill_budget, fit_budget sizes screen_samples from the budget.
    screen: bool = False
    screen_samples: int = 0
    screen_keep: int = 2
    screen_cost: float = 1.0  # plain rollouts a screening rollout is charged (optim.screen_rollout_cost)
    # with screen -- every later evaluation is screened too (module doc): as many candidates as B real rollouts
    # pay for (screen_keep real and the rest screened), the screen_keep best of them rolled out for real
    screen_every: bool = False
    # B of the evaluations after the first (0: B): with screen_every, fewer candidates in each later evaluation
    # pay for more evaluations of the same first batch (fit_budget), a deeper refinement for a narrower one
    later_samples: int = 0

    def __post_init__(self):
        if self.schedule not in SCHEDULES:
            raise ValueError(f"dcubed: unknown schedule {self.schedule!r} (one of {', '.join(SCHEDULES)})")
        if self.start not in STARTS:
            raise ValueError(f"dcubed: unknown start {self.start!r} (one of {', '.join(STARTS)})")
        if self.samples < 1 or self.eval_steps < 1 or self.first_samples < 0:
            raise ValueError(f"dcubed: samples and eval_steps must be >= 1, first_samples >= 0 (got {self.samples}, "
                             f"{self.eval_steps}, {self.first_samples})")
        if self.first_samples and self.start != "samples":
            raise ValueError("dcubed: first_samples is the first batch of start: samples")
        if 0 < self.first_samples < self.samples:
            raise ValueError(f"dcubed: first_samples adds to the B = {self.samples} samples of the first batch "
                             f"(0, or {self.samples} or more; got {self.first_samples})")
        if self.first_iid and self.start != "samples":
            raise ValueError("dcubed: first_iid is part of the first batch of start: samples")
        if self.first_iid < 0:
            raise ValueError(f"dcubed: first_iid must be >= 0 (got {self.first_iid})")
        if self.first_second_ldm and self.start != "samples":
            raise ValueError("dcubed: first_second_ldm is part of the first batch of start: samples")
        if self.first_second_ldm < 0:
            raise ValueError(f"dcubed: first_second_ldm must be >= 0 (got {self.first_second_ldm})")
        if self.second_ldm_rounds and self.start != "samples":
            raise ValueError("dcubed: second_ldm_rounds are first batches of start: samples")
        self.second_ldm_rounds = tuple(int(r) for r in self.second_ldm_rounds)
        if any(r < 0 for r in self.second_ldm_rounds):
            raise ValueError(f"dcubed: second_ldm_rounds are round numbers >= 0 (got {self.second_ldm_rounds})")
        if self.follow_best_prior and not (self.first_second_ldm or self.second_ldm_rounds):
            raise ValueError("dcubed: follow_best_prior chooses between the LDM and a second one (first_second_ldm "
                             "or second_ldm_rounds)")
        if self.schedule == "strided" and self.start != "noise":
            raise ValueError("dcubed: the strided schedule starts from noise (start: noise)")
        if not 0.0 <= self.first_share < 1.0 or (self.first_share and not self.fill_budget):
            raise ValueError(f"dcubed: first_share is a share of the budget in [0, 1) and needs fill_budget "
                             f"(got {self.first_share}, fill_budget {self.fill_budget})")
        if self.score not in SCORES:
            raise ValueError(f"dcubed: unknown score {self.score!r} (one of {', '.join(SCORES)})")
        if self.schedule == "strided" and self.score != "noisy":
            raise ValueError("dcubed: the strided schedule scores the latents as they are (score: noisy)")
        if not 0.0 <= self.coupled_hands <= 1.0:
            raise ValueError(f"dcubed: coupled_hands is a share of the candidates in [0, 1] (got {self.coupled_hands})")
        if not self.fresh_rounds and self.start != "samples":
            raise ValueError("dcubed: fresh_rounds: false leaves out the later rounds' first batch (start: samples)")
        if self.screen and self.start != "samples":
            raise ValueError("dcubed: screen is the first batch of start: samples")
        if self.screen and not (1 <= self.screen_keep <= self.samples and self.screen_cost > 0):
            raise ValueError(f"dcubed: screen_keep must be 1 to B = {self.samples} and screen_cost > 0 (got "
                             f"{self.screen_keep}, {self.screen_cost})")
        if self.screen_every and not self.screen:
            raise ValueError("dcubed: screen_every screens the later evaluations as the first batch is (screen)")
        if not 0 <= self.later_samples <= self.samples or (self.screen_every and 0 < self.later_samples <
                                                           self.screen_keep):
            raise ValueError(f"dcubed: later_samples must be 0 (B) or at most B = {self.samples}, and with "
                             f"screen_every at least screen_keep = {self.screen_keep} (got {self.later_samples})")
        if self.restarts < 1 or self.run_budget < 0:
            raise ValueError(f"dcubed: restarts must be >= 1 and run_budget >= 0 (got {self.restarts}, "
                             f"{self.run_budget})")

    def guided(self, k: int, total: int) -> bool:
        """Whether evaluation k of `total` (1-based) guides the samples of the next step."""
        return self.guidance_scale > 0 and k < total and k > total - round(total * self.guide_fraction)

    def coupled(self, n: int) -> list[int]:
        """Which of n candidates move both hands by one trajectory: coupled_hands of them, spread evenly."""
        return coupled_indices(n, self.coupled_hands)

    def first_batch(self) -> int:
        """Candidates of the first evaluation (B unless first_samples says otherwise); with screening, the
        screened candidates the first evaluation rolls out for real."""
        return self.screen_keep if self.screening() else self.first_samples or self.samples

    def screening(self) -> bool:
        """Whether the first batch is screened: screen on, with more candidates to screen than B."""
        return self.screen and self.screen_samples > self.samples

    def first_drawn(self) -> int:
        """Clean LDM samples the first batch draws: the screened ones, or those the first evaluation rolls out."""
        return self.screen_samples if self.screening() else self.first_batch()

    def screen_charge(self) -> float:
        """Rollouts the screening of a first batch is charged (0 without screening)."""
        return round(self.screen_samples * self.screen_cost, 9) if self.screening() else 0  # 31 x 0.35: 10.85

    def later_samples_or_b(self) -> int:
        """The B of each evaluation after the first: later_samples, or B."""
        return self.later_samples or self.samples

    def later_batch(self) -> int:
        """Candidates of each evaluation after the first: its B (later_samples_or_b), or with screen_every as many
        as that many real rollouts pay for when screen_keep of them are rolled out for real and all are
        screened (8 -> 17 at 0.35 a rollout)."""
        b = self.later_samples_or_b()
        if self.screen_every and self.screen:
            return max(b, screens_paid_by(b, self.screen_keep, self.screen_cost))
        return b

    def screens_later(self) -> bool:
        """Whether the evaluations after the first are screened (screen_every, with more candidates than their B)."""
        return self.later_batch() > self.later_samples_or_b()

    def later_charge(self) -> float:
        """Rollouts an evaluation after the first is charged for its candidates (its mean aside): its B, or with
        screen_every its screening rollouts and its screen_keep real ones (17 x 0.35 + 2 = 7.95)."""
        if self.screens_later():
            return round(self.later_batch() * self.screen_cost + self.screen_keep, 9)
        return self.later_samples_or_b()

    def screen_envs(self) -> int:
        """Candidates the screening simulator takes at once: the first batch's, or a later evaluation's."""
        return max(self.screen_samples if self.screening() else 0, self.later_batch() if self.screens_later() else 0)

    def first_charge(self) -> float:
        """Rollouts the first evaluation is charged: its candidates, and the screening rollouts before it."""
        return self.screen_charge() + self.first_batch()

    def rollouts(self, total: int) -> int:
        """Rollouts of a run of `total` evaluations: B each (the first first_batch()), one per mean rolled out
        (every evaluation's on the strided schedule; on the full one, none at step 0 -- the last evaluation,
        and the first with start: samples), plus gradient_cost per guided step."""
        at_zero = 0 if self.schedule == "strided" else min(total, 1 + (self.start == "samples"))
        guided = sum(self.guided(k, total) for k in range(1, total + 1))
        first_extra = self.first_charge() - self.samples if total else 0
        later_extra = (self.later_charge() - self.samples) * max(0, total - 1)
        return round(total * (self.samples + 1) - at_zero + guided * self.gradient_cost + first_extra + later_extra, 9)

    def first_iid_count(self) -> int:
        """The first batch's iid prior latents: first_iid, at most the whole first batch."""
        return min(self.first_iid, self.first_drawn())

    def first_second_ldm_count(self, r: int = 0) -> int:
        """Round r's first batch's samples of the second LDM: all that the iid ones leave in second_ldm_rounds,
        else first_second_ldm, at most that."""
        if not self.second_ldm_active():
            return 0
        left = self.first_drawn() - self.first_iid_count()
        return left if r in self.second_ldm_rounds else min(self.first_second_ldm, left)

    def second_ldm_active(self) -> bool:
        """Whether the second LDM's settings apply to this run: always, or with second_ldm_in_rounds only where
        the budget runs in rounds (after fit_budget)."""
        return not (self.second_ldm_in_rounds and self.restarts == 1)

    def uses_second_ldm(self) -> bool:
        return bool(self.first_second_ldm or self.second_ldm_rounds) and self.second_ldm_active()

    def steps_for_budget(self, budget: int) -> int:
        """The most evaluations whose rollouts fit the budget (at least 1)."""
        k = 1
        while self.rollouts(k + 1) <= budget:
            k += 1
        return k

    def fit_budget(self, budget: int):
        """Set K for a budget of rollouts (the most evaluations of B that fit); with fill_budget and start:
        samples the first evaluation then takes the rollouts left over. With restarts, each round gets
        budget // restarts; with run_budget, restarts are as many rounds of at least run_budget as fit. Without
        fresh_rounds the first round is fitted so, and the rest of the budget makes as many refinement rounds
        as fit (the remainder to the first batch, with fill_budget)."""
        if self.run_budget:
            self.restarts = restarts_for(budget, self.run_budget)
        whole, budget = budget, budget // self.restarts
        self.first_samples, self.screen_samples = 0, 0
        filling = self.fill_budget and self.start == "samples"
        reserved = max(0, round(self.first_share * budget) - self.samples) if filling else 0
        self.eval_steps = self.steps_for_budget(budget - reserved)
        if filling:
            self.first_samples = self.samples + max(0, int(budget - self.rollouts(self.eval_steps)))
        if self.restarts > 1 and self.refines(1):
            left = whole - self.rollouts(self.eval_steps)
            refine = self.round_rollouts(1)
            self.restarts = 1 + int(left // refine)
            if filling:
                self.first_samples += int(left % refine)
        if self.screen and self.start == "samples":
            # what the first batch would roll out for real, spent instead on screen_keep real rollouts and as many
            # screening rollouts as the rest pays for
            fine = self.first_samples or self.samples
            self.screen_samples = int((fine - self.screen_keep) / self.screen_cost + 1e-9)
        return self

    def refines(self, r: int) -> bool:
        """Whether round r only refines the best so far (no first batch of its own: fresh_rounds false)."""
        return r > 0 and not self.fresh_rounds and self.eval_steps > 1

    def round_rollouts(self, r: int) -> int:
        """Rollouts of round r: a whole run's, or without its first batch where it only refines."""
        whole = self.rollouts(self.eval_steps)
        return whole - self.first_charge() if self.refines(r) else whole

    def round_evaluations(self, r: int) -> int:
        """Evaluations round r reports: K, or K - 1 where it only refines."""
        return self.eval_steps - self.refines(r)

    def budget(self) -> int:
        """Rollouts of this configuration as it stands (all its restarts)."""
        return sum(self.round_rollouts(r) for r in range(self.restarts))


@dataclass
class StepRecord:
    step: int  # 1..K: the evaluation
    diffusion_step: int  # the reverse step i it happened at
    evaluations: int  # rollouts so far
    best_cost: float  # cost of what would be returned now (C_best, or the best evaluated: see the config)
    current_cost: float  # cost of this step's predicted mean mu_i (nan where it was not rolled out)
    batch_best: float  # lowest cost among this step's B candidates
    elapsed_s: float
    total_steps: int = 0  # K
    improvement: float = 0.0  # max(0, 1 - best_cost / initial in-loop cost): a progress estimate


@dataclass
class Result:
    actions: np.ndarray  # (T, A) in [-1, 1]
    cost: float  # in-loop cost of `actions`
    evaluations: float  # rollouts charged; a gradient rollout counts gradient_cost plain ones
    history: list[StepRecord] = field(default_factory=list)
    cancelled: bool = False
    gradient_rollouts: int = 0  # of them, forward + backward passes through the differentiable simulator
    gradient_cost: float = 1.0  # plain rollouts charged per gradient rollout


def strided_schedule(alphas_cumprod: torch.Tensor, k: int):
    """The K diffusion steps to visit (descending, the last one 0) and, per step, the respaced posterior
    coefficients (coef_x0, coef_xt, variance) of p(z_{tau_{k-1}} | z_{tau_k}). K = 1 visits only the top
    step and jumps from there to clean latents in one posterior step."""
    n = len(alphas_cumprod)
    k = max(1, min(int(k), n))
    taus = [n - 1] if k == 1 else np.unique(np.round(np.linspace(0, n - 1, k)).astype(int))[::-1]
    abar = alphas_cumprod.double()
    coefs = []
    for j, t in enumerate(taus):
        a_t = abar[t]
        a_prev = abar[taus[j + 1]] if j + 1 < len(taus) else torch.tensor(1.0, dtype=torch.float64)
        beta = 1 - a_t / a_prev
        coefs.append(((a_prev.sqrt() * beta / (1 - a_t)).item(),
                      ((1 - a_prev) * (a_t / a_prev).sqrt() / (1 - a_t)).item(),
                      (beta * (1 - a_prev) / (1 - a_t)).item()))
    return [int(t) for t in taus], coefs


def evaluation_steps(n_steps: int, k: int, first: int | None = None) -> list[int]:
    """K distinct reverse steps, descending from `first` (default N - 1) to 0, evenly spaced; fewer when
    there are fewer steps than K between `first` and 0."""
    first = n_steps - 1 if first is None else int(first)
    if not 0 <= first < n_steps:
        raise ValueError(f"dcubed: evaluation start {first} outside the diffusion steps 0..{n_steps - 1}")
    if k <= 1:
        return [0]
    return [int(t) for t in np.unique(np.round(np.linspace(0, first, k)).astype(int))[::-1]]


class DCubed:
    """Optimise one task problem with the skills' LDM; `problem` scores up to its n_envs candidates at once
    and `mean_problem` the predicted means, one at a time (None: `problem`, in its first environment);
    `screen_problem`, the same goal on the screening simulator (Problem(screen=True)), screens the first batch;
    `second_ldm`, a second diffusion model over the same VAE's latents (pretrained.load_second_ldm), draws
    first_second_ldm of the first batch's candidates."""

    def __init__(self, skills, problem, mean_problem=None, cfg: DCubedConfig | None = None, grad_problem=None,
                 screen_problem=None, second_ldm=None):
        self.skills, self.problem = skills, problem
        self.second_ldm = None if second_ldm is None else ReframedLDM(second_ldm.ldm, skills.ldm)
        self.mean_problem = problem if mean_problem is None else mean_problem
        self.cfg = cfg or DCubedConfig()
        self.grad_problem = grad_problem  # a one-environment DifferentiableProblem, for the guided ablation
        self.screen_problem = screen_problem
        if self.cfg.guidance_scale > 0 and grad_problem is None:
            raise ValueError("gradient guidance (guidance_scale > 0) needs a differentiable problem")
        if self.cfg.uses_second_ldm() and second_ldm is None:
            raise ValueError("first_second_ldm > 0 or second_ldm_rounds draw from a second LDM; none was given "
                             "(second_ldm)")
        screened = self.cfg.screen_envs()
        if screened and (screen_problem is None or screen_problem.n_envs < screened):
            raise ValueError(f"screening {screened} candidates needs a screening problem of as many "
                             f"environments (got {getattr(screen_problem, 'n_envs', None)})")
        if problem.n_envs < self.cfg.first_batch():
            raise ValueError(f"problem simulates {problem.n_envs} candidates, D-Cubed samples {self.cfg.first_batch()}")
        self.n_hands = problem.spec.n_hands
        self.fixed_base = problem.spec.fixed_base
        # the second hand's skills are read mirrored wherever some candidates couple the hands
        self.mirror = mirrors_second_hand(self.cfg.coupled_hands, self.n_hands, self.fixed_base)
        if problem.horizon != skills.horizon:
            raise ValueError(f"task horizon {problem.horizon} != skill trajectory length {skills.horizon}")

    # latents are (B, hands, 15, Z); the LDM sees each hand's trajectory separately
    def _flat(self, z):
        return z.reshape(-1, *z.shape[2:])

    def _unflat(self, z):
        return z.reshape(-1, self.n_hands, *z.shape[1:])

    def actions(self, z: torch.Tensor) -> np.ndarray:
        """Latents (B, hands, 15, Z) -> actions (B, T, hands * A) for the problem's action contract."""
        return latents_to_actions(self.skills, z, self.fixed_base, self.mirror)

    def _couple(self, z: torch.Tensor) -> torch.Tensor:
        """The coupled candidates' second hand takes the first hand's latents (a projection, after every
        update of the samples), so their two hands stay one mirrored trajectory."""
        if self.mirror:
            idx = self.cfg.coupled(len(z))
            z[idx, 1] = z[idx, 0]
        return z

    @torch.no_grad()
    def run(self, progress=None, should_stop=None) -> Result:
        """Run the optimisation. `progress(record)` is called after every evaluation; `should_stop()`
        returning True ends it after the current one (the best so far is returned)."""
        cfg = self.cfg
        self._shape = (cfg.samples, self.n_hands, self.skills.n_latents, self.skills.latent_dim)
        self._best = (None, np.inf)  # the lowest-cost latents evaluated (sample or mean) and their cost
        self._best_from_second = False  # whether the second LDM drew them (or carried them down)
        self._pooled_cost = np.inf  # in a second_ldm_rounds round: the cost of the pool's best, kept aside
        self._evaluations, self._gradient_rollouts = 0, 0
        self._history, self._start = [], time.perf_counter()
        walk = self._strided if cfg.schedule == "strided" else self._full
        best_mean, cancelled = (None, np.inf), False
        for r in range(cfg.restarts):
            if r and should_stop is not None and should_stop():
                cancelled = True  # asked to stop during the last evaluation of the run before
                break
            self._restart, self._seed = r, round_seed(cfg.seed, r)
            self._round_offset = len(self._history)  # evaluations the rounds before reported
            self._gen = torch.Generator(device=self.skills.device).manual_seed(self._seed)
            self._mu_best, self._c_best = None, np.inf
            self._pending_mean = None  # a mean whose rollout waits for the next batch (see _select)
            self._ldm = self.skills.ldm  # the LDM that carries the samples down (follow_best_prior may switch)
            # the second LDM's own round: it refines its own best
            own = cfg.uses_second_ldm() and r in cfg.second_ldm_rounds
            pooled, self._pooled_cost = (self._best, self._best_from_second), self._best[1] if own else np.inf
            if own:
                self._best = (None, np.inf)
            cancelled = walk(progress, should_stop)
            if self._pending_mean is not None:  # cancelled with a mean not rolled out yet: roll it out alone
                self._settle_pending_mean()
            if own and pooled[0][1] <= self._best[1]:  # the pool's best stays the best
                self._best, self._best_from_second = pooled
            self._pooled_cost = np.inf
            if self._mu_best is not None and self._c_best < best_mean[1]:
                best_mean = (self._mu_best, self._c_best)
            if cancelled:
                break
        z, c = self._best
        if not cfg.return_best_evaluated and best_mean[0] is not None:  # the paper's decode(mu_best)
            z, c = best_mean
        return Result(self.actions(z)[0], c, self._evaluations, self._history, cancelled, self._gradient_rollouts,
                      cfg.gradient_cost)

    # -- the two walks through the reverse process; each calls _evaluate at its evaluation steps and returns
    #    whether it was cancelled before its last one
    def _full(self, progress, should_stop) -> bool:
        cfg, sk = self.cfg, self.skills
        top, done = sk.n_steps - 1, 0
        if cfg.refines(self._restart):
            # a refinement round (fresh_rounds: false): no first batch, the best so far re-noised at once
            taus = evaluation_steps(sk.n_steps, cfg.eval_steps - 1, cfg.restart_step)
            self._mu_best, self._c_best = self._best
            top = cfg.restart_step
            self._follow_best_prior()
            z = self._renoised_best(top)
        elif cfg.start == "samples":
            # the first evaluation: first_batch() clean samples of the LDM (no selection on the way), then the
            # best one re-noised to restart_step, q(z_top | z_best), where the other K - 1 evaluations begin.
            # Samples beyond B come from a generator of their own: the first B are those a run of B alone
            # draws, and where none of the extra ones is best the run goes on as that run would.
            z, extra = self._couple(self._noise()), cfg.first_drawn() - cfg.samples
            extra_gen = None
            if extra > 0:
                extra_gen = torch.Generator(device=sk.device).manual_seed(stream_seed(self._seed, EXTRA_STREAM))
                z = self._couple(torch.cat([z, self._noise(extra, extra_gen)]))
            for i in range(top, -1, -1):
                z = self._ancestral(z, i, extra_gen)
            n_iid, n_second = cfg.first_iid_count(), cfg.first_second_ldm_count(self._restart)
            from_second = torch.zeros(len(z), dtype=torch.bool)
            if n_second:  # the n_second before the iid ones are the second LDM's (a generator of their own)
                end = len(z) - n_iid
                z[end - n_second:end] = self._second_ldm_samples(n_second, stream_seed(self._seed, SECOND_LDM_STREAM))
                z, from_second[end - n_second:end] = self._couple(z), True
            if n_iid:  # the last n_iid candidates are the VAE prior's instead (their own generator again)
                iid_gen = torch.Generator(device=sk.device).manual_seed(stream_seed(self._seed, IID_STREAM))
                z[len(z) - n_iid:] = self._noise(n_iid, iid_gen)
                z = self._couple(z)
            if cfg.screening():
                kept = self._screened(z)
                z, from_second = z[kept], from_second[kept]
            taus = [0] + evaluation_steps(sk.n_steps, cfg.eval_steps - 1, cfg.restart_step)
            taus = taus[:cfg.eval_steps]
            self._evaluate(z, from_second=from_second)
            self._mu_best, self._c_best = self._best  # clean latents: each candidate is its own mean
            self._report(1, 0, len(taus), progress)
            done = 1
            if len(taus) == 1 or (should_stop is not None and should_stop()):
                return len(taus) > 1
            top = cfg.restart_step  # with K = 2 the one evaluation left is of the clean latents, at step 0
            self._follow_best_prior()
            z = self._renoised_best(top)
        else:
            z, taus = self._couple(self._noise()), evaluation_steps(sk.n_steps, cfg.eval_steps)
        total = len(taus)
        for i in range(top, -1, -1):
            if done == total or i != taus[done]:  # between evaluations the LDM carries the samples down
                z = self._ancestral(z, i)
                continue
            done += 1
            centre, spread = self._select(z, i)
            self._report(done, i, total, progress)
            if should_stop is not None and should_stop():
                return done < total
            if i > 0:
                if cfg.guided(done, total):
                    centre = self._guided(centre)
                z = self._couple(centre + spread * self._noise(self.cfg.later_batch()))
        return False

    def _screened(self, z, scored=None):
        """The indices of the screen_keep candidates of z (their latents `scored` when given) with the lowest
        costs on the screening simulator, best first; each screening rollout is charged screen_cost."""
        costs = self.screen_problem.evaluate(self.actions(z if scored is None else scored))
        self._charge(len(costs) * self.cfg.screen_cost)
        return torch.as_tensor(np.argsort(costs, kind="stable")[:self.cfg.screen_keep])

    def _charge(self, rollouts: float):
        """Add to the rollouts charged (rounded: fractional screening charges must not drift past a budget)."""
        self._evaluations = round(self._evaluations + rollouts, 9)

    def _follow_best_prior(self):
        """follow_best_prior: the rest of the round is carried by the LDM that drew the best latents so far."""
        if self.cfg.uses_second_ldm() and (self.cfg.follow_best_prior or self._restart in self.cfg.second_ldm_rounds):
            self._ldm = self.second_ldm if self._best_from_second else self.skills.ldm

    def _renoised_best(self, i):
        """Samples of q(z_i | z_best), as many as a later evaluation takes: the lowest-cost latents evaluated so
        far, re-noised to step i (in the units of the LDM that carries them down)."""
        abar, noise = self._ldm.alphas_cumprod[i], self._noise(self.cfg.later_batch())
        if not self._carried_by_second():
            return self._couple(abar.sqrt() * self._best[0] + (1 - abar).sqrt() * noise)
        own = self._ldm.to_own(self._best[0])
        return self._couple(self._ldm.to_frame(abar.sqrt() * own + (1 - abar).sqrt() * noise))

    def _strided(self, progress, should_stop) -> bool:
        """The old sampler: K Gaussian jumps between K of the N steps (kept for the ablation)."""
        cfg = self.cfg
        taus, coefs = strided_schedule(self.skills.ldm.alphas_cumprod, cfg.eval_steps)
        z = self._couple(self._noise())
        for k, (tau, (c_x0, c_xt, var)) in enumerate(zip(taus, coefs), start=1):
            z_best = self._evaluate(z)
            x0 = self.skills.ldm.predict_x0(self._flat(z_best), tau, cfg.clip_x0)
            self._consider_mean(self._unflat(c_x0 * x0 + c_xt * self._flat(z_best)))
            self._report(k, tau, len(taus), progress)
            if should_stop is not None and should_stop():
                return k < len(taus)
            centre = self._mu_best
            if cfg.guided(k, len(taus)):
                centre = self._guided(centre)
            z = self._couple(centre + (var ** 0.5) * self._noise())
        return False

    # -- one evaluation (Algorithm 1, lines 5-10)
    def _select(self, z, i):
        """Roll out the B candidates at step i (with screen_every, the screen_keep best of later_batch()
        screened) and the posterior mean mu_i of the best one (mu_best if it is the best mean yet); returns the
        centre and spread of the next samples (at step i - 1): N(mu_i, Sigma_i). At step 0 the candidates are first
        carried to clean latents, where the best one is its own mean (no extra rollout).

        Algorithm 1 centres the next samples on mu_best, which, when this step's mean is worse, is the mean of
        an earlier evaluation -- a latent of a noisier step. With every step evaluated that step is the one
        before; with K of 200 it is up to 100 steps back, and N(mu_best, Sigma_i) puts it at step i - 1 with
        far too little noise: the LDM collapses it (decoded mean |a| 0.008 against 0.097 for its own samples,
        K = 3, test_dcubed.py). So the next samples always follow this step's best candidate; mu_best and
        C_best decide only what is returned (return_best_evaluated: False).

        So mu_i's cost decides nothing about the next samples, and where the problem has room for one more
        candidate (and scores the means too) mu_i is rolled out with the next step's batch, B + 1 in one
        simulation, instead of alone: the same rollouts and the same result, one batched simulation fewer per
        evaluation (a batch of 1 uses one of the CPU's cores; docs/sim.md)."""
        screen = self.cfg.screens_later()  # every later batch then has later_batch() > B >= screen_keep
        if i == 0:
            z = self._ancestral(z, 0)
            z_best = self._evaluate(z[self._screened(z)] if screen else z)
            if self._batch_best < self._c_best or not self.cfg.select:
                self._mu_best, self._c_best = z_best, self._batch_best
            return z_best, 0.0
        x0 = self.cfg.score == "x0"
        scored = self._clean(z, i) if x0 else None
        if screen:  # screen_every: the candidates screened, the screen_keep best rolled out for real
            kept = self._screened(z, scored)
            z, scored = z[kept], None if scored is None else scored[kept]
        z_best = self._evaluate(z, scored)
        mu, var, _ = self._ldm.posterior(self._flat(z_best), i, self.cfg.clip_x0)
        mu = self._unflat(mu)
        if x0:  # the mean is scored (and may be returned) as its clean prediction too
            mu = self._clean(mu, i - 1)
        if self.mean_problem is self.problem and self.problem.n_envs > self.cfg.samples:
            self._pending_mean = mu  # rolled out with the next batch (_evaluate)
        else:
            self._consider_mean(mu)
        return mu, var[0].sqrt()

    def _evaluate(self, z, scored=None, from_second=None):
        """Roll out the B candidates -- their latents `scored` when given (score: x0), else z -- and a pending
        mean in the same batch, considered first, as it was predicted first; returns the best one's z
        (1, hands, 15, Z). What is kept as the best evaluated is what was rolled out; `from_second` says which
        candidates the second LDM drew (default: all or none, as the LDM carrying them is)."""
        pending = self._pending_mean
        scored = z if scored is None else scored
        costs = self.problem.evaluate(self.actions(scored if pending is None else torch.cat([scored, pending])))
        if pending is not None:
            self._settle_pending_mean(float(costs[-1]))
            costs = costs[:-1]
        self._charge(len(costs))
        b = int(np.argmin(costs))
        self._batch_best, self._current = float(costs[b]), float("nan")
        if costs[b] < self._best[1]:
            self._best = (scored[b][None].clone(), float(costs[b]))
            self._best_from_second = bool(from_second[b]) if from_second is not None else self._carried_by_second()
        return z[b][None]

    def _settle_pending_mean(self, cost: float | None = None):
        """Consider the mean that waited for a batch (its cost, or rolled out alone) and put its cost in the
        record of the evaluation that predicted it."""
        self._consider_mean(self._pending_mean, cost)
        self._history[-1].current_cost, self._pending_mean = self._current, None

    def _consider_mean(self, mu, cost: float | None = None) -> bool:
        """Roll out a predicted mean (unless its cost is given: rolled out in a batch); it becomes mu_best when
        it beats C_best (always, without selection)."""
        if cost is None:
            cost = float(self.mean_problem.evaluate(self.actions(mu))[0])
        self._charge(1)
        self._current = cost
        if cost < self._best[1]:
            self._best = (mu.clone(), cost)
            self._best_from_second = self._carried_by_second()
        if cost < self._c_best or not self.cfg.select:
            self._mu_best, self._c_best = mu, cost
            return True
        return False

    def _report(self, k, i, total, progress):
        """Record evaluation k of a run of `total` (numbered on through the restarts)."""
        reported = self._best[1] if self.cfg.return_best_evaluated or self._mu_best is None else self._c_best
        reported = min(reported, self._pooled_cost)  # in the second LDM's own round, the pool's best still counts
        later = sum(self.cfg.round_evaluations(r) for r in range(self._restart + 1, self.cfg.restarts))
        k, total = k + self._round_offset, self._round_offset + total + later
        record = StepRecord(k, int(i), self._evaluations, reported, self._current, self._batch_best,
                            time.perf_counter() - self._start, total,
                            max(0.0, 1.0 - reported / max(self.problem.d0_in_loop, 1e-12)))
        self._history.append(record)
        if progress is not None:
            progress(record)

    # -- the LDM's reverse process
    def _noise(self, n: int | None = None, gen: torch.Generator | None = None):
        """Standard normal latents for n samples (default B), from the run's generator unless told."""
        shape = self._shape if n is None else (n,) + self._shape[1:]
        return torch.randn(shape, generator=self._gen if gen is None else gen, device=self.skills.device)

    def _second_ldm_samples(self, n: int, seed: int):
        """n clean samples (n, hands, 15, Z) of the second LDM, a trajectory per hand, in the LDM's normalised
        units (each model normalises the VAE's latents by the statistics of its own play data)."""
        gen = torch.Generator(device=self.skills.device).manual_seed(seed)
        return self._unflat(self.second_ldm.sample(n * self.n_hands, gen, self.cfg.clip_x0))

    def _carried_by_second(self) -> bool:
        return self._ldm is not self.skills.ldm

    def _clean(self, z, i):
        """The LDM's prediction of the clean latents of z at step i."""
        return self._unflat(self._ldm.predict_x0(self._flat(z), i, self.cfg.clip_x0))

    def _ancestral(self, z, i, extra_gen=None):
        """One step of the LDM's ancestral sampling, z_i -> z_{i-1}, for every sample (the noise of samples
        beyond B from `extra_gen`, when given)."""
        mu, var, _ = self._ldm.posterior(self._flat(z), i, self.cfg.clip_x0)
        mu = self._unflat(mu)
        if i == 0:
            return self._couple(mu)
        noise = self._noise(len(mu)) if extra_gen is None else torch.cat(
            [self._noise(), self._noise(len(mu) - self.cfg.samples, extra_gen)])
        return self._couple(mu + var[0].sqrt() * noise)

    def _guided(self, mu: torch.Tensor) -> torch.Tensor:
        """mu - gamma * d cost(decode(mu)) / d mu, through the decoder and the differentiable simulator (one
        gradient rollout, charged gradient_cost)."""
        self._charge(self.cfg.gradient_cost)
        self._gradient_rollouts += 1
        with torch.enable_grad():
            zg = mu.detach().requires_grad_(True)
            cost = self.grad_problem.costs(latents_to_actions_torch(self.skills, zg, self.fixed_base, self.mirror))
            grad, = torch.autograd.grad(cost.sum(), zg)
        return (zg - self.cfg.guidance_scale * grad).detach()

