"""The baselines (MPPI, skill-based MPPI, Diffusion-ES, the guided LDM, gradient trajectory optimisation): each lowers the cost of a toy problem with a known
optimum, spends exactly its simulator budget and never more, and runs once on the real flip task."""
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dcubed_ros import config
from dcubed_ros.optim.baselines import BASELINES, DiffusionES, DiffusionESConfig, GradOpt, GradOptConfig, LDMGuidance, \
    LDMGuidanceConfig, MPPI, MPPIConfig, SkillMPPI, SkillMPPIConfig
from dcubed_ros.optim.baselines.base import Budget, BudgetExceeded
from dcubed_ros.optim.baselines.rounds import rounds_of, run_in_rounds
from dcubed_ros.optim.dcubed import round_seed
from dcubed_ros.optim.latents import latents_to_actions
from dcubed_ros.optim.planning import METHODS, baseline_batch, optimiser_settings, settings_digest
from dcubed_ros.optim.problem import Problem
from dcubed_ros.skills.pretrained import load_skills


class ToyProblem:
    """Problem's interface over a quadratic: cost = mean squared distance to a target action sequence."""

    def __init__(self, target, n_envs, n_hands=1, fixed_base=True):
        self.target = np.asarray(target, dtype=np.float64)
        self.horizon, self.action_dim = self.target.shape
        self.n_envs, self.evaluations = n_envs, 0
        self.spec = SimpleNamespace(n_hands=n_hands, fixed_base=fixed_base)
        self.d0_in_loop = self.cost(np.zeros_like(self.target))

    def cost(self, actions):
        return ((np.asarray(actions) - self.target) ** 2).mean(axis=(-2, -1))

    def evaluate(self, actions):
        assert actions.shape == (self.n_envs, self.horizon, self.action_dim)
        assert np.abs(actions).max() <= 1.0
        self.evaluations += len(actions)
        return self.cost(actions)


class ToyDifferentiableProblem(ToyProblem):
    """DifferentiableProblem's interface over the same quadratic: costs as a torch function of the actions."""

    def costs(self, actions):
        a = torch.as_tensor(actions, dtype=torch.float64)
        assert a.shape == (self.n_envs, self.horizon, self.action_dim)
        self.evaluations += len(a)
        return ((a - torch.as_tensor(self.target)) ** 2).mean(dim=(-2, -1))


@pytest.fixture(scope="module")
def skills():
    return load_skills("quick")


@pytest.fixture(scope="module")
def skill_target(skills):
    """A toy whose optimum is the decoding of a known skill trajectory (an LDM sample)."""
    z = skills.sample(1, torch.Generator().manual_seed(3), clip=3.0)[:, None]  # (1, hands, 15, Z)
    return latents_to_actions(skills, z, fixed_base=True)[0]


def test_mppi_lowers_a_quadratic_and_spends_its_budget_exactly():
    t = np.linspace(0, 3 * np.pi, 40)  # low-dimensional: 40 steps x 2 actions (windows of 15 x 2)
    target = 0.5 * np.sin(t[:, None] + np.arange(2)[None] * 0.3)
    prob = ToyProblem(target, n_envs=30)
    seen = []
    res = MPPI(prob, MPPIConfig(samples=30, horizon=15, budget=30 * 60)).run(progress=seen.append)
    assert res.evaluations == prob.evaluations == 30 * 60 and len(seen) == 60
    assert res.cost == pytest.approx(prob.cost(res.actions)) and res.actions.shape == (40, 2)
    assert res.cost < 0.5 * prob.d0_in_loop  # from the zero sequence towards the optimum (cost 0)
    assert [r.diffusion_step for r in seen][::59] == [0, 25]  # the window recedes over the whole horizon
    best = [r.best_cost for r in seen]
    assert all(b1 <= b0 for b0, b1 in zip(best, best[1:]))


def test_skill_mppi_lowers_the_distance_to_a_decoded_skill_trajectory(skills, skill_target):
    prob = ToyProblem(skill_target, n_envs=10)
    res = SkillMPPI(prob, SkillMPPIConfig(samples=10, budget=10 * 12), skills=skills).run()
    assert res.evaluations == prob.evaluations == 120
    assert res.cost == pytest.approx(prob.cost(res.actions), rel=1e-5)
    first = res.history[0].current_cost  # the nominal: the prior mean's decoding
    assert res.cost < 0.8 * first


