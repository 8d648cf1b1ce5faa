"""D-Cubed (Algorithm 1) on a real task with the shipped quick skills: a small budget, checked for what the
planner relies on (valid actions, monotone best cost, exact budget accounting, cancellation)."""
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dcubed_ros.optim.dcubed import DCubed, DCubedConfig, strided_schedule
from dcubed_ros.optim.problem import Problem
from dcubed_ros.skills.pretrained import load_skills


@pytest.fixture(scope="module")
def setup():
    skills = load_skills("quick")
    prob, mean_prob = Problem("flip", 2, "quick", n_envs=2, arch="cpu"), Problem("flip", 2, "quick", 1, arch="cpu")
    yield skills, prob, mean_prob
    prob.close()
    mean_prob.close()


def test_strided_schedule_matches_the_full_posterior_when_not_strided():
    skills = load_skills("quick")
    ldm = skills.ldm
    taus, coefs = strided_schedule(ldm.alphas_cumprod, ldm.n_steps)
    assert taus == list(range(ldm.n_steps - 1, -1, -1))
    for t, (c0, ct, var) in zip(taus[:5] + taus[-5:], coefs[:5] + coefs[-5:]):
        assert c0 == pytest.approx(ldm.coef_x0[t].item(), rel=1e-4, abs=1e-7)
        assert ct == pytest.approx(ldm.coef_xt[t].item(), rel=1e-4, abs=1e-7)
        assert var == pytest.approx(ldm.posterior_variance[t].item(), rel=1e-4, abs=1e-9)
    taus, coefs = strided_schedule(ldm.alphas_cumprod, 4)
    assert taus[0] == ldm.n_steps - 1 and taus[-1] == 0 and len(taus) == 4
    assert coefs[-1][2] == pytest.approx(0.0, abs=1e-9)  # the last step is deterministic


def test_dcubed_returns_the_best_trajectory_it_evaluated(setup):
    skills, prob, mean_prob = setup
    seen = []
    res = DCubed(skills, prob, mean_prob, DCubedConfig(samples=2, reverse_steps=2, seed=1)).run(progress=seen.append)
    assert res.actions.shape == (150, 16) and np.abs(res.actions).max() <= 1.0  # flip: fixed base, 16 joints
    assert res.evaluations == 2 * (2 + 1) == seen[-1].evaluations
    best = [r.best_cost for r in seen]
    assert all(b1 <= b0 for b0, b1 in zip(best, best[1:])) and res.cost == best[-1]
    # the returned actions reproduce their recorded cost (the CPU simulator is deterministic) and no step's
    # candidates or mean did better
    assert mean_prob.evaluate(res.actions[None])[0] == pytest.approx(res.cost, rel=1e-6)
    assert res.cost <= min(min(r.batch_best, r.current_cost) for r in seen)


def test_paper_return_value_is_the_best_mean(setup):
    skills, prob, mean_prob = setup
    seen = []
    cfg = DCubedConfig(samples=2, reverse_steps=2, seed=1, return_best_evaluated=False)
    res = DCubed(skills, prob, mean_prob, cfg).run(progress=seen.append)
    assert res.cost == min(r.current_cost for r in seen)  # C_best: the predicted means' costs only
    assert mean_prob.evaluate(res.actions[None])[0] == pytest.approx(res.cost, rel=1e-6)


def test_cancel_stops_after_the_current_step(setup):
    skills, prob, mean_prob = setup
    res = DCubed(skills, prob, mean_prob, DCubedConfig(samples=2, reverse_steps=5)).run(should_stop=lambda: True)
    assert res.cancelled and len(res.history) == 1 and res.evaluations == 3
    assert np.all(np.isfinite(res.actions))


def test_wrong_batch_is_refused(setup):
    skills, prob, mean_prob = setup
    with pytest.raises(ValueError, match="candidates"):
        DCubed(skills, prob, mean_prob, DCubedConfig(samples=4))


def test_dcubed_strictly_improves_on_its_initial_best(setup):
    skills, prob, mean_prob = setup
    seen = []
    DCubed(skills, prob, mean_prob, DCubedConfig(samples=2, reverse_steps=3, seed=0)).run(progress=seen.append)
    assert seen[-1].best_cost < seen[0].batch_best  # lower than the best of the initial samples


class CountingToy:
    """A cost that records every trajectory it is asked about (D-Cubed's problem interface)."""

    def __init__(self, n_envs):
        self.n_envs, self.horizon, self.d0_in_loop = n_envs, 150, 1.0
        self.spec = SimpleNamespace(n_hands=1, fixed_base=False)
        self.seen = []

    def evaluate(self, actions):
        self.seen.append(np.array(actions))
        return np.abs(actions).mean(axis=(1, 2))


def test_one_sample_without_selection_is_plain_ancestral_sampling():
    """B = 1, mu_best always the latest mean, all 200 trained steps: the returned trajectory is the decoding
    of the LDM's own ancestral sample drawn with the same seed (noise for noise)."""
    skills = load_skills("quick")
    cfg = DCubedConfig(samples=1, reverse_steps=skills.n_steps, seed=5, clip_x0=None, select=False,
                       return_best_evaluated=False)
    res = DCubed(skills, CountingToy(1), CountingToy(1), cfg).run()
    z = skills.sample(1, torch.Generator().manual_seed(5))
    np.testing.assert_allclose(res.actions, skills.decode(z)[0].numpy(), atol=1e-5)
    # with selection the same run keeps a better mean and ends elsewhere
    selected = DCubed(skills, CountingToy(1), CountingToy(1), DCubedConfig(
        samples=1, reverse_steps=skills.n_steps, seed=5, clip_x0=None, return_best_evaluated=False)).run()
    assert np.abs(selected.actions - res.actions).max() > 1e-3


class ToyGradient(CountingToy):
    """CountingToy's cost as a torch function too (DifferentiableProblem's interface)."""

    def costs(self, actions):
        self.seen.append(actions.detach().numpy())
        return actions.abs().mean(dim=(1, 2))


def test_gradient_guided_ablation_charges_its_gradient_rollouts_and_moves_the_centre():
    skills = load_skills("quick")
    cfg = DCubedConfig(samples=2, reverse_steps=4, seed=3, guidance_scale=50.0)
    assert [cfg.guided(k, 4) for k in (1, 2, 3, 4)] == [False, False, True, False]  # second half, not the last
    assert cfg.rollouts(4) == 4 * 3 + 1 and cfg.steps_for_budget(13) == 4 and cfg.steps_for_budget(12) == 3
    grad_problem = ToyGradient(1)
    res = DCubed(skills, CountingToy(2), CountingToy(1), cfg, grad_problem).run()
    assert res.evaluations == 13 and len(grad_problem.seen) == 1
    plain = DCubed(skills, CountingToy(2), CountingToy(1), DCubedConfig(samples=2, reverse_steps=4, seed=3)).run()
    assert np.abs(res.actions - plain.actions).max() > 1e-4  # the last step started from a guided centre
    with pytest.raises(ValueError, match="differentiable problem"):
        DCubed(skills, CountingToy(2), CountingToy(1), cfg)


def test_the_raw_action_ablation_plans_through_the_planner():
    from dcubed_ros.optim.planning import PlanRequest, make_plan

    plan = make_plan(PlanRequest("flip", 2, "dcubed_raw", "quick", seed=0, budget=3, arch="cpu", samples=2))
    assert plan.evaluations == 3 and plan.actions.shape == (150, 16) and np.isfinite(plan.final_distance)