def test_diffusion_es_improves_on_its_initial_population(skills, skill_target):
    prob = ToyProblem(skill_target, n_envs=8)
    res = DiffusionES(prob, DiffusionESConfig(samples=8, init_steps=10, budget=8 * 10), skills=skills).run()
    assert res.evaluations == prob.evaluations == 80 and len(res.history) == 10
    assert res.cost == pytest.approx(prob.cost(res.actions), rel=1e-5)
    assert res.cost < res.history[0].batch_best  # better than the best of the initial full-diffusion samples
    truncation = [r.diffusion_step for r in res.history[1:]]
    assert truncation[0] == 10 and truncation[-1] == 1 and truncation == sorted(truncation, reverse=True)


class RecordingTwoHands(ToyProblem):
    """ToyProblem of two free-base hands that keeps every batch it is asked to roll out."""

    def __init__(self, n_envs):
        super().__init__(np.zeros((150, 44)), n_envs, n_hands=2, fixed_base=False)
        self.seen = []

    def evaluate(self, actions):
        self.seen.append(np.array(actions))
        return super().evaluate(actions)


@pytest.mark.parametrize("method, cfg, coupled", [
    ("mppi", MPPIConfig(samples=5, budget=10, coupled_hands=0.5), [2, 4]),   # of the perturbed 1..4
    ("skill_mppi", SkillMPPIConfig(samples=5, budget=10, coupled_hands=0.5), [2, 4]),
    ("diffusion_es", DiffusionESConfig(samples=4, budget=8, coupled_hands=0.5), [1, 3]),
])
def test_every_method_can_couple_the_two_hands_as_dcubed_does(method, cfg, coupled, skills):
    """coupled_hands gives the baselines D-Cubed's option: that share of the candidates drive the second hand
    as the mirror image of the first (raw actions for MPPI, skill latents for the others), every batch."""
    from dcubed_ros.optim.latents import MIRROR_X

    toy = RecordingTwoHands(cfg.samples)
    _, cls, needs_skills = BASELINES[method]
    cls(toy, cfg, skills if needs_skills else None).run()
    mirror = MIRROR_X.numpy()
    first = 0 if method == "diffusion_es" else 1   # MPPI's candidate 0 is the nominal, as it stands
    for batch in toy.seen:
        mirrored = [b for b in range(first, cfg.samples)
                    if np.abs(batch[b, :, 22:] - batch[b, :, :22] * mirror).max() < 1e-6]
        assert mirrored == coupled and np.abs(batch[coupled, :, 16]).max() > 0, (method, mirrored)


class RecordingToy(ToyProblem):
    """ToyProblem that rolls out up to n_envs candidates at once and keeps every batch and its costs."""

    def __init__(self, target, n_envs, offset=0.0):
        super().__init__(target, n_envs)
        self.offset, self.seen, self.costs = offset, [], []

    def evaluate(self, actions):
        assert 1 <= len(actions) <= self.n_envs and np.abs(actions).max() <= 1.0
        self.evaluations += len(actions)
        self.seen.append(np.array(actions))
        self.costs.append(self.cost(actions) + self.offset)
        return self.costs[-1]


@pytest.mark.parametrize("method", ["mppi", "skill_mppi", "diffusion_es"])
def test_every_gradient_free_baseline_can_screen_its_first_batch_as_dcubed_does(method, skills, skill_target):
    """screen: the first batch is drawn screened_count() large and rolled out on the screening problem, charged
    screen_cost each; its screen_keep lowest are rolled out for real, best first, and the rest of the budget
    goes in whole batches as before. The best so far is one the real problem scored."""
    cfg_cls, cls, _ = BASELINES[method]
    extra = {"init_steps": 2} if method == "diffusion_es" else {}
    cfg = cfg_cls(samples=4, budget=12, screen=True, screen_keep=2, screen_cost=0.25, **extra)
    assert cfg.screened_count() == 8  # (4 - 2) / 0.25: the screen costs what the kept pair leaves of a batch
    screen, real = RecordingToy(skill_target, 8, offset=5.0), RecordingToy(skill_target, 4)
    res = cls(real, cfg, skills=skills, screen_problem=screen).run()
    assert [len(a) for a in screen.seen] == [8] and [len(a) for a in real.seen] == [2, 4, 4]
    assert res.evaluations == pytest.approx(8 * 0.25 + 2 + 4 + 4) and res.history[0].evaluations == 4
    np.testing.assert_allclose(real.seen[0], screen.seen[0][np.argsort(screen.costs[0])[:2]])
    assert res.cost == min(c.min() for c in real.costs)  # never a screening cost (they are 5 higher here)
    with pytest.raises(ValueError, match="screening 8 candidates needs a screening problem"):
        cls(real, cfg, skills=skills)
    with pytest.raises(ValueError, match="screen_keep must be 1 to samples = 4"):
        cls(real, replace(cfg, screen_keep=5), skills=skills, screen_problem=screen)
    assert replace(cfg, screen_cost=1.0).screened_count() == 0  # no more than a batch to screen: not screened


def test_mppis_first_update_weighs_the_screened_candidates():
    """MPPI's screened first iteration moves the nominal by the softmin of all screened candidates' screening
    costs, as a first batch that large would: the second iteration's nominal is that weighted mean."""
    from dcubed_ros.optim.baselines.base import softmin_weights

    target = np.full((30, 2), 0.4)
    cfg = MPPIConfig(samples=4, horizon=30, budget=8, screen=True, screen_keep=1, screen_cost=0.25)
    screen, real = RecordingToy(target, cfg.screened_count()), RecordingToy(target, 4)
    MPPI(real, cfg, screen_problem=screen).run()
    moved = np.tensordot(softmin_weights(screen.costs[0], cfg.temperature), screen.seen[0], axes=1)
    np.testing.assert_allclose(real.seen[1][0], moved)  # candidate 0 is the nominal


def test_gradient_trajectory_optimisation_lowers_a_quadratic_and_spends_its_budget_exactly():
    target = np.random.default_rng(0).uniform(-0.6, 0.6, (150, 16))
    prob = ToyDifferentiableProblem(target, n_envs=1)
    seen = []
    res = GradOpt(prob, GradOptConfig(budget=20, lr=0.1)).run(progress=seen.append)
    assert res.evaluations == prob.evaluations == 20 == len(seen)
    assert res.cost < 0.1 * prob.d0_in_loop  # Adam at lr 0.1 closes most of the gap in 20 steps
    assert np.abs(res.actions).max() <= 1.0 and res.cost == pytest.approx(prob.cost(res.actions))


def test_a_gradient_rollout_is_charged_its_cost_in_plain_rollouts(skills, skill_target):
    """Budgets are simulator compute: a pass through the differentiable simulator is charged the profile's
    gradient_rollout_cost plain rollouts, so at budget 20 and cost 2.5 Adam gets 8 iterations, not 20, and the
    guided LDM fewer samples and guided steps; the profile's cost reaches exactly the gradient methods."""
    target = np.random.default_rng(0).uniform(-0.6, 0.6, (150, 16))
    prob = ToyDifferentiableProblem(target, n_envs=1)
    res = GradOpt(prob, GradOptConfig(budget=20, gradient_cost=2.5)).run()
    assert prob.evaluations == res.gradient_rollouts == len(res.history) == 8 and res.evaluations == 20.0
    assert res.gradient_cost == 2.5
    with pytest.raises(ValueError, match="does not pay for one iteration"):
        GradOpt(ToyDifferentiableProblem(target, n_envs=2), GradOptConfig(samples=2, budget=4, gradient_cost=2.5)).run()
    cfg = LDMGuidanceConfig(budget=30, gradient_cost=6.0)  # 5 guided steps would cost 31 with one sample
    assert (cfg.guided_steps(), cfg.batch_size()) == (4, 1)
    res = LDMGuidance(ToyDifferentiableProblem(skill_target, n_envs=1), cfg, skills=skills).run()
    assert res.evaluations == 4 * 6.0 + 1 and res.gradient_rollouts == 4
    assert LDMGuidanceConfig(budget=90, gradient_cost=6.0).batch_size() == 2  # 2 x (5 x 6 + 1) = 62 <= 90
    cost = config.profile("quick")["optim"]["gradient_rollout_cost"]
    for method in ("grad_opt", "ldm_guidance", "dcubed_grad"):
        assert optimiser_settings(method, "quick")["gradient_cost"] == cost > 1
    assert all("gradient_cost" not in optimiser_settings(m, "quick") for m in ("mppi", "skill_mppi", "dcubed"))


def test_gradient_trajectory_optimisation_stops_where_the_gradient_is_zero():
    """No contact, no gradient (Wrap's hand above the sheet): Adam then leaves the actions where they are, and
    the rest of the budget would roll out the same sequence again; the run says so and stops, with the cost
    the whole budget would have given."""

    class Flat(ToyDifferentiableProblem):
        def costs(self, actions):
            a = torch.as_tensor(actions, dtype=torch.float64)
            self.evaluations += len(a)
            return 0.0 * a.sum(dim=(-2, -1)) + 0.3  # attached to the actions, with a gradient of exactly zero

    prob = Flat(np.zeros((150, 16)), n_envs=1)
    with pytest.warns(UserWarning, match="stopped at iteration 1/20: the gradient is zero"):
        res = GradOpt(prob, GradOptConfig(budget=20)).run()
    assert res.evaluations == prob.evaluations == 1 and len(res.history) == 1 and not res.cancelled
    assert res.cost == 0.3 and np.abs(res.actions).max() <= 1e-4  # the initial sequence, never moved


class ToyLanes(ToyDifferentiableProblem):
    """DifferentiableProblem(lane_goals=...)'s interface: lane l's candidates are scored against targets[l]."""

    def __init__(self, targets, n_envs):
        super().__init__(targets[0], n_envs)
        self.targets, self.lanes = [np.asarray(t, dtype=np.float64) for t in targets], len(targets)
        self.lane_d0_in_loop = [float((t ** 2).mean()) for t in self.targets]

    def costs(self, actions):
        a = torch.as_tensor(actions, dtype=torch.float64)
        assert a.shape == (self.n_envs * self.lanes, self.horizon, self.action_dim)
        self.evaluations += len(a)
        target = torch.as_tensor(np.repeat(np.stack(self.targets), self.n_envs, axis=0))
        return ((a - target) ** 2).mean(dim=(-2, -1))

    def evaluate(self, actions):
        assert np.abs(actions).max() <= 1.0
        with torch.no_grad():
            return self.costs(actions).numpy()


def test_gradient_optimisations_side_by_side_are_the_runs_one_at_a_time():
    """Lanes of one batched problem (the evaluation's batched grad_opt cells) give exactly the runs that
    each lane's problem and seed give alone, each within its own budget."""
    rng = np.random.default_rng(1)
    targets = [rng.uniform(-0.6, 0.6, (150, 16)) for _ in range(3)]
    seeds = [4, 0, 7]
    lanes = ToyLanes(targets, n_envs=2)
    together = GradOpt(lanes, GradOptConfig(samples=2, budget=12)).run_lanes(seeds)
    assert lanes.evaluations == 3 * 12
    for target, seed, res in zip(targets, seeds, together):
        alone = GradOpt(ToyDifferentiableProblem(target, n_envs=2), GradOptConfig(samples=2, budget=12, seed=seed)).run()
        assert res.evaluations == alone.evaluations == 12 and res.cost == alone.cost
        np.testing.assert_array_equal(res.actions, alone.actions)
        assert [h.best_cost for h in res.history] == [h.best_cost for h in alone.history]
        assert [h.improvement for h in res.history] == [h.improvement for h in alone.history]
    with pytest.raises(ValueError, match="2 seeds for a problem of 3 lane"):
        GradOpt(lanes, GradOptConfig(samples=2, budget=12)).run_lanes([0, 1])


def test_guided_samplings_side_by_side_are_the_runs_one_at_a_time(skills, skill_target):
    """The evaluation's batched ldm_guidance cells: each lane, with its own target, seed and budget, is the run
    its problem and seed give alone (to float rounding: the LDM and the decoder see a larger batch)."""
    targets = [skill_target, 0.5 * skill_target]
    seeds = [5, 2]
    cfg = dict(samples=2, reverse_steps=4, guidance_scale=100.0, budget=6)
    lanes = ToyLanes(targets, n_envs=2)
    together = LDMGuidance(lanes, LDMGuidanceConfig(**cfg), skills=skills).run_lanes(seeds)
    assert lanes.evaluations == 2 * 6
    for target, seed, res in zip(targets, seeds, together):
        alone = LDMGuidance(ToyDifferentiableProblem(target, n_envs=2), LDMGuidanceConfig(**cfg, seed=seed),
                            skills=skills).run()
        assert res.evaluations == alone.evaluations == 6  # 2 guided steps and the final samples, 2 each
        np.testing.assert_allclose(res.actions, alone.actions, atol=1e-5)
        np.testing.assert_allclose([h.best_cost for h in res.history], [h.best_cost for h in alone.history],
                                   rtol=1e-5)
    assert together[0].cost != together[1].cost  # the lanes are scored against their own targets
    with pytest.raises(ValueError, match="1 seeds for a problem of 2 lane"):
        LDMGuidance(lanes, LDMGuidanceConfig(**cfg), skills=skills).run_lanes([0])


@pytest.mark.parametrize("method,cfg", [("grad_opt", dict(samples=2, budget=12)),
                                        ("ldm_guidance", dict(samples=2, reverse_steps=6, guidance_scale=100.0, budget=8))])
def test_a_group_cut_off_part_way_carries_on_where_it_stopped(method, cfg, skills, skill_target, tmp_path):
    """The evaluation's hours-long gradient groups survive the end of a sitting: stopped after its second
    iteration, a group started again from its state file spends only the rest of its budget and ends with
    exactly the runs of a group that was never stopped."""
    cfg_cls, cls, _ = BASELINES[method]
    targets, seeds = [skill_target, 0.5 * skill_target], [3, 1]
    state = tmp_path / "partial" / "group.pt"
    straight = cls(ToyLanes(targets, n_envs=2), cfg_cls(**cfg), skills=skills).run_lanes(seeds)
    iterations = []
    first = cls(ToyLanes(targets, n_envs=2), cfg_cls(**cfg), skills=skills).run_lanes(
        seeds, progress=lambda rec: iterations.append(rec.step), should_stop=lambda: len(iterations) >= 4,
        state_path=state)
    assert all(r.cancelled and r.evaluations == 2 * 2 for r in first) and state.is_file()
    rest = ToyLanes(targets, n_envs=2)
    resumed = cls(rest, cfg_cls(**cfg), skills=skills).run_lanes(seeds, state_path=state)
    assert rest.evaluations == 2 * (cfg["budget"] - 2 * 2)  # nothing done twice
    for a, b in zip(resumed, straight):
        assert not a.cancelled and a.evaluations == b.evaluations == cfg["budget"]
        np.testing.assert_array_equal(a.actions, b.actions)
        assert [h.best_cost for h in a.history] == [h.best_cost for h in b.history]
        assert [h.step for h in a.history] == [h.step for h in b.history]
    with pytest.raises(ValueError, match="another run .*seeds"):  # the state of other seeds is not carried on
        cls(ToyLanes(targets, n_envs=2), cfg_cls(**cfg), skills=skills).run_lanes([3, 2], state_path=state)
    state.write_bytes(b"cut short")  # a damaged file: a warning, and the group runs from the beginning
    with pytest.warns(UserWarning, match="unreadable saved state"):
        again = cls(ToyLanes(targets, n_envs=2), cfg_cls(**cfg), skills=skills).run_lanes(seeds, state_path=state)
    np.testing.assert_array_equal(again[0].actions, straight[0].actions)


def test_classifier_guidance_lowers_the_cost_below_unguided_sampling(skills, skill_target):
    """Same seed, same samples: the guided run ends closer to the target than the unguided one."""
    costs = {}
    for scale in (0.0, 100.0):
        prob = ToyDifferentiableProblem(skill_target, n_envs=3)
        cfg = LDMGuidanceConfig(samples=3, reverse_steps=8, guidance_scale=scale, budget=15)
        res = LDMGuidance(prob, cfg, skills=skills).run()
        assert res.evaluations == prob.evaluations == 3 * (4 + 1)  # 4 guided steps and the final samples
        costs[scale] = res.cost
    assert costs[100.0] < 0.8 * costs[0.0]
    with pytest.raises(ValueError, match="exceed the budget"):
        LDMGuidance(ToyDifferentiableProblem(skill_target, n_envs=3), LDMGuidanceConfig(samples=3, budget=10),
                    skills=skills)
    assert LDMGuidanceConfig(budget=30).batch_size() == 5  # B from the budget: 5 x (5 guided + 1) = 30


@pytest.mark.parametrize("method", ["mppi", "skill_mppi", "diffusion_es"])
def test_a_budget_overrun_is_impossible(method, skills):
    cfg_cls, cls, _ = BASELINES[method]
    prob = ToyProblem(np.zeros((150, 16)), n_envs=4)
    res = cls(prob, cfg_cls(samples=4, budget=14, **({"init_steps": 2} if method == "diffusion_es" else {})),
              skills=skills).run()
    assert res.evaluations == prob.evaluations == 12  # whole batches of 4, never past 14
    with pytest.raises(ValueError, match="less than one batch"):
        cls(prob, cfg_cls(samples=4, budget=3), skills=skills).run()
    budget = Budget(prob, 8)
    budget.evaluate(np.zeros((4, 150, 16)))
    budget.evaluate(np.zeros((4, 150, 16)))
    with pytest.raises(BudgetExceeded):
        budget.evaluate(np.zeros((4, 150, 16)))


def test_cancel_stops_after_the_first_iteration():
    prob = ToyProblem(np.full((150, 16), 0.3), n_envs=5)
    res = MPPI(prob, MPPIConfig(samples=5, budget=50)).run(should_stop=lambda: True)
    assert res.cancelled and res.evaluations == 5 and len(res.history) == 1


@pytest.mark.parametrize("method", ["mppi", "skill_mppi", "diffusion_es"])
def test_a_baseline_in_rounds_returns_the_best_of_its_independent_runs(method, skills, skill_target):
    """run_budget 30 at a budget of 90: three runs of 30 (the cell's seed, then D-Cubed's round seeds), the
    lowest in-loop cost returned, and one record per iteration going on through the rounds."""
    cfg_cls, cls, _ = BASELINES[method]
    extra = {"init_steps": 4} if method == "diffusion_es" else {}
    make = lambda prob: (lambda c: cls(prob, c, skills=skills))
    alone = [cls(ToyProblem(skill_target, n_envs=5), cfg_cls(samples=5, budget=30, seed=round_seed(4, r), **extra),
                 skills=skills).run() for r in range(3)]
    assert len({round(a.cost, 12) for a in alone}) == 3  # three different runs
    prob, seen = ToyProblem(skill_target, n_envs=5), []
    cfg = cfg_cls(samples=5, budget=90, seed=4, run_budget=30, **extra)
    assert rounds_of(cfg) == 3
    res = run_in_rounds(make(prob), cfg, progress=seen.append)
    best = min(alone, key=lambda a: a.cost)
    assert res.cost == best.cost and np.array_equal(res.actions, best.actions)
    assert res.evaluations == prob.evaluations == 90 and not res.cancelled
    assert seen == res.history and [r.step for r in seen] == list(range(1, 19))
    assert {r.total_steps for r in seen} == {18}
    assert [r.evaluations for r in seen] == [5 * (i + 1) for i in range(18)]
    assert [r.best_cost for r in seen[5::6]] == list(np.minimum.accumulate([a.cost for a in alone]))
    # one round: the run as it was without rounds
    one = run_in_rounds(make(ToyProblem(skill_target, n_envs=5)), replace(cfg, budget=30))
    assert one.cost == alone[0].cost and len(one.history) == 6


@pytest.mark.parametrize("method", ["skill_mppi", "diffusion_es"])
def test_a_baselines_second_ldm_rounds_run_with_the_second_ldms_skills(method, skills, skill_target):
    """second_ldm_rounds: those rounds are the method's own run with a second LDM's skills (its prior, its
    normalised units), the others as without; without the second skills the config is refused."""
    from dcubed_ros.skills.pretrained import load_second_ldm, shipped_dir

    second = load_second_ldm(shipped_dir("quick") / "ldm.pt", skills)
    second.ldm.latent_mean += 0.5  # other statistics: another prior in the VAE's latent space
    second.ldm.latent_std *= 1.5
    cfg_cls, cls, _ = BASELINES[method]
    extra = {"init_steps": 4} if method == "diffusion_es" else {}
    alone = [cls(ToyProblem(skill_target, n_envs=5), cfg_cls(samples=5, budget=30, seed=round_seed(4, r), **extra),
                 skills=sk).run() for r, sk in enumerate((skills, second))]
    mixed = [cls(ToyProblem(skill_target, n_envs=5), cfg_cls(samples=5, budget=30, seed=round_seed(4, 1), **extra),
                 skills=skills).run()]
    assert alone[1].cost != mixed[0].cost  # the second skills make another run
    cfg = cfg_cls(samples=5, budget=60, seed=4, run_budget=30, second_ldm_rounds=(1,), **extra)
    make = lambda c, sk=skills: cls(ToyProblem(skill_target, n_envs=5), c, skills=sk)
    res = run_in_rounds(make, cfg, second_skills=second)
    best = min(alone, key=lambda a: a.cost)
    assert res.cost == best.cost and np.array_equal(res.actions, best.actions)
    n0 = len(alone[0].history)  # round 1's records are the second skills' run's, batch for batch
    assert [h.batch_best for h in res.history[n0:]] == [h.batch_best for h in alone[1].history]
    assert [h.batch_best for h in res.history[:n0]] == [h.batch_best for h in alone[0].history]
    with pytest.raises(ValueError, match="second_ldm_rounds"):
        run_in_rounds(make, cfg)


def test_diffusion_es_draws_a_share_of_its_population_from_a_second_ldm_and_each_member_keeps_its_ldm(
        skills, skill_target):
    """first_second_ldm: the last members of the initial population are the second LDM's (read in the LDM's
    units), the others the ones a run without them draws; every later member descended from one of them is
    mutated by the second LDM, the others by the LDM. The second LDM here predicts one constant clean latent, so
    its members decode to one known trajectory at every generation."""
    from dcubed_ros.optim.baselines.diffusion_es import DiffusionES, DiffusionESConfig
    from dcubed_ros.skills.pretrained import ReframedLDM, load_second_ldm, shipped_dir

    second = load_second_ldm(shipped_dir("quick") / "ldm.pt", skills)
    second.ldm.latent_mean += 0.5  # its own statistics: reading its members in the LDM's units must undo them
    second.ldm.latent_std *= 1.5
    second.ldm.predict_x0 = lambda z, i, clip=None: torch.full_like(z, 0.3)
    own = torch.full((1, skills.n_latents, skills.latent_dim), 0.3)
    theirs = latents_to_actions(skills, ReframedLDM(second.ldm, skills.ldm).to_frame(own)[:, None], True)[0]
    kw = dict(samples=5, budget=30, seed=4, init_steps=4, temperature=1.0)
    plain, mixed = RecordingToy(skill_target, n_envs=5), RecordingToy(skill_target, n_envs=5)
    DiffusionES(plain, DiffusionESConfig(**kw), skills=skills).run()
    res = DiffusionES(mixed, DiffusionESConfig(**kw, first_second_ldm=2), skills=skills, second_ldm=second).run()
    assert res.evaluations == 30 and len(mixed.seen) == 6
    np.testing.assert_allclose(mixed.seen[0][:3], plain.seen[0][:3], atol=1e-6)  # the LDM's members as without
    is_theirs = [np.abs(batch - theirs).max(axis=(1, 2)) < 1e-5 for batch in mixed.seen]
    assert list(is_theirs[0]) == [False, False, False, True, True]
    later = np.concatenate(is_theirs[1:])
    assert later.any() and not later.all()  # both LDMs' lines live on, and each keeps its own LDM's mutations
    assert not any(np.abs(b - theirs).max(axis=(1, 2)).min() < 1e-5 for b in plain.seen)
    with pytest.raises(ValueError, match="second LDM"):
        DiffusionES(RecordingToy(skill_target, n_envs=5), DiffusionESConfig(**kw, first_second_ldm=2), skills=skills)
    with pytest.raises(ValueError, match="choose one"):
        DiffusionESConfig(first_second_ldm=2, second_ldm_rounds=(1,))


def test_a_cancelled_run_in_rounds_stops_in_its_round():
    prob = ToyProblem(np.full((150, 16), 0.3), n_envs=5)
    res = run_in_rounds(lambda c: MPPI(prob, c), MPPIConfig(samples=5, budget=60, run_budget=20),
                        should_stop=lambda: True)
    assert res.cancelled and res.evaluations == prob.evaluations == 5 and len(res.history) == 1
    with pytest.raises(ValueError, match="MPPIConfig: run_budget must be 0"):
        run_in_rounds(lambda c: MPPI(prob, c), MPPIConfig(samples=5, budget=60, run_budget=-30))


def test_a_baselines_rounds_are_part_of_its_settings_where_they_split_the_budget(monkeypatch):
    """A row at 90 with rounds is another measurement than one without; at 30 (one round) it is the same."""
    plain = {b: settings_digest("diffusion_es", "quick", "bun", budget=b) for b in (30, 90)}
    quick = config.profile("quick")
    optim = {**quick["optim"], "diffusion_es": {**quick["optim"]["diffusion_es"], "run_budget": 30}}
    monkeypatch.setattr(config, "profile", lambda name: {**quick, "optim": optim})
    assert settings_digest("diffusion_es", "quick", "bun", budget=30) == plain[30]
    assert settings_digest("diffusion_es", "quick", "bun", budget=90) != plain[90]


def test_the_planner_knows_every_baseline_and_its_profile_settings():
    for method, (cfg_cls, _, _) in BASELINES.items():
        assert method in METHODS
        for profile in ("quick", "paper"):
            cfg = cfg_cls(**optimiser_settings(method, profile))
            assert cfg.budget >= baseline_batch(cfg)


@pytest.fixture(scope="module")
def flip():
    prob = Problem("flip", 2, "quick", n_envs=2, arch="cpu")
    yield prob
    prob.close()


@pytest.mark.parametrize("method,budget,extra", [("mppi", 2, {}), ("skill_mppi", 2, {}),
                                                 ("diffusion_es", 4, {"init_steps": 2})])
def test_one_iteration_on_the_flip_task(flip, skills, method, budget, extra):
    cfg_cls, cls, _ = BASELINES[method]
    before = flip.evaluations
    res = cls(flip, cfg_cls(samples=2, budget=budget, **extra), skills=skills).run()
    assert flip.evaluations - before == res.evaluations == budget
    assert res.actions.shape == (150, 16) and np.abs(res.actions).max() <= 1.0  # flip: fixed base, 16 joints
    assert np.isfinite(res.cost) and res.history[-1].best_cost == res.cost


def test_holding_still_scores_the_dough_settling_by_itself(flip):
    """The table's floor: the plan of no motion, at any budget one rollout, scores what the forward simulator
    gives the zero action sequence."""
    from dcubed_ros.optim.planning import PlanRequest, make_plan

    plan = make_plan(PlanRequest("flip", 2, "hold_still", "quick", budget=30, arch="cpu"))
    assert plan.evaluations == 1 and not plan.actions.any() and plan.actions.shape == (150, 16)
    dT = float(flip.metric(flip.rollout(np.zeros((2, 150, 16)))[0]))
    assert plan.final_distance == pytest.approx(dT, rel=1e-5)
    assert plan.improvement == pytest.approx(max(0.0, (flip.d0 - dT) / flip.d0), rel=1e-5)


def test_a_baseline_plan_with_screening_builds_the_screening_simulator(monkeypatch):
    """With `screen: true` in a baseline's profile settings the planner hands it a screening simulator, and
    the plan is charged its screening rollouts at optim.screen_rollout_cost, within its budget."""
    from dcubed_ros.optim.planning import PlanRequest, baseline_config, make_plan

    prof = config.profile("quick")
    optim = {**prof["optim"], "skill_mppi": {**prof["optim"]["skill_mppi"], "screen": True}}
    monkeypatch.setattr(config, "profile", lambda name: {**prof, "optim": optim})
    req = PlanRequest("flip", 2, "skill_mppi", "quick", seed=0, budget=8, arch="cpu", samples=4)
    cfg, cost = baseline_config(req), prof["optim"]["screen_rollout_cost"]
    assert cfg.screen_cost == cost and cfg.screened_count() == int(2 / cost)  # (4 - 2 kept) / cost
    plan = make_plan(req)
    charged = cfg.screened_count() * cost + 2
    assert plan.history[0]["evaluations"] == pytest.approx(charged)
    assert plan.evaluations == pytest.approx(charged + 4) and charged + 4 <= 8
    assert plan.actions.shape == (150, 16) and np.isfinite(plan.final_distance)


@pytest.mark.parametrize("method,budget", [("grad_opt", 1)])
def test_the_gradient_methods_run_on_the_flip_task(skills, method, budget):
    """One real pass through the differentiable simulator: the best trajectory's recorded cost is what the
    forward simulator gives it (the two programs agree). It runs two lanes (goals 2 and 0) side by side, as
    the evaluation runs its cells: each lane's cost is its own goal's. (A pass of two lanes costs about 45 s
    here; carrying on a group cut off part way, and ldm_guidance's own steps and lanes, go through the same
    DifferentiableProblem and run_lanes and are tested above on the toy problems.)"""
    from dcubed_ros.optim.problem import DifferentiableProblem

    cfg_cls, cls, _ = BASELINES[method]
    cfg = cfg_cls(budget=budget)
    samples = baseline_batch(cfg)
    goals = [2, 0]
    dprob = DifferentiableProblem("flip", 2, "quick", n_envs=samples, arch="cpu", lane_goals=goals)
    checks = [Problem("flip", g, "quick", n_envs=1, arch="cpu") for g in goals]
    try:
        results = cls(dprob, cfg, skills=skills).run_lanes([0, 1])
        assert dprob.evaluations == budget * len(goals)
        for res, check in zip(results, checks):
            assert res.evaluations == budget
            assert res.actions.shape == (150, 16) and np.abs(res.actions).max() <= 1.0
            assert check.evaluate(res.actions[None])[0] == pytest.approx(res.cost, rel=1e-3)
        # the goals differ enough that a lane scored against the other goal would show
        assert checks[1].evaluate(results[0].actions[None])[0] != pytest.approx(results[0].cost, rel=1e-2)
    finally:
        dprob.close()
        for check in checks:
            check.close()
